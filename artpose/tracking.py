"""Tracking: per-part poses of one object frame after frame, each frame warm-started from the last.

A :class:`Tracker` estimates every frame with a cheap refine method (``method``, a registered name
with ``overrides``; by default icp+gtsam with small budgets, :data:`FRAME_OVERRIDES`) started from
the previous frame's root pose (the observation's ``init_root_pose``) and joint states (handed to
the method's joint solve as ``q_init`` where its ``estimate`` takes one). The first frame starts
from the tracker's ``init`` (or the observation's own init) without joint states, or, without
either, from the re-initialisation method. A frame in which some part is barely seen is estimated
from the previous root pose with its joints scanned (``min_part_points``).

After each frame the fit is judged by its residual (:func:`fit_residual`): the median distance
(metres) of the observed points to their part's model surface at the estimate. When
it exceeds ``lost_residual`` of the diagonal the track counts as lost on that frame: the frame is
refined again from its estimate by the method at its full budget, and when that still does not
fit, the re-initialisation method (``reinit``, a global method) estimates the frame from scratch; its
estimate replaces the tracked one when it fits clearly better (``reinit_margin``), and the next frame starts from whichever
was kept.
"""
from __future__ import annotations

import inspect
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from artpose.errors import ConfigError
from artpose.model import ArticulatedObject
from artpose.observation import Observation
from artpose.pipeline import Estimate

__all__ = ["FRAME_METHOD", "FRAME_OVERRIDES", "REINIT_METHOD", "TrackedFrame", "Tracker", "fit_residual",
           "track_summary", "frame_paths", "track_files"]

log = logging.getLogger(__name__)

#: the per-frame method of a tracker by default
FRAME_METHOD = "icp+gtsam"
#: its overrides by default: the root registration skipped (the joint solve refines the root from
#: the previous frame's pose), no half-turned root candidates, few association rounds and points
FRAME_OVERRIDES: dict[str, Any] = {"min_root_points": 1_000_000_000, "children.flip_candidates": False,
                                   "children.max_outer": 3, "children.max_points_per_part": 200}
#: the re-initialisation method by default (a global method)
REINIT_METHOD = "auto"


@dataclass
class TrackedFrame:
    """One tracked frame: the estimate (``time_s``: the tracker's whole step, re-initialisation
    included; ``extras["cpu_s"]``: the same step's CPU seconds in this thread), the fit's residual (metres), whether the track was lost on it, whether the
    re-initialisation's estimate was kept, and where the frame started from (``init``: the given
    initial root pose, ``previous``: the previous frame, ``global``: the re-initialisation method)."""

    estimate: Estimate
    residual_m: float
    lost: bool
    reinitialised: bool
    start: str
    index: int = 0
    extras: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The estimate contract's OUT.json with a ``track`` entry (frame index, residual, lost,
        reinitialised, start)."""
        out = self.estimate.to_json()
        out["track"] = {"frame": int(self.index), "residual_m": float(self.residual_m), "lost": bool(self.lost),
                        "reinitialised": bool(self.reinitialised), "start": self.start, **self.extras}
        return out


def fit_residual(model: ArticulatedObject, estimate: Estimate, observation: Observation,
                 max_points_per_part: int = 256, seed: int = 0) -> float:
    """Median point-to-plane distance (metres) of the observed points (at most
    ``max_points_per_part`` per part, evenly strided) to their part's model surface at ``estimate``
    (the tangent plane of the nearest surface sample, so the samples' spacing hardly counts): a median, so the share of
    outliers and mislabelled points near part boundaries a sensor gives leaves it near the noise
    level of a right fit. Points without labels go by the estimate's ``point_links`` (outliers
    left out). Infinity when no point is left."""
    from artpose.geometry import invert_pose, transform_points
    from artpose.kinematics.samples import observed_by_part, part_samples, subsample
    from artpose.kinematics.tree import KinematicTree

    if observation.labels is None:
        if estimate.point_links is None:
            return float("inf")
        names = list(model.link_names)
        index = {n: i for i, n in enumerate(names)}
        keep = np.array([link is not None for link in estimate.point_links], dtype=bool)
        labels = np.array([index[link] for link in estimate.point_links if link is not None], dtype=np.int64)
        observation = Observation(observation.points[keep], labels, names)
    samples = part_samples(model, 1500, seed)
    q = np.array([estimate.joints[name] for name in model.joint_names], dtype=float)
    camera_T_part = KinematicTree(model).poses(estimate.camera_T_link[model.root_link], q)[0]
    distances = []
    for p, points in enumerate(observed_by_part(model, observation)):
        if not len(points) or not samples.has_geometry(p):
            continue
        in_part = transform_points(invert_pose(camera_T_part[p]), subsample(points, max_points_per_part))
        nearest = samples.trees[p].query(in_part)[1]
        offsets = in_part - samples.points[p][nearest]
        distances.append(np.abs(np.einsum("ij,ij->i", offsets, samples.normals[p][nearest])))
    return float(np.median(np.concatenate(distances))) if distances else float("inf")


def _takes_q_init(method: Any) -> bool:
    try:
        return "q_init" in inspect.signature(method.estimate).parameters
    except (TypeError, ValueError):
        return False


class Tracker:
    """Tracks one model frame after frame (see the module docstring).

    model: the object. method, overrides: the per-frame refine method (a registered name) and its
    configuration overrides (dotted keys; the default method's go over :data:`FRAME_OVERRIDES`);
    the first frame, started from an init without joint states, and a lost frame's second try get
    the method with ``overrides`` alone (its full budgets). reinit, reinit_overrides: the
    re-initialisation method (a global method) and its overrides. init: camera_T_<root link> (4x4, metres) of the first frame, or None (the first frame's own
    init, else the re-initialisation method). lost_residual: the residual, as a fraction of the
    object diagonal, above which the track counts as lost. reinit_margin: the re-initialisation's
    estimate is kept when its residual is below this fraction of the tracked one's (a body that
    looks alike turned half round fits about as well either way, and the track is the prior).
    min_part_points: a frame in which a part with geometry is seen by fewer labelled points is
    estimated by the method at its full budget from the previous root pose, its joints scanned
    rather than started at the previous states (the scans keep an unseen part out of where it would
    have hidden observed points or been seen; a previous state is no evidence); 0: never.
    """

    def __init__(self, model: ArticulatedObject, method: str = FRAME_METHOD,
                 overrides: Mapping[str, Any] | None = None, reinit: str = REINIT_METHOD,
                 reinit_overrides: Mapping[str, Any] | None = None, init: np.ndarray | None = None,
                 lost_residual: float = 0.007, reinit_margin: float = 0.8, min_part_points: int = 15):
        from artpose.options import check_number
        from artpose.registry import get_method

        check_number("lost_residual", lost_residual, low=0)
        check_number("reinit_margin", reinit_margin, low=0)
        check_number("min_part_points", min_part_points, integer=True, low=0)
        self.min_part_points = int(min_part_points)
        self.reinit_margin = float(reinit_margin)
        given = dict(overrides or {})
        budgets = {**FRAME_OVERRIDES, **given} if method == FRAME_METHOD else given
        self.model = model
        self.method = get_method(method, **budgets)
        self.first_method = get_method(method, **given) if budgets != given else self.method
        self.method_name = method
        if not _takes_q_init(self.method):
            log.info("%s: its estimate takes no joint-state init; frames start from the previous root pose only",
                     method)
        self.reinit = get_method(reinit, **dict(reinit_overrides or {}))
        self.reinit_name = reinit
        if getattr(self.reinit, "needs_init", False):
            raise ConfigError(f"reinit {reinit!r}: expected a global method (one that needs no initial root pose)")
        for built, with_init in ((self.method, True), (self.first_method, True), (self.reinit, False)):
            build = getattr(built, "method_for", None)  # a method built on first use: built now, outside the frames
            if build is not None:
                build(with_init)
        self.lost_residual = float(lost_residual)
        self.init = None if init is None else _checked_pose(init)
        self.reset(self.init)

    def reset(self, init: np.ndarray | None = None) -> None:
        """Forget the track; the next frame starts from ``init`` (or as a first frame does)."""
        self._root = None if init is None else _checked_pose(init)
        self._q: np.ndarray | None = None
        self._frames = 0

    def _run(self, method: Any, name: str, observation: Observation, q_init: np.ndarray | None) -> Estimate:
        if q_init is not None and _takes_q_init(method):
            result = method.estimate(self.model, observation, q_init=q_init)
        else:
            result = method.estimate(self.model, observation)
        result.method = name
        return result.check_contract(self.model)

    def _first(self, observation: Observation) -> tuple[Estimate, str]:
        init = self._root if self._root is not None else observation.init_root_pose
        if init is None:
            return self._global(observation), "global"
        seen = Observation(observation.points, observation.labels, observation.link_names, init)
        return self._run(self.first_method, self.method_name, seen, None), "init"

    def _global(self, observation: Observation) -> Estimate:
        seen = Observation(observation.points, observation.labels, observation.link_names, None)
        return self._run(self.reinit, self.reinit_name, seen, None)

    def step(self, observation: Observation) -> TrackedFrame:
        """Estimate the next frame ``observation`` (camera frame, metres; checked against the model)."""
        start, cpu_start = time.perf_counter(), time.thread_time()
        observation.check_against(self.model.link_names)
        if self._frames == 0 or self._q is None:
            result, source = self._first(observation)
        else:
            seen = Observation(observation.points, observation.labels, observation.link_names, self._root)
            if self._barely_seen(observation):  # the joint scans' free-space check places what no point shows
                result, source = self._run(self.first_method, self.method_name, seen, None), "previous"
            else:
                result, source = self._run(self.method, self.method_name, seen, self._q), "previous"
        residual = fit_residual(self.model, result, observation)
        limit = self.lost_residual * self.model.diagonal
        lost = not residual <= limit
        reinitialised, extras = False, {}
        if lost and source != "global":
            result, residual, reinitialised, extras = self._recover(observation, result, residual, limit)
        self._root = np.asarray(result.camera_T_link[self.model.root_link], dtype=float)
        self._q = np.array([result.joints[name] for name in self.model.joint_names], dtype=float)
        result.time_s = time.perf_counter() - start
        extras["cpu_s"] = time.thread_time() - cpu_start
        frame = TrackedFrame(result, residual, bool(lost), reinitialised, source, self._frames, extras)
        self._frames += 1
        return frame

    def _barely_seen(self, observation: Observation) -> bool:
        """Whether a part with geometry is seen by fewer than ``min_part_points`` labelled points."""
        if observation.labels is None or self.min_part_points == 0:
            return False
        counts = np.bincount(observation.labels, minlength=len(observation.link_names))
        per_part = np.zeros(len(self.model.parts), dtype=np.int64)
        for name, count in zip(observation.link_names, counts):
            per_part[self.model.part_of_link[name]] += int(count)
        return any(per_part[p.index] < self.min_part_points for p in self.model.parts if not p.mesh.is_empty)

    def _recover(self, observation: Observation, result: Estimate, residual: float,
                 limit: float) -> tuple[Estimate, float, bool, dict[str, Any]]:
        """A lost frame: refined again from its estimate by the method at its full budget, then, when still over ``limit`` (metres), estimated from scratch by the
        re-initialisation method (kept only when it fits clearly better); (estimate, residual,
        re-initialised, extras)."""
        seen = Observation(observation.points, observation.labels, observation.link_names,
                           np.asarray(result.camera_T_link[self.model.root_link], dtype=float))
        again = self._run(self.first_method, self.method_name, seen, None)
        extras = {"refined_residual_m": fit_residual(self.model, again, observation)}
        if extras["refined_residual_m"] < residual:
            result, residual = again, extras["refined_residual_m"]
        if residual <= limit:
            return result, residual, False, extras
        log.info("frame %d: residual %.4g m over the limit, re-initialising with %s", self._frames, residual,
                 self.reinit_name)
        fresh = self._global(observation)
        extras["reinit_residual_m"] = fit_residual(self.model, fresh, observation)
        if extras["reinit_residual_m"] < self.reinit_margin * residual:
            return fresh, extras["reinit_residual_m"], True, extras
        return result, residual, False, extras

    def track(self, observations: Iterable[Observation],
              progress: Callable[[int, int], None] | None = None) -> list[TrackedFrame]:
        """Every frame of ``observations`` in order, from a reset track (started from ``init``);
        ``progress(done, total)`` after each frame."""
        observations = list(observations)
        self.reset(self.init)
        frames = []
        for done, observation in enumerate(observations, start=1):
            frames.append(self.step(observation))
            if progress is not None:
                progress(done, len(observations))
        return frames


def _checked_pose(pose: Any) -> np.ndarray:
    from artpose.geometry import is_rigid

    try:
        pose = np.asarray(pose, dtype=float)
    except (TypeError, ValueError):
        pose = None
    if pose is None or pose.shape != (4, 4) or not is_rigid(pose):
        raise ConfigError("init: expected a finite rigid 4x4 camera_T_<root link>")
    return pose


def track_summary(frames: list[TrackedFrame], inputs: list[str | Path] | None = None) -> dict[str, Any]:
    """A tracks file's content: the frames (OUT.json each, with its input path), the lost and
    re-initialised frame counts, the total time (seconds) and the frames per second."""
    total = float(sum(f.estimate.time_s for f in frames))
    out_frames = []
    for i, frame in enumerate(frames):
        data = frame.to_json()
        if inputs is not None:
            data["input"] = str(inputs[i])
        out_frames.append(data)
    return {"frames": out_frames, "n_frames": len(frames), "lost_frames": sum(f.lost for f in frames),
            "reinitialised_frames": sum(f.reinitialised for f in frames), "time_s": total,
            "fps": len(frames) / total if total > 0 else None}


# ---------------------------------------------------------------- files in, files out (`artpose track`)
def frame_paths(frames: Iterable[str | Path]) -> list[Path]:
    """The frames' input files in order: each path as given, a folder standing for its ``*.npz``
    files sorted by name (a sequence folder of ``artpose data make --sequences``)."""
    from artpose.errors import DataError

    out: list[Path] = []
    for path in (Path(p) for p in frames):
        if not path.exists():
            raise DataError(f"{path}: expected an observation file or a sequence folder, found nothing there")
        if path.is_dir():
            found = sorted(path.glob("*.npz"))
            if not found:
                raise DataError(f"{path}: expected a sequence folder of observation .npz files, found none")
            out.extend(found)
        else:
            out.append(path)
    if not out:
        raise ConfigError("frames: expected at least one observation file or a sequence folder")
    return out


def _checked_outputs(paths: list[Path], output: Path | None, output_dir: Path | None) -> None:
    from artpose.errors import OutputError

    if output is not None and output_dir is not None:
        raise ConfigError("--output and --output-dir: expected one of them, got both")
    if output is not None and output.is_dir():
        raise OutputError(f"{output}: expected a tracks file path, found a folder")
    if output_dir is not None:
        if output_dir.exists() and not output_dir.is_dir():
            raise OutputError(f"{output_dir}: expected a folder for the frames' OUT.json files, found a file")
        if len({p.stem for p in paths}) != len(paths):
            raise ConfigError("--output-dir: expected frames with distinct file names, some share a stem")


def _write_folder(folder: Path, files: dict[str, str]) -> None:
    """Write ``files`` (name -> text) into ``folder`` whole or not at all: into a temporary folder
    beside it first, then renamed into place (the folder itself when it does not exist yet)."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        for name, text in files.items():
            (tmp / name).write_text(text, encoding="utf-8")
        if not folder.exists():
            os.replace(tmp, folder)
            return
        for name in files:
            os.replace(tmp / name, folder / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def track_files(model_path: str | Path, frames: Iterable[str | Path], method: str = FRAME_METHOD,
                overrides: Mapping[str, Any] | None = None, reinit: str = REINIT_METHOD, init: Any = None,
                output: str | Path | None = None, output_dir: str | Path | None = None,
                progress: Callable[[int, int], None] | None = None, **tracker_options: Any) -> dict[str, Any]:
    """Load the model once, read every frame (observation files, or sequence folders: their
    ``*.npz`` sorted; all read and checked before the first is tracked), track them with a
    :class:`Tracker` started from ``init`` (a 4x4 camera_T_<root link>: an array, an .npy or a JSON
    file) and return the tracks (:func:`track_summary`). Written to ``output`` (one tracks file) or
    ``output_dir/<frame stem>.json`` per frame (the estimate contract's OUT.json with a ``track``
    entry), whole or not at all, or nowhere."""
    from artpose.inputs import read_init, read_input
    from artpose.pipeline import MAX_OBSERVED_POINTS, downsample_large
    from artpose.urdf import load_model

    paths = frame_paths(frames)
    output = Path(output) if output is not None else None
    output_dir = Path(output_dir) if output_dir is not None else None
    _checked_outputs(paths, output, output_dir)
    model = load_model(model_path)
    start = None if init is None else (init if isinstance(init, np.ndarray) else read_init(init))
    tracker = Tracker(model, method, overrides, reinit, init=start, **tracker_options)
    observations = []
    for path in paths:
        observation = downsample_large(read_input(path, model.link_names), MAX_OBSERVED_POINTS)
        observation.check_against(model.link_names)
        observations.append(observation)
    tracked = tracker.track(observations, progress)
    summary = {"model": str(model_path), "method": method, "reinit": reinit, **track_summary(tracked, paths)}
    if output is not None:
        from artpose.observation import atomic_write_text

        atomic_write_text(output, json.dumps(summary, indent=1))
    elif output_dir is not None:
        _write_folder(output_dir, {f"{p.stem}.json": json.dumps(f.to_json(), indent=1)
                                   for p, f in zip(paths, tracked)})
    return summary
