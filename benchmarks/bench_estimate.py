"""Whole estimates (root + every child) on a benchmark split under the refine protocol.

Run:  OMP_NUM_THREADS=1 python benchmarks/bench_estimate.py [--split-dir data/builtin] [--split test]
          [--methods icp+gtsam,icp+energy] [--repeats 1] [--json out.json]

For every case and method: the observation with the evaluator's refine init (evaluation.protocols:
rotation up to 30 degrees, translation up to 5 % of the diagonal, seeded by (seed, case id)), joint
states unknown; ``artpose.estimate`` timed around ``method.estimate`` only (model loading, imports and
the method's construction excluded; the first call per method is a warm-up and is not timed; with
``--repeats N`` a case's time is its best of N calls, as timeit does), scored
with evaluation.metrics.score_estimate. Prints per method: mean child-part rotation error (degrees),
mean joint error (revolute degrees; prismatic % of the object diagonal), median and p90 wall time
(ms) and median CPU time of the process (ms; what a loaded machine does not inflate),
per category; and, child by child, the joint solve against the per-child energy on children with
fewer than 100 observed points.
"""
from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict

import numpy as np

from artpose.data import load_split
from artpose.registry import get_method
from evaluation.metrics import ModelReference, score_estimate
from evaluation.protocols import Protocol


def run(split_dir: str = "data/builtin", split: str = "test", methods=("icp+gtsam", "icp+energy"),
        seed: int = 0, repeats: int = 1, categories=None) -> dict:
    """Per-case, per-child rows of every method (see the module docstring)."""
    protocol = Protocol("refine", seed=seed)
    runners = {m: get_method(m) for m in methods}
    cases = load_split(split_dir, split=split, categories=categories)
    rows, children = [], []
    warmed = set()
    for case in cases:
        model, observation, truth = case.load_model(), case.load_observation(), case.load_ground_truth()
        reference = ModelReference(model)
        prepared = protocol.prepare(case.id, observation, truth.camera_T_link[model.root_link], model.diagonal)
        for method, runner in runners.items():
            if method not in warmed:
                runner.estimate(model, prepared)
                warmed.add(method)
            times, cpu = [], []
            for _ in range(repeats):
                start, start_cpu = time.perf_counter(), time.process_time()
                estimate = runner.estimate(model, prepared)
                times.append(time.perf_counter() - start)
                cpu.append(time.process_time() - start_cpu)
            metrics = score_estimate(reference, estimate.camera_T_link, estimate.joints, truth, prepared)
            child_rot = [p.rot_err_deg for p in metrics.parts if p.index > 0]
            rows.append({"case": case.id, "category": case.category, "method": method,
                         "time_s": float(np.min(times)), "cpu_s": float(np.min(cpu)), "points": int(len(prepared.points)),
                         "root_rot_deg": metrics.parts[0].rot_err_deg, "child_rot_deg": child_rot})
            for j in metrics.joints:
                part = metrics.parts[j.part]
                children.append({
                    "case": case.id, "category": case.category, "method": method, "joint": j.name,
                    "type": j.type, "n_obs": part.n_obs, "rot_deg": part.rot_err_deg,
                    "err_deg": j.joint_err_deg,
                    "err_pct_diag": None if j.joint_err_m is None else 100.0 * j.joint_err_m / model.diagonal,
                })
    return {"rows": rows, "children": children, "methods": list(methods), "cases": len(cases)}


def _mean(values) -> float:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else float("nan")


def summarise(result: dict) -> str:
    lines = []
    by_method = defaultdict(list)
    for r in result["rows"]:
        by_method[r["method"]].append(r)
    kids = defaultdict(list)
    for c in result["children"]:
        kids[c["method"]].append(c)
    lines.append(f"{result['cases']} cases")
    lines.append("| method | child rot (deg) | revolute joint (deg) | prismatic joint (% diag) | root rot (deg) "
                 "| time median (ms) | time p90 (ms) | CPU median (ms) |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for method in result["methods"]:
        rows, ch = by_method[method], kids[method]
        t = np.array([r["time_s"] for r in rows]) * 1000
        lines.append(
            f"| {method} | {_mean([c['rot_deg'] for c in ch]):.2f} | "
            f"{_mean([c['err_deg'] for c in ch if c['type'] != 'prismatic']):.2f} | "
            f"{_mean([c['err_pct_diag'] for c in ch if c['type'] == 'prismatic']):.2f} | "
            f"{_mean([r['root_rot_deg'] for r in rows]):.2f} | {np.median(t):.1f} | {np.percentile(t, 90):.1f} | "
            f"{np.median([r['cpu_s'] for r in rows]) * 1000:.1f} |")
    lines.append("")
    lines.append("per category (child rot deg / joint err: deg or % diag / median ms):")
    cats = sorted({r["category"] for r in result["rows"]})
    for method in result["methods"]:
        parts = []
        for cat in cats:
            ch = [c for c in kids[method] if c["category"] == cat]
            rows = [r for r in by_method[method] if r["category"] == cat]
            err = _mean([c["err_deg"] if c["err_deg"] is not None else c["err_pct_diag"] for c in ch])
            parts.append(f"{cat} {_mean([c['rot_deg'] for c in ch]):.2f}/{err:.2f}/"
                         f"{np.median([r['time_s'] for r in rows]) * 1000:.0f}")
        lines.append(f"  {method}: " + ", ".join(parts))
    # the joint solve against the per-child energy, child by child, where a child is barely seen
    pairs = defaultdict(dict)
    for c in result["children"]:
        pairs[(c["case"], c["joint"])][c["method"]] = c
    for gtsam_name in [m for m in result["methods"] if m.endswith(("+gtsam", "+gtsam-rootfixed")) or "+" not in m]:
        root = gtsam_name.split("+")[0]
        energy_name = f"{root}+energy"
        if energy_name not in result["methods"]:
            continue
        for label, keep in (("< 100 observed points", lambda n: n < 100), (">= 100 observed points", lambda n: n >= 100)):
            sel = [p for p in pairs.values() if gtsam_name in p and energy_name in p and keep(p[gtsam_name]["n_obs"])]
            if not sel:
                continue
            g_rot = _mean([p[gtsam_name]["rot_deg"] for p in sel])
            e_rot = _mean([p[energy_name]["rot_deg"] for p in sel])
            rev = [p for p in sel if p[gtsam_name]["type"] != "prismatic"]
            pri = [p for p in sel if p[gtsam_name]["type"] == "prismatic"]
            g_rev, e_rev = _mean([p[gtsam_name]["err_deg"] for p in rev]), _mean([p[energy_name]["err_deg"] for p in rev])
            g_pri = _mean([p[gtsam_name]["err_pct_diag"] for p in pri])
            e_pri = _mean([p[energy_name]["err_pct_diag"] for p in pri])
            wins = sum(p[gtsam_name]["rot_deg"] < p[energy_name]["rot_deg"] for p in sel)
            lines.append(
                f"children with {label} ({len(sel)}: {len(rev)} revolute, {len(pri)} prismatic): "
                f"{gtsam_name} vs {energy_name}: child rot {g_rot:.2f} vs {e_rot:.2f} deg; "
                f"revolute joint {g_rev:.2f} vs {e_rev:.2f} deg; prismatic {g_pri:.2f} vs {e_pri:.2f} % diag; "
                f"joint solve better on {wins}/{len(sel)}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split-dir", default="data/builtin")
    parser.add_argument("--split", default="test")
    parser.add_argument("--methods", default="icp+gtsam,icp+energy")
    parser.add_argument("--categories", default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--json", default=None, help="write the raw rows here")
    parser.add_argument("--root-fixed", action="store_true",
                        help="also run icp+gtsam-rootfixed: the joint solve with the ICP root kept, to set the "
                             "child solve against the per-child energy on the same root")
    args = parser.parse_args()
    methods = [m for m in args.methods.split(",") if m]
    if args.root_fixed:
        from functools import partial

        from artpose.registry import register_method
        from baselines.methods import make_estimator

        register_method("icp+gtsam-rootfixed", partial(make_estimator, "icp", "gtsam", "icp+gtsam-rootfixed",
                                                        refine_root=False), "benchmark variant")
        methods.append("icp+gtsam-rootfixed")
    result = run(args.split_dir, args.split, methods, args.seed, args.repeats,
                 args.categories.split(",") if args.categories else None)
    print(summarise(result))
    if args.json:
        from artpose.observation import atomic_write_text

        atomic_write_text(args.json, json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
