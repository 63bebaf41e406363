"""Per-method means of a run folder's results.jsonl, one line per (protocol, method): root and child
part errors, revolute and prismatic joint errors, the share of cases with every part within
5 deg / 5 cm, and the median estimate time. Failed cases are counted in n, left out of the means.

Run:  python benchmarks/run_means.py runs/benchmark-full/results.jsonl
"""
from __future__ import annotations

import argparse
import collections
import json

import numpy as np


def run_means(records: list[dict]) -> list[dict]:
    groups = collections.defaultdict(list)
    for r in records:
        groups[(r.get("protocol", "?"), r["method"])].append(r)
    rows = []
    for (protocol, method), recs in sorted(groups.items()):
        ok = [r for r in recs if r["status"] == "ok"]

        def mean(values):
            return float(np.mean(values)) if values else float("nan")

        rows.append({
            "protocol": protocol, "method": method, "n": len(recs), "failed": len(recs) - len(ok),
            "root_deg": mean([r["parts"][0]["rot_err_deg"] for r in ok]),
            "child_deg": mean([p["rot_err_deg"] for r in ok for p in r["parts"][1:]]),
            "child_m": mean([p["trans_err_m"] for r in ok for p in r["parts"][1:]]),
            "revolute_deg": mean([j["joint_err_deg"] for r in ok for j in r["joints"] if "joint_err_deg" in j]),
            "prismatic_mm": mean([1000 * j["joint_err_m"] for r in ok for j in r["joints"] if "joint_err_m" in j]),
            "all_parts_5deg_5cm": mean([all(p["success"]["success_5deg_5cm"] for p in r["parts"]) for r in ok]),
            "median_time_ms": 1000 * float(np.median([r["estimate"]["time_s"] for r in ok])) if ok else float("nan"),
        })
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", help="a run folder's results.jsonl")
    args = parser.parse_args()
    with open(args.results) as f:
        records = [json.loads(line) for line in f if line.strip()]
    if any("parts" not in r and r.get("status") == "ok" for r in records):
        raise SystemExit(f"{args.results}: expected the results.jsonl of `artpose evaluate` or `benchmark` "
                         "(records with per-part errors); a robustness run's records have no parts")
    rows = run_means(records)
    keys = list(rows[0]) if rows else []
    print(" | ".join(keys))
    for row in rows:
        print(" | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in row.values()))


if __name__ == "__main__":
    main()
