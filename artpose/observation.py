"""Observations and ground truth in the estimate contract's file forms.

An observation .npz holds ``points`` (M, 3) float, camera frame, metres; optional ``labels`` (M,) int,
index into ``link_names``, with ``link_names`` (L,) str, URDF link names (both or neither); optional
``init_root_pose`` (4, 4), a guess of camera_T_<URDF root link>; optional ``up`` (3,), the direction
against gravity in the camera frame, and ``model_up`` (3,), the model's own up axis in its root-link
frame (absent: +z). Ground truth sits beside it as ``<stem>.gt.json``.
"""
from __future__ import annotations

import json
import os
import tempfile
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from artpose.errors import ObservationError, OutputError
from artpose.geometry import is_rigid

__all__ = ["Observation", "GroundTruth", "load_observation", "atomic_write_bytes", "atomic_write_text",
           "ground_truth_path", "npz_bytes", "unit_direction", "DIRECTION_KEYS"]

#: the optional direction fields of an observation and keys of its .npz: ``up`` (camera frame) and
#: ``model_up`` (root-link frame)
DIRECTION_KEYS = ("up", "model_up")


def unit_direction(value: Any, what: str) -> np.ndarray:
    """``value`` (three real numbers) as a (3,) float64 unit vector; ObservationError naming
    ``what`` unless it is three finite numbers, not all zero."""
    try:
        vector = np.asarray(value)
    except (TypeError, ValueError):
        vector = np.zeros(0)
    if vector.dtype == object or not np.issubdtype(vector.dtype, np.number) \
            or np.issubdtype(vector.dtype, np.complexfloating):
        raise ObservationError(f"{what}: expected a direction of three real numbers X,Y,Z, got {value!r:.80}")
    if vector.shape != (3,):
        got = f"{vector.size} numbers" if vector.ndim == 1 else f"shape {vector.shape}"
        raise ObservationError(f"{what}: expected a direction of three numbers X,Y,Z, got {got}")
    vector = vector.astype(np.float64)
    if not np.all(np.isfinite(vector)):
        raise ObservationError(f"{what}: expected a direction of three finite numbers X,Y,Z, got {vector.tolist()}")
    norm = float(np.linalg.norm(vector))
    if norm < 1e-12:
        raise ObservationError(f"{what}: expected a nonzero direction X,Y,Z, got {vector.tolist()}")
    return vector / norm


@dataclass
class Observation:
    """A partial point cloud (camera frame, metres) with, optionally, per-point link labels:
    ``labels`` (M,) int index into ``link_names`` (URDF link names), or None (and ``link_names``
    None or empty) for an unlabelled cloud. ``init_root_pose``: a guess of camera_T_<root link>
    (4x4), or None. ``up``: the unit direction against gravity in the camera frame (3,), or None
    when unknown; ``model_up``: the model's up axis in its root-link frame (3,), None meaning +z.
    Both are normalised on construction; methods without a gravity-aware mode ignore them. A copy
    with some fields changed is ``dataclasses.replace(observation, ...)``."""

    points: np.ndarray
    labels: np.ndarray | None = None
    link_names: list[str] | None = None
    init_root_pose: np.ndarray | None = None
    up: np.ndarray | None = None
    model_up: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        points = np.asarray(self.points)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ObservationError(f"points: expected shape (M, 3), got {points.shape}")
        if not np.issubdtype(points.dtype, np.number) or np.issubdtype(points.dtype, np.complexfloating):
            raise ObservationError(f"points: expected a real float array, got dtype {points.dtype}")
        if len(points) == 0:
            raise ObservationError("points: expected at least one point, the cloud is empty")
        if not np.all(np.isfinite(points)):
            raise ObservationError(f"points: expected finite coordinates, found {int((~np.isfinite(points)).any(1).sum())} NaN/inf points")
        if self.labels is not None:
            self._validate_labels(len(points))
        elif self.link_names:
            raise ObservationError("link_names: expected none without labels, got "
                                   f"{[str(n) for n in self.link_names]}")
        else:
            self.link_names = []
        self._validate_init()
        self.points = points.astype(np.float64, copy=False)
        for name in DIRECTION_KEYS:
            if getattr(self, name) is not None:
                setattr(self, name, unit_direction(getattr(self, name), name))

    @property
    def has_labels(self) -> bool:
        """Whether the points carry link labels."""
        return self.labels is not None

    def require_labels(self, what: str) -> None:
        """Raise ObservationError unless the points carry labels; ``what`` names what needs them."""
        if self.labels is None:
            raise ObservationError(f"{what}: expected an observation with per-point labels (labels, link_names); "
                                   "this method needs labels, the observation has none")

    def _validate_labels(self, n_points: int) -> None:
        labels = np.asarray(self.labels)
        if labels.shape != (n_points,):
            raise ObservationError(f"labels: expected shape ({n_points},) matching points, got {labels.shape}")
        if labels.size and not np.issubdtype(labels.dtype, np.integer):
            raise ObservationError(f"labels: expected integers, got dtype {labels.dtype}")
        names = [str(n) for n in (self.link_names if self.link_names is not None else [])]
        if len(set(names)) != len(names):
            raise ObservationError(f"link_names: expected unique names, got duplicates in {names}")
        if labels.size and (labels.min() < 0 or labels.max() >= len(names)):
            raise ObservationError(
                f"labels: expected values in [0, {len(names)}) indexing link_names, got range [{labels.min()}, {labels.max()}]"
            )
        self.labels = labels.astype(np.int64, copy=False)
        self.link_names = names

    def _validate_init(self) -> None:
        if self.init_root_pose is not None:
            pose = np.asarray(self.init_root_pose)
            if not np.issubdtype(pose.dtype, np.number) or np.issubdtype(pose.dtype, np.complexfloating):
                raise ObservationError(f"init_root_pose: expected a real numeric 4x4 transform, got dtype {pose.dtype}")
            pose = pose.astype(float, copy=False)
            if pose.shape != (4, 4) or not is_rigid(pose, tol=1e-4):
                raise ObservationError("init_root_pose: expected a finite rigid 4x4 transform")
            self.init_root_pose = pose

    def points_of_link(self, link: str) -> np.ndarray:
        """The points labelled ``link`` (camera frame); raises ObservationError without labels."""
        self.require_labels(f"points of link {link!r}")
        if link not in self.link_names:
            return np.zeros((0, 3))
        return self.points[self.labels == self.link_names.index(link)]

    def check_against(self, model_link_names: list[str]) -> None:
        """Raise when the observation names links the model lacks."""
        unknown = sorted(set(self.link_names) - set(model_link_names))
        if unknown:
            raise ObservationError(f"link_names: expected links of the model {model_link_names}, got unknown {unknown}")

    def save(self, path: str | Path) -> None:
        """Write the .npz atomically (temporary file, then rename)."""
        arrays: dict[str, Any] = {"points": self.points.astype(np.float32)}
        if self.labels is not None:
            arrays["labels"] = self.labels.astype(np.int32)
            arrays["link_names"] = np.array(self.link_names, dtype=str)
        if self.init_root_pose is not None:
            arrays["init_root_pose"] = self.init_root_pose
        arrays.update({name: getattr(self, name) for name in DIRECTION_KEYS if getattr(self, name) is not None})
        atomic_write_bytes(path, npz_bytes(arrays))

    def __repr__(self) -> str:
        links = self.link_names if self.labels is not None else "unlabelled"
        up = "".join(f", {name}={np.round(getattr(self, name), 3).tolist()}" for name in DIRECTION_KEYS
                     if getattr(self, name) is not None)
        return (f"Observation(points={len(self.points)}, links={links}, "
                f"init={'yes' if self.init_root_pose is not None else 'no'}{up})")


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """The bytes of a compressed .npz of ``arrays`` that depend on the arrays only: unlike
    ``np.savez_compressed`` (which stamps each member with the current time) every zip member gets
    a fixed timestamp, so the same arrays always give the same file."""
    import io

    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, mode="w", compression=zipfile.ZIP_DEFLATED) as archive:
        for key, value in arrays.items():
            member = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            member.compress_type = zipfile.ZIP_DEFLATED
            member.external_attr = 0o600 << 16
            with archive.open(member, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)
    return buffer.getvalue()


def load_observation(path: str | Path) -> Observation:
    """Read an observation .npz, raising ObservationError on anything the contract does not allow."""
    path = Path(path)
    if not path.is_file():
        raise ObservationError(f"{path}: expected an observation .npz file, found nothing")
    try:
        with np.load(path, allow_pickle=False) as data:
            if "points" not in data.files:
                raise ObservationError(f"{path}: expected keys points and optionally labels with link_names; "
                                       "missing ['points']")
            given = [k for k in ("labels", "link_names") if k in data.files]
            if len(given) == 1:
                lacking = [k for k in ("labels", "link_names") if k not in given]
                raise ObservationError(f"{path}: expected keys labels and link_names together or neither; "
                                       f"missing {lacking}")
            points = data["points"]
            labels, names = (data["labels"], data["link_names"]) if given else (None, None)
            init = data["init_root_pose"] if "init_root_pose" in data.files else None
            directions = {name: data[name] for name in DIRECTION_KEYS if name in data.files}
    except ObservationError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise ObservationError(f"{path}: expected a readable .npz archive ({type(exc).__name__}: {exc})") from None
    if names is not None:
        if names.ndim != 1 or not (np.issubdtype(names.dtype, np.str_) or np.issubdtype(names.dtype, np.bytes_)):
            raise ObservationError(f"{path}: link_names: expected a 1-D array of strings, got {names.dtype} {names.shape}")
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in names.tolist()]
    try:
        return Observation(points, labels, names, init, **directions)
    except ObservationError as exc:
        raise ObservationError(f"{path}: {exc}") from None


@dataclass
class GroundTruth:
    """The true state of one observation: camera_T_link for every link and every joint's state."""

    camera_T_link: dict[str, np.ndarray]
    joints: dict[str, float]
    meta: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "camera_T_link": {k: np.asarray(v).tolist() for k, v in self.camera_T_link.items()},
            "joints": {k: float(v) for k, v in self.joints.items()},
            "meta": self.meta,
        }

    @staticmethod
    def from_json(data: Mapping[str, Any]) -> "GroundTruth":
        return GroundTruth(
            {k: np.asarray(v, dtype=float) for k, v in data["camera_T_link"].items()},
            {k: float(v) for k, v in data["joints"].items()},
            dict(data.get("meta", {})),
        )

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, json.dumps(self.to_json(), indent=1, sort_keys=True))

    @staticmethod
    def load(path: str | Path) -> "GroundTruth":
        try:
            return GroundTruth.from_json(json.loads(Path(path).read_text()))
        except (OSError, ValueError, KeyError) as exc:
            raise ObservationError(f"{path}: expected a ground-truth JSON ({exc})") from None


def ground_truth_path(observation_path: str | Path) -> Path:
    """Where the ground truth of ``case.npz`` lives: ``case.gt.json`` beside it."""
    p = Path(observation_path)
    return p.with_name(p.stem + ".gt.json")


def _file_mode() -> int:
    """The mode a plain ``open`` would give a new file under this process's umask (mkstemp's is 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _file_mode()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write a file whole or not at all: a temporary file in the same folder, then rename. The
    file gets the permissions a plain ``open`` would give it (the umask's)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise OutputError(f"{path}: expected a writable location ({exc.strerror})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):  # a folder in the way, a full disk, ...: nothing was written
            what = "a file path, found a folder" if path.is_dir() else f"a writable file ({exc.strerror or exc})"
            raise OutputError(f"{path}: expected {what}") from None
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))
