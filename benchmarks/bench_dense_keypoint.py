"""Accuracy and time of the dense (A-NCSH-style) and keypoint (OMAD-style) rows on a split.

Run:  OMP_NUM_THREADS=1 nice python benchmarks/bench_dense_keypoint.py [--split-dir data/builtin]
          [--split test] [--methods dense,keypoint] [--protocols refine,global] [--json out.json]

Every case under each protocol of evaluation.protocols (refine: the evaluator's seeded init, up to
30 degrees and 5 % of the diagonal; global: no init), with a fresh method object per case so the
model-side features are computed inside the timed call (cold, as the paper's per-object times).
Times are wall-clock and process CPU seconds of ``method.estimate`` only (model loading and
imports excluded); CPU time is the fairer figure on a shared machine. Scored with
evaluation.metrics.score_estimate. Prints one markdown row per method, protocol and category:
median root / child rotation error (degrees), median root / child translation error (% of the
diagonal), median joint error (revolute degrees, prismatic cm), the 5-degree / 5-cm success
rate of whole cases, median wall and CPU time; and the paper's per-object times beside them.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from collections import defaultdict

import numpy as np

from artpose.data import load_split
from artpose.registry import get_method
from baselines.dense_features import clear_feature_cache
from evaluation.metrics import ModelReference, score_estimate
from evaluation.protocols import Protocol

PAPER_TIME_S = {"dense": (6.6, 16.5), "keypoint": (1.6, 2.5)}  # A-NCSH, OMAD (Table 1)


def run(split_dir: str = "data/builtin", split: str = "test", methods=("dense", "keypoint"),
        protocols=("refine", "global"), seed: int = 0, categories=None) -> list[dict]:
    """One row per (method, protocol, case)."""
    cases = load_split(split_dir, split=split, categories=categories)
    rows = []
    references = {}
    for method in methods:
        get_method(method)  # imports and registry lookup outside the timing
        for name in protocols:
            protocol = Protocol(name, seed=seed)
            for case in cases:
                model, truth = case.load_model(), case.load_ground_truth()
                if case.model_path not in references:
                    references[case.model_path] = ModelReference(model)
                reference = references[case.model_path]
                observation = case.load_observation()
                seen = protocol.prepare(case.id, observation, truth.camera_T_link[model.root_link], reference.diagonal_m)
                runner = get_method(method)
                clear_feature_cache()  # cold: the model-side features are part of the timed call
                wall, cpu = time.perf_counter(), time.process_time()
                estimate = runner.estimate(model, seen)
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                metrics = score_estimate(reference, estimate.camera_T_link, estimate.joints, truth, observation)
                rows.append({
                    "method": method, "protocol": name, "case": case.id, "category": case.category,
                    "wall_s": wall, "cpu_s": cpu,
                    "root_rot_deg": metrics.parts[0].rot_err_deg, "root_trans_frac": metrics.parts[0].trans_err_frac,
                    "child_rot_deg": [p.rot_err_deg for p in metrics.parts[1:]],
                    "child_trans_frac": [p.trans_err_frac for p in metrics.parts[1:]],
                    "joint_deg": [j.joint_err_deg for j in metrics.joints if j.joint_err_deg is not None],
                    "joint_m": [j.joint_err_m for j in metrics.joints if j.joint_err_m is not None],
                    "success_5deg_5cm": bool(metrics.success.get("success_5deg_5cm", False)),
                })
                logging.info("%s %s %s %.2fs root %.1f deg", method, name, case.id, wall, rows[-1]["root_rot_deg"])
    return rows


def _median(values) -> float:
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else float("nan")


def table(rows: list[dict]) -> str:
    groups = defaultdict(list)
    for row in rows:
        groups[(row["method"], row["protocol"], row["category"])].append(row)
        groups[(row["method"], row["protocol"], "all")].append(row)
    lines = ["| method | protocol | category | cases | root rot deg | child rot deg | root trans % | child trans % "
             "| joint deg | joint cm | success 5deg/5cm | wall s (median) | CPU s (median) | paper s |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for (method, protocol, category), group in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2] == "all", kv[0][2])):
        flat = lambda key: [v for r in group for v in r[key]]  # noqa: E731
        paper = PAPER_TIME_S.get(method.split("+")[0])
        lines.append(
            f"| {method} | {protocol} | {category} | {len(group)} | {_median(r['root_rot_deg'] for r in group):.1f} "
            f"| {_median(flat('child_rot_deg')):.1f} | {100 * _median(r['root_trans_frac'] for r in group):.1f} "
            f"| {100 * _median(flat('child_trans_frac')):.1f} | {_median(flat('joint_deg')):.1f} "
            f"| {100 * _median(flat('joint_m')):.1f} | {np.mean([r['success_5deg_5cm'] for r in group]):.2f} "
            f"| {_median(r['wall_s'] for r in group):.2f} | {_median(r['cpu_s'] for r in group):.2f} "
            f"| {'' if paper is None else f'{paper[0]}-{paper[1]}'} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split-dir", default="data/builtin")
    parser.add_argument("--split", default="test")
    parser.add_argument("--methods", default="dense,keypoint")
    parser.add_argument("--protocols", default="refine,global")
    parser.add_argument("--categories", default=None)
    parser.add_argument("--json", default=None, help="write the per-case rows here")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    rows = run(args.split_dir, args.split, args.methods.split(","), args.protocols.split(","),
               categories=args.categories.split(",") if args.categories else None)
    if args.json:
        from artpose.observation import atomic_write_text

        atomic_write_text(args.json, json.dumps(rows, indent=1))
    print(table(rows))


if __name__ == "__main__":
    main()
