"""Accuracy regression: committed baseline figures per method, protocol and category, and the check
of a fresh run against them with stated tolerances.

A baseline file (``evaluation/baselines/<name>.json``) holds, per (protocol, category, method), the
mean rotation error (degrees) and translation error (fraction of the diagonal) of every part index,
the mean state error of every joint, the 5 deg / 5 cm success rate and the failure count. A fresh
figure regresses when it is worse than the baseline by more than the tolerance:

- rotation error: more than ``max(rot_abs_deg, rel * baseline)`` higher (default 0.5 deg, 25 %);
- translation error: more than ``max(trans_abs_frac, rel * baseline)`` higher (0.5 % of the diagonal, 25 %);
- joint error: more than ``max(joint_abs_deg | joint_abs_m, rel * baseline)`` higher (0.5 deg | 5 mm, 25 %);
- success rate: more than ``success_drop`` lower (0.10);
- failures: any more failed cases than the baseline.

A figure the baseline has and the run lacks (a part or joint without a finite mean) regresses. Cells
of the baseline missing from the run are listed by method, and not failed (a run may cover a subset)
unless ``require_all`` (``artpose regress --require-all``); a cell with
another number of cases than in the baseline is an error (DataError), not a list of regressions.
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from artpose.errors import ConfigError, DataError
from artpose.observation import atomic_write_text

from evaluation.environment import differences, read_environment
from evaluation.stats import ALL_CATEGORIES

__all__ = ["Tolerances", "RegressionRow", "RegressionResult", "make_baseline", "load_baseline", "load_summary",
           "compare", "check_run", "BASELINE_DIR"]

BASELINE_DIR = Path(__file__).resolve().parent / "baselines"


@dataclass(frozen=True)
class Tolerances:
    rel: float = 0.25
    rot_abs_deg: float = 0.5
    trans_abs_frac: float = 0.005
    joint_abs_deg: float = 0.5
    joint_abs_m: float = 0.005
    success_drop: float = 0.10


@dataclass
class RegressionRow:
    """One compared figure: ``allowed`` is the largest acceptable value (smallest, for success);
    ``reason`` says why a figure the run lacks (``current`` NaN) regressed."""

    protocol: str
    category: str
    method: str
    quantity: str
    baseline: float
    current: float
    allowed: float
    regressed: bool
    reason: str = ""


@dataclass
class RegressionResult:
    rows: list[RegressionRow]
    missing: list[str] = field(default_factory=list)
    require_all: bool = False
    """Whether a baseline cell the run lacks fails the check (``artpose regress --require-all``)."""
    environment_changes: list[str] = field(default_factory=list)
    """How the run's environment differs from the baseline's (evaluation.environment.differences);
    reported, not failed: it says where to look when figures moved without a change of code."""

    @property
    def regressions(self) -> list[RegressionRow]:
        return [r for r in self.rows if r.regressed]

    @property
    def ok(self) -> bool:
        return not self.regressions and not (self.require_all and self.missing)

    def missing_by_method(self) -> dict[str, int]:
        """'protocol/method' -> how many of its baseline cells (categories) the run lacks."""
        counts: dict[str, int] = {}
        for cell in self.missing:
            protocol, _, method = cell.split("/", 2)
            counts[f"{protocol}/{method}"] = counts.get(f"{protocol}/{method}", 0) + 1
        return counts

    def format(self, only_regressions: bool = False) -> str:
        rows = self.regressions if only_regressions else self.rows
        lines = [f"{'protocol':<8} {'category':<16} {'method':<24} {'quantity':<22} {'baseline':>9} "
                 f"{'current':>9} {'allowed':>9}  verdict"]
        for r in rows:
            lines.append(f"{r.protocol:<8} {r.category:<16} {r.method:<24} {r.quantity:<22} {r.baseline:>9.4f} "
                         f"{r.current:>9.4f} {r.allowed:>9.4f}  {'REGRESSED' if r.regressed else 'ok'}"
                         + (f" ({r.reason})" if r.reason else ""))
        if self.missing:
            named = ", ".join(f"{m} ({n} cells)" for m, n in sorted(self.missing_by_method().items()))
            lines.append(f"not in the run ({'FAILED: --require-all' if self.require_all else 'not counted'}): {named}")
        if self.environment_changes:
            lines.append("the run's environment differs from the baseline's (FPFH/RANSAC rows move with it: "
                         "FPFH features differ in their last bits on another CPU or library version, and "
                         "RANSAC then picks another hypothesis): " + "; ".join(self.environment_changes))
        lines.append(f"{len(self.rows)} figures compared, {len(self.regressions)} regressed"
                     + (f", {len(self.missing)} baseline cells not in the run" if self.missing else ""))
        return "\n".join(lines)


def _cell_figures(cell: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "n_cases": cell["n_cases"],
        "n_failed": cell["n_failed"],
        "rot_err_deg_mean": [p["rot_err_deg"]["mean"] for p in cell["parts"]],
        "trans_err_frac_mean": [p["trans_err_frac"]["mean"] for p in cell["parts"]],
        "joint_err_mean": [j[f"joint_err_{j['unit']}"]["mean"] for j in cell["joints"]],
        "joint_units": [j["unit"] for j in cell["joints"]],
        "success_5deg_5cm": cell["success_rate"].get("success_5deg_5cm", 0.0),
    }


def make_baseline(summary: Mapping[str, Any], description: str = "", command: str = "",
                  tolerances: Tolerances = Tolerances(), environment: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Baseline figures from a run's summary (``summary.json['summary']``), with the environment the
    run was made in (``environment.json`` of its folder) where known."""
    figures = {protocol: {category: {method: _cell_figures(cell) for method, cell in sorted(methods.items())}
                          for category, methods in sorted(cats.items()) if category != ALL_CATEGORIES}
               for protocol, cats in sorted(summary.items())}
    baseline = {"version": 1, "description": description, "command": command, "tolerances": asdict(tolerances),
                "figures": figures}
    if environment:
        baseline["environment"] = dict(environment)
    return baseline


def load_baseline(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: expected a regression baseline JSON ({exc})") from None
    if data.get("version") != 1 or "figures" not in data:
        raise DataError(f"{path}: expected a version-1 baseline with 'figures'")
    return data


def save_baseline(path: str | Path, baseline: Mapping[str, Any]) -> None:
    atomic_write_text(path, json.dumps(baseline, indent=1, sort_keys=True) + "\n")


def _finite(value: Any) -> bool:
    return value is not None and math.isfinite(float(value))


def _higher(row: tuple, base: float | None, cur: float | None, abs_tol: float, rel: float) -> RegressionRow | None:
    """A lower-is-better figure; one the baseline has and the run lacks (missing, None, NaN) regresses."""
    if not _finite(base):
        return None
    allowed = base + max(abs_tol, rel * base)
    if not _finite(cur):
        reason = "missing in the run" if cur is None else f"{cur} in the run"
        return RegressionRow(*row, float(base), float("nan"), float(allowed), True, reason)
    return RegressionRow(*row, float(base), float(cur), float(allowed), bool(cur > allowed))


def _indexed(values: Sequence[Any], like: Sequence[Any]) -> list[Any]:
    """``values`` as long as the baseline's ``like``: None for the indices the run does not have."""
    return [values[i] if i < len(values) else None for i in range(len(like))]


def _check_case_counts(summary: Mapping[str, Any], baseline: Mapping[str, Any]) -> None:
    """Raise DataError when a cell of both has another number of cases in the run than in the baseline."""
    differ = []
    for protocol, cats in baseline["figures"].items():
        for category, methods in cats.items():
            for method, base in methods.items():
                cell = summary.get(protocol, {}).get(category, {}).get(method)
                if cell is not None and base.get("n_cases") is not None and cell["n_cases"] != base["n_cases"]:
                    differ.append(f"{protocol}/{category}/{method}: {cell['n_cases']} in the run, "
                                  f"{base['n_cases']} in the baseline")
    if differ:
        raise DataError(f"regress: the run and the baseline differ in the number of cases of {len(differ)} "
                        f"cell(s) ({'; '.join(differ[:3])}{' ...' if len(differ) > 3 else ''}); expected a run "
                        f"of the same split and settings as the baseline, or update the baseline")


def compare(summary: Mapping[str, Any], baseline: Mapping[str, Any], tolerances: Tolerances | None = None,
            require_all: bool = False) -> RegressionResult:
    """Compare a run's summary against baseline figures (tolerances from the file unless given).
    Raises DataError when a cell has another number of cases than in the baseline; a figure of the
    baseline that the run lacks (missing, None or NaN) counts as regressed; a whole cell the run lacks
    is listed by name, and fails the check only with ``require_all``."""
    tol = tolerances or Tolerances(**baseline.get("tolerances", {}))
    _check_case_counts(summary, baseline)
    rows: list[RegressionRow] = []
    missing: list[str] = []
    for protocol, cats in baseline["figures"].items():
        for category, methods in cats.items():
            for method, base in methods.items():
                cell = summary.get(protocol, {}).get(category, {}).get(method)
                if cell is None:
                    missing.append(f"{protocol}/{category}/{method}")
                    continue
                cur = _cell_figures(cell)
                key = (protocol, category, method)
                rot, trans = base["rot_err_deg_mean"], base["trans_err_frac_mean"]
                for i, (b, c) in enumerate(zip(rot, _indexed(cur["rot_err_deg_mean"], rot))):
                    rows.append(_higher((*key, f"rot_err_deg[{i}]"), b, c, tol.rot_abs_deg, tol.rel))
                for i, (b, c) in enumerate(zip(trans, _indexed(cur["trans_err_frac_mean"], trans))):
                    rows.append(_higher((*key, f"trans_err_frac[{i}]"), b, c, tol.trans_abs_frac, tol.rel))
                current_joints = _indexed(cur["joint_err_mean"], base["joint_err_mean"])
                for i, (b, c, unit) in enumerate(zip(base["joint_err_mean"], current_joints, base["joint_units"])):
                    abs_tol = tol.joint_abs_deg if unit == "deg" else tol.joint_abs_m
                    rows.append(_higher((*key, f"joint_err_{unit}[{i}]"), b, c, abs_tol, tol.rel))
                b, c = base["success_5deg_5cm"], cur["success_5deg_5cm"]
                rows.append(RegressionRow(*key, "success_5deg_5cm", b, c, b - tol.success_drop, c < b - tol.success_drop))
                b, c = base["n_failed"], cur["n_failed"]
                rows.append(RegressionRow(*key, "n_failed", b, c, b, c > b))
    rows = [r for r in rows if r is not None]
    if not rows:
        raise ConfigError(f"regress: the run shares no (protocol, category, method) with the baseline; "
                          f"baseline cells: {', '.join(missing[:8])}{' ...' if len(missing) > 8 else ''}")
    return RegressionResult(rows, missing, require_all)


def check_run(run_dir: str | Path, baseline_path: str | Path, tolerances: Tolerances | None = None,
              require_all: bool = False) -> RegressionResult:
    """Compare ``RUN_DIR/summary.json`` (written by the evaluator's report) against a baseline file,
    and say how the run's environment differs from the baseline's (when both are recorded)."""
    baseline = load_baseline(baseline_path)
    result = compare(load_summary(run_dir), baseline, tolerances, require_all)
    result.environment_changes = differences(baseline.get("environment"), read_environment(run_dir))
    return result


def load_summary(run_dir: str | Path) -> dict[str, Any]:
    """The statistics of a run (``RUN_DIR/summary.json['summary']``); DataError when the file is
    missing, not JSON, or has no summary."""
    summary_path = Path(run_dir) / "summary.json"
    if not summary_path.is_file():
        raise DataError(f"{run_dir}: expected a run folder with summary.json (run 'artpose evaluate' first)")
    try:
        data = json.loads(summary_path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{summary_path}: expected a run summary JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("summary"), dict):
        raise DataError(f"{summary_path}: expected a run summary JSON with a 'summary' object")
    return data["summary"]
