"""The evaluator: run registered methods over the cases of a split under a protocol.

Steps: lock the run folder; read what ``results.jsonl`` already holds (an interrupted run resumes
there); build one task per (protocol, method, case) still missing; run the tasks in worker
processes (or in-process, or on a dask.distributed cluster); append each record as it arrives
(flushed at once, fsynced at most once a second), so a stop loses nothing finished; finally rewrite the file sorted, so the same
seed gives the same file whatever the worker order (time fields aside).

A worker loads each model once, builds each method once, prepares the observation under the
protocol, times ``method.estimate`` only, and scores the estimate (:mod:`evaluation.metrics`). A
case that raises becomes a ``status: failed`` record carrying the message, never a crash of the run.
"""
from __future__ import annotations

import json
import logging
import os
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from artpose.errors import ArtposeError, ConfigError, DataError, OutputError
from artpose.geometry import rotation_error_deg
from artpose.observation import atomic_write_text

from evaluation.environment import ENVIRONMENT_FILE, record_environment
from evaluation.protocols import Protocol

__all__ = ["CaseTask", "EvaluationRun", "EvaluationError", "RunLock", "evaluate", "run_task", "read_records", "round_floats",
           "RESULTS_FILE", "BACKENDS"]

log = logging.getLogger(__name__)

RESULTS_FILE = "results.jsonl"
RUN_FILE = "run.json"
LOCK_FILE = ".lock"
BACKENDS = ("process", "serial", "dask")


class EvaluationError(ArtposeError):
    """A run that could not go on (a worker process died); what finished is kept."""


# ---------------------------------------------------------------------------------------- tasks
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


def _init_worker() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _init_pool_worker() -> None:
    """A pool worker's start: one thread, and an end of its own once orphaned (a worker outlives a run
    killed with SIGKILL, which runs no shutdown). Never in the caller's process: the serial backend
    runs there, and its parent may well go (nohup, a notebook's launcher)."""
    import threading

    _init_worker()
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


def _check_by_building(name: str, options: tuple) -> None:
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
        from artpose.pipeline import downsample_large

        seen = downsample_large(seen)  # a huge cloud is voxel-downsampled with a warning, as `artpose estimate` does
        t0 = time.perf_counter()
        estimate = runner.estimate(model, seen)
        time_s = time.perf_counter() - t0
        estimate.method, estimate.time_s = task.method, time_s
        metrics = score_estimate(reference, estimate.camera_T_link, estimate.joints, truth, observation)
        record.update(metrics.to_json())
        record.update(status="ok", time_s=time_s, unobserved_parts=list(estimate.unobserved_parts),
                      estimate=estimate.to_json())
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


# ---------------------------------------------------------------------------------------- run folder
class RunLock:
    """``DIR/.lock`` created with O_EXCL holding our pid; a lock whose pid is gone is stale and taken over."""

    def __init__(self, out_dir: Path):
        self.path = Path(out_dir) / LOCK_FILE

    def __enter__(self) -> "RunLock":
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                pid = self._holder()
                if pid is not None and _alive(pid):
                    raise OutputError(f"{self.path.parent}: expected a run folder no other run is writing; "
                                      f"process {pid} holds {self.path}") from None
                log.warning("removing stale lock %s (pid %s is gone)", self.path, pid)
                self.path.unlink(missing_ok=True)
                continue
            except OSError as exc:
                raise OutputError(f"{self.path.parent}: expected a writable run folder ({exc.strerror})") from None
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            return self
        raise OutputError(f"{self.path}: could not take the run lock")

    def _holder(self) -> int | None:
        try:
            return int(self.path.read_text().strip() or "0") or None
        except (OSError, ValueError):
            return None

    def __exit__(self, *exc: object) -> None:
        self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def read_records(path: str | Path, repair: bool = False) -> list[dict[str, Any]]:
    """Records of a results.jsonl; a torn last line (a run killed mid-write) is dropped, and with
    ``repair`` cut off the file so appends start on a clean line."""
    path = Path(path)
    if not path.is_file():
        return []
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end < len(data):
        log.warning("%s: dropping a torn last line (%d bytes)", path, len(data) - end)
        if repair:
            with open(path, "r+b") as f:
                f.truncate(end)
    records = []
    for number, line in enumerate(data[:end].decode("utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            log.warning("%s:%d: skipping a line that is not JSON", path, number)
    return records


def _record_key(rec: Mapping[str, Any]) -> tuple[str, str, str, str]:
    # the split too: cases of two splits may share ids (in a split folder made by hand)
    return (rec["method"], rec["protocol"], rec["case"], str(rec.get("split", "")))


_RECORD_KEYS = ("method", "protocol", "case", "status")


def _keyed_records(path: Path, records: Iterable[Any]) -> dict[tuple[str, str, str, str], dict[str, Any]]:
    """``records`` of the results file ``path`` by (method, protocol, case, split); a record that is not
    an object with those keys and a status raises DataError."""
    keyed = {}
    for rec in records:
        missing = [k for k in _RECORD_KEYS if k not in rec] if isinstance(rec, dict) else list(_RECORD_KEYS)
        if missing:
            raise DataError(f"{path}: expected records that are JSON objects with keys {', '.join(_RECORD_KEYS)}; "
                            f"one lacks {', '.join(missing)}: {json.dumps(rec)[:120]} (fix or delete the file, "
                            "or use --fresh)")
        keyed[_record_key(rec)] = rec
    return keyed


def check_run_settings(out_dir: Path, config: dict[str, Any]) -> None:
    """Write ``config`` (the settings a run's records depend on) to ``out_dir/run.json``, or, when
    the folder holds an earlier run, raise ConfigError if any of them differs (a resume must not
    mix records made under other settings)."""
    path = out_dir / RUN_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}: expected the JSON run settings of an earlier run ({exc}); fix or delete it, "
                            "or use --fresh") from None
        if not isinstance(old, dict):
            raise DataError(f"{path}: expected the run settings as a JSON object, got {type(old).__name__}; "
                            "fix or delete it, or use --fresh")
        for key in config:
            if old.get(key) != config.get(key):
                raise ConfigError(f"{out_dir}: holds a run with {key}={old.get(key)!r}, this one has "
                                  f"{config.get(key)!r}; expected the same settings to resume (use another --out)")
    else:
        atomic_write_text(path, json.dumps(config, indent=1, sort_keys=True))


class _Appender:
    """Appends one JSON line per record: flushed at once (a killed run loses nothing), fsynced at
    most every ``sync_s`` seconds and on close (a power cut loses at most that much)."""

    def __init__(self, path: Path, sync_s: float = 1.0):
        self.file = open(path, "a", encoding="utf-8")
        self.sync_s = sync_s
        self.last_sync = time.monotonic()

    def write(self, record: Mapping[str, Any]) -> None:
        self.file.write(json.dumps(record, sort_keys=True) + "\n")
        self.file.flush()
        if time.monotonic() - self.last_sync >= self.sync_s:
            os.fsync(self.file.fileno())
            self.last_sync = time.monotonic()

    def close(self) -> None:
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()


# ---------------------------------------------------------------------------------------- backends
def _run_serial(tasks: Sequence[CaseTask], emit: Callable[[dict], None], **_: Any) -> None:
    _init_worker()
    for task in tasks:
        emit(run_task(task))


def _run_process(tasks: Sequence[CaseTask], emit: Callable[[dict], None], workers: int, **_: Any) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    # fork keeps methods registered at run time (plugins, tests) visible in the workers
    context = multiprocessing.get_context("fork")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_pool_worker)
    try:
        futures = [pool.submit(run_task, t) for t in tasks]
        for future in as_completed(futures):
            emit(future.result())
    except BrokenProcessPool as exc:
        raise EvaluationError(f"a worker process died ({exc}); finished cases are kept, rerun to resume "
                              "or use --workers 1 to find the case") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_dask(tasks: Sequence[CaseTask], emit: Callable[[dict], None], workers: int,
              client: Any = None, scheduler: str | None = None, **_: Any) -> None:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise ConfigError("--backend dask: expected the optional extra, pip install 'artpose[dask]'") from None
    own = None
    if client is None:
        if scheduler:
            own = client = Client(scheduler)
        else:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, host="127.0.0.1",
                                   dashboard_address=None, processes=True)
            own = client = Client(cluster)
    try:
        # dask's workers are other processes (not forks): they know only the methods of entry points, so
        # the specs of the run's methods go with the tasks (methods registered at run time failed case by case)
        from functools import partial

        from artpose.registry import method_spec, parse_method

        specs = {base: method_spec(base) for base in {parse_method(t.method)[0] for t in tasks}}
        futures = client.map(partial(_run_task_with_methods, specs), list(tasks), pure=False)
        for future in as_completed(futures):
            emit(future.result())
    finally:
        if own is not None:
            cluster = own.cluster
            own.close()
            if cluster is not None:
                cluster.close()


def _run_task_with_methods(specs: Mapping[str, Any], task: CaseTask) -> dict[str, Any]:
    """:func:`run_task` after registering those of ``specs`` (name -> MethodSpec) this process lacks."""
    from artpose.registry import list_methods, register_method

    known = {spec.name for spec in list_methods()}
    for name, spec in specs.items():
        if name not in known:
            register_method(name, spec.factory, spec.description, global_mode=spec.global_mode, family=spec.family)
    return run_task(task)


_BACKENDS = {"serial": _run_serial, "process": _run_process, "dask": _run_dask}


# ---------------------------------------------------------------------------------------- driver
@dataclass
class EvaluationRun:
    """A finished (or resumed) run: its folder, every record in it, how many were new, wall time."""

    out_dir: Path
    records: list[dict[str, Any]]
    n_new: int
    wall_s: float
    skipped: list[str] = field(default_factory=list)

    def __repr__(self) -> str:
        failed = sum(r["status"] != "ok" for r in self.records)
        return f"EvaluationRun({str(self.out_dir)!r}, records={len(self.records)}, new={self.n_new}, failed={failed}, wall_s={self.wall_s:.1f})"


def _case_field(case: Any, name: str) -> str:
    return str(getattr(case, name))


def build_tasks(cases: Iterable[Any], methods: Sequence[str], protocols: Sequence[Protocol],
                method_options: Mapping[str, Any] | None = None) -> tuple[list[CaseTask], list[str]]:
    """One task per (protocol, case, method); methods without global mode are left out of the
    global protocol (returned as 'method/protocol' strings). A method may be a variant
    ``name[key=value;...]`` (:func:`artpose.registry.parse_method`): its options go to its factory
    over ``method_options``, and its records keep the whole spec as their method."""
    from artpose.registry import accepted_options, check_method

    # unknown names, malformed variants (name[key=value;...]) and options a method's factory does
    # not accept fail here, before any work
    checked = {m: check_method(m, **dict(method_options or {})) for m in methods}
    specs = {m: spec for m, (spec, _) in checked.items()}
    options = tuple(sorted((method_options or {}).items()))
    for method, (spec, merged) in checked.items():
        if merged and accepted_options(spec) is None:  # a factory passing **options on: build it once to know
            _check_by_building(method, options)
    cases = sorted(cases, key=lambda c: (_case_field(c, "model_path"), _case_field(c, "id")))
    tasks, skipped = [], []
    for protocol in protocols:
        for method in methods:
            if protocol.needs_global_mode and not specs[method].global_mode:
                skipped.append(f"{method}/{protocol.name}")
                continue
            for case in cases:
                tasks.append(CaseTask(method, protocol.to_json(), case.id, _case_field(case, "split"),
                                      _case_field(case, "category"), _case_field(case, "instance"),
                                      _case_field(case, "model_path"), _case_field(case, "observation_path"),
                                      _case_field(case, "ground_truth_path"), options))
    return tasks, skipped


def evaluate(cases: Iterable[Any], methods: Sequence[str], out_dir: str | Path, *,
             protocols: Sequence[str] = ("refine",), seed: int = 0, max_angle_deg: float = 30.0,
             max_translation_frac: float = 0.05, workers: int | None = None, backend: str = "process",
             client: Any = None, scheduler: str | None = None, split_dir: str | None = None,
             method_options: Mapping[str, Any] | None = None, fresh: bool = False, retry_failed: bool = False,
             on_start: Callable[[int], None] | None = None,
             on_record: Callable[[dict], None] | None = None) -> EvaluationRun:
    """Run ``methods`` over ``cases`` (artpose.data Case objects or anything with the same fields)
    under ``protocols`` into ``out_dir``; resumes what the folder already holds (``fresh``: start
    over; ``retry_failed``: run the failed cases again)."""
    if backend not in _BACKENDS:
        raise ConfigError(f"--backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    if not methods:
        raise ConfigError("methods: expected at least one method name")
    if len(set(methods)) < len(methods):  # each would run every case again, and count twice
        log.warning("methods named twice are run once: %s", ", ".join(sorted({m for m in methods if list(methods).count(m) > 1})))
        methods = list(dict.fromkeys(methods))
    workers = max(1, int(workers or os.cpu_count() or 1))
    protos = [Protocol(p, max_angle_deg, max_translation_frac, seed) for p in protocols]
    cases = list(cases)
    tasks, skipped = build_tasks(cases, list(methods), protos, method_options)
    if skipped:
        log.warning("no global mode, left out of the global protocol: %s", ", ".join(skipped))
    if not tasks:
        raise ConfigError(f"nothing to run: methods {list(methods)} under {list(protocols)} give no task "
                          f"({len(cases)} cases given; methods without global mode are left out of the global protocol)")
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out_dir}: expected a folder that can be created ({exc.strerror})") from None
    start = time.perf_counter()
    with RunLock(out_dir):
        results = out_dir / RESULTS_FILE
        if fresh:
            results.unlink(missing_ok=True)
            (out_dir / RUN_FILE).unlink(missing_ok=True)
            (out_dir / ENVIRONMENT_FILE).unlink(missing_ok=True)
        check_run_settings(out_dir, {"version": 1, "seed": seed, "max_angle_deg": max_angle_deg,
                                    "max_translation_frac": max_translation_frac, "split_dir": split_dir})
        record_environment(out_dir)
        done = _keyed_records(results, read_records(results, repair=True))
        if retry_failed and any(r["status"] != "ok" for r in done.values()):
            done = {k: r for k, r in done.items() if r["status"] == "ok"}
            atomic_write_text(results, "".join(json.dumps(r, sort_keys=True) + "\n" for r in done.values()))
        todo = [t for t in tasks if t.key not in done]
        log.info("%d tasks, %d already in %s, %d to run on %s x%d", len(tasks), len(tasks) - len(todo),
                 results, len(todo), backend, workers)
        if on_start is not None:
            on_start(len(todo))
        appender = _Appender(results)
        new: list[dict] = []

        def emit(record: dict) -> None:
            appender.write(record)
            new.append(record)
            if on_record is not None:
                on_record(record)

        try:
            if todo:
                run = _BACKENDS["serial" if workers == 1 and backend == "process" else backend]
                run(todo, emit, workers=min(workers, len(todo)), client=client, scheduler=scheduler)
        finally:
            appender.close()
            records = _keyed_records(results, read_records(results))
            ordered = [records[k] for k in sorted(records, key=lambda k: (k[1], k[0], k[2], k[3]))]
            atomic_write_text(results, "".join(json.dumps(r, sort_keys=True) + "\n" for r in ordered))
    # the file keeps every record the folder ever got; the run (and so its tables) holds this run's tasks
    # alone: an earlier run's other categories or methods used to join its tables, so that methods
    # were compared on different cases
    asked = {t.key for t in tasks}
    return EvaluationRun(out_dir, [r for r in ordered if _record_key(r) in asked], len(new),
                         time.perf_counter() - start, skipped)
