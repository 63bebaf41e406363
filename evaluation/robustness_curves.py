"""Robustness curves from a robustness run's records: one row per (method, axis, level) with part
success at 5 deg / 5 cm and at 5 deg / 5 % of the diagonal and mean rotation (deg) and
translation (m) errors; the check of the combined axis against the clean one; markdown tables,
``curves.csv``, ``summary.json`` and one PNG per axis."""
from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from artpose.observation import atomic_write_bytes, atomic_write_text

from evaluation.perturbations import AXES, AXIS_UNITS

__all__ = ["format_extremes", "format_tables", "summarise", "target_check", "write_curves"]


_METRICS = ("part_success_5deg_5cm", "part_success_5deg_5pct", "rot_err_deg", "trans_err_m")


def summarise(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per (method, axis, level); the clean records stand at level 0 of every noise axis.
    A failed estimate counts as a failure (success 0) and is left out of the mean errors."""
    clean = [r for r in records if r["axis"] == "depth_noise" and r["level"] == 0]
    by_key: dict[tuple, list] = {}
    axes = sorted({r["axis"] for r in records} | {"outliers", "boundary_flips", "random_flips", "occlusion", "combined"})
    for r in records:
        by_key.setdefault((r["method"], r["axis"], r["level"]), []).append(r)
    for r in clean:
        for axis in axes:
            if axis not in ("points", "init_error", "depth_noise") and any(k[1] == axis for k in by_key):
                by_key.setdefault((r["method"], axis, 0.0), []).append(r)
    if not any(r["axis"] == "depth_noise" and r["level"] > 0 for r in records):
        # the clean records alone: depth noise was not asked for, they serve the other axes' level 0
        by_key = {k: v for k, v in by_key.items() if k[1] != "depth_noise"}
    rows = []
    for (method, axis, level), group in sorted(by_key.items()):
        ok = [r for r in group if r["status"] == "ok"]
        row = {"method": method, "axis": axis, "level": level, "cases": len(group), "failed": len(group) - len(ok)}
        for key in _METRICS[:2]:
            row[key] = float(np.sum([r[key] for r in ok]) / len(group))
        for key in _METRICS[2:]:
            row[key] = float(np.mean([r[key] for r in ok])) if ok else float("nan")
        row["n_points"] = float(np.mean([r.get("n_points", 0) for r in group]))
        rows.append(row)
    return rows


def target_check(rows: Sequence[Mapping[str, Any]], method: str = "icp+gtsam", metric: str = "part_success_5deg_5cm",
                 keep: float = 0.9) -> dict[str, Any]:
    """Whether at 20 % outliers + 10 % flips (``combined`` level 1) ``method`` keeps at least
    ``keep`` of its clean (level 0) ``metric``: the figures, their ratio and the verdict."""
    find = {(r["method"], r["axis"], r["level"]): r for r in rows}
    clean, hard = find.get((method, "combined", 0.0)), find.get((method, "combined", 1.0))
    if clean is None or hard is None:
        return {"method": method, "measured": False}
    ratio = hard[metric] / clean[metric] if clean[metric] > 0 else float("nan")
    return {"method": method, "metric": metric, "clean": clean[metric], "perturbed": hard[metric], "ratio": ratio,
            "target": keep, "met": bool(ratio >= keep), "cases": hard["cases"], "measured": True}


def _cell(row: Mapping[str, Any] | None, metric: str) -> str:
    return "-" if row is None else ("failed" if row["failed"] == row["cases"] else f"{row[metric]:.2f}")


def format_extremes(rows: Sequence[Mapping[str, Any]], metric: str = "part_success_5deg_5cm") -> str:
    """One markdown table: a row per method, ``metric`` on the clean observation (level 0 of the
    first noise axis run) and at the hardest level of every axis (the fewest points, the largest
    level of the others)."""
    find = {(r["method"], r["axis"], r["level"]): r for r in rows}
    axes = [a for a in AXES if any(r["axis"] == a for r in rows)]
    clean_axis = next((a for a in axes if a not in ("points", "init_error")), None)
    hardest = {a: (min if a == "points" else max)(r["level"] for r in rows if r["axis"] == a) for a in axes}
    head = (["clean"] if clean_axis else []) + [f"{a} {lv:g}" for a, lv in hardest.items()]
    out = [f"| method | {' | '.join(head)} |", "|---|" + "---:|" * len(head)]
    for method in sorted({r["method"] for r in rows}):
        cells = ([find.get((method, clean_axis, 0.0))] if clean_axis else []) + \
                [find.get((method, a, lv)) for a, lv in hardest.items()]
        out.append(f"| {method} | " + " | ".join(_cell(c, metric) for c in cells) + " |")
    return "\n".join(out) + "\n"


def format_tables(rows: Sequence[Mapping[str, Any]], metric: str = "part_success_5deg_5cm") -> str:
    """Markdown tables: the clean and hardest levels of every axis (:func:`format_extremes`), then
    one table per axis: a row per method, a column per level, ``metric`` in each cell (failed
    estimates count as failures; '-' where a method has no figure)."""
    cases = max((r["cases"] for r in rows), default=0)
    out = [f"### clean and hardest levels: {metric} ({cases} cases per cell)\n", format_extremes(rows, metric)]
    methods = sorted({r["method"] for r in rows})
    find = {(r["method"], r["axis"], r["level"]): r for r in rows}
    for axis in [a for a in AXES if any(r["axis"] == a for r in rows)]:
        levels = sorted({r["level"] for r in rows if r["axis"] == axis})
        cases = max(r["cases"] for r in rows if r["axis"] == axis)
        out.append(f"### {axis}: {metric} against {AXIS_UNITS[axis]} ({cases} cases per cell)\n")
        out.append("| method | " + " | ".join(f"{lv:g}" for lv in levels) + " |")
        out.append("|---|" + "---:|" * len(levels))
        for method in methods:
            cells = [find.get((method, axis, lv)) for lv in levels]
            if all(c is None for c in cells):
                continue
            out.append(f"| {method} | " + " | ".join(_cell(c, metric) for c in cells) + " |")
        out.append("")
    return "\n".join(out)


def _finite_or_null(value: Any) -> Any:
    """``value`` with every non-finite float as None (null): JSON has no NaN."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    return value


def write_curves(records: Sequence[Mapping[str, Any]], out_dir: str | Path, img_dir: str | Path | None = None,
                 prefix: str = "robustness_") -> dict[str, Path]:
    """``curves.csv`` and ``summary.json`` in ``out_dir``, one PNG per axis in ``img_dir`` (default
    out_dir); returns the written paths by name."""
    out_dir, img_dir = Path(out_dir), Path(img_dir or out_dir)
    rows = summarise(records)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]) if rows else ["method"], lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    written = {"csv": out_dir / "curves.csv", "summary": out_dir / "summary.json", "tables": out_dir / "tables.md"}
    atomic_write_text(written["csv"], buffer.getvalue())
    atomic_write_text(written["tables"], format_tables(rows))
    atomic_write_text(written["summary"], json.dumps(_finite_or_null({"rows": rows, "target": target_check(rows)}),
                                                     indent=1, allow_nan=False))
    # methods that never produced an estimate (no checkpoint, ...) stay in the tables, not in the plots
    methods = sorted({r["method"] for r in rows if r["failed"] < r["cases"]})
    for axis in [a for a in AXES if any(r["axis"] == a for r in rows)]:
        written[axis] = img_dir / f"{prefix}{axis}.png"
        atomic_write_bytes(written[axis], _axis_png(rows, axis, methods))
    return written


def _axis_png(rows: Sequence[Mapping[str, Any]], axis: str, methods: Sequence[str]) -> bytes:
    """The PNG of one axis: part success and mean part rotation error against the level, a line
    per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = ["-", "--", "-.", ":"]
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    for i, method in enumerate(methods):
        line = sorted((r for r in rows if r["method"] == method and r["axis"] == axis), key=lambda r: r["level"])
        if not line:
            continue
        x = [r["level"] for r in line]
        style = dict(linestyle=styles[i // 10 % len(styles)], marker="o", markersize=3, label=method)
        axes[0].plot(x, [r["part_success_5deg_5cm"] for r in line], **style)
        axes[1].plot(x, [r["rot_err_deg"] for r in line], **style)
    axes[0].set_ylabel("part success (5 deg, 5 cm)")
    axes[0].set_ylim(-0.02, 1.02)
    axes[1].set_ylabel("mean part rotation error (deg)")
    axes[1].set_yscale("symlog", linthresh=1.0)
    for ax in axes:
        ax.set_xlabel(AXIS_UNITS[axis])
        if axis == "points":
            ax.set_xscale("log", base=2)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    cases = max(r["cases"] for r in rows if r["axis"] == axis)
    fig.suptitle(f"robustness: {axis} ({cases} cases per point)")
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=90, metadata={"Software": None})
    plt.close(fig)
    return png.getvalue()
