"""Tracking evaluation: trackers run over the sequences of a sequence folder and scored frame by frame.

``artpose evaluate-track SPLIT --methods M1,M2 [--refine R] --out RUN``: for every (method,
sequence) a :class:`~artpose.tracking.Tracker` with ``method`` as its per-frame refine method
tracks the sequence from the first frame's initial root pose of the refine protocol (the truth
perturbed by up to ``max_angle_deg`` and ``max_translation_frac`` of the diagonal, seeded by
(seed, first frame's id)); every frame's estimate is scored as a case is
(:func:`evaluation.metrics.score_estimate`). With ``refine`` the same frames are also estimated
one by one by that method under the refine protocol (each frame its own perturbed init, joint
states unknown): the reference the tracked errors are compared with.

The run folder holds ``tracks.jsonl`` (one record per (kind, method, sequence): ``kind`` "track" or
"refine", per-frame errors, lost and re-initialised frames, seconds; appended as each finishes, so
an interrupted run resumes), ``summary.json`` and ``table.md``. Frames per second: frames over
the tracker's own wall time (reading files and scoring excluded), in this one process; frames per
CPU second: over its CPU time in this thread, the figure that a machine shared with other work
leaves comparable.
"""
from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from artpose.errors import ArtposeError, ConfigError
from artpose.observation import GroundTruth, atomic_write_text, load_observation

from evaluation.metrics import ModelReference, score_estimate
from evaluation.protocols import Protocol
from evaluation.report import category_order
from evaluation.run_folder import Appender, read_records, write_records
from evaluation.stats import ALL_CATEGORIES

__all__ = ["TRACKS_FILE", "TrackRun", "evaluate_tracks", "summarise_tracks", "format_track_table", "track_command"]

log = logging.getLogger(__name__)

TRACKS_FILE = "tracks.jsonl"
SUCCESS = "success_5deg_5cm"


@dataclass
class TrackRun:
    """A finished (or resumed) tracking run: its folder, records, summary and table."""

    out_dir: Path
    records: list[dict[str, Any]]
    summary: dict[str, Any]
    table: str
    n_new: int

    def __repr__(self) -> str:
        return f"TrackRun({str(self.out_dir)!r}, records={len(self.records)}, new={self.n_new})"


def _frame_record(k: int, metrics: Any, time_s: float, **extra: Any) -> dict[str, Any]:
    data = metrics.to_json()
    return {"frame": k, "time_s": float(time_s), "parts": [{key: p[key] for key in ("index", "rot_err_deg",
                                                                                   "trans_err_m", "add_m")}
                                                           for p in data["parts"]],
            "joints": [{k2: v for k2, v in j.items() if k2 in ("index", "joint_err_deg", "joint_err_m")}
                       for j in data["joints"]],
            "success": bool(data["success"][SUCCESS]), **extra}


def _load_frames(sequence: Any) -> tuple[Any, ModelReference, list, list]:
    from artpose.data import load_model_cached

    model = load_model_cached(str(sequence.model_path))
    observations = [load_observation(p) for p in sequence.observation_paths]
    truths = [GroundTruth.load(p) for p in sequence.ground_truth_paths]
    return model, ModelReference(model), observations, truths


def _track_record(sequence: Any, method: str, protocol: Protocol, reinit: str,
                  lost_residual: float) -> dict[str, Any]:
    from artpose.registry import parse_method
    from artpose.tracking import Tracker

    model, reference, observations, truths = _load_frames(sequence)
    name, overrides = parse_method(method)
    root = np.asarray(truths[0].camera_T_link[model.root_link], dtype=float)
    init = protocol.initial_root_pose(sequence.frame_ids[0], root, model.diagonal)
    tracker = Tracker(model, name, overrides, reinit, init=init, lost_residual=lost_residual)
    frames = tracker.track(observations)
    records = [_frame_record(k, score_estimate(reference, f.estimate.camera_T_link, f.estimate.joints, truth, obs),
                             f.estimate.time_s, lost=f.lost, reinitialised=f.reinitialised, residual_m=f.residual_m,
                             cpu_s=f.extras["cpu_s"])
               for k, (f, truth, obs) in enumerate(zip(frames, truths, observations))]
    return {"lost": sum(f.lost for f in frames), "reinitialised": sum(f.reinitialised for f in frames),
            "frames": records}


def _refine_record(sequence: Any, method: str, protocol: Protocol) -> dict[str, Any]:
    from artpose.pipeline import MethodRun
    from artpose.registry import get_method, parse_method

    model, reference, observations, truths = _load_frames(sequence)
    name, overrides = parse_method(method)
    run = MethodRun(model, get_method(name, **overrides), method)
    records = []
    for k, (case_id, obs, truth) in enumerate(zip(sequence.frame_ids, observations, truths)):
        root = np.asarray(truth.camera_T_link[model.root_link], dtype=float)
        seen = protocol.prepare(case_id, obs, root, model.diagonal)
        cpu_start = time.thread_time()
        result = run(seen)
        cpu_s = time.thread_time() - cpu_start
        records.append(_frame_record(k, score_estimate(reference, result.camera_T_link, result.joints, truth, obs),
                                     result.time_s, cpu_s=cpu_s))
    return {"lost": 0, "reinitialised": 0, "frames": records}


def _key(record: dict[str, Any]) -> tuple[str, str, str]:
    return (record["kind"], record["method"], record["sequence"])


def evaluate_tracks(split_dir: str | Path, methods: Sequence[str], out_dir: str | Path, *, split: str = "test",
                    categories: Sequence[str] | None = None, refine: str | None = None, reinit: str = "auto",
                    seed: int = 0, max_angle_deg: float = 30.0, max_translation_frac: float = 0.05,
                    lost_residual: float = 0.007, fresh: bool = False,
                    on_start: Callable[[int], None] | None = None,
                    on_record: Callable[[dict], None] | None = None) -> TrackRun:
    """Track every sequence of ``split`` of the sequence folder ``split_dir`` with each of
    ``methods`` (per-frame methods; variants ``name[key=value;...]``) and, with ``refine``, estimate
    every frame alone with that method under the refine protocol; write the run folder ``out_dir``
    (see the module docstring) and return the run. Resumes what ``tracks.jsonl`` holds unless
    ``fresh``; a sequence that raises becomes a failed record."""
    from artpose.sequences import load_sequences

    if not methods:
        raise ConfigError("methods: expected at least one per-frame method")
    sequences = load_sequences(split_dir, split, categories)
    if not sequences:
        raise ConfigError(f"{split_dir}: expected sequences in split {split!r}, found none")
    protocol = Protocol("refine", max_angle_deg, max_translation_frac, seed)
    jobs = [("track", m, s) for m in methods for s in sequences] + ([("refine", refine, s) for s in sequences]
                                                                   if refine else [])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / TRACKS_FILE
    if fresh:
        path.unlink(missing_ok=True)
    done = {_key(r): r for r in read_records(path, repair=True)}
    todo = [j for j in jobs if (j[0], j[1], j[2].id) not in done]
    if on_start is not None:
        on_start(len(todo))
    appender = Appender(path)
    try:
        for kind, method, sequence in todo:
            record = _run_job(kind, method, sequence, protocol, reinit, lost_residual)
            appender.write(record)
            done[_key(record)] = record
            if on_record is not None:
                on_record(record)
    finally:
        appender.close()
    records = [done[(k, m, s.id)] for k, m, s in jobs]
    write_records(path, sorted(done.values(), key=_key))
    summary = summarise_tracks(records)
    summary["settings"] = {"split_dir": str(split_dir), "split": split, "methods": list(methods), "refine": refine,
                           "reinit": reinit, "seed": seed, "max_angle_deg": max_angle_deg,
                           "max_translation_frac": max_translation_frac, "lost_residual": lost_residual}
    table = format_track_table(summary)
    atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=1, sort_keys=True))
    atomic_write_text(out_dir / "table.md", f"`{track_command(summary, out_dir)}`\n\n{table}")
    return TrackRun(out_dir, records, summary, table, len(todo))


def _run_job(kind: str, method: str, sequence: Any, protocol: Protocol, reinit: str,
             lost_residual: float) -> dict[str, Any]:
    base = {"kind": kind, "method": method, "sequence": sequence.id, "category": sequence.category,
            "split": sequence.split, "n_frames": len(sequence.frame_ids)}
    start = time.perf_counter()
    try:
        body = (_track_record(sequence, method, protocol, reinit, lost_residual) if kind == "track"
                else _refine_record(sequence, method, protocol))
    except ArtposeError as exc:
        log.warning("%s %s on %s failed: %s", kind, method, sequence.id, exc)
        return {**base, "status": "failed", "error": f"{type(exc).__name__}: {exc}"}
    time_s = float(sum(f["time_s"] for f in body["frames"]))
    return {**base, "status": "ok", **body, "time_s": time_s, "wall_s": time.perf_counter() - start,
            "fps": len(body["frames"]) / time_s if time_s > 0 else None}


# ---------------------------------------------------------------- summaries and the table
def _cell(records: list[dict[str, Any]], root_only: bool) -> dict[str, Any]:
    ok = [r for r in records if r["status"] == "ok"]
    frames = [f for r in ok for f in r["frames"]]
    parts = sorted({p["index"] for f in frames for p in f["parts"]})
    if root_only:
        parts = parts[:1]

    def mean(values: list[float]) -> float | None:
        return float(np.mean(values)) if values else None

    rot = [mean([p["rot_err_deg"] for f in frames for p in f["parts"] if p["index"] == i]) for i in parts]
    trans = [mean([p["trans_err_m"] for f in frames for p in f["parts"] if p["index"] == i]) for i in parts]
    every = [p for f in frames for p in f["parts"]]
    joints = sorted({j["index"] for f in frames for j in f["joints"]}) if not root_only else []
    joint_err = []
    for i in joints:
        values = [j.get("joint_err_deg", j.get("joint_err_m")) for f in frames for j in f["joints"] if j["index"] == i]
        unit = "deg" if any("joint_err_deg" in j for f in frames for j in f["joints"] if j["index"] == i) else "m"
        joint_err.append({"unit": unit, "mean": mean(values)})
    time_s = float(sum(r["time_s"] for r in ok))
    cpu_s = float(sum(f.get("cpu_s", 0.0) for f in frames))
    return {"n_sequences": len(records), "n_failed": len(records) - len(ok), "n_frames": len(frames),
            "rot_err_deg": rot, "trans_err_m": trans, "joint_err": joint_err,
            "part_rot_err_deg": mean([p["rot_err_deg"] for p in every]),
            "part_trans_err_m": mean([p["trans_err_m"] for p in every]),
            "success_rate": mean([float(f["success"]) for f in frames]),
            "lost_frames": int(sum(r["lost"] for r in ok)), "reinitialised_frames": int(sum(r["reinitialised"] for r in ok)),
            "fps": len(frames) / time_s if time_s > 0 else None,
            "fps_cpu": len(frames) / cpu_s if cpu_s > 0 else None,
            "median_frame_ms": 1000 * float(np.median([f["time_s"] for f in frames])) if frames else None}


def summarise_tracks(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per kind ("track", "refine"), category (and ``all``: the root part, plus the mean over every
    part of every frame) and method: frames, per-part mean errors, frame success (5°/5 cm), lost and
    re-initialised frames, frames per second; ``ratio``: per tracked method, its mean part rotation
    and translation errors over the refine reference's."""
    out: dict[str, Any] = {}
    for kind in ("track", "refine"):
        mine = [r for r in records if r["kind"] == kind]
        if not mine:
            continue
        table: dict[str, dict[str, Any]] = {}
        for category in sorted({r["category"] for r in mine}) + [ALL_CATEGORIES]:
            chosen = [r for r in mine if category in (ALL_CATEGORIES, r["category"])]
            table[category] = {m: _cell([r for r in chosen if r["method"] == m], category == ALL_CATEGORIES)
                               for m in dict.fromkeys(r["method"] for r in chosen)}
        out[kind] = table
    if "track" in out and "refine" in out:
        reference = next(iter(out["refine"][ALL_CATEGORIES].values()))
        out["ratio"] = {m: {key: (cell[key] / reference[key] if cell[key] is not None and reference[key] else None)
                            for key in ("part_rot_err_deg", "part_trans_err_m")}
                        for m, cell in out["track"][ALL_CATEGORIES].items()}
    return out


def _fmt(value: float | None, spec: str, suffix: str = "") -> str:
    return "—" if value is None else f"{value:{spec}}{suffix}"


def format_track_table(summary: dict[str, Any]) -> str:
    """The tracking table in Markdown: per category (``all``: root part; mean over all parts in the
    ``parts`` columns) and method, tracked and refine rows."""
    lines = ["| Category | Method | run | rotation error ↓ | translation error (m) ↓ | joint state error ↓ | "
             "all parts: rot / trans ↓ | 5°/5 cm frames ↑ | lost | re-init | frames/s ↑ | frames/CPU s ↑ | frames |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    categories = category_order(sorted({c for kind in ("track", "refine") for c in summary.get(kind, {})}))
    for category in categories:
        label = "all (root part)" if category == ALL_CATEGORIES else category.replace("_", " ")
        for kind in ("track", "refine"):
            for method, cell in summary.get(kind, {}).get(category, {}).items():
                joints = ", ".join(_fmt(j["mean"], ".1f" if j["unit"] == "deg" else ".3f",
                                        "°" if j["unit"] == "deg" else " m") for j in cell["joint_err"]) or "—"
                lines.append(
                    f"| {label} | {method} | {kind} | {', '.join(_fmt(v, '.1f', '°') for v in cell['rot_err_deg'])} | "
                    f"{', '.join(_fmt(v, '.3f') for v in cell['trans_err_m'])} | {joints} | "
                    f"{_fmt(cell['part_rot_err_deg'], '.2f', '°')} / {_fmt(cell['part_trans_err_m'], '.4f')} | "
                    f"{_fmt(None if cell['success_rate'] is None else 100 * cell['success_rate'], '.0f', '%')} | "
                    f"{cell['lost_frames'] if kind == 'track' else '—'} | "
                    f"{cell['reinitialised_frames'] if kind == 'track' else '—'} | {_fmt(cell['fps'], '.1f')} | {_fmt(cell.get('fps_cpu'), '.1f')} | "
                    f"{cell['n_frames']}" + (f" ({cell['n_failed']} sequences failed)" if cell["n_failed"] else "")
                    + " |")
                label = ""
    text = "\n".join(lines) + "\n"
    for method, ratio in summary.get("ratio", {}).items():
        text += (f"\n{method} tracked / refine, mean over every part of every frame: rotation error "
                 f"{_fmt(ratio['part_rot_err_deg'], '.2f', 'x')}, translation error "
                 f"{_fmt(ratio['part_trans_err_m'], '.2f', 'x')}.\n")
    return text


def track_command(summary: dict[str, Any], out_dir: str | Path) -> str:
    """The ``artpose evaluate-track`` command of a tracking run, from its summary's settings."""
    s = summary["settings"]
    command = f"artpose evaluate-track {s['split_dir']} --methods {','.join(s['methods'])}"
    command += f" --refine {s['refine']}" if s.get("refine") else ""
    command += f" --reinit {s['reinit']}" if s.get("reinit") != "auto" else ""
    command += f" --split {s['split']}" if s.get("split") != "test" else ""
    return f"{command} --out {out_dir}"
