"""The dense (A-NCSH-style) and keypoint (OMAD-style) rows, cold, under both protocols.

One round: ``method.estimate(model, observation)`` on every bench case (conftest.py) with a
freshly built method and freshly loaded models, so the model-side features (cached per model
object) are computed inside the timed call, as the paper's per-object times are; the protocol's
observation (refine: the seeded init; global: none). Loading the models and building the method
happen before each round, outside the timing; one estimate before the rounds takes the imports.
``extra_info["paper_time_s"]``: the paper's per-object range of the method it follows (Table 1).
Errors of the same rows: ``artpose evaluate --methods dense,keypoint --protocol both``.
"""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.benchmark(group="dense / keypoint (cold)")

ROUNDS = 2
PAPER_TIME_S = {"dense": (6.6, 16.5), "keypoint": (1.6, 2.5)}  # A-NCSH, OMAD (Table 1)


@pytest.mark.parametrize("protocol", ["refine", "global"])
@pytest.mark.parametrize("method", ["dense", "keypoint"])
def test_estimate_cold(benchmark, protocol_inputs, method, protocol):
    from artpose.registry import get_method
    from artpose.urdf import load_model

    inputs = protocol_inputs(protocol)
    get_method(method).estimate(load_model(inputs.cases[0].model_path), inputs.observations[0])  # imports

    def fresh():
        return (get_method(method), [load_model(case.model_path) for case in inputs.cases]), {}

    def one_pass(runner, models):
        return [runner.estimate(model, obs) for model, obs in zip(models, inputs.observations)]

    benchmark.extra_info.update(method=method, paper_time_s=list(PAPER_TIME_S[method]), **inputs.sizes())
    estimates = benchmark.pedantic(one_pass, setup=fresh, rounds=ROUNDS, iterations=1)
    assert [set(e.camera_T_link) for e in estimates] == [set(m.link_names) for m in inputs.models]
