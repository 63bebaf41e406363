"""Reports of a run folder: table.md (like the paper's Table 1), table.csv, summary.json, plots,
pictures of the worst cases per method, and report.md tying them together.

Table cells use means over the cases that finished (per-part lists read root first, then the
children in model part order); ``n`` counts all cases and failures separately; success rates count
a failure as a miss. Translation errors are metres, as in the paper.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from artpose.observation import atomic_write_text

from evaluation.environment import read_environment
from evaluation.protocols import GLOBAL_PROTOCOLS, protocol_order
from evaluation.stats import ALL_CATEGORIES, summarize_records

__all__ = ["Report", "write_report", "format_table", "category_order", "worst_records"]

log = logging.getLogger(__name__)

HEADLINE_SUCCESS = "success_5deg_5cm"
RELATIVE_SUCCESS = "success_5deg_5pct"  # 5 deg / 5 % of the object diagonal: comparable across object sizes
SYMMETRIC_SUCCESS = "success_sym_5deg_5pct"  # the same with the symmetry-aware rotation error


def category_order(categories: Sequence[str]) -> list[str]:
    """The paper's order for known categories, then the rest alphabetically, then 'all'."""
    try:
        from artpose.shapes import CATEGORIES
    except ImportError:  # shapes not importable: alphabetical
        CATEGORIES = ()
    known = [c for c in CATEGORIES if c in categories]
    rest = sorted(c for c in categories if c not in known and c != ALL_CATEGORIES)
    return known + rest + ([ALL_CATEGORIES] if ALL_CATEGORIES in categories else [])


def _fmt(value: float | None, spec: str, suffix: str = "") -> str:
    return "—" if value is None else f"{value:{spec}}{suffix}"


def _cell_strings(cell: Mapping[str, Any]) -> dict[str, str]:
    rot = ", ".join(_fmt(p["rot_err_deg"]["mean"], ".1f", "°") for p in cell["parts"]) or "—"
    trans = ", ".join(_fmt(p["trans_err_m"]["mean"], ".3f") for p in cell["parts"]) or "—"
    joints = ", ".join(_fmt(j[f"joint_err_{j['unit']}"]["mean"], ".1f" if j["unit"] == "deg" else ".3f",
                            "°" if j["unit"] == "deg" else " m") for j in cell["joints"]) or "—"
    rot_sym = ", ".join(_fmt(p["rot_err_sym_deg"]["mean"], ".1f", "°") for p in cell["parts"]
                        if "rot_err_sym_deg" in p) or "—"
    rate = cell["success_rate"].get(HEADLINE_SUCCESS)
    relative = cell["success_rate"].get(RELATIVE_SUCCESS)  # None in records made before this threshold existed
    symmetric = cell["success_rate"].get(SYMMETRIC_SUCCESS)
    return {
        "rot": rot, "trans": trans, "joints": joints, "rot_sym": rot_sym,
        "success": _fmt(None if rate is None else 100 * rate, ".0f", "%"),
        "relative": _fmt(None if relative is None else 100 * relative, ".0f", "%"),
        "symmetric": _fmt(None if symmetric is None else 100 * symmetric, ".0f", "%"),
        "time": _fmt(cell["time_s"]["mean"], ".2f", "s"),
        "points": _fmt(100 * cell["point_accuracy"]["mean"], ".1f", "%") if "point_accuracy" in cell else "—",
        "n": f"{cell['n_cases']}" + (f" ({cell['n_failed']} failed)" if cell["n_failed"] else ""),
    }


def format_table(summary: Mapping[str, Any], protocol: str, methods_order: Sequence[str] | None = None) -> str:
    """One protocol's Table-1 analog in Markdown; records scored with the symmetry-aware errors add
    the columns "5°/5 % (sym)" and "rotation error (sym)" (:mod:`evaluation.symmetry`)."""
    cats = summary.get(protocol, {})
    cells = [cell for methods in cats.values() for cell in methods.values()]
    # runs whose labels were withheld get a column of the share of points assigned to their part
    points = any("point_accuracy" in cell for cell in cells)
    sym = any(SYMMETRIC_SUCCESS in cell["success_rate"] for cell in cells)
    lines = ["| Category | Method | rotation error ↓ | translation error (m) ↓ | joint state error ↓ | "
             "5°/5 cm ↑ | 5°/5 % ↑ | " + ("5°/5 % (sym) ↑ | rotation error (sym) ↓ | " if sym else "")
             + ("points labelled ↑ | " if points else "") + "time ↓ | n |",
             "|---|---|---|---|---|---|---|---|---|" + ("---|" if points else "") + ("---|---|" if sym else "")]
    for category in category_order(list(cats)):
        methods = list(cats[category])
        if methods_order:
            methods.sort(key=lambda m: (methods_order.index(m) if m in methods_order else len(methods_order), m))
        label = "all (root part)" if category == ALL_CATEGORIES else category.replace("_", " ")
        for i, method in enumerate(methods):
            s = _cell_strings(cats[category][method])
            lines.append(f"| {label if i == 0 else ''} | {method} | {s['rot']} | {s['trans']} | {s['joints']} | "
                         f"{s['success']} | {s['relative']} | " + (f"{s['symmetric']} | {s['rot_sym']} | " if sym else "")
                         + (f"{s['points']} | " if points else "") + f"{s['time']} | {s['n']} |")
    return "\n".join(lines) + "\n"


def _csv_text(summary: Mapping[str, Any]) -> str:
    buffer = io.StringIO()
    stat_keys = ["n", "mean", "median", "std", "min", "max", "p25", "p75", "p90", "p95"]
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["protocol", "category", "method", "quantity", "index", "unit", *stat_keys])
    for protocol, cats in summary.items():
        for category in category_order(list(cats)):
            for method, cell in sorted(cats[category].items()):
                rows = []
                for p in cell["parts"]:
                    for key, unit in (("rot_err_deg", "deg"), ("trans_err_m", "m"), ("trans_err_frac", "diagonal"),
                                      ("add_m", "m"), ("rot_err_sym_deg", "deg"), ("add_s_m", "m")):
                        if key in p:
                            rows.append((key, p["index"], unit, p[key]))
                for j in cell["joints"]:
                    rows.append((f"joint_err_{j['unit']}", j["index"], j["unit"], j[f"joint_err_{j['unit']}"]))
                rows.append(("time_s", "", "s", cell["time_s"]))
                if "point_accuracy" in cell:
                    rows.append(("point_accuracy", "", "fraction", cell["point_accuracy"]))
                for quantity, index, unit, st in rows:
                    writer.writerow([protocol, category, method, quantity, index, unit,
                                     *("" if st[k] is None else f"{st[k]:.6g}" for k in stat_keys)])
                for key, rate in sorted(cell["success_rate"].items()):
                    writer.writerow([protocol, category, method, key, "", "fraction", cell["n_cases"], f"{rate:.6g}",
                                     *[""] * (len(stat_keys) - 2)])
    return buffer.getvalue()


def worst_records(records: Sequence[Mapping[str, Any]], k: int = 2) -> dict[tuple[str, str], list[dict]]:
    """Per (protocol, method): the k finished cases of largest root rotation error (ties by ADD)."""
    groups: dict[tuple[str, str], list] = {}
    for rec in records:
        if rec["status"] == "ok" and rec["parts"] and "estimate" in rec:
            groups.setdefault((rec["protocol"], rec["method"]), []).append(rec)
    return {key: sorted(recs, key=lambda r: (-r["parts"][0]["rot_err_deg"], -r["parts"][0]["add_m"], r["case"]))[:k]
            for key, recs in sorted(groups.items())}


def _render_worst(out_dir: Path, records: Sequence[Mapping[str, Any]], k: int) -> dict[tuple[str, str], list[tuple[dict, str]]]:
    import numpy as np

    from artpose.observation import GroundTruth, ground_truth_path, load_observation
    from artpose.urdf import load_model

    from evaluation.show import render_estimate

    pictures: dict[tuple[str, str], list[tuple[dict, str]]] = {}
    models: dict[str, Any] = {}
    for (protocol, method), recs in worst_records(records, k).items():
        for rec in recs:
            raw = f"{protocol}__{method.replace('+', '_')}__{rec['case']}"
            stem = re.sub(r"[^A-Za-z0-9_.=-]", "_", raw)  # a variant value may hold '/', which made folders
            if stem != raw:  # two variants may clean to one name: the whole spec's digest tells them apart
                stem += "__" + hashlib.sha1(f"{protocol}|{method}|{rec['case']}".encode()).hexdigest()[:8]
            name = f"worst/{stem}.png"
            try:
                if rec["model_path"] not in models:
                    models[rec["model_path"]] = load_model(rec["model_path"])
                obs = load_observation(rec["observation_path"])
                truth = GroundTruth.load(ground_truth_path(rec["observation_path"]))
                est = {"method": method, "camera_T_link": {link: np.asarray(T, dtype=float)
                                                           for link, T in rec["estimate"]["camera_T_link"].items()}}
                root = rec["parts"][0]
                render_estimate(models[rec["model_path"]], obs, out_dir / name, est,
                                reference_T_link=truth.camera_T_link,
                                title=f"{rec['case']} ({protocol}): root {root['rot_err_deg']:.1f}°, "
                                      f"{root['trans_err_m']:.3f} m")
                pictures.setdefault((protocol, method), []).append((rec, name))
            except Exception as exc:  # a picture that cannot be drawn must not lose the report
                log.warning("could not draw %s: %s", name, exc)
    return pictures


@dataclass
class Report:
    """Paths of what :func:`write_report` wrote, and the Markdown tables per protocol."""

    out_dir: Path
    tables: dict[str, str]
    summary: dict[str, Any]
    files: list[Path]


def write_report(out_dir: str | Path, records: Sequence[Mapping[str, Any]], *, worst_k: int = 2,
                 pictures: bool = True, plots: bool = True, methods_order: Sequence[str] | None = None,
                 notes: Sequence[str] = (), protocol_notes: Mapping[str, Sequence[str]] | None = None) -> Report:
    """Write table.md, table.csv, summary.json, report.md (+ PNG plots and worst-case pictures)."""
    out_dir = Path(out_dir)
    summary = summarize_records(records)
    run_path = out_dir / "run.json"
    run = json.loads(run_path.read_text()) if run_path.is_file() else {}
    protocols = protocol_order(list(summary))
    tables = {p: format_table(summary, p, methods_order) for p in protocols}
    files = []
    about = {"refine": f"Initial root pose perturbed from the truth up to {run.get('max_angle_deg', '?')}° and "
                       f"{run.get('max_translation_frac', '?')} of the object diagonal (seed {run.get('seed', '?')}); "
                       "joint states start unknown.",
             "global": "No initial pose; only methods with a global mode.",
             "global-up": f"No initial pose; the up direction given, the root link's +z in the camera frame tilted by "
                          f"{run.get('up_tilt_deg', '?')}° (seed {run.get('seed', '?')}); only methods with a global "
                          "mode (those without a gravity-aware mode ignore it)."}
    protocol_notes = protocol_notes or {}
    table_md = "".join(f"## Protocol: {p}\n\n" + "\n".join([about.get(p, ""), *notes, *protocol_notes.get(p, ())])
                       + "\n\n" + tables[p] + "\n" for p in protocols)
    atomic_write_text(out_dir / "table.md", "# Results (means; per-part lists are root first)\n\n" + table_md)
    atomic_write_text(out_dir / "table.csv", _csv_text(summary))
    failures = [{"method": r["method"], "protocol": r["protocol"], "case": r["case"], "error": r["error"]}
                for r in records if r["status"] != "ok"]
    environment = read_environment(out_dir)
    atomic_write_text(out_dir / "summary.json", json.dumps(
        {"version": 1, "run": run, "environment": environment, "n_records": len(records), "summary": summary,
         "failures": failures}, indent=1, sort_keys=True))
    files += [out_dir / "table.md", out_dir / "table.csv", out_dir / "summary.json"]
    lines = ["# Evaluation report", "", table_md]
    if environment:
        cpu = environment.get("cpu", {})
        packages = ", ".join(f"{k} {v}" for k, v in sorted(environment.get("packages", {}).items()))
        lines.append(f"Made with Python {environment.get('python')} on {cpu.get('model') or cpu.get('machine')} "
                     f"({' '.join(cpu.get('simd', [])) or 'no SIMD flags read'}): {packages}.\n")
    if plots and records:
        from evaluation.plots import (GLOBAL_SUCCESS_PLOT, plot_accuracy_vs_time, plot_error_cdfs,
                                      plot_global_success_vs_time)

        for p in protocols:
            files.append(plot_error_cdfs(records, p, out_dir / f"cdf_{p}.png"))
            lines.append(f"![error CDFs, {p}](cdf_{p}.png)\n")
        files.append(plot_accuracy_vs_time(summary, out_dir / "accuracy_vs_time.png"))
        lines.append("![accuracy against time](accuracy_vs_time.png)\n")
        if any(p in summary for p in GLOBAL_PROTOCOLS):
            files.append(plot_global_success_vs_time(summary, out_dir / GLOBAL_SUCCESS_PLOT))
            lines.append(f"![part success against time, global protocols]({GLOBAL_SUCCESS_PLOT})\n")
    if pictures and worst_k > 0:
        for stale in (out_dir / "worst").glob("*.png"):  # pictures of an earlier report of this folder
            stale.unlink()
        drawn = _render_worst(out_dir, records, worst_k)
        lines.append("## Worst cases per method (largest root rotation error)\n")
        lines.append("Black: observed points; colours: the model posed by the estimate, a colour per part; "
                     "grey: the truth.\n")
        for (protocol, method), items in drawn.items():
            links = ", ".join(f"[{rec['case']} ({rec['parts'][0]['rot_err_deg']:.1f}°)]({name})" for rec, name in items)
            lines.append(f"- {method} / {protocol}: {links}")
            files += [out_dir / name for _, name in items]
        lines.append("")
    if failures:
        lines.append(f"## Failures ({len(failures)})\n")
        lines += [f"- {f['method']} / {f['protocol']} / {f['case']}: {f['error']}" for f in failures[:50]]
        if len(failures) > 50:
            lines.append(f"- ... {len(failures) - 50} more in summary.json")
    atomic_write_text(out_dir / "report.md", "\n".join(lines) + "\n")
    files.append(out_dir / "report.md")
    return Report(out_dir, tables, summary, files)
