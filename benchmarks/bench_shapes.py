"""Cost of one procedural instance: ``make_instance`` (draw, triangulate, write the
PartNet-Mobility folder) and ``load_model`` (read it back through the URDF reader, meshes
included), per category. Each round writes a new seed's instance to a new folder, so the reader's
mesh cache (keyed by file) never answers and the files are really parsed.
"""
from __future__ import annotations

import itertools

import pytest

from artpose.shapes import CATEGORIES

pytestmark = pytest.mark.benchmark(group="procedural instance")


@pytest.mark.parametrize("category", CATEGORIES)
def test_make_and_load(benchmark, tmp_path, category):
    from artpose.shapes import make_instance
    from artpose.urdf import load_model

    seeds = itertools.count()

    def make_and_load():
        seed = next(seeds)
        return load_model(make_instance(category, seed, tmp_path / f"{category}_{seed}"))

    model = benchmark(make_and_load)
    benchmark.extra_info.update(category=category, links=len(model.link_names),
                                triangles=sum(len(p.mesh.faces) for p in model.parts))
    assert model.category == category
