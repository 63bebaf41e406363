"""Report plots (matplotlib, Agg): error CDFs per method, accuracy against time, and part success
against median time under the global protocols."""
from __future__ import annotations

import io
import logging
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from artpose.observation import atomic_write_bytes

from evaluation.protocols import GLOBAL_PROTOCOLS, protocol_order
from evaluation.stats import ALL_CATEGORIES, every_part_success

__all__ = ["plot_error_cdfs", "plot_accuracy_vs_time", "part_success_and_time", "plot_global_success_vs_time",
           "GLOBAL_SUCCESS_PLOT", "plot_speed_scaling"]

#: the file name of :func:`plot_global_success_vs_time`'s plot in a run folder
GLOBAL_SUCCESS_PLOT = "success_vs_time_global.png"

log = logging.getLogger(__name__)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    _pyplot().close(fig)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def _model_key(rec: Mapping[str, Any]) -> str | None:
    return rec.get("model_path") or rec.get("instance")


def _failed_part_count(rec: Mapping[str, Any], known: dict[str | None, int]) -> int:
    """Number of scored parts of a failed case's model: as scored in another case of the same model,
    else counted from the model file, else 1 (with a warning); remembered in ``known``."""
    key = _model_key(rec)
    if key not in known:
        known[key] = 1
        if rec.get("model_path"):
            try:
                from artpose.urdf import load_model
                from evaluation.metrics import scored_parts

                known[key] = max(len(scored_parts(load_model(rec["model_path"]))), 1)
            except Exception as exc:  # noqa: BLE001 - a plot falls back rather than failing the report
                log.warning("CDF: cannot count the parts of %s (%s); its failed case counts as one part",
                            rec["model_path"], exc)
    return known[key]


def plot_error_cdfs(records: Sequence[Mapping[str, Any]], protocol: str, path: str | Path) -> Path:
    """CDFs of every part's rotation error (degrees) and translation error (fraction of the
    diagonal), one line per method; a failed case counts as errors beyond the axis, one per part of
    its model."""
    plt = _pyplot()
    series: dict[str, dict[str, list[float]]] = defaultdict(lambda: {"rot": [], "trans": [], "failed": 0})
    known = {_model_key(r): len(r["parts"]) for r in records
             if r["status"] == "ok" and r.get("parts") and _model_key(r) is not None}
    for rec in records:
        if rec["protocol"] != protocol:
            continue
        cell = series[rec["method"]]
        if rec["status"] != "ok":
            cell["failed"] += _failed_part_count(rec, known)
            continue
        cell["rot"].extend(p["rot_err_deg"] for p in rec["parts"])
        cell["trans"].extend(p["trans_err_frac"] for p in rec["parts"])
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.4), dpi=90)
    colours = plt.get_cmap("tab10")
    for i, method in enumerate(sorted(series)):
        cell = series[method]
        style = {"color": colours(i % 10), "linestyle": ("-", "--", ":")[(i // 10) % 3]}
        for ax, key in zip(axes, ("rot", "trans")):
            values = np.sort(np.asarray(cell[key], dtype=float))
            total = len(values) + cell["failed"]
            if total == 0 or len(values) == 0:
                continue
            ax.step(values, np.arange(1, len(values) + 1) / total, where="post", label=method, **style)
    axes[0].set(xlabel="per-part rotation error (deg)", ylabel="fraction of parts", xscale="log",
                title=f"rotation error CDF — {protocol}")
    axes[1].set(xlabel="per-part translation error (fraction of diagonal)", xscale="log",
                title=f"translation error CDF — {protocol}")
    for ax in axes:
        ax.axvline(5.0 if ax is axes[0] else 0.05, color="0.6", ls=":")
        ax.grid(alpha=0.3)
    if any(ax.get_lines() for ax in axes):
        axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_accuracy_vs_time(summary: Mapping[str, Any], path: str | Path, category: str = "all",
                          success_key: str = "success_5deg_5cm") -> Path:
    """Per protocol (one panel each) and method: mean time per object against the root part's
    5 deg / 5 cm success rate over all categories."""
    plt = _pyplot()
    order = protocol_order(list(summary))
    protocols = [p for p in order if summary[p].get(category)] or ["refine"]
    fig, axes = plt.subplots(1, len(protocols), figsize=(7.5 * len(protocols), 6), dpi=90, squeeze=False)
    colours = plt.get_cmap("tab10")
    for ax, protocol in zip(axes[0], protocols):
        for i, (method, cell) in enumerate(sorted(summary.get(protocol, {}).get(category, {}).items())):
            t = cell["time_s"]["mean"]
            if t is None:
                continue
            rate = cell["success_rate"].get(success_key, 0.0)
            ax.scatter([t], [rate], color=colours(i % 10), marker="os^D"[(i // 10) % 4])
            ax.annotate(method, (t, rate), fontsize=7, xytext=(4, 4 - 9 * (i % 3)), textcoords="offset points")
        ax.set(xlabel="mean time per object (s)", ylabel=f"root-part {success_key.replace('success_', '')} success",
               xscale="log", ylim=(-0.03, 1.05), title=f"accuracy against time — {protocol}")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, Path(path))


def part_success_and_time(summary: Mapping[str, Any], protocol: str,
                          success_key: str = "success_5deg_5pct") -> dict[str, tuple[float, float]]:
    """Per method of ``protocol``: (part success, median time per object in seconds). Part success
    is the share of cases, over every category, whose every part meets ``success_key`` (failures
    count as misses; :func:`evaluation.stats.every_part_success`); methods without a finished case
    are left out."""
    pooled = summary.get(protocol, {}).get(ALL_CATEGORIES, {})
    return {method: (rate, pooled[method]["time_s"]["median"])
            for method, (rate, _) in every_part_success(summary, protocol, success_key).items()
            if pooled[method]["time_s"]["median"] is not None}


def plot_global_success_vs_time(summary: Mapping[str, Any], path: str | Path,
                                success_key: str = "success_5deg_5pct") -> Path:
    """One plot of every method measured under the global protocols of one run: part success
    (every part within 5 deg and 5 % of the diagonal, over all cases) against median time per
    object; a colour per method, a marker per protocol."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8.5, 6), dpi=90)
    colours = plt.get_cmap("tab10")
    methods = sorted({m for p in GLOBAL_PROTOCOLS for m in summary.get(p, {}).get("all", {})})
    for marker, protocol in zip("o^", GLOBAL_PROTOCOLS):
        points = part_success_and_time(summary, protocol, success_key)
        for method, (rate, median) in sorted(points.items()):
            i = methods.index(method)
            ax.scatter([median], [rate], color=colours(i % 10), marker=marker)
            ax.annotate(method, (median, rate), fontsize=7, xytext=(4, 4 - 9 * (i % 3)), textcoords="offset points")
        if points:  # the legend names the protocols by marker
            ax.scatter([], [], color="0.4", marker=marker, label=protocol)
    ax.set(xlabel="median time per object (s)", xscale="log", ylim=(-0.03, 1.05),
           ylabel=f"part success ({success_key.replace('success_', '').replace('_', ' ')}: every part, all cases)",
           title="global protocols: part success against median time")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_speed_scaling(scaling: Mapping[str, Any], path: str | Path) -> Path:
    """Median milliseconds per estimate against the points per observation (left) and the parts
    per object (right), one line per method, log-log; ``scaling`` as
    :func:`evaluation.speed.scaling` returns it."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, label in ((axes[0], "points", "points per observation"), (axes[1], "parts", "parts per object")):
        block = scaling[key]
        for name, times in block["median_ms"].items():
            slope = block["fit"][name]["loglog_slope"]
            ax.plot(block["sizes"], times, marker="o", label=f"{name} (slope {slope:.2f})")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(block["sizes"], [str(v) for v in block["sizes"]])
        ax.xaxis.set_minor_locator(_pyplot().NullLocator())
        ax.yaxis.set_major_formatter(_pyplot().ScalarFormatter())
        ax.yaxis.set_minor_formatter(_pyplot().ScalarFormatter())
        ax.set_xlabel(label)
        ax.set_ylabel("median time per estimate (ms)")
        fixed = f"{block['parts']} parts" if key == "points" else f"{block['points']} points"
        ax.set_title(f"time against {key} ({fixed})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    return _save(fig, Path(path))
