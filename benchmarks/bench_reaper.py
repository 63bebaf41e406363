"""ReAPER on the root parts of a benchmark split (refine protocol), against the greedy agent.

Run:  OMP_NUM_THREADS=1 python benchmarks/bench_reaper.py [--split-dir data/builtin] [--split test]
          [--checkpoint NAME=PATH ...] [--max-steps 40,20,10] [--greedy] [--estimate reaper+gtsam,icp+gtsam]
          [--categories a,b] [--seeds 0,1,2] [--ensemble 1,3] [--levels 8,7,6] [--level-budget 2]
          [--source-embedding current,initial] [--polish 0,5] [--greedy-polish 4:5] [--json out.json]

Every row gets the same inputs per case: the root part's mesh sampled with ``--source-points``
points and their triangles' normals (8192, what artpose.pipeline.Estimator gives the reaper
methods' root registrar, which uses the normals when its policy was trained with them); the greedy
agent keeps at most its max_source_points of them, 4096; seeded by the case id), the
observed points labelled with the root part's links, and the evaluator's refine init (rotation up
to 30 degrees, translation up to 5 % of the object diagonal, seeded by (seed, case id)). The greedy
agent gets the object diagonal as its scale (as in bench_greedy.py); ReAPER normalises by the
source's bounding-box diagonal, as in training. Errors: rotation (degrees), centroid translation
(% of the object diagonal); times per registration (ms, wall clock, one run per case: on a shared
machine read them with the load average printed at the end). ``--estimate`` also times the whole
``artpose.estimate`` (root + child solver) per case. ``--polish K`` adds ReAPER rows whose pose gets at
most K point-to-plane Gauss-Newton iterations after the episode; ``--greedy-polish L:K`` adds a row of
the greedy agent run over the first L levels only and then polished the same way (the same dense
source, normals and residual target points as ReAPER's polish), to tell what the policy adds.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_greedy import problem_row, summarise  # noqa: E402  (same summary as the greedy bench)
from artpose.registration import register_with_normals  # noqa: E402
from evaluation.protocols import root_problems  # noqa: E402  (the same cases)


def run_rows(registrar_factory, problems, give_normals: bool = True) -> list[dict]:
    """Problems carry the source normals (``root_problems(..., with_normals=True)``); a registrar
    that takes them (``uses_source_normals``, as the Estimator gives them) gets them, unless
    ``give_normals`` is False (a bare point cloud)."""
    rows = []
    for case, source, target, truth, diagonal, init, normals in problems:
        registrar = registrar_factory(diagonal)
        start, cpu_start = time.perf_counter(), time.process_time()
        result = register_with_normals(registrar, source, target, init, normals if give_normals else None)
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu_start
        rows.append(problem_row(case, source, target, truth, diagonal, init, result, [elapsed], [cpu]))
    return rows


class PolishedGreedy:
    """The greedy agent over the first ``levels`` magnitude levels, then :func:`policies.polish.polish_pose`
    with at most ``iterations`` steps on the context ReAPER's registrar would build (its dense source
    of 8192 points with the given normals, 512 residual target points, seed 0)."""

    needs_init = True
    uses_source_normals = True

    def __init__(self, levels: int, iterations: int, sigma: float | None, diagonal: float):
        from artpose.actions import MagnitudeSchedule
        from baselines.greedy import GreedyAgent

        full = MagnitudeSchedule()
        self.agent = GreedyAgent(scale=diagonal, schedule=MagnitudeSchedule(full.rotation_deg[:levels],
                                                                            full.translation_frac[:levels]))
        self.iterations, self.sigma = iterations, {} if sigma is None else {"sigma": sigma}

    def register(self, source, target, init, source_normals=None):
        from artpose.geometry import bounding_box_diagonal
        from policies.context import ContextOptions, dense_copy, make_context
        from policies.polish import polish_pose
        from policies.problems import Problem

        start = time.perf_counter()
        result = self.agent.register(source, target, init)
        rng = np.random.default_rng(0)
        problem = Problem(source, target, None, diagonal=max(bounding_box_diagonal(source), 1e-9))
        context = make_context(problem, 256, rng, ContextOptions(residual_points=512),
                               dense=dense_copy(source, 8192, rng, source_normals))
        pose, _ = polish_pose(context, result.target_T_source, self.iterations, **self.sigma)
        return replace(result, target_T_source=pose, time_s=time.perf_counter() - start)


def estimate_times(methods: list[tuple[str, str, dict]], split_dir: str, split: str, categories, passes: int = 1) -> dict:
    """Median ``artpose.estimate`` time of each (label, method, options), interleaved case by case
    (every method estimates case 1, then case 2, ...), so a change of machine speed during the run
    hits them alike. Each call gets a freshly loaded model, as a new process would."""
    import artpose
    from artpose.data import load_split
    from artpose.observation import Observation
    from evaluation.protocols import Protocol

    protocol = Protocol("refine")
    times: dict[str, list[float]] = {label: [] for label, _, _ in methods}
    cases = list(load_split(split_dir, split=split, categories=categories))
    for _ in range(passes):
        for case in cases:
            obs, truth = case.load_observation(), case.load_ground_truth()
            for label, method, options in methods:
                model = case.load_model()
                init = protocol.initial_root_pose(case.id, np.asarray(truth.camera_T_link[model.root_part.frame_link]),
                                                  model.diagonal)
                est = artpose.estimate(model, Observation(obs.points, obs.labels, obs.link_names, init), method=method, **options)
                times[label].append(est.time_s)
    return {label: {"cases": len(t), "median_ms": 1e3 * float(np.median(t)), "mean_ms": 1e3 * float(np.mean(t)),
                    "p90_ms": 1e3 * float(np.percentile(t, 90))} for label, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split-dir", default="data/builtin")
    parser.add_argument("--split", default="test")
    parser.add_argument("--source-points", type=int, default=8192)
    parser.add_argument("--checkpoint", action="append", default=[], help="NAME=PATH (repeatable; default: the shipped one)")
    parser.add_argument("--max-steps", default="", help="comma-separated step budgets (default: the checkpoint's)")
    parser.add_argument("--levels", default="", help="comma-separated numbers of magnitude levels an episode runs "
                        "(the first ones of the schedule; default the checkpoint's 8): one row each")
    parser.add_argument("--source-embedding", default="current", help="comma-separated ReaperRegistrar "
                        "source_embedding values, one row each: current (every step) or initial (once)")
    parser.add_argument("--polish", default="0", help="comma-separated ReaperRegistrar polish values (most "
                        "Gauss-Newton iterations after the episode), one row each")
    parser.add_argument("--polish-sigma", type=float, default=None, help="ReaperRegistrar polish_sigma (default its own)")
    parser.add_argument("--greedy-polish", default="", help="comma-separated LEVELS:K: a greedy row over the first "
                        "LEVELS levels, then polished with at most K Gauss-Newton iterations")
    parser.add_argument("--level-budget", type=int, default=None, help="moves per level before refining (default: the checkpoint's)")
    parser.add_argument("--num-points", type=int, default=None, help="points per cloud given to the network (default: the checkpoint's)")
    parser.add_argument("--residual-points", type=int, default=None, help="target points of the residual branch (default: the registrar's, 0 = num_points)")
    parser.add_argument("--dense-points", type=int, default=None, help="source points of the residual branch's dense copy (default: the registrar's)")
    parser.add_argument("--ensemble", default="1", help="comma-separated ensemble sizes (episodes averaged per registration)")
    parser.add_argument("--greedy", action="store_true", help="add the greedy agent's row")
    parser.add_argument("--greedy-source-points", type=int, default=None,
                        help="the greedy agent's max_source_points (default its own, 4096)")
    parser.add_argument("--interleave", action="store_true", help="run the rows case by case in turn (for timings on a "
                        "machine whose speed drifts) instead of row after row")
    parser.add_argument("--estimate", default="", help="also time artpose.estimate with these comma-separated methods or "
                        "variants NAME[key=value;...], interleaved case by case (reaper ones once per --ensemble)")
    parser.add_argument("--estimate-passes", type=int, default=1, help="passes over the cases for --estimate")
    parser.add_argument("--no-normals", action="store_true", help="give ReAPER the source points only, as a bare "
                        "point cloud (a policy trained with mesh normals then estimates PCA normals)")
    parser.add_argument("--categories", default="")
    parser.add_argument("--seeds", default="0", help="comma-separated protocol seeds: each case once per seed "
                        "(another refine init and source sample), for less noisy means on small splits")
    parser.add_argument("--json", default="")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    from policies.registrar import ReaperRegistrar

    categories = [c for c in args.categories.split(",") if c] or None
    seeds = [int(x) for x in args.seeds.split(",") if x]
    problems = [p for seed in seeds for p in root_problems(args.split_dir, args.split, args.source_points, seed=seed,
                                                           with_normals=True)
                if categories is None or p[0].category in categories]
    checkpoints = [c.split("=", 1) for c in args.checkpoint] or [["reaper", None]]
    budgets = [int(b) for b in args.max_steps.split(",") if b] or [None]
    dense = {} if args.dense_points is None else {"dense_points": args.dense_points}
    ensembles = [int(k) for k in args.ensemble.split(",") if k]
    level_counts = [int(x) for x in args.levels.split(",") if x] or [None]
    embeddings = [x for x in args.source_embedding.split(",") if x] or ["current"]
    polishes = [int(x) for x in args.polish.split(",") if x] or [0]
    sigma = {} if args.polish_sigma is None else {"polish_sigma": args.polish_sigma}

    def reaper(path, budget, k, levels, embedding, polish, diagonal):  # a fresh registrar per case, as run_rows expects
        return ReaperRegistrar(checkpoint=path, max_steps=budget, level_budget=args.level_budget, num_points=args.num_points,
                               residual_points=args.residual_points, ensemble=k, levels=levels,
                               source_embedding=embedding, polish=polish, **sigma, **dense)

    factories = {}
    for (name, path), budget, k, levels, embedding, polish in itertools.product(
            checkpoints, budgets, ensembles, level_counts, embeddings, polishes):
        label = name if budget is None else f"{name} (max {budget} steps)"
        label += f", ensemble {k}" if k > 1 else ""
        label += f", {levels} levels" if levels is not None else ""
        label += ", source embedded once" if embedding == "initial" else ""
        label += f", polish {polish}" if polish else ""
        factories[label] = partial(reaper, path, budget, k, levels, embedding, polish)
    if args.greedy:
        from baselines.greedy import GreedyAgent

        greedy_options = {} if args.greedy_source_points is None else {"max_source_points": args.greedy_source_points}
        factories["greedy"] = lambda diag: GreedyAgent(scale=diag, **greedy_options)
    for spec in [x for x in args.greedy_polish.split(",") if x]:
        levels, k = (int(x) for x in spec.split(":"))
        factories[f"greedy, {levels} levels, polish {k}"] = partial(PolishedGreedy, levels, k, args.polish_sigma)
    if args.interleave:  # case by case, every row in turn: a drift of the machine's speed hits all rows alike
        rows = {label: [] for label in factories}
        for problem in problems:
            for label, factory in factories.items():
                rows[label] += run_rows(factory, [problem], not args.no_normals)
        results = {label: summarise(r) for label, r in rows.items()}
    else:
        results = {label: summarise(run_rows(factory, problems, not args.no_normals)) for label, factory in factories.items()}
    print(f"cases: {len(problems)} ({args.split} split of {args.split_dir}, protocol seeds {args.seeds}"
          f"{', categories ' + ','.join(categories) if categories else ''})\n")
    print("| method | mean rot (deg) | median rot (deg) | max rot (deg) | mean trans (% diag) | median time (ms) "
          "| median CPU (ms) | median steps | converged |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for label, out in results.items():
        s = out["per_category"]["all"]
        print(f"| {label} | {s['mean_rotation_deg']:.2f} | {s['median_rotation_deg']:.2f} | {s['max_rotation_deg']:.2f} | "
              f"{s['mean_translation_pct']:.2f} | {s['median_time_ms']:.1f} | {s['median_cpu_ms']:.1f} | "
              f"{s['median_steps']:.0f} | {s['converged']}/{s['cases']} |")
    first = next(iter(results.values()))["per_category"]
    print("\nper category (" + next(iter(results)) + "):\n")
    print("| category | cases | mean rot (deg) | mean trans (% diag) |" + (" greedy mean rot | greedy mean trans |" if args.greedy else ""))
    print("|---|---:|---:|---:|" + ("---:|---:|" if args.greedy else ""))
    for cat, s in first.items():
        line = f"| {cat} | {s['cases']} | {s['mean_rotation_deg']:.2f} | {s['mean_translation_pct']:.2f} |"
        if args.greedy:
            g = results["greedy"]["per_category"][cat]
            line += f" {g['mean_rotation_deg']:.2f} | {g['mean_translation_pct']:.2f} |"
        print(line)
    if args.estimate:
        from artpose.registry import parse_method

        variants = []
        for spec in [m for m in args.estimate.split(",") if m.strip()]:
            name, options = parse_method(spec)
            if name.startswith("reaper"):
                options = {**({"checkpoint": checkpoints[0][1]} if checkpoints[0][1] else {}),
                           **({"residual_points": args.residual_points} if args.residual_points is not None else {}), **options}
                for k in ensembles:
                    variants.append((f"{spec}, ensemble {k}" if k > 1 else spec, name, {**options, **({"ensemble": k} if k > 1 else {})}))
            else:
                variants.append((spec, name, options))
        est = estimate_times(variants, args.split_dir, args.split, categories, args.estimate_passes)
        print()
        for label, e in est.items():
            results[f"estimate {label}"] = e
            print(f"artpose.estimate {label}: median {e['median_ms']:.1f} ms, mean {e['mean_ms']:.1f} ms, "
                  f"p90 {e['p90_ms']:.1f} ms over {e['cases']} calls")
    print(f"\nload average (1 min) at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
