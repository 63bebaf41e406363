"""Observation inputs: every form an observation can arrive in, turned into an :class:`Observation`.

The forms (all camera frame, metres):

- the estimate contract's ``.npz`` (:func:`artpose.observation.load_observation`);
- a point cloud file Open3D reads (``.ply``, ``.pcd``, ``.xyz``, ``.pts``);
- a depth image, a 16-bit PNG (default unit millimetres) or a ``.npy`` float array (default unit
  metres), back-projected through pinhole intrinsics (:class:`Intrinsics`, pixels) with an optional
  object mask; pixel (u, v) at depth z is the point ((u - cx) z / fx, (v - cy) z / fy, z), so (u, v)
  = (0, 0) is the centre of the top-left pixel (the OpenCV and Open3D convention);
- in Python also an (N, 3) array, an ``open3d.geometry.PointCloud`` or an
  ``open3d.t.geometry.PointCloud``.

Labels given beside the points (``labels``: an ``.npy`` of link indices, one per point in the
order of the points, or for a depth image a label image of its size whose pixel value is the link
index) index the model's ``link_names``. A depth image's points come in row-major pixel order
(row by row, left to right), which is also the order of per-point labels given for it. ``init`` is
a 4x4 guess of camera_T_<URDF root link>, as ``.npy`` or JSON (a list of lists, or
``{"init_root_pose": ...}``). ``up`` (the direction against gravity, camera frame) and
``model_up`` (the model's up axis, root-link frame) are three numbers each, as a string
``"X,Y,Z"`` or a sequence; given here they replace an ``.npz``'s own. Every fault raises an
ObservationError naming the file and what was expected.
"""
from __future__ import annotations

import json
import math
import os
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from artpose.errors import ConfigError, ObservationError
from artpose.observation import DIRECTION_KEYS, Observation, load_observation, unit_direction

__all__ = ["POINT_CLOUD_SUFFIXES", "DEPTH_SUFFIXES", "PLAUSIBLE_DEPTH_M", "Intrinsics", "parse_intrinsics",
           "read_point_cloud", "points_array", "read_depth", "read_mask", "back_project", "read_labels",
           "read_init", "read_direction", "read_input", "as_observation"]

POINT_CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".pts")
DEPTH_SUFFIXES = (".png", ".npy")
#: metres per depth unit assumed when none is given, by file suffix
DEFAULT_DEPTH_SCALE = {".png": 0.001, ".npy": 1.0}
#: (low, high) metres: a median object depth outside it, under the default depth scale, is taken
#: for a depth image in another unit and refused
PLAUSIBLE_DEPTH_M = (0.05, 20.0)
_FORMS = (f"an observation .npz, a point cloud file ({', '.join(POINT_CLOUD_SUFFIXES)}) or a depth image "
          f"({', '.join(DEPTH_SUFFIXES)})")


# ---------------------------------------------------------------- intrinsics
@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera intrinsics in pixels: focal lengths fx, fy and principal point cx, cy;
    optionally the image size (width, height) they belong to, checked against the depth image."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None = None
    height: int | None = None

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise ObservationError(f"intrinsics: expected finite numbers fx, fy, cx, cy, got {values}")
        if self.fx <= 0 or self.fy <= 0 or self.cx < 0 or self.cy < 0:
            raise ObservationError(f"intrinsics: expected positive fx, fy and non-negative cx, cy (pixels), "
                                   f"got fx={self.fx}, fy={self.fy}, cx={self.cx}, cy={self.cy}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value <= 0):
                raise ObservationError(f"intrinsics: expected a positive integer {name} (pixels), got {value!r}")

    def check_image(self, shape: tuple[int, ...], source: object) -> None:
        """Raise unless an image of ``shape`` (H, W) matches the intrinsics' width and height."""
        for name, expected, got in (("width", self.width, shape[1]), ("height", self.height, shape[0])):
            if expected is not None and expected != got:
                raise ObservationError(f"{source}: expected an image {name} of {expected} pixels as the "
                                       f"intrinsics say, got {got}")


def _number(value: Any, what: str, source: object) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ObservationError(f"{source}: expected a number as {what}, got {value!r}") from None


def _matrix_intrinsics(matrix: Any, column_major: bool, source: object) -> tuple[float, ...]:
    """(fx, fy, cx, cy) of a 3x3 camera matrix (nested, or 9 numbers row-major; Open3D's JSON
    writes its ``intrinsic_matrix`` column-major)."""
    try:
        k = np.asarray(matrix, dtype=float)
    except (TypeError, ValueError):
        k = np.zeros(0)
    if k.size != 9:
        raise ObservationError(f"{source}: expected a 3x3 camera matrix (9 numbers), got {matrix!r}")
    k = k.reshape(3, 3).T if column_major and k.ndim == 1 else k.reshape(3, 3)
    if k[0, 1] != 0 or not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[1, 0] != 0:
        raise ObservationError(f"{source}: expected a pinhole camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "
                               f"got {k.tolist()}")
    return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])


def _intrinsics_from_mapping(data: Mapping[str, Any], source: object) -> Intrinsics:
    """Intrinsics of a JSON object: ``fx, fy, cx, cy``, or ``K`` (a 3x3 camera matrix), or
    Open3D's ``intrinsic_matrix``; optional ``width`` and ``height``."""
    if all(k in data for k in ("fx", "fy", "cx", "cy")):
        values = tuple(_number(data[k], k, source) for k in ("fx", "fy", "cx", "cy"))
    elif "K" in data or "intrinsic_matrix" in data:
        key = "K" if "K" in data else "intrinsic_matrix"
        values = _matrix_intrinsics(data[key], key == "intrinsic_matrix", source)
    else:
        raise ObservationError(f"{source}: expected intrinsics keys fx, fy, cx, cy (or K, a 3x3 camera matrix), "
                               f"got keys {sorted(data)}")
    size = []
    for key in ("width", "height"):
        value = data.get(key)
        if value is not None and not (isinstance(value, int) and not isinstance(value, bool)):
            raise ObservationError(f"{source}: expected an integer {key} (pixels), got {value!r}")
        size.append(value)
    try:
        return Intrinsics(*values, *size)
    except ObservationError as exc:
        raise ObservationError(f"{source}: {exc}") from None


def parse_intrinsics(value: "Intrinsics | str | Path | Mapping[str, Any] | Sequence[float]") -> Intrinsics:
    """Intrinsics from an :class:`Intrinsics`, a string ``"fx,fy,cx,cy"``, a JSON file (see
    :func:`_intrinsics_from_mapping`), a mapping of the same keys, or a sequence of four numbers."""
    if isinstance(value, Intrinsics):
        return value
    if isinstance(value, Mapping):
        return _intrinsics_from_mapping(value, "intrinsics")
    if isinstance(value, (str, os.PathLike)):
        text = str(value)
        if Path(text).suffix.lower() == ".json" or Path(text).is_file():
            try:
                data = json.loads(Path(text).read_text())
            except (OSError, ValueError) as exc:
                raise ObservationError(f"{text}: expected a readable intrinsics JSON file ({exc})") from None
            if not isinstance(data, Mapping):
                raise ObservationError(f"{text}: expected a JSON object with fx, fy, cx, cy, got {type(data).__name__}")
            return _intrinsics_from_mapping(data, text)
        value = text.split(",")
    numbers = list(value) if isinstance(value, Sequence) else []
    if len(numbers) != 4:
        raise ObservationError(f"intrinsics: expected fx,fy,cx,cy (four numbers, pixels) or a JSON file, got {value!r}")
    return Intrinsics(*(_number(v, "an intrinsic", "intrinsics") for v in numbers))


# ---------------------------------------------------------------- point clouds
@contextmanager
def _captured_native_stderr() -> Iterator[list[str]]:
    """Capture what native code writes to the process's stderr (file descriptor 2) inside the
    block (Open3D's PLY reader reports malformed files there); the list gets the text on exit."""
    captured: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield captured
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            captured.append(sink.read().decode("utf-8", "replace"))


def read_point_cloud(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points of a point cloud file Open3D reads (.ply, .pcd, .xyz, .pts), as
    stored (camera frame, metres); NaN and infinite points are kept (the Observation refuses them)."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise ObservationError(f"{path}: expected a point cloud file, found nothing")
    kind = path.suffix.lower()[1:]
    if path.stat().st_size == 0:
        raise ObservationError(f"{path}: expected a {kind.upper()} point cloud file, found an empty file")
    try:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error), _captured_native_stderr() as native:
            cloud = o3d.io.read_point_cloud(str(path), format=kind, remove_nan_points=False,
                                            remove_infinite_points=False)
    except RuntimeError as exc:  # Open3D's errors
        raise ObservationError(f"{path}: expected a readable {kind.upper()} point cloud file ({exc})") from None
    points = np.asarray(cloud.points, dtype=np.float64)
    complaint = " ".join(native[0].split())
    if complaint:
        raise ObservationError(f"{path}: expected a well-formed {kind.upper()} point cloud file, the reader "
                               f"says: {complaint[:200]}")
    if len(points) == 0:
        raise ObservationError(f"{path}: expected at least one point, Open3D read none (an empty or malformed "
                               f"{kind.upper()} file)")
    return points


def points_array(data: Any) -> np.ndarray:
    """The points of an (N, 3) array-like, an ``open3d.geometry.PointCloud`` (legacy) or an
    ``open3d.t.geometry.PointCloud`` (tensor, any device) as a numpy array (shape not checked)."""
    if (type(data).__module__ or "").startswith("open3d"):
        if hasattr(data, "point"):  # tensor point cloud
            if "positions" not in data.point:
                raise ObservationError("open3d.t.geometry.PointCloud: expected at least one point, it has no positions")
            return data.point.positions.cpu().numpy()
        if hasattr(data, "points"):
            return np.asarray(data.points)
        raise ObservationError(f"points: expected an (N, 3) array or an Open3D point cloud, got {type(data).__name__}")
    try:
        return np.asarray(data)
    except (TypeError, ValueError) as exc:
        raise ObservationError(f"points: expected an (N, 3) array of coordinates ({exc})") from None


# ---------------------------------------------------------------- images: depth, mask, labels
def _read_image(path: str | Path, what: str) -> np.ndarray:
    """The array of a PNG (Pillow) or .npy file (no pickles)."""
    path = Path(path)
    if not path.is_file():
        raise ObservationError(f"{path}: expected a {what} file (.png or .npy), found nothing")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            return np.load(path, allow_pickle=False)
        if suffix == ".png":
            from PIL import Image

            with Image.open(path) as image:  # a palette image gives its indices
                return np.array(image)
    except (OSError, ValueError, EOFError) as exc:
        raise ObservationError(f"{path}: expected a readable {what} ({type(exc).__name__}: {exc})") from None
    raise ObservationError(f"{path}: expected a {what} as .png or .npy, got {suffix or 'no suffix'!r}")


def read_depth(path: str | Path, depth_scale: float | None = None) -> np.ndarray:
    """(H, W) float64 depth in metres along the optical axis of a 16-bit PNG or a .npy, its
    values times ``depth_scale`` (metres per unit; default 0.001 for PNG, 1 for .npy). Zero, negative
    and non-finite pixels are invalid (left as they are)."""
    path = Path(path)
    if depth_scale is not None and (not isinstance(depth_scale, (int, float)) or not math.isfinite(depth_scale)
                                    or depth_scale <= 0):
        raise ConfigError(f"--depth-scale: expected a positive number of metres per depth unit, got {depth_scale!r}")
    raw = _read_image(path, "depth image")
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[:, :, 0]
    if raw.ndim != 2 or raw.size == 0:
        raise ObservationError(f"{path}: expected a single-channel depth image (H, W), got shape {raw.shape}")
    if path.suffix.lower() == ".png" and not (raw.dtype.kind in "ui" and raw.dtype.itemsize >= 2):
        raise ObservationError(f"{path}: expected a 16-bit depth PNG (millimetres), got {raw.dtype} pixels")
    if not np.issubdtype(raw.dtype, np.number) or np.issubdtype(raw.dtype, np.complexfloating):
        raise ObservationError(f"{path}: expected a real numeric depth image, got dtype {raw.dtype}")
    scale = DEFAULT_DEPTH_SCALE[path.suffix.lower()] if depth_scale is None else float(depth_scale)
    return raw.astype(np.float64) * scale


def _check_depth_unit(depth_m: np.ndarray, path: Path) -> None:
    """Refuse depth whose median (metres, valid pixels) is outside PLAUSIBLE_DEPTH_M: a depth image
    in another unit than the default one assumed for its suffix."""
    median = float(np.median(depth_m))
    low, high = PLAUSIBLE_DEPTH_M
    if low <= median <= high:
        return
    suffix = path.suffix.lower()
    unit = "millimetres" if suffix == ".png" else "metres"
    raise ObservationError(
        f"{path}: expected depth in {unit} (a median object depth within {low}-{high} m), got a median of "
        f"{median:.4g} m under the default scale {DEFAULT_DEPTH_SCALE[suffix]} m per unit; give --depth-scale "
        f"METRES_PER_UNIT (depth_scale= in Python), e.g. 0.001 for millimetres, 0.0001 for 0.1 mm, 1 for metres")


def read_mask(mask: Any, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool object mask (nonzero = object) of a PNG or .npy file, or of an array, checked to
    be of the depth image's ``shape``."""
    source = mask if isinstance(mask, (str, os.PathLike)) else "mask"
    array = _read_image(mask, "mask image") if isinstance(mask, (str, os.PathLike)) else np.asarray(mask)
    if array.ndim == 3:  # colour or grey + alpha: any nonzero channel but alpha
        array = array[:, :, :3] if array.shape[2] in (3, 4) else array[:, :, :1]
        array = array.any(axis=2)
    if array.shape != tuple(shape):
        raise ObservationError(f"{source}: expected a mask of the depth image's size {shape[0]}x{shape[1]} (HxW), "
                               f"got {'x'.join(map(str, array.shape))}")
    return array != 0


def back_project(depth_m: np.ndarray, intrinsics: Intrinsics, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N, 3, metres) of the ``valid`` pixels of ``depth_m`` (H, W, metres),
    in row-major pixel order, and their flat pixel indices (v * W + u)."""
    pixels = np.flatnonzero(valid)
    v, u = np.divmod(pixels, depth_m.shape[1])
    z = depth_m.ravel()[pixels]
    points = np.stack([(u - intrinsics.cx) * z / intrinsics.fx, (v - intrinsics.cy) * z / intrinsics.fy, z], axis=1)
    return points, pixels


def read_labels(labels: Any, n_points: int | None, pixels: np.ndarray | None = None,
                image_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Per-point link indices from an array or a file (.npy, or a PNG label image): a 1-D array of
    ``n_points`` (the points' order; None: not checked), or for a depth image (``pixels``: the flat index of each point's
    pixel, ``image_shape``: (H, W)) a label image of the depth image's size."""
    source = labels if isinstance(labels, (str, os.PathLike)) else "labels"
    array = _read_image(labels, "labels") if isinstance(labels, (str, os.PathLike)) else np.asarray(labels)
    if array.ndim == 2 and image_shape is not None:
        if array.shape != tuple(image_shape):
            raise ObservationError(f"{source}: expected a label image of the depth image's size "
                                   f"{image_shape[0]}x{image_shape[1]} (HxW), got {'x'.join(map(str, array.shape))}")
        return array.ravel()[pixels]
    if array.ndim != 1:
        raise ObservationError(f"{source}: expected a 1-D array of link indices, one per point"
                               f"{' (or a label image of the depth image size)' if image_shape else ''}, "
                               f"got shape {array.shape}")
    if n_points is not None and len(array) != n_points:
        raise ObservationError(f"{source}: expected {n_points} labels, one per point, got {len(array)}")
    return array


def read_init(init: Any) -> np.ndarray:
    """The 4x4 initial root pose of an array, an .npy file or a JSON file (a list of lists, or an
    object with ``init_root_pose``); rigidity is checked by the Observation."""
    source = init if isinstance(init, (str, os.PathLike)) else "init"
    value = init
    if isinstance(init, (str, os.PathLike)):
        path = Path(init)
        if not path.is_file():
            raise ObservationError(f"{path}: expected an init 4x4 pose file (.npy or .json), found nothing")
        try:
            if path.suffix.lower() == ".npy":
                value = np.load(path, allow_pickle=False)
            else:
                value = json.loads(path.read_text())
        except (OSError, ValueError, EOFError) as exc:
            raise ObservationError(f"{path}: expected a 4x4 pose as .npy or JSON ({type(exc).__name__}: {exc})") from None
        if isinstance(value, Mapping):
            if "init_root_pose" not in value:
                raise ObservationError(f"{path}: expected a 4x4 list of lists or an object with init_root_pose, "
                                       f"got keys {sorted(value)}")
            value = value["init_root_pose"]
    try:
        pose = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ObservationError(f"{source}: expected a finite rigid 4x4 transform, got {value!r:.80}") from None
    if pose.shape != (4, 4):
        raise ObservationError(f"{source}: expected a finite rigid 4x4 transform, got shape {pose.shape}")
    return pose


def read_direction(value: Any, what: str) -> np.ndarray:
    """A (3,) unit vector of a string ``"X,Y,Z"`` or three numbers (a sequence or an array);
    ObservationError naming ``what`` unless they are three finite numbers, not all zero."""
    if isinstance(value, str):
        try:
            value = [float(t) for t in value.replace(" ", "").split(",")]
        except ValueError:
            raise ObservationError(f"{what}: expected a direction of three numbers X,Y,Z, got {value!r:.80}") from None
    return unit_direction(value, what)


def _with_directions(observation: Observation, directions: Mapping[str, np.ndarray]) -> Observation:
    """``observation`` with the given ``up`` / ``model_up`` replaced (itself when none is given)."""
    return replace(observation, **directions) if directions else observation


def _read_directions(up: Any, model_up: Any) -> dict[str, np.ndarray]:
    return {name: read_direction(value, name) for name, value in (("up", up), ("model_up", model_up))
            if value is not None}


# ---------------------------------------------------------------- observations
def _observation(points: np.ndarray, labels: np.ndarray | None, link_names: list[str], init: np.ndarray | None,
                 sources: Mapping[str, object]) -> Observation:
    """An Observation whose errors name their file: ``sources["labels"]`` or ``sources["init"]``
    for faults of those, ``sources["points"]`` for the rest (None: an in-memory value, the message
    names the field alone). Without ``labels`` the points are unlabelled (the methods assign them)."""
    try:
        return Observation(points, labels, list(link_names) if labels is not None else None, init)
    except ObservationError as exc:
        field = str(exc).split(":", 1)[0]
        source = sources.get({"init_root_pose": "init"}.get(field, field)) or sources["points"]
        if source is None:
            raise
        raise ObservationError(f"{source}: {exc}") from None


def _refuse_depth_options(source: object, intrinsics: Any, mask: Any, depth_scale: Any) -> None:
    given = [name for name, value in (("--intrinsics", intrinsics), ("--mask", mask), ("--depth-scale", depth_scale))
             if value is not None]
    if given:
        raise ObservationError(f"{source}: expected {', '.join(given)} only with a depth image input "
                               f"({', '.join(DEPTH_SUFFIXES)}), this input is not one")


def _source(value: Any) -> object | None:
    return value if isinstance(value, (str, os.PathLike)) else None


def _overridden(observation: Observation, model_link_names: list[str], labels: Any, init: Any,
                source: object | None) -> Observation:
    """``observation`` with ``labels`` (indexing the model's link names) and/or ``init`` replaced
    (its ``up`` and ``model_up`` kept)."""
    if labels is None and init is None:
        return observation
    new_labels, names = observation.labels, observation.link_names
    if labels is not None:
        new_labels, names = read_labels(labels, len(observation.points)), model_link_names
    new_init = observation.init_root_pose if init is None else read_init(init)
    kept = {name: getattr(observation, name) for name in DIRECTION_KEYS if getattr(observation, name) is not None}
    return _with_directions(_observation(observation.points, new_labels, names, new_init,
                                         {"points": source, "labels": _source(labels), "init": _source(init)}), kept)


def _depth_observation(path: Path, model_link_names: list[str], intrinsics: Any, mask: Any, labels: Any,
                       init: Any, depth_scale: float | None) -> Observation:
    """The observation of a depth image: its valid pixels inside the mask, back-projected."""
    depth = read_depth(path, depth_scale)
    if intrinsics is None:
        hint = "; an (N, 3) array of points goes in a .ply or .xyz file instead" if depth.shape[1] == 3 else ""
        raise ObservationError(f"{path}: expected camera intrinsics with a depth image: give --intrinsics "
                               f"fx,fy,cx,cy (pixels) or a JSON file (intrinsics= in Python){hint}")
    camera = parse_intrinsics(intrinsics)
    camera.check_image(depth.shape, path)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= read_mask(mask, depth.shape)
    if not valid.any():
        raise ObservationError(f"{path}: expected at least one pixel of valid depth (finite, > 0)"
                               f"{' inside the mask' if mask is not None else ''}, found none")
    if depth_scale is None:
        _check_depth_unit(depth[valid], path)
    points, pixels = back_project(depth, camera, valid)
    given = None if labels is None else read_labels(labels, len(points), pixels, depth.shape)
    return _observation(points, given, model_link_names,
                        None if init is None else read_init(init),
                        {"points": path, "labels": _source(labels), "init": _source(init)})


def read_input(path: str | Path, model_link_names: list[str], *, intrinsics: Any = None, mask: Any = None,
               labels: Any = None, init: Any = None, depth_scale: float | None = None, up: Any = None,
               model_up: Any = None) -> Observation:
    """The Observation of one input file, chosen by suffix: ``.npz`` (the contract's observation;
    ``labels`` / ``init`` / ``up`` / ``model_up``, when given, replace its own), a point cloud file
    (.ply, .pcd, .xyz, .pts) or a depth image (.png, .npy; needs ``intrinsics``). Labels given here
    index ``model_link_names``; see the module's docstring for every form."""
    directions = _read_directions(up, model_up)
    return _with_directions(_read_file(Path(path), model_link_names, intrinsics, mask, labels, init, depth_scale),
                            directions)


def _read_file(path: Path, model_link_names: list[str], intrinsics: Any, mask: Any, labels: Any, init: Any,
               depth_scale: float | None) -> Observation:
    """:func:`read_input` without the directions."""
    suffix = path.suffix.lower()
    if suffix in DEPTH_SUFFIXES:
        return _depth_observation(path, list(model_link_names), intrinsics, mask, labels, init, depth_scale)
    _refuse_depth_options(path, intrinsics, mask, depth_scale)
    if suffix == ".npz":
        return _overridden(load_observation(path), list(model_link_names), labels, init, path)
    if suffix in POINT_CLOUD_SUFFIXES:
        points = read_point_cloud(path)
        given = None if labels is None else read_labels(labels, len(points))
        return _observation(points, given, list(model_link_names),
                            None if init is None else read_init(init),
                            {"points": path, "labels": _source(labels), "init": _source(init)})
    raise ObservationError(f"{path}: expected {_FORMS}, got {suffix or 'no suffix'!r}")


def as_observation(data: Any, model_link_names: list[str], *, labels: Any = None, init: Any = None,
                   intrinsics: Any = None, mask: Any = None, depth_scale: float | None = None, up: Any = None,
                   model_up: Any = None) -> Observation:
    """The Observation of ``data``: an Observation (itself when none of ``labels``, ``init``,
    ``up`` and ``model_up`` is given, else a copy with them replaced), a path of any form
    :func:`read_input` reads, an (N, 3) array (camera frame, metres), or an Open3D point cloud
    (legacy or tensor)."""
    if isinstance(data, (str, os.PathLike)):
        return read_input(data, model_link_names, intrinsics=intrinsics, mask=mask, labels=labels, init=init,
                          depth_scale=depth_scale, up=up, model_up=model_up)
    directions = _read_directions(up, model_up)
    _refuse_depth_options("points", intrinsics, mask, depth_scale)
    if isinstance(data, Observation):
        return _with_directions(_overridden(data, list(model_link_names), labels, init, None), directions)
    points = points_array(data)
    given = None if labels is None else read_labels(labels, len(points) if points.ndim == 2 else None)
    return _with_directions(_observation(points, given, list(model_link_names),
                                         None if init is None else read_init(init),
                                         {"points": None, "labels": _source(labels), "init": _source(init)}),
                            directions)
