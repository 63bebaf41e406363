"""Speed machinery: the many-part cabinet, the stacked factor of every part, the one-joint scan
poses, the stage timer, the slope fit and the profile's section of the benchmarks page."""
from __future__ import annotations

import json
from functools import partial

import gtsam
import numpy as np
import pytest

from artpose.errors import ConfigError
from artpose.geometry import make_pose, rotvec_to_matrix


@pytest.fixture(scope="module")
def cabinet(tmp_path_factory):
    from artpose.shapes import make_instance
    from artpose.urdf import load_model

    return load_model(make_instance("cabinet", 3, tmp_path_factory.mktemp("cabinet") / "c", parts=7))


def test_cabinet_has_the_asked_parts_and_stays_out_of_the_builtin_categories(cabinet):
    from artpose.shapes import CATEGORIES, EXTRA_CATEGORIES, build_spec

    assert "cabinet" not in CATEGORIES and "cabinet" in EXTRA_CATEGORIES
    assert len(cabinet.parts) == 7 and cabinet.num_joints == 6
    assert {j.type.value for j in cabinet.movable_joints} <= {"revolute", "prismatic"}
    assert 0.5 < cabinet.diagonal < 3.0  # real-sized: metres
    assert len(build_spec("cabinet", 0, parts=15).children) == 14
    with pytest.raises(ConfigError, match="parts"):
        build_spec("cabinet", 0, parts=1)


def _blocks(tree, rng):
    blocks = []
    for p in range(tree.num_parts):
        x, y, n = rng.normal(size=(6, 3)), rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
        blocks.append((p, x, n / np.linalg.norm(n, axis=1, keepdims=True), y, rng.uniform(0.5, 2.0, 6)))
    return blocks


def test_stacked_factor_is_every_part_residual_and_linearizes_to_numerical_jacobians(cabinet):
    from artpose.kinematics.gtsam_factors import StackedParts, part_residual, parts_error
    from artpose.kinematics.tree import KinematicTree

    tree = KinematicTree(cabinet)
    rng = np.random.default_rng(1)
    blocks = _blocks(tree, rng)
    stacked = StackedParts.of(tree, blocks)
    camera_T_root = make_pose(rotvec_to_matrix(np.array([0.2, -0.4, 0.1])), np.array([0.1, 0.2, 3.0]))
    q = np.array([0.3 * (j + 1) if joint.is_angular else 0.05 * j for j, joint in enumerate(cabinet.movable_joints)])
    values = gtsam.Values()
    values.insert(0, gtsam.Pose3(camera_T_root))
    for j, state in enumerate(q):
        values.insert(1 + j, float(state))
    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(stacked.part)),
                                [0] + [1 + j for j in stacked.joints], partial(parts_error, tree, stacked))
    per_part = np.concatenate([part_residual(tree, p, camera_T_root, q, x, n, y, s, True) for p, x, n, y, s in blocks])
    np.testing.assert_allclose(factor.unwhitenedError(values), per_part, atol=1e-12)
    a, _ = factor.linearize(values).jacobian()
    eps, numerical = 1e-6, []
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        plus, minus = (values.atPose3(0).retract(s * d).matrix() for s in (1, -1))
        numerical.append((parts_error(tree, stacked, None, _values(plus, q), None)
                          - parts_error(tree, stacked, None, _values(minus, q), None)) / (2 * eps))
    for j in stacked.joints:
        dq = np.zeros_like(q)
        dq[j] = eps
        numerical.append((parts_error(tree, stacked, None, _values(camera_T_root, q + dq), None)
                          - parts_error(tree, stacked, None, _values(camera_T_root, q - dq), None)) / (2 * eps))
    np.testing.assert_allclose(a, np.stack(numerical, axis=1), atol=1e-5)


def _values(camera_T_root, q):
    values = gtsam.Values()
    values.insert(0, gtsam.Pose3(camera_T_root))
    for j, state in enumerate(q):
        values.insert(1 + j, float(state))
    return values


def test_moved_poses_equal_forward_kinematics_of_each_state(cabinet):
    from artpose.kinematics.tree import kinematic_tree

    tree = kinematic_tree(cabinet)
    assert kinematic_tree(cabinet) is tree
    camera_T_root = make_pose(rotvec_to_matrix(np.array([0.0, 0.5, 0.2])), np.array([0.0, 0.1, 2.5]))
    q = np.array([0.1 * (j + 1) for j in range(cabinet.num_joints)])
    part, states = 2, np.linspace(-0.2, 0.6, 5)
    parts = list(range(len(cabinet.parts)))
    moved = tree.moved_poses(camera_T_root, q, part, states, parts)
    j = tree.part_joint[part].joint_index
    for k, state in enumerate(states):
        qk = q.copy()
        qk[j] = state
        base_T = cabinet.forward_kinematics(qk)
        expected = np.stack([camera_T_root @ base_T[p.frame_link] for p in cabinet.parts])
        np.testing.assert_allclose(moved[k], expected, atol=1e-12)


def test_stage_timer_charges_exclusive_time_and_restores_the_functions():
    import artpose.geometry as geometry
    from evaluation.stage_timer import StageTimer

    original = geometry.chamfer_distance
    stages = (("artpose.geometry", "chamfer_distance", "chamfer"), ("artpose.geometry", "directed_distances", "nn"),
              ("artpose.no_such_module", "f", "skipped"))
    points = np.random.default_rng(0).normal(size=(3000, 3))
    with StageTimer(stages) as timer:
        for _ in range(3):
            geometry.chamfer_distance(points, points + 0.01)
    assert geometry.chamfer_distance is original
    assert timer.calls == {"chamfer": 3, "nn": 6}
    assert timer.seconds["nn"] > 0 and timer.seconds["chamfer"] >= 0 and "skipped" not in timer.seconds


def test_fit_slope_reads_linear_and_quadratic_growth():
    from evaluation.speed import fit_slope

    sizes = [1000, 2000, 4000, 8000]
    linear = fit_slope(sizes, [2.0 + 0.01 * s for s in sizes])
    assert linear["ms_per_unit"] == pytest.approx(0.01) and linear["intercept_ms"] == pytest.approx(2.0)
    assert fit_slope(sizes, [1e-6 * s * s for s in sizes])["loglog_slope"] == pytest.approx(2.0)


PROFILE = {
    "date": "2026-12-25", "cpu": "Test CPU", "python": "3.11.7", "timer": "time.thread_time, one warm process",
    "objects": {"parts": [6, 10], "points": 4096, "cases": 8},
    "profile": {"icp+gtsam": {"median_ms": 30.0, "mean_ms": 31.0, "p90_ms": 40.0, "best_median_ms": 28.0,
                              "stages_ms": {"joint solve: association": 12.5, "other": 1.0}}},
    "scaling": {"points": {"sizes": [1024, 2048], "parts": 10, "median_ms": {"icp+gtsam": [20.0, 30.0]},
                           "fit": {"icp+gtsam": {"loglog_slope": 0.58, "ms_per_unit": 0.0098, "intercept_ms": 10.0}}},
                "parts": {"sizes": [2, 4], "points": 4096, "median_ms": {"icp+gtsam": [10.0, 20.0]},
                          "fit": {"icp+gtsam": {"loglog_slope": 1.0, "ms_per_unit": 5.0, "intercept_ms": 0.0}}}},
    "hostile": {"perturbation": "combined", "points": 2048, "hostile_points": 2048,
                "icp+gtsam": {"clean_ms": 20.0, "hostile_ms": 22.0, "ratio": 1.1}},
}


def test_profile_section_holds_the_stages_scaling_plot_and_hostile_ratio(tmp_path):
    from evaluation.benchmarks_page import profile_tables

    lines = "\n".join(profile_tables(PROFILE))
    assert "| joint solve: association | 12.5 |" in lines and "| **whole estimate, median** | **30.0** |" in lines
    assert "| **whole estimate, median of each case's least** | **28.0** |" in lines
    assert "| icp+gtsam | 20.0 | 30.0 | 0.58 | 9.80 |" in lines  # ms per 1k points
    assert "| icp+gtsam | 10.0 | 20.0 | 1.00 | 5.00 |" in lines
    assert "| icp+gtsam | 20.0 | 22.0 | 1.10 |" in lines
    from evaluation.plots import plot_speed_scaling

    assert plot_speed_scaling(PROFILE["scaling"], tmp_path / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / "bad.json").write_text(json.dumps({"profile": {}}))
    from evaluation.benchmarks_page import _profile_section

    with pytest.raises(Exception, match="expected a speed profile JSON"):
        _profile_section(tmp_path / "bad.json", tmp_path, tmp_path)


def test_cli_profile_writes_the_figures_of_a_tiny_run(tmp_path):
    from typer.testing import CliRunner

    from artpose.cli import app

    out = tmp_path / "profile.json"
    result = CliRunner().invoke(app, ["profile", "--out", str(out), "--work-dir", str(tmp_path / "objects"),
                                      "--methods", "icp+gtsam", "--rounds", "1", "--profile-parts", "3",
                                      "--points", "256,512", "--parts", "2,3"])
    assert result.exit_code == 0, (result.output, result.exception)
    doc = json.loads(out.read_text())
    row = doc["profile"]["icp+gtsam"]
    assert 0 < row["best_median_ms"] and row["median_ms"] > 0 and row["estimates"] == 4  # one 3-part cabinet, four views, one round
    assert sum(row["stages_ms"].values()) == pytest.approx(row["mean_ms"])
    assert row["stages_ms"]["joint solve: association"] > 0 and "root registration" in row["stages_ms"]
    assert doc["scaling"]["points"]["sizes"] == [256, 512] and len(doc["scaling"]["parts"]["median_ms"]["icp+gtsam"]) == 2
    assert doc["hostile"]["icp+gtsam"]["ratio"] > 0
    assert "icp+gtsam: median" in result.output
