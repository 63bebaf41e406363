"""Whole estimates (root part and every child) of the registered methods.

One round: ``method.estimate(model, observation)`` on every bench case (conftest.py: one test case
per category of data/builtin), what ``Estimate.time_s`` counts: model loading, imports and the
method's construction stay outside. Local methods get the refine protocol's seeded init; the
global ones (``fpfh-ransac+icp``) get no init. One warm-up round first (imports, the checkpoint,
per-model caches), then ``ROUNDS`` rounds. The child solvers are compared by their rows:
``icp+gtsam`` (GTSAM joint solve) against ``icp+energy`` (the per-child energy) on the same root
registrar. Errors of the same methods: ``artpose evaluate --methods ...``.
"""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.benchmark(group="estimate")

ROUNDS = 3
METHODS = [
    ("icp+gtsam", "refine"),
    ("icp+energy", "refine"),
    ("kiss-icp+gtsam", "refine"),
    ("greedy+gtsam", "refine"),
    ("reaper+gtsam", "refine"),
    ("reaper-fast", "refine"),
    ("fpfh-ransac+icp", "global"),
]


@pytest.mark.parametrize(("method", "protocol"), METHODS, ids=[f"{m}-{p}" for m, p in METHODS])
def test_estimate(benchmark, protocol_inputs, method, protocol):
    from artpose.registry import get_method

    inputs = protocol_inputs(protocol)
    runner = get_method(method)
    pairs = list(zip(inputs.models, inputs.observations))
    benchmark.extra_info.update(method=method, **inputs.sizes())

    estimates = benchmark.pedantic(lambda: [runner.estimate(model, obs) for model, obs in pairs],
                                   rounds=ROUNDS, warmup_rounds=1, iterations=1)
    assert [set(e.camera_T_link) for e in estimates] == [set(m.link_names) for m in inputs.models]
