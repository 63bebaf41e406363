"""Robustness curves: how a method's accuracy falls as its input gets worse, one axis at a time.

Each case of a split is re-rendered without noise and degraded along one axis at a time
(:mod:`evaluation.perturbations`). Level 0 of the noise axes is the shared clean observation
(2048 points), computed once per case and method. Every (method, case, axis, level) gives one
record in ``results.jsonl``: part success at 5 deg / 5 cm and at 5 deg / 5 % of the diagonal over
the parts with geometry, mean rotation (deg) and translation (m) errors. Randomness derives from
(seed, case id, axis, level) only, so the same seed gives the same records whatever the worker
count; a killed run resumes. The curves, tables and plots come from
:mod:`evaluation.robustness_curves` (``summarise``, ``write_curves``).
"""
from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from artpose.errors import ConfigError
from artpose.observation import GroundTruth, atomic_write_text
from artpose.pipeline import prepare_method
from artpose.registry import parse_method

from evaluation.perturbations import AXES, Perturbation, clean_render, perturb

__all__ = ["RESULTS_FILE", "run_robustness"]

log = logging.getLogger(__name__)

RESULTS_FILE = "results.jsonl"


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
            prepare_method(runner, obs)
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
    from evaluation.benchmark import subsample
    from evaluation.environment import ENVIRONMENT_FILE, record_environment
    from evaluation.run_folder import RUN_FILE, RunLock, check_run_settings, read_records

    axes = _checked_request(methods, axes, per_category)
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
        _run_and_append(tasks, results, workers, on_record)
        records = list({_key(r): r for r in read_records(results)}.values())
        records.sort(key=lambda r: (r["method"], r["axis"], r["level"], r["case"]))
        atomic_write_text(results, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    return records


def _checked_request(methods: Sequence[str], axes: Sequence[str] | None, per_category: int) -> list[str]:
    """The axes to run (default all), after checking every axis and method name and the case count."""
    from artpose.registry import method_spec

    axes = list(axes or AXES)
    for axis in axes:
        Perturbation(axis, 0.0)
    if not methods:
        raise ConfigError("methods: expected at least one method name")
    for m in methods:
        method_spec(parse_method(m)[0])  # unknown names fail before any work, with close names suggested
    if per_category < 1:
        raise ConfigError(f"--cases: expected at least 1 case per category, got {per_category}")
    return axes


def _run_and_append(tasks: Sequence[_Task], results: Path, workers: int,
                    on_record: Callable[[list[dict]], None] | None) -> None:
    """Run ``tasks`` (in this process, or in ``workers`` forked processes), appending each task's
    records to ``results`` as they arrive; fsynced at the end."""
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
