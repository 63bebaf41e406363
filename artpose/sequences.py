"""Benchmark sequences: trajectories of a smoothly moving camera and joints, rendered frame by frame.

A sequence folder (``artpose data make --sequences N --frames F``) is a benchmark folder whose
cases are frames: ``manifest.json`` (written last) lists every frame as a case, so
:func:`artpose.data.load_split` and ``artpose evaluate`` score frames one by one, and under
``sequences`` every sequence with its frames in order. Files::

    OUT/manifest.json                      cases (one per frame) + sequences
    OUT/models/<instance>/                 PartNet-Mobility folder
    OUT/<split>/<instance>_sNN/fFFFF.npz   observation of one frame (the estimate contract's form)
    OUT/<split>/<instance>_sNN/fFFFF.gt.json  its ground truth (meta: sequence, frame, time_s)

A trajectory (:class:`SequenceMotion`): the camera starts at a viewpoint drawn like a view's and
circles the object (its azimuth turning ``camera_deg_per_frame`` degrees per frame, elevation and
distance swaying gently), every bounded joint swings along a cosine over its range at most
``joint_range_per_frame`` of the range per frame, a continuous joint turns at that fraction of a
whole turn. Each frame is rendered with the benchmark's camera, noise and point cap, from its own
seeded generator, so the folder is resumable frame by frame and the same seed gives the same bytes.
"""
from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from artpose.data import (MANIFEST, MANIFEST_VERSION, PARTIAL, InstanceFactory, PlannedInstance, Progress,
                          RenderSettings, checked_categories, check_settings, finished_manifest, load_manifest,
                          load_model_cached, make_model, manifest_text, no_progress, part_meta, plan_instances, render_settings,
                          seed_sequence,
                          split_counts, start_or_resume)
from artpose.errors import ConfigError, DataError, ObservationError
from artpose.model import ArticulatedObject
from artpose.observation import atomic_write_text
from artpose.render import RaycastScene, render, viewpoint_pose

__all__ = ["SequenceMotion", "TrackSequence", "make_sequences", "write_sequences", "load_sequences",
           "trajectory", "frame_name"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SequenceMotion:
    """How a sequence moves (see :func:`trajectory`)."""

    frames: int = 30
    """frames per sequence"""
    fps: float = 30.0
    """frames per second: frame k is at k / fps seconds"""
    camera_deg_per_frame: float = 1.0
    """degrees the camera's azimuth turns per frame"""
    elevation_sway_deg: float = 5.0
    """degrees the camera's elevation sways by at most"""
    distance_sway: float = 0.05
    """fraction of its distance the camera's distance sways by at most"""
    joint_range_per_frame: float = 0.02
    """fraction of a joint's range it moves per frame at most (a continuous joint: of a whole turn)"""

    def __post_init__(self) -> None:
        if not isinstance(self.frames, (int, np.integer)) or isinstance(self.frames, bool) or self.frames < 1:
            raise ConfigError(f"frames: expected an integer of at least 1 per sequence, got {self.frames!r}")
        values = {"fps": self.fps, "camera_deg_per_frame": self.camera_deg_per_frame,
                  "elevation_sway_deg": self.elevation_sway_deg, "distance_sway": self.distance_sway,
                  "joint_range_per_frame": self.joint_range_per_frame}
        for name, value in values.items():
            if not isinstance(value, (int, float, np.integer, np.floating)) or not np.isfinite(value) or value < 0:
                raise ConfigError(f"{name}: expected a finite number >= 0, got {value!r}")
        if self.fps <= 0 or self.distance_sway >= 1:
            raise ConfigError(f"fps, distance_sway: expected fps > 0 and distance_sway < 1, got {self.fps}, "
                              f"{self.distance_sway}")

    def to_json(self) -> dict[str, Any]:
        return {k: (int(v) if k == "frames" else float(v)) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class TrackSequence:
    """One sequence of a sequence folder: its id, split, category, instance, model folder and its
    frames' case ids, observation and ground-truth paths, in order."""

    id: str
    split: str
    category: str
    instance: str
    model_path: Path
    frame_ids: tuple[str, ...]
    observation_paths: tuple[Path, ...]
    ground_truth_paths: tuple[Path, ...]
    fps: float

    def __repr__(self) -> str:
        return f"TrackSequence({self.id!r}, {self.split}, {self.category}, frames={len(self.frame_ids)})"


def frame_name(frame: int) -> str:
    """The file stem of frame ``frame`` of a sequence."""
    return f"f{frame:04d}"


def trajectory(model: ArticulatedObject, rng: np.random.Generator, motion: SequenceMotion,
               view_ranges: dict[str, tuple[float, float]], centre_base: np.ndarray,
               diagonal: float) -> tuple[np.ndarray, list[tuple[np.ndarray, dict[str, float]]]]:
    """The joint states (frames, J) and (camera_T_base, viewpoint values) per frame of one sequence
    drawn from ``rng``: the camera looks at ``centre_base`` (base frame, metres) from a start drawn
    in ``view_ranges`` (distance in diagonals of ``diagonal`` metres, angles in degrees)."""
    t = np.arange(motion.frames, dtype=float)
    q = np.zeros((motion.frames, model.num_joints))
    for j, joint in enumerate(model.movable_joints):
        phase, sign = rng.uniform(0, 2 * np.pi), rng.choice([-1.0, 1.0])
        if joint.bounded:  # lo + (hi - lo) (1 - cos) / 2: at most (hi - lo) w / 2 per frame
            lo, hi = joint.range
            w = 2.0 * motion.joint_range_per_frame
            q[:, j] = lo + (hi - lo) * 0.5 * (1.0 - np.cos(phase + sign * w * t))
        else:
            q[:, j] = (phase - np.pi) + sign * motion.joint_range_per_frame * 2 * np.pi * t
            if joint.is_circular:
                q[:, j] = (q[:, j] + np.pi) % (2 * np.pi) - np.pi
    distance = rng.uniform(*view_ranges["distance_range"]) * diagonal
    elevation = rng.uniform(*view_ranges["elevation_range"])
    azimuth = rng.uniform(*view_ranges["azimuth_range"])
    turn = rng.choice([-1.0, 1.0]) * motion.camera_deg_per_frame
    sway_e, sway_d = rng.uniform(0, 2 * np.pi, 2)
    # the sways change at most half the azimuth's rate: A w = 0.5 camera_deg_per_frame (degrees)
    w_e = np.radians(0.5 * motion.camera_deg_per_frame / max(motion.elevation_sway_deg, 1e-9))
    elevations = elevation + motion.elevation_sway_deg * np.sin(sway_e + w_e * t)
    distances = distance * (1.0 + motion.distance_sway * np.sin(sway_d + 0.5 * w_e * t))
    views = [viewpoint_pose(centre_base, distances[k], elevations[k], azimuth + turn * t[k])
             for k in range(motion.frames)]
    return q, views


def _sequence_id(instance: PlannedInstance, s: int) -> str:
    return f"{instance.name}_s{s:02d}"


def _frame_files(out: Path, instances: Sequence[PlannedInstance], n_sequences: int,
                 motion: SequenceMotion) -> dict[Path, set[str]]:
    names = {f"{frame_name(k)}{ext}" for k in range(motion.frames) for ext in (".npz", ".gt.json")}
    return {out / i.split / _sequence_id(i, s): set(names) for i in instances for s in range(n_sequences)}


def make_sequences(
    out: str | Path,
    categories: Sequence[str] | None = None,
    instances: int = 8,
    sequences: int = 1,
    seed: int = 0,
    *,
    motion: SequenceMotion = SequenceMotion(),
    progress: Progress = no_progress,
    instance_factory: InstanceFactory | None = None,
    **rendering: Any,
) -> dict[str, Any]:
    """Generate a sequence folder at ``out`` (see the module docstring) and return its manifest:
    per category ``instances`` procedural instances (split train / val / test by instance, as
    :func:`artpose.data.make_split` splits them), each with ``sequences`` sequences of
    ``motion.frames`` frames. ``rendering``: :func:`artpose.data.render_settings`' keywords (the
    point cap, camera, noise and the first frame's viewpoint ranges), as ``make_split`` takes them.
    Resumable frame by frame; a folder made with other settings is refused."""
    categories, instance_factory = checked_categories(categories, instance_factory)
    counts = split_counts(instances)
    if not isinstance(sequences, (int, np.integer)) or isinstance(sequences, bool) or sequences < 1:
        raise ConfigError(f"sequences: expected an integer of at least 1 per instance, got {sequences!r}")
    settings = render_settings(**rendering)
    check_settings(1, seed, settings.max_points, settings.view_ranges)
    config = {"categories": list(categories), "instances_per_category": int(instances),
              "sequences_per_instance": int(sequences), "motion": motion.to_json(), "seed": int(seed),
              **settings.to_json(), "split_counts": dict(zip(("train", "val", "test"), counts))}
    planned = plan_instances(categories, instances, seed, instance_factory, counts)
    return write_sequences(out, config, planned, sequences, motion, seed, settings, progress)


def write_sequences(out: str | Path, config: dict[str, Any], instances: Sequence[PlannedInstance], n_sequences: int,
                    motion: SequenceMotion, seed: int, settings: RenderSettings,
                    progress: Progress = no_progress) -> dict[str, Any]:
    """Write the sequence folder ``out`` of ``instances`` (``n_sequences`` sequences each, moving as
    ``motion`` says) and return its manifest, which records ``config``. Resumable: finished models and
    frames are kept, the manifest is written last; a folder made with another ``config`` is refused."""
    out = Path(out)
    if (out / MANIFEST).is_file():
        return finished_manifest(out, config)
    start_or_resume(out, config, instances, _frame_files(out, instances, n_sequences, motion))
    total, done, cases, sequences = len(instances) * n_sequences * motion.frames, 0, [], []
    for instance in instances:
        model_dir = make_model(instance.write, out / "models", instance.name)
        for s in range(n_sequences):
            entry, frames = _write_sequence(out, model_dir, instance, s, motion, seed, settings)
            for case in frames:
                cases.append(case)
                done += 1
                progress(done, total, case["id"])
            sequences.append(entry)
    manifest = {"version": MANIFEST_VERSION, "seed": int(seed), "config": config, "cases": cases,
                "sequences": sequences}
    atomic_write_text(out / MANIFEST, manifest_text(manifest))
    (out / PARTIAL).unlink(missing_ok=True)
    log.info("%s: %d sequences, %d frames", out, len(sequences), len(cases))
    return manifest


def _write_sequence(out: Path, model_dir: Path, instance: PlannedInstance, s: int, motion: SequenceMotion, seed: int,
                    settings: RenderSettings) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Render the frames of sequence ``s`` of ``instance`` that are not on disk yet; its manifest
    entry and its frames' case entries."""
    sequence_id = _sequence_id(instance, s)
    folder = out / instance.split / sequence_id
    model: ArticulatedObject | None = None
    path_of = {}
    for k in range(motion.frames):
        path_of[k] = (folder / f"{frame_name(k)}.npz", folder / f"{frame_name(k)}.gt.json")
    todo = [k for k, (obs, gt) in path_of.items() if not (obs.is_file() and gt.is_file())]  # truth written last
    if todo:
        model = load_model_cached(str(model_dir))
        rng = np.random.default_rng(seed_sequence(seed, instance.category, instance.key, s))
        centre_scene = RaycastScene(model, None)  # the camera looks at the object's centre at rest
        q, views = trajectory(model, rng, motion, settings.view_ranges, centre_scene.centre_base,
                              centre_scene.diagonal)
        for k in todo:
            _render_frame(model, q[k], views[k], instance, s, k, motion, seed, settings, path_of[k])
    frames, ids = [], []
    for k in range(motion.frames):
        case_id = f"{sequence_id}_{frame_name(k)}"
        ids.append(case_id)
        frames.append({"id": case_id, "split": instance.split, "category": instance.category,
                       "instance": instance.name, "model": model_dir.relative_to(out).as_posix(),
                       "observation": path_of[k][0].relative_to(out).as_posix(),
                       "ground_truth": path_of[k][1].relative_to(out).as_posix()})
    entry = {"id": sequence_id, "split": instance.split, "category": instance.category, "instance": instance.name,
             "model": model_dir.relative_to(out).as_posix(), "folder": folder.relative_to(out).as_posix(),
             "fps": float(motion.fps), "frames": ids}
    return entry, frames


def _render_frame(model: ArticulatedObject, q: np.ndarray, view: tuple[np.ndarray, dict[str, float]],
                  instance: PlannedInstance, s: int, k: int, motion: SequenceMotion, seed: int,
                  settings: RenderSettings, paths: tuple[Path, Path]) -> None:
    """Render frame ``k`` of sequence ``s`` at joint state ``q`` from ``view`` and write its
    observation, then its truth."""
    camera_T_base, viewpoint = view
    sequence_id = _sequence_id(instance, s)
    rng = np.random.default_rng(seed_sequence(seed, instance.category, instance.key, s, k))
    meta = {"case": f"{sequence_id}_{frame_name(k)}", "category": instance.category, "instance": instance.name,
            "split": instance.split, "sequence": sequence_id, "frame": k, "time_s": k / motion.fps,
            "viewpoint": viewpoint, **instance.meta}
    try:
        rendered = render(model, q, camera_T_base, settings.camera, rng, settings.noise, settings.max_points,
                          meta=meta)
    except ObservationError:
        raise DataError(f"{meta['case']}: expected a frame that sees the object, the camera saw nothing "
                        "(try other viewpoint ranges)") from None
    rendered.ground_truth.meta.update(part_meta(model, rendered.ground_truth.meta["visible_points"]))
    paths[0].parent.mkdir(parents=True, exist_ok=True)
    rendered.observation.save(paths[0])
    rendered.ground_truth.save(paths[1])


def load_sequences(directory: str | Path, split: str | None = "test",
                   categories: Sequence[str] | None = None) -> list[TrackSequence]:
    """The sequences of one split (None: all) of a sequence folder, optionally only some
    categories, in manifest order; DataError when the folder holds no sequences or misses a frame."""
    directory = Path(directory)
    manifest = load_manifest(directory)
    if not isinstance(manifest.get("sequences"), list):
        raise DataError(f"{directory}: expected a sequence folder (made by `artpose data make --sequences N`), "
                        "its manifest lists no sequences")
    cases = {c["id"]: c for c in manifest["cases"]}
    out = []
    for entry in manifest["sequences"]:
        if (split is not None and entry["split"] != split) or (categories and entry["category"] not in categories):
            continue
        frames = [cases[i] for i in entry["frames"]]
        sequence = TrackSequence(entry["id"], entry["split"], entry["category"], entry["instance"],
                                 directory / entry["model"], tuple(entry["frames"]),
                                 tuple(directory / f["observation"] for f in frames),
                                 tuple(directory / f["ground_truth"] for f in frames), float(entry["fps"]))
        missing = [p for p in (*sequence.observation_paths, *sequence.ground_truth_paths) if not p.is_file()]
        if missing:
            raise DataError(f"{directory}: expected every frame of {sequence.id} on disk, {len(missing)} missing "
                            f"(first {missing[0]})")
        out.append(sequence)
    return out
