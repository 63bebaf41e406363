"""Cost of one procedural instance (pytest-benchmark): ``make_instance`` (draw, triangulate, write
the PartNet-Mobility folder) and ``load_model`` (read it back through the URDF reader, meshes
included; the reader's mesh cache is cleared each round so files are really parsed).

Run:  OMP_NUM_THREADS=1 nice .venv/bin/python -m pytest benchmarks/bench_shapes.py --benchmark-enable -q -p no:randomly
"""
from __future__ import annotations

import itertools

import pytest

from artpose.shapes import CATEGORIES, make_instance
from artpose.urdf import _read_mesh_cached, load_model


@pytest.mark.parametrize("category", CATEGORIES)
def test_make_and_load(benchmark, tmp_path, category):
    seeds = itertools.count()

    def make_and_load():
        _read_mesh_cached.cache_clear()
        return load_model(make_instance(category, next(seeds), tmp_path / category))

    model = benchmark(make_and_load)
    benchmark.extra_info["triangles"] = sum(len(p.mesh.faces) for p in model.parts)
    assert model.category == category
