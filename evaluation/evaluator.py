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

import logging
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from artpose.errors import ConfigError, OutputError

from evaluation.backends import BACKENDS, RUNNERS
from evaluation.case_task import CaseTask, check_by_building
from evaluation.environment import ENVIRONMENT_FILE, record_environment
from evaluation.protocols import Protocol
from evaluation.run_folder import (RESULTS_FILE, RUN_FILE, Appender, RunLock, check_run_settings, keyed_records,
                                   read_records, record_key, write_records)

__all__ = ["EvaluationRun", "build_tasks", "evaluate", "read_records"]  # read_records: re-exported for callers

log = logging.getLogger(__name__)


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
            check_by_building(method, options)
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
             on_record: Callable[[dict], None] | None = None, labels: str = "given",
             up_tilt_deg: float = 3.0) -> EvaluationRun:
    """Run ``methods`` over ``cases`` (artpose.data Case objects or anything with the same fields)
    under ``protocols`` into ``out_dir``; resumes what the folder already holds (``fresh``: start
    over; ``retry_failed``: run the failed cases again). ``labels``: "given" hands the methods
    the points' part labels, "none" withholds them (records then carry ``point_accuracy``).
    ``up_tilt_deg``: the global-up protocol's tilt of the up direction (degrees)."""
    methods = _checked_methods(methods, backend)
    workers = max(1, int(workers or os.cpu_count() or 1))
    protos = [Protocol(p, max_angle_deg, max_translation_frac, seed, labels, up_tilt_deg) for p in protocols]
    cases = list(cases)
    tasks, skipped = build_tasks(cases, list(methods), protos, method_options)
    if skipped:
        log.warning("no global mode, left out of the global protocol: %s", ", ".join(skipped))
    if not tasks:
        raise ConfigError(f"nothing to run: methods {list(methods)} under {list(protocols)} give no task "
                          f"({len(cases)} cases given; methods without global mode are left out of the global protocol)")
    out_dir = _make_folder(Path(out_dir))
    start = time.perf_counter()
    with RunLock(out_dir):
        results = out_dir / RESULTS_FILE
        settings = {"version": 1, "seed": seed, "max_angle_deg": max_angle_deg,
                    "max_translation_frac": max_translation_frac, "split_dir": split_dir}
        if labels != "given":  # labelled runs keep the settings their folders already hold
            settings["labels"] = labels
        if "global-up" in protocols:  # a folder without the setting holds no global-up record
            settings["up_tilt_deg"] = up_tilt_deg
        done = _resume(out_dir, settings, fresh, retry_failed)
        todo = [t for t in tasks if t.key not in done]
        log.info("%d tasks, %d already in %s, %d to run on %s x%d", len(tasks), len(tasks) - len(todo),
                 results, len(todo), backend, workers)
        if on_start is not None:
            on_start(len(todo))
        appender = Appender(results)
        try:
            new = _run_tasks(todo, appender, backend, workers, client, scheduler, on_record)
        finally:
            appender.close()
            records = keyed_records(results, read_records(results))
            ordered = [records[k] for k in sorted(records, key=lambda k: (k[1], k[0], k[2], k[3]))]
            write_records(results, ordered)
    # the file keeps every record the folder ever got; the run (and so its tables) holds this run's tasks
    # alone: an earlier run's other categories or methods in its tables would compare methods on
    # different cases
    asked = {t.key for t in tasks}
    return EvaluationRun(out_dir, [r for r in ordered if record_key(r) in asked], len(new),
                         time.perf_counter() - start, skipped)


def _checked_methods(methods: Sequence[str], backend: str) -> Sequence[str]:
    """``methods`` without repeats (a warning names them), after checking there is one and that
    ``backend`` is known."""
    if backend not in RUNNERS:
        raise ConfigError(f"--backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    if not methods:
        raise ConfigError("methods: expected at least one method name")
    if len(set(methods)) < len(methods):  # each would run every case again, and count twice
        log.warning("methods named twice are run once: %s", ", ".join(sorted({m for m in methods if list(methods).count(m) > 1})))
        methods = list(dict.fromkeys(methods))
    return methods


def _make_folder(out_dir: Path) -> Path:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out_dir}: expected a folder that can be created ({exc.strerror})") from None
    return out_dir


def _resume(out_dir: Path, settings: dict[str, Any], fresh: bool,
            retry_failed: bool) -> dict[tuple[str, str, str, str], dict[str, Any]]:
    """The records the locked run folder already holds, by key, after starting it over
    (``fresh``), checking its settings, recording the environment and (``retry_failed``)
    dropping the failed records from the results file."""
    results = out_dir / RESULTS_FILE
    if fresh:
        results.unlink(missing_ok=True)
        (out_dir / RUN_FILE).unlink(missing_ok=True)
        (out_dir / ENVIRONMENT_FILE).unlink(missing_ok=True)
    check_run_settings(out_dir, settings, added=("up_tilt_deg",))
    record_environment(out_dir)
    done = keyed_records(results, read_records(results, repair=True))
    if retry_failed and any(r["status"] != "ok" for r in done.values()):
        done = {k: r for k, r in done.items() if r["status"] == "ok"}
        write_records(results, done.values())
    return done


def _run_tasks(todo: Sequence[CaseTask], appender: Appender, backend: str, workers: int, client: Any,
               scheduler: str | None, on_record: Callable[[dict], None] | None) -> list[dict]:
    """Run the tasks ``todo`` on ``backend`` (one worker: in-process), appending each record to
    the results file as it arrives; the new records."""
    new: list[dict] = []

    def emit(record: dict) -> None:
        appender.write(record)
        new.append(record)
        if on_record is not None:
            on_record(record)

    if todo:
        run = RUNNERS["serial" if workers == 1 and backend == "process" else backend]
        run(todo, emit, workers=min(workers, len(todo)), client=client, scheduler=scheduler)
    return new
