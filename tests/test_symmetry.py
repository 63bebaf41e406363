"""Self-symmetries of parts and the symmetry-aware errors they give (evaluation.symmetry)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from artpose.geometry import make_pose, rotation_error_deg
from artpose.model import Mesh
from evaluation.symmetry import add_s, part_symmetries, symmetric_rotation_error_deg


def _box(size, centre=(0.0, 0.0, 0.0)) -> Mesh:
    corners = np.array(list(itertools.product((-0.5, 0.5), repeat=3))) * size + centre
    faces = []
    for axis in range(3):
        for side in (0, 1):  # the 4 corners on one face, in a cycle, as two triangles
            quad = [i for i, c in enumerate(corners) if (c[axis] > centre[axis]) == bool(side)]
            a, b, c, d = quad[0], quad[1], quad[3], quad[2]
            faces += [[a, b, c], [a, c, d]]
    return Mesh(corners, np.array(faces))


def _symmetries(mesh: Mesh) -> np.ndarray:
    samples = mesh.sample(400, np.random.default_rng(0))
    areas = mesh.triangle_areas  # the area-weighted centroid: the box's centre
    centre = (areas[:, None] * mesh.vertices[mesh.faces].mean(1)).sum(0) / areas.sum()
    return part_symmetries(mesh, centre, samples)


def test_a_box_has_its_three_half_turns_and_nothing_else():
    symmetries = _symmetries(_box(np.array([0.4, 0.2, 0.1]), centre=(0.3, -0.1, 1.0)))
    angles = sorted(float(rotation_error_deg(np.eye(3), s[:3, :3])) for s in symmetries)
    assert len(symmetries) == 4 and angles[0] == 0.0 and np.allclose(angles[1:], 180.0, atol=1e-6)
    assert np.allclose(symmetries[0], np.eye(4))
    for s in symmetries:  # turns about the box's centre: it stays where it is
        np.testing.assert_allclose(s[:3, :3] @ [0.3, -0.1, 1.0] + s[:3, 3], [0.3, -0.1, 1.0], atol=1e-6)


def test_a_part_with_a_handle_has_only_the_identity(tmp_path):
    from artpose.shapes import make_instance
    from artpose.urdf import load_model
    from evaluation.metrics import ModelReference

    reference = ModelReference(load_model(make_instance("oven", 0, tmp_path / "oven")))
    door = reference.parts[1]  # the door and its handle
    assert len(reference.symmetries[door.index]) == 1
    assert np.allclose(reference.symmetries[door.index][0], np.eye(4))


def test_a_half_turned_estimate_of_a_symmetric_part_scores_zero_symmetry_aware_error():
    box = _box(np.array([0.4, 0.2, 0.1]))
    symmetries = _symmetries(box)
    half_turn = symmetries[1]
    truth = make_pose(None, np.array([0.1, 0.0, 2.0]))
    estimate = truth @ half_turn
    assert float(rotation_error_deg(estimate, truth)) == pytest.approx(180.0, abs=1e-6)
    assert symmetric_rotation_error_deg(estimate, truth, symmetries) == pytest.approx(0.0, abs=1e-4)
    samples = box.sample(300, np.random.default_rng(1))
    moved = lambda pose: samples @ pose[:3, :3].T + pose[:3, 3]  # noqa: E731
    assert add_s(moved(estimate), moved(truth)) < 0.02 < float(np.linalg.norm(moved(estimate) - moved(truth), axis=1).mean())
    # a turn that is no symmetry still counts
    tilted = truth @ make_pose(np.array([[1.0, 0, 0], [0, np.cos(0.2), -np.sin(0.2)], [0, np.sin(0.2), np.cos(0.2)]]))
    assert symmetric_rotation_error_deg(tilted, truth, symmetries) == pytest.approx(np.degrees(0.2), abs=1e-4)


def _cylinder(radius: float = 0.1, height: float = 0.3, segments: int = 72) -> Mesh:
    angles = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(segments)], axis=1)
    vertices = np.concatenate([ring, ring + [0.0, 0.0, height], [[0.0, 0.0, 0.0], [0.0, 0.0, height]]])
    faces = []
    for i in range(segments):
        j, n = (i + 1) % segments, segments
        faces += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return Mesh(vertices, np.array(faces))


def test_a_body_of_revolution_keeps_its_turns_about_its_axis():
    symmetries = _symmetries(_cylinder())
    about_axis = [s for s in symmetries if np.allclose(s[:3, :3] @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-6)]
    assert len(about_axis) >= 180  # the identity and every 2 degree turn
    truth = make_pose(None, np.array([0.0, 0.0, 1.5]))
    spun = truth @ make_pose(np.array([[np.cos(0.65), -np.sin(0.65), 0], [np.sin(0.65), np.cos(0.65), 0], [0, 0, 1.0]]))
    assert symmetric_rotation_error_deg(spun, truth, symmetries) <= 1.0 < float(rotation_error_deg(spun, truth))
