"""Greedy chamfer-descent agent on the root parts of a benchmark split (refine protocol).

Run:  OMP_NUM_THREADS=1 python benchmarks/bench_greedy.py [--split-dir data/builtin] [--split test]
      OMP_NUM_THREADS=1 python benchmarks/bench_greedy.py --registration-table [--trials 2]
         (the greedy rows, its exact-KD and two-sided variants and ICP for reference, through
         benchmarks/bench_registration.py's ``run``, the "Root registration" protocol)

For every case: the source is the root part's mesh sampled with ``--source-points`` points (seeded
by the case id), the target the observed points labelled with the root part's links (<= 2048 in the
built-in split), the init the evaluator's refine perturbation (evaluation.protocols: rotation up to
30 degrees, translation up to 5 % of the object diagonal, seeded by (seed, case id)). The object
diagonal is given to the agent as its scale. Prints per-category and overall rotation error
(degrees), centroid translation error (% of the diagonal) and time per registration (ms): the
median over cases of the median over ``--repeats`` runs, and of the minimum (the best estimate of
the uncontended cost on a shared machine).
"""
from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict

import numpy as np

from artpose.geometry import rotation_error_deg, transform_points
from baselines.greedy import GreedyAgent
from evaluation.protocols import root_problems


def problem_row(case, source, target, truth, diagonal, init, result, times, cpu) -> dict:
    """One benchmark row: errors of ``result`` against ``truth`` and the wall / CPU seconds of its runs."""
    centre = source.mean(axis=0)[None]
    return {
        "case": case.id, "category": case.category, "target_points": len(target),
        "init_rotation_deg": float(rotation_error_deg(init, truth)),
        "rotation_deg": float(rotation_error_deg(result.target_T_source, truth)),
        "translation_frac": float(np.linalg.norm(transform_points(result.target_T_source, centre)
                                                 - transform_points(truth, centre)) / diagonal),
        "time_ms": 1e3 * float(np.median(times)), "time_min_ms": 1e3 * float(np.min(times)),
        "cpu_ms": 1e3 * float(np.median(cpu)), "steps": result.iterations, "converged": result.converged,
    }


def run(split_dir: str = "data/builtin", split: str = "test", source_points: int = 4096, repeats: int = 1,
        **agent_options) -> dict:
    rows = []
    for case, source, target, truth, diagonal, init in root_problems(split_dir, split, source_points):
        times, cpu = [], []
        for _ in range(repeats):
            agent = GreedyAgent(scale=diagonal, **agent_options)  # a fresh agent: no cached source fields
            start, cpu_start = time.perf_counter(), time.process_time()
            result = agent.register(source, target, init)
            times.append(time.perf_counter() - start)
            cpu.append(time.process_time() - cpu_start)
        rows.append(problem_row(case, source, target, truth, diagonal, init, result, times, cpu))
    return summarise(rows)


def summarise(rows: list[dict]) -> dict:
    groups = defaultdict(list)
    for r in rows:
        groups[r["category"]].append(r)
    groups["all"] = rows

    def stats(rs):
        rot = np.array([r["rotation_deg"] for r in rs])
        return {"cases": len(rs), "mean_rotation_deg": float(rot.mean()), "median_rotation_deg": float(np.median(rot)),
                "max_rotation_deg": float(rot.max()),
                "mean_translation_pct": 100 * float(np.mean([r["translation_frac"] for r in rs])),
                "median_time_ms": float(np.median([r["time_ms"] for r in rs])),
                "median_min_time_ms": float(np.median([r["time_min_ms"] for r in rs])),
                "median_cpu_ms": float(np.median([r["cpu_ms"] for r in rs])),
                "median_steps": float(np.median([r["steps"] for r in rs])),
                "converged": int(sum(r["converged"] for r in rs))}

    return {"per_category": {k: stats(v) for k, v in sorted(groups.items())}, "rows": rows}


def registration_table(split_dir: str, split: str, source_points: int, trials: int) -> str:
    """The greedy rows in bench_registration's table (warm/cold/CPU times, success rates)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_registration import format_markdown, run as run_registration

    from baselines.icp import Open3DICP

    rows = {
        "greedy": lambda s: GreedyAgent(scale=s),
        "greedy (distance=exact)": lambda s: GreedyAgent(scale=s, distance="exact"),
        "greedy (chamfer_mode=two-sided)": lambda s: GreedyAgent(scale=s, chamfer_mode="two-sided"),
        "icp (reference)": lambda s: Open3DICP("point-to-plane", scale=s),
    }
    report = run_registration(split_dir, rows, trials=trials, split=split, source_points=source_points)
    settings = report["settings"]
    return (format_markdown(report) + f"\n\n{settings['problems']} problems x {trials} trials, source points "
            f"{source_points}, load average {settings['load_average_1min_at_end']:.1f} on {settings['cpu_count']} CPUs")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split-dir", default="data/builtin")
    parser.add_argument("--split", default="test")
    parser.add_argument("--source-points", type=int, default=4096)
    parser.add_argument("--num-points", default="", help="target points per candidate: one count, or one per "
                        "level comma-separated (default: the agent's)")
    parser.add_argument("--chamfer-mode", default="target-to-source")
    parser.add_argument("--distance", default="field", help="field (distance-field chamfer) or exact (KD-tree)")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--json", default="")
    parser.add_argument("--registration-table", action="store_true")
    parser.add_argument("--trials", type=int, default=2)
    args = parser.parse_args()
    if args.registration_table:
        print(registration_table(args.split_dir, args.split, args.source_points, args.trials))
        return
    counts = [int(n) for n in args.num_points.split(",") if n]
    num_points = None if not counts else counts[0] if len(counts) == 1 else tuple(counts)
    out = run(args.split_dir, args.split, args.source_points, args.repeats, num_points=num_points,
              chamfer_mode=args.chamfer_mode, distance=args.distance)
    print(f"load average (1 min) at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs\n")
    print("| category | cases | mean rot (deg) | median rot (deg) | max rot (deg) | mean trans (% diag) | median time (ms) "
          "| median of per-case min time (ms) | median CPU time (ms) | median steps | converged |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, s in out["per_category"].items():
        print(f"| {name} | {s['cases']} | {s['mean_rotation_deg']:.2f} | {s['median_rotation_deg']:.2f} | "
              f"{s['max_rotation_deg']:.2f} | {s['mean_translation_pct']:.2f} | {s['median_time_ms']:.1f} | "
              f"{s['median_min_time_ms']:.1f} | {s['median_cpu_ms']:.1f} | "
              f"{s['median_steps']:.0f} | {s['converged']}/{s['cases']} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
