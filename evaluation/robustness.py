"""Robustness curves: how a method's accuracy falls as its input gets worse, one axis at a time.

Each case of a split is re-rendered without noise from its ground-truth camera and joint state (a
camera of twice the benchmark's resolution, so up to 16k points are there to take), then degraded
along one axis at a time:

- ``depth_noise``: Gaussian noise along each ray, std as a fraction of the object diagonal;
- ``outliers``: a share of the points replaced by points uniform in the object's box grown by 10 %
  of the diagonal, labelled like their nearest surface point (what a segmenter would do);
- ``boundary_flips``: a share of all points, those nearest to another part, take that part's label;
- ``random_flips``: a share of all points, drawn at random, take another observed link's label;
- ``occlusion``: the share of the cloud beyond a random plane (normal across the view) is cut away;
- ``points``: the clean cloud subsampled to N points (64 .. 16k; fewer when fewer pixels hit);
- ``init_error``: the initial root pose off by exactly this many degrees (about a random axis) and
  2.5 % of the diagonal; every other axis uses the refine protocol's init (up to 30 deg, 5 %);
- ``combined``: outliers and random label flips together (level 1 = 20 % outliers + 10 % flips).

Level 0 of the noise axes is the shared clean observation (2048 points), computed once per case
and method. Every (method, case, axis, level) gives one record in ``results.jsonl``: part success
at 5 deg / 5 cm and at 5 deg / 5 % of the diagonal over the parts with geometry, mean rotation
(deg) and translation (m) errors. Randomness derives from (seed, case id, axis, level) only, so
the same seed gives the same records whatever the worker count; a killed run resumes.
``summarise`` averages the records per (method, axis, level); ``write_curves`` writes the CSV and
one PNG per axis.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from artpose.errors import ConfigError
from artpose.geometry import axis_angle_matrix
from artpose.observation import GroundTruth, Observation, atomic_write_bytes, atomic_write_text
from artpose.registry import parse_method

__all__ = ["AXES", "AXIS_UNITS", "CLEAN_POINTS", "Perturbation", "clean_render", "perturb", "parse_method",
           "run_robustness", "summarise", "format_tables", "write_curves", "target_check"]

log = logging.getLogger(__name__)

#: default levels per axis (level 0 of a noise axis is the clean observation)
AXES: dict[str, tuple[float, ...]] = {
    "depth_noise": (0.0, 0.005, 0.01, 0.02),
    "outliers": (0.0, 0.1, 0.25, 0.5),
    "boundary_flips": (0.0, 0.1, 0.2, 0.3),
    "random_flips": (0.0, 0.1, 0.2, 0.3),
    "occlusion": (0.0, 0.2, 0.4, 0.6),
    "points": (64, 256, 1024, 2048, 4096, 16384),
    "init_error": (0.0, 15.0, 45.0, 90.0),
    "combined": (0.0, 1.0),
}
AXIS_UNITS = {
    "depth_noise": "depth noise std (fraction of diagonal)", "outliers": "outlier fraction",
    "boundary_flips": "label flips near part boundaries (fraction of points)",
    "random_flips": "random label flips (fraction of points)", "occlusion": "fraction cut away by a plane",
    "points": "points in the cloud", "init_error": "initial rotation error (deg)",
    "combined": "x (20 % outliers + 10 % random flips)",
}
CLEAN_POINTS = 2048
RESULTS_FILE = "results.jsonl"
#: hi-res camera of the clean re-render (the benchmark's camera at twice the resolution)
_CAMERA = dict(width=640, height=480, fx=600.0, fy=600.0, cx=320.0, cy=240.0)
_MAX_POINTS = 16384


@dataclass(frozen=True)
class Perturbation:
    """One point of one curve: an axis and its level."""

    axis: str
    level: float

    def __post_init__(self) -> None:
        if self.axis not in AXES:
            raise ConfigError(f"axis {self.axis!r}: expected one of {', '.join(AXES)}")

    @property
    def is_clean(self) -> bool:
        return self.axis not in ("points", "init_error") and self.level == 0

    def key(self) -> str:
        return "clean" if self.is_clean else f"{self.axis}={self.level:g}"


def _rng(seed: int, case_id: str, what: str) -> np.random.Generator:
    from evaluation.protocols import case_rng

    return case_rng(seed, f"{case_id}/{what}")


# ---------------------------------------------------------------------------------------- observations
def clean_render(model: Any, truth: GroundTruth, seed: int, case_id: str) -> Observation:
    """The case re-rendered without noise (up to 16k points) from its true camera and joint state."""
    from artpose.render import Camera, RenderNoise, render

    camera_T_base = np.asarray(truth.meta["camera_T_base"], dtype=float) if "camera_T_base" in truth.meta else \
        truth.camera_T_link[model.root_link] @ np.linalg.inv(model.forward_kinematics(None)[model.root_link])
    q = np.array([truth.joints[n] for n in model.joint_names], dtype=float)
    rendered = render(model, q, camera_T_base, Camera(**_CAMERA), _rng(seed, case_id, "render"), RenderNoise.none(),
                      max_points=_MAX_POINTS)
    return rendered.observation


def _subsample(obs: Observation, n: int, rng: np.random.Generator) -> Observation:
    if len(obs.points) <= n:
        return obs
    keep = np.sort(rng.choice(len(obs.points), size=n, replace=False))
    return Observation(obs.points[keep], obs.labels[keep], obs.link_names)


def _add_outliers(obs: Observation, fraction: float, diagonal: float, rng: np.random.Generator) -> Observation:
    from scipy.spatial import cKDTree

    n_out = int(round(fraction * len(obs.points)))
    if n_out == 0:
        return obs
    keep = np.sort(rng.choice(len(obs.points), size=len(obs.points) - n_out, replace=False))
    points, labels = obs.points[keep], obs.labels[keep]
    lo, hi = points.min(0) - 0.1 * diagonal, points.max(0) + 0.1 * diagonal
    outliers = rng.uniform(lo, hi, size=(n_out, 3))
    nearest = cKDTree(points).query(outliers)[1]
    return Observation(np.concatenate([points, outliers]), np.concatenate([labels, labels[nearest]]), obs.link_names)


def _part_labels(model: Any, obs: Observation) -> np.ndarray:
    part_of = np.array([model.part_of_link.get(n, -1) for n in obs.link_names])
    return part_of[obs.labels]


def _boundary_flips(model: Any, obs: Observation, fraction: float, rng: np.random.Generator) -> Observation:
    """The ``fraction`` of all points nearest to another part take the label of that nearest point."""
    from scipy.spatial import cKDTree

    n_flip = int(round(fraction * len(obs.points)))
    parts = _part_labels(model, obs)
    if n_flip == 0 or len(np.unique(parts)) < 2:
        return obs
    distance = np.full(len(obs.points), np.inf)
    source = np.zeros(len(obs.points), dtype=np.int64)
    for part in np.unique(parts):
        mine, others = np.flatnonzero(parts == part), np.flatnonzero(parts != part)
        d, i = cKDTree(obs.points[others]).query(obs.points[mine])
        distance[mine], source[mine] = d, others[i]
    # ties broken at random, so equal distances do not favour one part
    order = np.lexsort((rng.random(len(distance)), distance))[:n_flip]
    labels = obs.labels.copy()
    labels[order] = obs.labels[source[order]]
    return Observation(obs.points, labels, obs.link_names)


def _random_flips(obs: Observation, fraction: float, rng: np.random.Generator) -> Observation:
    present = np.unique(obs.labels)
    n_flip = int(round(fraction * len(obs.points)))
    if n_flip == 0 or len(present) < 2:
        return obs
    which = rng.choice(len(obs.points), size=n_flip, replace=False)
    # another present label: shift the label's index among the present ones by 1..k-1
    index = np.searchsorted(present, obs.labels[which])
    shift = rng.integers(1, len(present), size=n_flip)
    labels = obs.labels.copy()
    labels[which] = present[(index + shift) % len(present)]
    return Observation(obs.points, labels, obs.link_names)


def _occlude(obs: Observation, fraction: float, rng: np.random.Generator) -> Observation:
    if fraction <= 0:
        return obs
    angle = rng.uniform(0, 2 * np.pi)
    normal = np.array([np.cos(angle), np.sin(angle), 0.0])  # across the view (camera z is the ray)
    side = obs.points @ normal
    keep = side <= np.quantile(side, 1.0 - fraction)
    return Observation(obs.points[keep], obs.labels[keep], obs.link_names)


def _init_pose(camera_T_root: np.ndarray, angle_deg: float, diagonal: float, rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    rotation = axis_angle_matrix(axis / np.linalg.norm(axis), np.radians(angle_deg))
    offset = 0.025 * diagonal * direction / np.linalg.norm(direction)
    # the error is applied about the root's own origin: rotate in place, then shift
    pose = camera_T_root.copy()
    pose[:3, :3] = rotation @ camera_T_root[:3, :3]
    pose[:3, 3] = camera_T_root[:3, 3] + offset
    return pose


def perturb(model: Any, clean_hi: Observation, truth: GroundTruth, perturbation: Perturbation, seed: int,
            case_id: str, diagonal: float) -> Observation:
    """The observation a method sees at one point of one curve (init pose included)."""
    from evaluation.protocols import Protocol

    axis, level = perturbation.axis, float(perturbation.level)
    rng = _rng(seed, case_id, perturbation.key())
    camera_T_root = truth.camera_T_link[model.root_link]
    n = int(level) if axis == "points" else CLEAN_POINTS
    obs = _subsample(clean_hi, n, _rng(seed, case_id, f"subsample{n}"))
    if axis == "init_error":
        init = _init_pose(camera_T_root, level, diagonal, rng)
    else:
        init = Protocol("refine", 30.0, 0.05, seed).initial_root_pose(case_id, camera_T_root, diagonal)
    if not perturbation.is_clean:
        if axis == "depth_noise":
            noise = rng.normal(0.0, level * diagonal, size=len(obs.points))
            obs = Observation(obs.points * (1.0 + noise / obs.points[:, 2])[:, None], obs.labels, obs.link_names)
        elif axis == "outliers":
            obs = _add_outliers(obs, level, diagonal, rng)
        elif axis == "boundary_flips":
            obs = _boundary_flips(model, obs, level, rng)
        elif axis == "random_flips":
            obs = _random_flips(obs, level, rng)
        elif axis == "occlusion":
            obs = _occlude(obs, level, rng)
        elif axis == "combined":
            obs = _add_outliers(_random_flips(obs, 0.1 * level, rng), 0.2 * level, diagonal, rng)
    return Observation(obs.points, obs.labels, obs.link_names, init)


# ---------------------------------------------------------------------------------------- one task
@dataclass(frozen=True)
class _Task:
    method: str
    case_id: str
    category: str
    model_path: str
    ground_truth_path: str
    perturbations: tuple[Perturbation, ...]
    seed: int


_CACHE: dict[str, Any] = {}


def _cached(key: str, make: Callable[[], Any]) -> Any:
    if key not in _CACHE:
        if len(_CACHE) > 64:
            _CACHE.clear()
        _CACHE[key] = make()
    return _CACHE[key]


def _score(reference: Any, estimate: Any, truth: GroundTruth) -> dict[str, Any]:
    from evaluation.metrics import score_estimate

    metrics = score_estimate(reference, estimate.camera_T_link, estimate.joints, truth)
    return {
        "n_parts": len(metrics.parts),
        "part_success_5deg_5cm": float(np.mean([p.success["success_5deg_5cm"] for p in metrics.parts])),
        "part_success_5deg_5pct": float(np.mean([p.success["success_5deg_5pct"] for p in metrics.parts])),
        "case_success_5deg_5cm": bool(metrics.success["success_5deg_5cm"]),
        "rot_err_deg": float(np.mean([p.rot_err_deg for p in metrics.parts])),
        "trans_err_m": float(np.mean([p.trans_err_m for p in metrics.parts])),
        "root_rot_err_deg": float(metrics.parts[0].rot_err_deg) if metrics.parts else float("nan"),
    }


def _run_task(task: _Task) -> list[dict[str, Any]]:
    """Every perturbation of one (method, case); a failing estimate is a record with status failed."""
    from artpose.urdf import load_model
    from evaluation.case_task import round_floats
    from evaluation.metrics import ModelReference

    model, reference = _cached(task.model_path, lambda: (lambda m: (m, ModelReference(m)))(load_model(task.model_path)))
    truth = GroundTruth.load(task.ground_truth_path)
    clean_hi = _cached(f"{task.ground_truth_path}/{task.seed}", lambda: clean_render(model, truth, task.seed, task.case_id))
    records = []
    try:
        from artpose.registry import get_method

        runner = _cached(f"method:{task.method}", lambda: get_method(task.method))  # a variant brings its options
        runner_error = None
    except Exception as exc:  # a method that cannot be built (no checkpoint, a broken import) fails its points
        runner, runner_error = None, exc
    for pert in task.perturbations:
        record: dict[str, Any] = {"method": task.method, "case": task.case_id, "category": task.category,
                                  "axis": pert.axis, "level": float(pert.level), "seed": task.seed,
                                  "status": "failed", "error": None}
        try:
            obs = perturb(model, clean_hi, truth, pert, task.seed, task.case_id, reference.diagonal_m)
            record["n_points"] = int(len(obs.points))
            if runner is None:
                raise runner_error
            start = time.perf_counter()
            estimate = runner.estimate(model, obs)
            record["time_s"] = time.perf_counter() - start
            record.update(_score(reference, estimate, truth), status="ok")
        except Exception as exc:  # a failing case is a point of the curve, not a crash of the run
            record["error"] = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
        records.append(round_floats(record))
    return records


# ---------------------------------------------------------------------------------------- the run
def _key(record: Mapping[str, Any]) -> tuple[str, str, str, float]:
    return (record["method"], record["case"], record["axis"], float(record["level"]))


def _perturbations(axes: Sequence[str]) -> list[Perturbation]:
    out = [Perturbation("depth_noise", 0.0)]  # the shared clean point
    for axis in axes:
        out.extend(p for p in (Perturbation(axis, lv) for lv in AXES[axis]) if not p.is_clean)
    return out


def run_robustness(split_dir: str | Path, methods: Sequence[str], out_dir: str | Path, *,
                   axes: Sequence[str] | None = None, per_category: int = 1, categories: Sequence[str] | None = None,
                   split: str = "test", seed: int = 0, workers: int = 1, fresh: bool = False,
                   on_start: Callable[[int], None] | None = None,
                   on_record: Callable[[list[dict]], None] | None = None) -> list[dict[str, Any]]:
    """Run every method on ``per_category`` cases per category along ``axes`` (default all) into
    ``out_dir/results.jsonl`` (resumed unless ``fresh``); returns every record, sorted."""
    from artpose.data import load_split
    from artpose.registry import method_spec
    from evaluation.benchmark import subsample
    from evaluation.environment import ENVIRONMENT_FILE, record_environment
    from evaluation.run_folder import RUN_FILE, RunLock, check_run_settings, read_records

    axes = list(axes or AXES)
    for axis in axes:
        Perturbation(axis, 0.0)
    if not methods:
        raise ConfigError("methods: expected at least one method name")
    for m in methods:
        method_spec(parse_method(m)[0])  # unknown names fail before any work, with close names suggested
    if per_category < 1:
        raise ConfigError(f"--cases: expected at least 1 case per category, got {per_category}")
    cases = subsample(load_split(split_dir, split, categories), per_category)
    perts = tuple(_perturbations(axes))
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        from artpose.errors import OutputError

        raise OutputError(f"{out_dir}: expected a folder that can be created ({exc.strerror})") from None
    with RunLock(out_dir):
        results = out_dir / RESULTS_FILE
        if fresh:
            results.unlink(missing_ok=True)
            (out_dir / RUN_FILE).unlink(missing_ok=True)
            (out_dir / ENVIRONMENT_FILE).unlink(missing_ok=True)
        # records are keyed by (method, case, axis, level): a resume under another seed or split would mix them
        check_run_settings(out_dir, {"kind": "robustness", "seed": seed, "split_dir": str(Path(split_dir).resolve()),
                                     "split": split})
        record_environment(out_dir)
        # failed points are run again (a checkpoint may have appeared since); the newest record wins
        done = {_key(r) for r in read_records(results, repair=True) if r["status"] == "ok"}
        tasks = []
        for method in methods:
            for case in cases:
                todo = tuple(p for p in perts if (method, case.id, p.axis, float(p.level)) not in done)
                if todo:
                    tasks.append(_Task(method, case.id, case.category, str(case.model_path),
                                       str(case.ground_truth_path), todo, seed))
        log.info("robustness: %d methods x %d cases x %d points, %d tasks to run", len(methods), len(cases),
                 len(perts), len(tasks))
        if on_start is not None:
            on_start(len(tasks))
        with open(results, "a", encoding="utf-8") as f:
            def emit(records: list[dict]) -> None:
                f.write("".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
                f.flush()
                if on_record is not None:
                    on_record(records)

            if workers <= 1 or len(tasks) <= 1:
                for task in tasks:
                    emit(_run_task(task))
            else:
                import multiprocessing
                from concurrent.futures import ProcessPoolExecutor

                with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=multiprocessing.get_context("fork")) as pool:
                    for records in pool.map(_run_task, tasks):
                        emit(records)
            os.fsync(f.fileno())
        records = list({_key(r): r for r in read_records(results)}.values())
        records.sort(key=lambda r: (r["method"], r["axis"], r["level"], r["case"]))
        atomic_write_text(results, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    return records


# ---------------------------------------------------------------------------------------- curves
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
    """The issue's target: at 20 % outliers + 10 % flips (``combined`` level 1) ``method`` keeps at
    least ``keep`` of its clean part-success rate."""
    find = {(r["method"], r["axis"], r["level"]): r for r in rows}
    clean, hard = find.get((method, "combined", 0.0)), find.get((method, "combined", 1.0))
    if clean is None or hard is None:
        return {"method": method, "measured": False}
    ratio = hard[metric] / clean[metric] if clean[metric] > 0 else float("nan")
    return {"method": method, "metric": metric, "clean": clean[metric], "perturbed": hard[metric], "ratio": ratio,
            "target": keep, "met": bool(ratio >= keep), "cases": hard["cases"], "measured": True}


def format_tables(rows: Sequence[Mapping[str, Any]], metric: str = "part_success_5deg_5cm") -> str:
    """One markdown table per axis: a row per method, a column per level, ``metric`` in each cell
    (failed estimates count as failures; '-' where a method has no figure)."""
    out = []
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
            text = ["-" if c is None else ("failed" if c["failed"] == c["cases"] else f"{c[metric]:.2f}") for c in cells]
            out.append(f"| {method} | " + " | ".join(text) + " |")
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    styles = ["-", "--", "-.", ":"]
    for axis in [a for a in AXES if any(r["axis"] == a for r in rows)]:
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
        written[axis] = img_dir / f"{prefix}{axis}.png"
        atomic_write_bytes(written[axis], png.getvalue())
    return written
