"""Closed triangle-mesh primitives for the procedural categories (metres, builder frame).

Every primitive is a watertight solid (a box, a cylinder, a ring, a plate with a round hole, an
extruded convex polygon), so ray casting sees real self-occlusion. Solids are built by
``trimesh.creation`` and returned as :class:`artpose.model.Mesh`. The builder frame is the base
frame of the written object: z up, +x the object's front.
"""
from __future__ import annotations

import numpy as np
import trimesh
from trimesh.creation import extrude_triangulation

from artpose.geometry import make_pose
from artpose.model import Mesh

__all__ = ["box", "bar", "cylinder", "ring", "prism", "plate_with_hole", "open_box", "grip_bar", "merge",
           "along"]

_AXES = {"x": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),  # local z -> x
         "y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),  # local z -> y
         "z": np.eye(3)}


def _mesh(solid: trimesh.Trimesh) -> Mesh:
    return Mesh(np.asarray(solid.vertices, dtype=float), np.asarray(solid.faces, dtype=np.int64))


def along(axis: str, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Pose that takes a solid built along local z (centred at 0) to lie along ``axis`` at ``centre``."""
    return make_pose(_AXES[axis], np.asarray(centre, dtype=float))


def merge(*meshes: Mesh) -> Mesh:
    return Mesh.concatenate(list(meshes))


def box(lo, hi) -> Mesh:
    """Axis-aligned closed box between corners ``lo`` and ``hi`` (3,)."""
    return _mesh(trimesh.creation.box(bounds=np.array([lo, hi], dtype=float)))


def bar(p0, p1, width: float, thickness: float, side=(0.0, 0.0, 1.0)) -> Mesh:
    """A straight bar from 3-D point p0 to p1: ``width`` along ``side`` (made orthogonal to the
    bar), ``thickness`` along the third direction."""
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    e1 = (p1 - p0) / np.linalg.norm(p1 - p0)
    e2 = np.asarray(side, dtype=float) - np.dot(side, e1) * e1
    e2 /= np.linalg.norm(e2)
    frame = make_pose(np.stack([e1, e2, np.cross(e1, e2)], axis=1), 0.5 * (p0 + p1))
    extents = [np.linalg.norm(p1 - p0), width, thickness]
    return _mesh(trimesh.creation.box(extents=extents, transform=frame))


def prism(polygon_xy: np.ndarray, z0: float, z1: float) -> Mesh:
    """A convex polygon (K, 2), counter-clockwise, extruded from z0 to z1."""
    polygon_xy = np.asarray(polygon_xy, dtype=float)
    k = len(polygon_xy)
    fan = np.stack([np.zeros(k - 2, dtype=np.int64), np.arange(1, k - 1), np.arange(2, k)], axis=1)
    solid = extrude_triangulation(polygon_xy, fan, z1 - z0, transform=make_pose(None, [0.0, 0.0, z0]))
    return _mesh(solid)


def cylinder(centre, radius: float, length: float, axis: str = "z", sections: int = 24,
             squash: float = 1.0) -> Mesh:
    """Closed cylinder of ``radius`` and ``length`` along ``axis`` centred at ``centre``;
    ``squash`` scales the cross-section like :func:`ring`."""
    solid = trimesh.creation.cylinder(radius, length, sections=sections)
    solid.apply_transform(np.diag([squash, 1.0, 1.0, 1.0]))
    solid.apply_transform(along(axis, centre))
    return _mesh(solid)


def ring(centre, r_in: float, r_out: float, length: float, axis: str = "z", sections: int = 24,
         squash: float = 1.0) -> Mesh:
    """Closed annular cylinder (a rim, a finger loop); ``squash`` scales one cross-section axis to
    make it elliptical: builder z for axis x, builder x for axes y and z."""
    solid = trimesh.creation.annulus(r_in, r_out, height=length, sections=sections)
    solid.apply_transform(np.diag([squash, 1.0, 1.0, 1.0]))
    solid.apply_transform(along(axis, centre))
    return _mesh(solid)


def plate_with_hole(centre, width: float, height: float, thickness: float, radius: float,
                    hole_offset=(0.0, 0.0), sections: int = 32) -> Mesh:
    """A plate facing +x (``width`` along y, ``height`` along z, ``thickness`` along x) centred at
    ``centre`` with a round through-hole of ``radius`` at ``hole_offset`` (y, z) from the centre.

    The ring between the hole and the plate outline is triangulated in 2-D (the outline sampled
    along the same rays from the hole centre as the circle, corners included) and extruded.
    """
    sections = max(16, int(sections))
    offset = np.asarray(hole_offset, dtype=float)
    angles = np.arange(sections) * (2 * np.pi / sections)
    unit = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    # the rectangle relative to the hole centre; each ray from the centre meets its edge at reach
    rel_lo = -np.array([width / 2, height / 2]) - offset
    rel_hi = np.array([width / 2, height / 2]) - offset
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.where(unit > 0, rel_hi / unit, np.where(unit < 0, rel_lo / unit, np.inf)).min(axis=1)
    outline = unit * reach[:, None]
    # the sample nearest each corner moves onto it, so the outline is the exact rectangle
    corners = np.array([rel_lo, [rel_hi[0], rel_lo[1]], rel_hi, [rel_lo[0], rel_hi[1]]])
    corner_angles = np.arctan2(corners[:, 1], corners[:, 0])
    outline[np.argmin(np.abs(np.angle(np.exp(1j * (angles[None] - corner_angles[:, None])))), axis=1)] = corners
    vertices = np.concatenate([unit * radius, outline]) + offset
    i = np.arange(sections)
    j = (i + 1) % sections
    faces = np.concatenate([np.stack([i, j, sections + j], 1), np.stack([i, sections + j, sections + i], 1)])
    solid = extrude_triangulation(vertices, faces, thickness)
    # local (u, v, w) = (y, z, x): the plate normal is +x
    to_builder = make_pose(np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]),
                           np.asarray(centre, dtype=float) - [thickness / 2, 0.0, 0.0])
    solid.apply_transform(to_builder)
    return _mesh(solid)


def open_box(lo, hi, wall: float, open_side: str) -> Mesh:
    """A hollow box of wall thickness ``wall`` between ``lo`` and ``hi`` with one side missing
    (``open_side`` one of +x, -x, +y, -y, +z, -z): five closed slabs."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    slabs = []
    for axis in range(3):
        for sign, name in ((1, f"+{'xyz'[axis]}"), (-1, f"-{'xyz'[axis]}")):
            if name == open_side:
                continue
            s_lo, s_hi = lo.copy(), hi.copy()
            if sign > 0:
                s_lo[axis] = hi[axis] - wall
            else:
                s_hi[axis] = lo[axis] + wall
            slabs.append(box(s_lo, s_hi))
    return merge(*slabs)


def grip_bar(front_x: float, z: float, half_length: float, reach: float, radius: float,
             standoff: float = 0.012, inset: float = 0.9, sections: int = 24) -> Mesh:
    """A handle: a round bar along y, ``reach`` in front of the face at ``front_x``, held by two
    square standoffs at ``inset`` of its ``half_length``."""
    posts = [bar([front_x - 0.002, s * half_length * inset, z], [front_x + reach, s * half_length * inset, z],
                 standoff, standoff) for s in (-1, 1)]
    return merge(cylinder([front_x + reach, 0.0, z], radius, 2 * half_length, "y", sections=sections), *posts)
