"""Writers of the input files tests hand to artpose.inputs: PNG images and point cloud files."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def write_png(path: Path, array: np.ndarray) -> Path:
    """``array`` as a PNG (Pillow picks the mode from the dtype: uint16 gives a 16-bit image)."""
    from PIL import Image

    Image.fromarray(array).save(path)
    return path


def o3d_cloud(points: np.ndarray):
    """An open3d.geometry.PointCloud of (N, 3) points."""
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))


def write_cloud(path: Path, points: np.ndarray) -> Path:
    """(N, 3) points as a point cloud file, its format by suffix (Open3D's writer)."""
    import open3d as o3d

    assert o3d.io.write_point_cloud(str(path), o3d_cloud(points))
    return path
