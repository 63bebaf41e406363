"""The greedy chamfer-descent agent on the root parts of the bench cases, by variant.

One round: a fresh ``GreedyAgent(scale=object diagonal, **variant)`` per problem (built before
the round, outside the timing; fresh, so no source field is cached from an earlier round)
registers the root part's mesh, sampled with 4096 points, to the observed root points from the
refine protocol's init (conftest.py, ``bench_problems``). Variants: the default distance field
against exact KD-tree distances (``distance="exact"``) and the two-sided chamfer
(``chamfer_mode="two-sided"``). Errors of the agent: ``artpose evaluate --methods greedy+gtsam``.
"""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.benchmark(group="greedy root registration")

SOURCE_POINTS = 4096
VARIANTS = {"field": {}, "exact": {"distance": "exact"}, "two-sided": {"chamfer_mode": "two-sided"}}
ROUNDS = {"field": 3, "exact": 3, "two-sided": 1}  # the two-sided pass is by far the slowest: one round


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_greedy_register(benchmark, bench_problems, variant):
    from baselines.greedy import GreedyAgent

    problems = bench_problems(SOURCE_POINTS)
    options = VARIANTS[variant]

    def fresh():
        return ([GreedyAgent(scale=diagonal, **options) for _, _, _, _, diagonal, _ in problems],), {}

    def one_pass(agents):
        return [agent.register(source, target, init)
                for agent, (_, source, target, _, _, init) in zip(agents, problems)]

    benchmark.extra_info.update(method="greedy", variant=variant, options=options, **problems.sizes())
    results = benchmark.pedantic(one_pass, setup=fresh, rounds=ROUNDS[variant], iterations=1)
    assert len(results) == len(problems)
