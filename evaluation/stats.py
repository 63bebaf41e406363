"""Statistics over many cases: one :class:`Statistics` per error series, and the grouping of case
records into (protocol, category, method) cells with per-part and per-joint series.

Part series are indexed as the paper's columns: root part first, then the children in model part
order (topological, stable). Failed cases count in ``n_failed`` and against success rates; their
errors do not exist and are not in the error statistics.
"""
from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from evaluation.metrics import RELATIVE_SUCCESS_THRESHOLDS, SUCCESS_THRESHOLDS, relative_success_key, success_key

__all__ = ["PERCENTILES", "PART_ERRORS", "Statistics", "summarize_records", "every_part_success", "ALL_CATEGORIES"]

PERCENTILES = (25, 75, 90, 95)
#: the per-part error series of a cell, by record key
PART_ERRORS = ("rot_err_deg", "trans_err_m", "trans_err_frac", "add_m", "rot_err_sym_deg", "add_s_m")
ALL_CATEGORIES = "all"


@dataclass(frozen=True)
class Statistics:
    """Summary of one series of values (same unit as the values); NaN fields when it is empty."""

    n: int
    mean: float
    median: float
    std: float
    min: float
    max: float
    p25: float
    p75: float
    p90: float
    p95: float

    @staticmethod
    def of(values: Iterable[float]) -> "Statistics":
        arr = np.asarray([v for v in values if v is not None], dtype=float)
        arr = arr[np.isfinite(arr)]
        if arr.size == 0:
            nan = float("nan")
            return Statistics(0, nan, nan, nan, nan, nan, nan, nan, nan, nan)
        p = np.percentile(arr, PERCENTILES)
        return Statistics(int(arr.size), float(arr.mean()), float(np.median(arr)), float(arr.std()),
                          float(arr.min()), float(arr.max()), *map(float, p))

    def to_json(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in asdict(self).items()}


def _part_series(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    by_index: dict[int, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    links: dict[int, set] = defaultdict(set)
    for rec in records:
        for part in rec.get("parts", []):
            cell = by_index[int(part["index"])]
            links[int(part["index"])].add(part["frame_link"])
            for key in PART_ERRORS:
                if part.get(key) is not None:  # records made before the symmetry-aware errors lack those
                    cell[key].append(part[key])
    out = []
    for index in sorted(by_index):
        cell = by_index[index]
        out.append({"index": index, "frame_links": sorted(links[index]),
                    **{key: Statistics.of(vals).to_json() for key, vals in cell.items()}})
    return out


def _joint_series(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    by_index: dict[int, list] = defaultdict(list)
    unit: dict[int, str] = {}
    for rec in records:
        for joint in rec.get("joints", []):
            key = "joint_err_deg" if "joint_err_deg" in joint else "joint_err_m"
            unit.setdefault(int(joint["index"]), key)
            if unit[int(joint["index"])] == key:
                by_index[int(joint["index"])].append(joint[key])
    return [{"index": i, "unit": unit[i][len("joint_err_"):], unit[i]: Statistics.of(by_index[i]).to_json()}
            for i in sorted(by_index)]


def _cell(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    ok = [r for r in records if r.get("status") == "ok"]
    # every threshold has a rate, 0 when every case failed; keys of other thresholds are kept too
    success_keys = sorted({success_key(a, t) for a, t in SUCCESS_THRESHOLDS}
                          | {relative_success_key(a, f) for a, f in RELATIVE_SUCCESS_THRESHOLDS}
                          | {k for r in ok for k in r.get("success", {})})
    # a threshold some scored record lacks (records made before it existed) has no rate: counting
    # those records as failures would show a made-up 0 %
    success_keys = [k for k in success_keys if all(k in r.get("success", {}) for r in ok)]
    cell = {
        "n_cases": len(records),
        "n_failed": len(records) - len(ok),
        "parts": _part_series(ok),
        "joints": _joint_series(ok),
        # success rates over all cases: a failure is not a success
        "success_rate": {k: float(sum(bool(r["success"].get(k)) for r in ok) / max(len(records), 1))
                         for k in success_keys},
        "time_s": Statistics.of(r["time_s"] for r in ok).to_json(),
    }
    accuracy = [r["point_accuracy"] for r in ok if r.get("point_accuracy") is not None]
    if accuracy:  # runs whose labels were withheld: how well the methods labelled the points
        cell["point_accuracy"] = Statistics.of(accuracy).to_json()
    return cell


def _root_only(rec: Mapping[str, Any]) -> dict[str, Any]:
    """A record reduced to its root part, so cells pooled across categories stay comparable."""
    out = dict(rec)
    out["parts"] = [p for p in rec.get("parts", []) if int(p["index"]) == 0]
    out["joints"] = []
    out["success"] = dict(out["parts"][0]["success"]) if out["parts"] else {}
    return out


def summarize_records(records: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Statistics per protocol, category and method:
    ``{protocol: {category: {method: cell}}}`` plus category ``"all"`` (root part only, pooled)."""
    groups: dict[tuple[str, str, str], list] = defaultdict(list)
    for rec in records:
        groups[(rec["protocol"], rec["category"], rec["method"])].append(rec)
        groups[(rec["protocol"], ALL_CATEGORIES, rec["method"])].append(_root_only(rec))
    out: dict[str, Any] = {}
    for (protocol, category, method) in sorted(groups):
        recs = sorted(groups[(protocol, category, method)], key=lambda r: r["case"])
        out.setdefault(protocol, {}).setdefault(category, {})[method] = _cell(recs)
    return out


def every_part_success(summary: Mapping[str, Any], protocol: str,
                       success_key: str = "success_5deg_5pct") -> dict[str, tuple[float, int]]:
    """Per method of ``protocol``'s pooled cell: (share of cases, over every category, whose every
    part meets ``success_key``, cases). The per-category cells score every part (the pooled
    ``all`` cell only the root); failures count as misses; methods without cases are left out."""
    cells = summary.get(protocol, {})
    out = {}
    for method in cells.get(ALL_CATEGORIES, {}):
        per_category = [c[method] for category, c in cells.items() if category != ALL_CATEGORIES and method in c]
        n = sum(cell["n_cases"] for cell in per_category)
        if n:
            hits = sum(cell["success_rate"].get(success_key, 0.0) * cell["n_cases"] for cell in per_category)
            out[method] = (hits / n, n)
    return out
