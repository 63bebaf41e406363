"""Root-part registration by each Registrar: speed (pytest-benchmark) and an accuracy table (script).

Speed, ``pytest benchmarks/bench_registration.py --benchmark-only``: the rows of ``SPEED_ROWS``
(factories of :func:`default_registrars`) on the root parts of the bench cases (conftest.py,
``bench_problems``: the root part's mesh sampled with 4096 points, the observed root points, the
refine protocol's init; global registrars get no init). ``test_register_cold``: one round is the
first call of a registrar built per problem before the round (it prepares the source: normals,
KD-tree, voxel maps, features); ``test_register_warm``: one round is a later call of registrars
that have seen their problem once.

Accuracy, as a script (these registrar variants are no registered method, so the evaluator does
not score them):

    OMP_NUM_THREADS=1 nice python benchmarks/bench_registration.py [--split-dir data/builtin]
      [--split test] [--trials 3] [--seed 0] [--methods icp,icp-p2p,kiss-icp,fpfh-ransac,...]
      [--scale object|source] [--json out.json]

For every case of the split: the source is the root part's mesh sampled with ``--source-points``
points (seeded by (seed, case id)), the target the observed points labelled with the root part's
links (<= 2048 in the built-in split). Local registrars start from the evaluator's refine
perturbation (evaluation.protocols: rotation up to 30 degrees, translation up to 5 % of the object
diagonal, seeded by (seed + trial, case id)); global ones get no initial pose (and run at most twice,
the second time warm). One registrar is built per case, so its first call (cold) prepares the source
and later calls reuse it; times are medians over the warm calls, the cold median beside them.
Reported: rotation error (degrees), translation error of the part's centroid (% of the object
diagonal), success at 5 degrees and 5 % of the diagonal, time per ``register`` call (ms, median over
calls: wall clock, and CPU time of this process).

``run(split_dir, registrars, ...)`` is the library entry: ``registrars`` maps a row name to a
factory ``scale -> Registrar`` (scale = the object diagonal, or None with ``scale="source"`` so the
registrar derives it from the source cloud), so other Registrars add their row the same way.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from artpose.geometry import rotation_error_deg, transform_points
from artpose.registration import GlobalThenLocal, Registrar
from evaluation.protocols import Protocol
from evaluation.protocols import root_problems as protocol_root_problems


SUCCESS_DEG = 5.0
SUCCESS_FRAC = 0.05


@dataclass
class RootProblem:
    """One root-part registration problem: model points (part frame), observed points (camera)."""

    case_id: str
    category: str
    source: np.ndarray
    target: np.ndarray
    true_target_T_source: np.ndarray
    diagonal: float


def root_problems(split_dir: str | Path, split: str = "test", source_points: int = 4096, seed: int = 0,
                  min_target: int = 16) -> Iterator[RootProblem]:
    """The root-part problem of every case with at least ``min_target`` observed root points
    (``evaluation.protocols.root_problems`` without the init)."""
    for case, source, target, camera_T_root, diagonal, _ in protocol_root_problems(split_dir, split, source_points,
                                                                                 min_target, seed):
        yield RootProblem(case.id, case.category, source, target, camera_T_root, diagonal)


def default_registrars() -> dict[str, Callable[[float | None], Registrar]]:
    """The classical rows: name -> factory(scale). ``-s2t`` rows run the other direction (full model
    moved onto the partial view; for KISS-ICP, the voxel map holds the observation)."""
    from baselines.fpfh import FPFHHypotheses, FPFHRansac
    from baselines.icp import Open3DICP
    from baselines.kiss import KissICPRegistrar

    return {
        "icp": lambda s: Open3DICP("point-to-plane", scale=s),
        "icp-restarts": lambda s: Open3DICP("point-to-plane", scale=s, restart_deg=15.0),
        "icp-restarts-512": lambda s: Open3DICP("point-to-plane", scale=s, restart_deg=15.0, max_points=512),
        "icp-plain": lambda s: Open3DICP("point-to-plane", None, scale=s),
        "icp-p2p": lambda s: Open3DICP("point-to-point", scale=s),
        "icp-s2t": lambda s: Open3DICP("point-to-plane", scale=s, direction="source-to-target"),
        "kiss-icp": lambda s: KissICPRegistrar(scale=s),
        "kiss-icp-s2t": lambda s: KissICPRegistrar(scale=s, direction="source-to-target"),
        "fpfh-ransac": lambda s: FPFHRansac(seed=0, scale=s),
        "fpfh-ransac+icp": lambda s: GlobalThenLocal(FPFHRansac(seed=0, scale=s), Open3DICP(scale=s)),
        "fpfh-multi+icp": lambda s: FPFHHypotheses(seed=0, scale=s),
    }


# --------------------------------------------------------------------------- speed (pytest-benchmark)
SPEED_ROWS = ("icp", "icp-plain", "icp-p2p", "kiss-icp", "fpfh-ransac", "fpfh-ransac+icp")
SPEED_ROUNDS = 3
SPEED_SOURCE_POINTS = 4096


def _register_all(registrars, problems) -> list:
    return [registrar.register(source, target, init if registrar.needs_init else None)
            for registrar, (_, source, target, _, _, init) in zip(registrars, problems)]


@pytest.mark.benchmark(group="root registration, cold")
@pytest.mark.parametrize("row", SPEED_ROWS)
def test_register_cold(benchmark, bench_problems, row):
    problems = bench_problems(SPEED_SOURCE_POINTS)
    factory = default_registrars()[row]

    def fresh():
        return ([factory(diagonal) for _, _, _, _, diagonal, _ in problems], problems), {}

    benchmark.extra_info.update(method=row, **problems.sizes())
    results = benchmark.pedantic(_register_all, setup=fresh, rounds=SPEED_ROUNDS, iterations=1)
    assert len(results) == len(problems)


@pytest.mark.benchmark(group="root registration, warm")
@pytest.mark.parametrize("row", SPEED_ROWS)
def test_register_warm(benchmark, bench_problems, row):
    problems = bench_problems(SPEED_SOURCE_POINTS)
    factory = default_registrars()[row]
    registrars = [factory(diagonal) for _, _, _, _, diagonal, _ in problems]
    _register_all(registrars, problems)  # the cold calls

    benchmark.extra_info.update(method=row, **problems.sizes())
    results = benchmark.pedantic(_register_all, args=(registrars, problems), rounds=SPEED_ROUNDS, iterations=1)
    assert len(results) == len(problems)


# --------------------------------------------------------------------------- accuracy table (script)
def run(split_dir: str | Path = "data/builtin", registrars: dict[str, Callable[[float | None], Registrar]] | None = None,
        seed: int = 0, trials: int = 1, split: str = "test", source_points: int = 4096,
        scale: str = "object") -> dict:
    """Every registrar on every root problem (``trials`` initial poses each for local ones).
    Returns {"summary": {name: {"all": stats, category: stats}}, "rows": [...], "settings": {...}}."""
    registrars = registrars or default_registrars()
    problems = list(root_problems(split_dir, split, source_points, seed))
    rows = []
    for name, factory in registrars.items():
        for problem in problems:
            registrar = factory(problem.diagonal if scale == "object" else None)
            n_trials = trials if registrar.needs_init else max(1, min(trials, 2))
            for trial in range(n_trials):
                init = None
                if registrar.needs_init:
                    init = Protocol("refine", seed=seed + trial).initial_root_pose(
                        problem.case_id, problem.true_target_T_source, problem.diagonal)
                start, cpu_start = time.perf_counter(), time.process_time()
                result = registrar.register(problem.source, problem.target, init)
                elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu_start
                rows.append(_row(name, problem, trial, result, elapsed, cpu))
                rows[-1]["cold"] = trial == 0  # the first call on a source prepares it (normals, trees, maps)
    summary = {name: summarise([r for r in rows if r["method"] == name]) for name in registrars}
    settings = {"split_dir": str(split_dir), "split": split, "seed": seed, "trials": trials,
                "source_points": source_points, "scale": scale, "problems": len(problems),
                "load_average_1min_at_end": os.getloadavg()[0], "cpu_count": os.cpu_count()}
    return {"summary": summary, "rows": rows, "settings": settings}


def _row(name: str, problem: RootProblem, trial: int, result, elapsed: float, cpu: float = float("nan")) -> dict:
    centre = problem.source.mean(axis=0)[None]
    truth = problem.true_target_T_source
    shift = transform_points(result.target_T_source, centre) - transform_points(truth, centre)
    return {"method": name, "case": problem.case_id, "category": problem.category, "trial": trial,
            "target_points": len(problem.target),
            "rotation_deg": float(rotation_error_deg(result.target_T_source, truth)),
            "translation_frac": float(np.linalg.norm(shift) / problem.diagonal),
            "time_ms": 1e3 * elapsed, "cpu_ms": 1e3 * cpu, "iterations": int(result.iterations), "converged": bool(result.converged)}


def _stats(rows: list[dict]) -> dict:
    """Accuracy over all rows; times over warm calls (a registrar's later calls on the same source)
    when there are any, else over all."""
    warm = [r for r in rows if not r.get("cold", True)] or rows
    rot = np.array([r["rotation_deg"] for r in rows])
    trans = np.array([r["translation_frac"] for r in rows])
    return {"n": len(rows), "mean_rotation_deg": float(rot.mean()), "median_rotation_deg": float(np.median(rot)),
            "p90_rotation_deg": float(np.percentile(rot, 90)),
            "mean_translation_pct": 100 * float(trans.mean()),
            "success_rate": float(np.mean((rot < SUCCESS_DEG) & (trans < SUCCESS_FRAC))),
            "median_time_ms": float(np.median([r["time_ms"] for r in warm])),
            "median_cpu_ms": float(np.median([r["cpu_ms"] for r in warm])),
            "median_cold_time_ms": float(np.median([r["time_ms"] for r in rows if r.get("cold", True)])),
            "converged_rate": float(np.mean([r["converged"] for r in rows]))}


def summarise(rows: list[dict]) -> dict:
    groups = defaultdict(list)
    for r in rows:
        groups[r["category"]].append(r)
    out = {"all": _stats(rows)}
    out.update({k: _stats(v) for k, v in sorted(groups.items())})
    return out


def format_markdown(report: dict, per_category: bool = False) -> str:
    """A markdown table: one row per method (and per category when asked)."""
    lines = ["| method | n | mean rot (deg) | median rot (deg) | p90 rot (deg) | mean trans (% diag) | "
             "success 5deg/5% | converged | median time (ms) | median CPU (ms) | median cold call (ms) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, groups in report["summary"].items():
        for group, s in groups.items():
            if group != "all" and not per_category:
                continue
            label = name if group == "all" else f"{name} / {group}"
            lines.append(f"| {label} | {s['n']} | {s['mean_rotation_deg']:.2f} | {s['median_rotation_deg']:.2f} | "
                         f"{s['p90_rotation_deg']:.2f} | {s['mean_translation_pct']:.2f} | {s['success_rate']:.2f} | "
                         f"{s['converged_rate']:.2f} | {s['median_time_ms']:.1f} | {s['median_cpu_ms']:.1f} | "
                         f"{s['median_cold_time_ms']:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--split-dir", default="data/builtin")
    parser.add_argument("--split", default="test")
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--source-points", type=int, default=4096)
    parser.add_argument("--scale", choices=("object", "source"), default="object")
    parser.add_argument("--methods", default=None, help="comma list of row names (default: all classical rows)")
    parser.add_argument("--per-category", action="store_true")
    parser.add_argument("--json", default=None, help="also write the full report (rows included) here")
    args = parser.parse_args(argv)
    registrars = default_registrars()
    if args.methods:
        names = [n.strip() for n in args.methods.split(",") if n.strip()]
        unknown = sorted(set(names) - set(registrars))
        if unknown:
            parser.error(f"--methods: unknown {unknown}; known {sorted(registrars)}")
        registrars = {n: registrars[n] for n in names}
    report = run(args.split_dir, registrars, seed=args.seed, trials=args.trials, split=args.split,
                 source_points=args.source_points, scale=args.scale)
    st = report["settings"]
    print(f"split {args.split_dir} [{args.split}], {st['problems']} root problems, trials {args.trials}, "
          f"seed {args.seed}, scale {args.scale}, source points {args.source_points}, "
          f"load average {st['load_average_1min_at_end']:.1f} on {st['cpu_count']} cores")
    print(format_markdown(report, args.per_category))
    if args.json:
        from artpose.observation import atomic_write_text

        atomic_write_text(args.json, json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
