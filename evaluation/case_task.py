"""One evaluation task, as a worker runs it: the (method, protocol, case) to run as plain picklable
values, the worker's one-thread set-up, the model and method built once per worker, and
:func:`run_task`, which prepares the observation under the protocol, times ``method.estimate``
alone (seconds) and scores the estimate into a record whose floats are rounded to
``RECORD_DIGITS`` significant digits. A case that raises becomes a ``status: failed`` record."""
from __future__ import annotations

import logging
import os
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np

from artpose.errors import ArtposeError, ConfigError
from artpose.geometry import rotation_error_deg

from evaluation.protocols import Protocol

__all__ = ["CaseTask", "RECORD_DIGITS", "check_by_building", "init_pool_worker", "init_worker", "round_floats",
           "run_task"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CaseTask:
    """Everything a worker needs for one (method, protocol, case): plain, picklable values."""

    method: str
    protocol: dict[str, Any]
    case_id: str
    split: str
    category: str
    instance: str
    model_path: str
    observation_path: str
    ground_truth_path: str
    method_options: tuple[tuple[str, Any], ...] = ()

    @property
    def key(self) -> tuple[str, str, str, str]:
        return (self.method, self.protocol["name"], self.case_id, self.split)


_MODELS: dict[str, Any] = {}
_RUNNERS: dict[tuple, Any] = {}


def init_worker() -> None:
    """One thread for the numerics of this process (OpenMP, and torch when loaded): the workers share the cores."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def init_pool_worker() -> None:
    """A pool worker's start: one thread, and an end of its own once orphaned (a worker outlives a run
    killed with SIGKILL, which runs no shutdown). Never in the caller's process: the serial backend
    runs there, and its parent may well go (nohup, a notebook's launcher)."""
    import threading

    init_worker()
    parent = os.getppid()
    threading.Thread(target=_exit_when_orphaned, args=(parent,), daemon=True, name="orphan-watch").start()


def _exit_when_orphaned(parent: int, period_s: float = 0.5) -> None:
    while os.getppid() == parent:
        time.sleep(period_s)
    os._exit(1)


def _model_and_reference(path: str):
    if path not in _MODELS:
        from artpose.urdf import load_model
        from evaluation.metrics import ModelReference

        model = load_model(path)
        _MODELS[path] = (model, ModelReference(model))
    return _MODELS[path]


def _runner(name: str, options: tuple) -> Any:
    """The method built once per worker; a method that cannot be built fails every case at once
    with the same error instead of trying again each time."""
    key = (name, options)
    if key not in _RUNNERS:
        from artpose.registry import get_method

        try:  # a variant name[key=value;...] brings its own options (artpose.registry.get_method)
            _RUNNERS[key] = get_method(name, **dict(options))
        except Exception as exc:  # noqa: BLE001 - re-raised below, for this case and the next ones
            _RUNNERS[key] = exc
    runner = _RUNNERS[key]
    if isinstance(runner, Exception):
        raise runner
    return runner


def check_by_building(name: str, options: tuple) -> None:
    """Build a method with options its factory passes on undeclared (``**options``) once here, so
    an option it rejects (ConfigError) stops the run before any case; the build is kept for the
    in-process and forked workers (:func:`_runner`), any other failure is left to each case."""
    try:
        _runner(name, options)
    except ConfigError:
        raise
    except Exception:  # noqa: BLE001 - recorded as each case's failure, as when built in a worker
        pass


def run_task(task: CaseTask) -> dict[str, Any]:
    """Estimate and score one case; never raises for a failing method (the record says failed)."""
    from artpose.observation import GroundTruth, load_observation
    from evaluation.metrics import score_estimate

    started = time.perf_counter()
    protocol = Protocol(**task.protocol)
    record: dict[str, Any] = {
        "method": task.method, "protocol": protocol.name, "case": task.case_id, "split": task.split,
        "category": task.category, "instance": task.instance, "seed": protocol.seed,
        "model_path": task.model_path, "observation_path": task.observation_path,
        "status": "failed", "error": None, "time_s": None,
        "parts": [], "joints": [], "success": {}, "unobserved_parts": [],
    }
    try:
        model, reference = _model_and_reference(task.model_path)
        observation = load_observation(task.observation_path)
        truth = GroundTruth.load(task.ground_truth_path)
        if model.root_link not in truth.camera_T_link:
            raise ConfigError(f"{task.ground_truth_path}: expected camera_T_link of root link {model.root_link!r}")
        camera_T_root = truth.camera_T_link[model.root_link]
        seen = protocol.prepare(task.case_id, observation, camera_T_root, reference.diagonal_m)
        if seen.init_root_pose is not None:
            record["init_rot_err_deg"] = float(rotation_error_deg(seen.init_root_pose, camera_T_root))
            record["init_trans_err_m"] = float(np.linalg.norm(seen.init_root_pose[:3, 3] - camera_T_root[:3, 3]))
        t0 = time.perf_counter()
        runner = _runner(task.method, task.method_options)
        record["method_setup_s"] = time.perf_counter() - t0  # building the method (once per worker): not evaluation work
        seen.check_against(model.link_names)
        from artpose.pipeline import downsample_large, prepare_method

        seen = downsample_large(seen)  # a huge cloud is voxel-downsampled with a warning, as `artpose estimate` does
        t0 = time.perf_counter()
        prepare_method(runner, seen)  # a method built on first use: building is set-up, not evaluation work
        record["method_setup_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        estimate = runner.estimate(model, seen)
        time_s = time.perf_counter() - t0
        estimate.method, estimate.time_s = task.method, time_s
        metrics = score_estimate(reference, estimate.camera_T_link, estimate.joints, truth, observation)
        record.update(metrics.to_json())
        record.update(status="ok", time_s=time_s, unobserved_parts=list(estimate.unobserved_parts),
                      estimate=estimate.to_json())
        if estimate.point_links is not None:
            from evaluation.metrics import point_accuracy

            record["point_accuracy"] = point_accuracy(model, observation, estimate.point_links)
    except Exception as exc:  # a failing case is a result, not a crash of the run
        record["error"] = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
        if not isinstance(exc, ArtposeError):
            log.warning("%s on %s raised:\n%s", task.method, task.case_id, traceback.format_exc(limit=6))
    record["eval_time_s"] = time.perf_counter() - started
    return round_floats(record)


#: significant digits kept of every float in a record: the last bits of a float sum depend on
#: memory alignment (BLAS kernels) and differ between processes by ~1e-13 relative; rounded, the
#: same seed gives the same results file with 1 or N workers
RECORD_DIGITS = 6


def round_floats(value: Any, digits: int = RECORD_DIGITS) -> Any:
    """``value`` (JSON-like: dicts, lists, floats) with every finite float rounded to ``digits``
    significant digits."""
    if isinstance(value, float):
        return float(f"{value:.{digits}g}") if np.isfinite(value) else value
    if isinstance(value, dict):
        return {k: round_floats(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [round_floats(v, digits) for v in value]
    return value
