"""What the evaluator adds to the methods' own time (target: < 5 %).

Run:  OMP_NUM_THREADS=1 nice python benchmarks/bench_evaluator.py [--split-dir data/builtin]
      [--methods icp+gtsam,greedy+gtsam] [--per-category 2] [--workers 1]
or, timed by pytest-benchmark (a tiny split it makes itself):
      OMP_NUM_THREADS=1 nice python -m pytest benchmarks/bench_evaluator.py -o python_files=bench_*.py --benchmark-enable

Overhead = (evaluator wall time - sum of the estimates' time_s - method set-up) / sum of time_s,
over a fresh run with the in-process backend (workers 1), so nothing runs in parallel and the
difference is the evaluator: loading models, observations and ground truth, the protocol,
scoring, writing results.jsonl, the final sort (the report is written afterwards and is not part
of the run). Method set-up (``method_setup_s``: building a method once per worker, e.g. loading a
checkpoint) is the method's cost outside its estimate time and is reported on its own. The
per-record in-worker share (``eval_time_s - time_s - method_setup_s``) is printed too; for the
process backend it is the part that matters. ``--run-dir`` gives the same figures for a finished
run folder (e.g. runs/benchmark). With W workers the wall-based figure is
(W x wall - time_s - set-up) / time_s: it also holds the idle tail when one worker ends first.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.benchmark import subsample  # noqa: E402
from evaluation.evaluator import evaluate  # noqa: E402


def measure_overhead(cases, methods, out_dir: Path, workers: int = 1) -> dict:
    """Run ``methods`` over ``cases`` into a fresh ``out_dir``; return the overhead figures.
    Method plugins and the model reader are imported first: imports are not evaluation work."""
    import artpose.urdf  # noqa: F401  (the model reader's imports: trimesh takes ~1 s once per process)
    from artpose.registry import load_plugins

    load_plugins()
    run = evaluate(cases, methods, out_dir, workers=workers, backend="process")
    return overhead_of(run.records, run.wall_s, workers, cases=len(cases), methods=list(methods))


def overhead_of(records, wall_s: float, workers: int, **info) -> dict:
    """Overhead figures of a run's records (see the module docstring)."""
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


def overhead_of_run_dir(run_dir: Path, wall_s: float, workers: int) -> dict:
    """Overhead figures of a finished run folder (``wall_s`` of the evaluation as printed by the CLI)."""
    from evaluation.evaluator import read_records

    return overhead_of(read_records(Path(run_dir) / "results.jsonl"), wall_s, workers, run=str(run_dir))


def _tiny_split(root: Path) -> Path:
    from artpose.data import make_split

    make_split(root, ["oven", "laptop"], instances=1, views=2, seed=0)
    return root


# --------------------------------------------------------------------------- pytest-benchmark
def test_evaluator_overhead(benchmark, tmp_path):
    from artpose.data import load_split

    cases = load_split(_tiny_split(tmp_path / "split"))
    counter = iter(range(1000))
    figures = benchmark.pedantic(lambda: measure_overhead(cases, ["icp+gtsam"], tmp_path / f"run{next(counter)}"),
                                 rounds=3, iterations=1)
    benchmark.extra_info.update({k: v for k, v in figures.items() if k != "methods"})


def test_scoring_one_estimate(benchmark, tmp_path):
    from artpose.data import load_split
    from evaluation.metrics import ModelReference, score_estimate

    case = load_split(_tiny_split(tmp_path / "split"))[0]
    model, truth, obs = case.load_model(), case.load_ground_truth(), case.load_observation()
    reference = ModelReference(model)
    benchmark(score_estimate, reference, truth.camera_T_link, truth.joints, truth, obs)


# --------------------------------------------------------------------------- script
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split-dir", type=Path, default=Path("data/builtin"))
    parser.add_argument("--methods", default="icp+gtsam,greedy+gtsam")
    parser.add_argument("--per-category", type=int, default=2)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--run-dir", type=Path, help="Figures of an existing run folder instead of a new run "
                        "(give --wall-s, the evaluation time the CLI printed, and --workers)")
    parser.add_argument("--wall-s", type=float)
    args = parser.parse_args()
    if args.run_dir:
        figures = overhead_of_run_dir(args.run_dir, args.wall_s, args.workers)
        for key, value in figures.items():
            print(f"{key:<26} {value:.4f}" if isinstance(value, float) else f"{key:<26} {value}")
        return
    from artpose.data import load_split

    cases = subsample(load_split(args.split_dir), args.per_category)
    with tempfile.TemporaryDirectory() as tmp:
        figures = measure_overhead(cases, args.methods.split(","), Path(tmp) / "run", args.workers)
    for key, value in figures.items():
        print(f"{key:<26} {value:.4f}" if isinstance(value, float) else f"{key:<26} {value}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
