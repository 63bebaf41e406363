"""ReAPER's root registration against the greedy agent, on the root parts of the bench cases.

One round: the root registrar of each named method (``get_method(name).root_registrar``: the
method's own settings, e.g. reaper-fast's four levels and polish), built fresh per problem before
the round, registers the root part's mesh sampled with 8192 points and their triangles' normals
(what the Estimator gives the reaper methods; the greedy agent keeps 4096 of them) to the observed
root points from the refine protocol's init (conftest.py, ``bench_problems``). One warm-up round
(torch's first calls). Whole estimates of the same methods: bench_estimate.py; their errors,
ablations included (method options): ``artpose evaluate``.
"""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.benchmark(group="reaper root registration")

ROUNDS = 5
SOURCE_POINTS = 8192
METHODS = ["reaper", "reaper-fast", "greedy"]


@pytest.mark.parametrize("method", METHODS)
def test_root_registration(benchmark, bench_problems, method):
    from artpose.registration import register_with_normals
    from artpose.registry import get_method

    problems = bench_problems(SOURCE_POINTS, with_normals=True)

    def fresh():
        return ([get_method(method).root_registrar for _ in problems],), {}

    def one_pass(registrars):
        return [register_with_normals(registrar, source, target, init, normals)
                for registrar, (_, source, target, _, _, init, normals) in zip(registrars, problems)]

    benchmark.extra_info.update(method=method, **problems.sizes())
    results = benchmark.pedantic(one_pass, setup=fresh, rounds=ROUNDS, warmup_rounds=1, iterations=1)
    assert len(results) == len(problems)
