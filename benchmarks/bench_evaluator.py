"""What the evaluator adds to the methods' own time, and the cost of scoring one estimate.

``test_evaluator_overhead``: one round is a fresh ``evaluation.evaluate`` run of ``icp+gtsam``
over the bench cases (conftest.py) into a new folder, with the in-process backend (workers 1), so
nothing runs in parallel and the difference to the estimates' own time is the evaluator: loading
models, observations and ground truth, the protocol, scoring, writing results.jsonl, the final
sort. ``extra_info`` holds the overhead figures of the last round (:func:`overhead_of`): overhead
= (wall time - the estimates' ``time_s`` - method set-up) / the estimates' ``time_s``. Method
set-up (``method_setup_s``: building a method once per worker) is the method's cost outside its
estimate time, apart. ``in_worker_overhead_frac`` is the per-record share
(``eval_time_s - time_s - method_setup_s``), the part that matters for the process backend.

``test_scoring``: one round scores the ground truth of every bench case against itself
(``evaluation.metrics.score_estimate``).
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest

pytestmark = pytest.mark.benchmark(group="evaluator")

METHOD = "icp+gtsam"


def overhead_of(records, wall_s: float, workers: int, **info) -> dict:
    """Overhead figures of a run's records (see the module docstring); fractions of the
    estimates' summed ``time_s``, per-record figures in ms."""
    ok = [r for r in records if r["status"] == "ok"]
    method_s = float(sum(r["time_s"] for r in ok))
    setup_s = float(sum(r.get("method_setup_s", 0.0) for r in records))
    in_worker = float(sum(r["eval_time_s"] - r["time_s"] - r.get("method_setup_s", 0.0) for r in ok))
    return {
        **info, "records": len(records), "failed": len(records) - len(ok), "workers": workers, "wall_s": wall_s,
        "method_s": method_s, "method_setup_s": setup_s,
        # the evaluator starts at most one worker per record
        "overhead_frac": (min(workers, max(1, len(records))) * wall_s - method_s - setup_s) / method_s,
        "in_worker_overhead_frac": in_worker / method_s,
        "per_record_overhead_ms": 1000 * float(np.median([r["eval_time_s"] - r["time_s"] - r.get("method_setup_s", 0.0)
                                                          for r in ok])),
    }


def test_evaluator_overhead(benchmark, bench_cases, tmp_path):
    import artpose.urdf  # noqa: F401  (the model reader's imports are not evaluation work)
    from artpose.registry import load_plugins
    from evaluation import evaluate

    load_plugins()
    folders = (tmp_path / f"run{i}" for i in itertools.count())
    run = benchmark.pedantic(lambda: evaluate(bench_cases, [METHOD], next(folders), workers=1, backend="process"),
                             rounds=3, iterations=1)
    figures = overhead_of(run.records, run.wall_s, 1, method=METHOD, cases=len(bench_cases))
    benchmark.extra_info.update(figures, case_ids=[c.id for c in bench_cases])
    assert figures["records"] == len(bench_cases) and figures["failed"] == 0


def test_scoring(benchmark, bench_cases):
    from evaluation.metrics import ModelReference, score_estimate

    inputs = []
    for case in bench_cases:
        model, truth = case.load_model(), case.load_ground_truth()
        inputs.append((ModelReference(model), truth, case.load_observation()))
    benchmark.extra_info.update(cases=len(inputs), points=int(sum(len(obs.points) for _, _, obs in inputs)),
                                links=int(sum(len(truth.camera_T_link) for _, truth, _ in inputs)))

    scores = benchmark(lambda: [score_estimate(ref, truth.camera_T_link, truth.joints, truth, obs)
                                for ref, truth, obs in inputs])
    assert all(p.rot_err_deg < 1e-3 for s in scores for p in s.parts)
