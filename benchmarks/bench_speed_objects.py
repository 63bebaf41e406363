"""Whole estimates on real-sized many-part objects: the refine chain's speed targets.

One round: ``method.estimate(model, observation)`` on every case of a speed split
(:func:`evaluation.speed.speed_split`: procedural cabinets of 6, 10 and 15 parts, four 4096-point
views each, 640 x 480 camera, the built-in benchmark's sensor noise; quick: the 6-part cabinet,
one view), under the refine protocol's init. The objects are made once per session in a
temporary folder (a few seconds). One warm-up round, then ``ROUNDS`` rounds. The per-stage
breakdown of the same estimates: ``artpose profile`` (evaluation.speed). Compare two commits::

    pytest benchmarks/bench_speed_objects.py --benchmark-only --benchmark-json runs/speed-a.json
    git checkout other-commit
    pytest benchmarks/bench_speed_objects.py --benchmark-only --benchmark-json runs/speed-b.json
    pytest-benchmark compare runs/speed-a.json runs/speed-b.json --group-by=group --sort=name
"""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.benchmark(group="speed-objects")

ROUNDS = 3
METHODS = ("icp+gtsam", "reaper-fast")


@pytest.fixture(scope="module")
def speed_pairs(tmp_path_factory, quick):
    """(model, observation with the refine init) of every case of the speed split."""
    from evaluation.speed import refine_pairs, speed_split

    parts, views = ((6,), 1) if quick else ((6, 10, 15), 4)
    split = speed_split(tmp_path_factory.mktemp("speed-objects"), parts, 4096, views)
    return [(model, observation) for _, model, observation in refine_pairs(split)]


@pytest.mark.parametrize("method", METHODS)
def test_estimate_many_parts(benchmark, speed_pairs, method):
    from artpose.registry import get_method

    runner = get_method(method)
    benchmark.extra_info.update(method=method, cases=len(speed_pairs),
                                points=int(sum(len(o.points) for _, o in speed_pairs)),
                                parts=int(sum(len(m.parts) for m, _ in speed_pairs)))
    estimates = benchmark.pedantic(lambda: [runner.estimate(model, obs) for model, obs in speed_pairs],
                                   rounds=ROUNDS, warmup_rounds=1, iterations=1)
    assert [set(e.camera_T_link) for e in estimates] == [set(m.link_names) for m, _ in speed_pairs]
