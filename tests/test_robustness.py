"""Robustness curves (evaluation.robustness): each perturbation does what its axis says, at its
level, deterministically; method ablation specs parse; summaries, the target check and the PNGs."""
from __future__ import annotations

import numpy as np
import pytest

from artpose.errors import ConfigError
from artpose.geometry import rotation_error_deg
from artpose.registry import parse_method
from evaluation.perturbations import AXES, Perturbation, clean_render, perturb
from evaluation.robustness_curves import summarise, target_check, write_curves


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from artpose.render import sample_viewpoint
    from artpose.render import RaycastScene
    from artpose.shapes import make_instance
    from artpose.observation import GroundTruth
    from artpose.urdf import load_model

    model = load_model(make_instance("laptop", 0, tmp_path_factory.mktemp("m") / "laptop"))
    rng = np.random.default_rng(0)
    q = np.array([1.5])
    scene = RaycastScene(model, q)
    camera_T_base, _ = sample_viewpoint(rng, scene.centre_base, scene.diagonal)
    truth = GroundTruth({n: camera_T_base @ T for n, T in model.forward_kinematics(q).items()}, model.joint_dict(q),
                        {"camera_T_base": camera_T_base.tolist()})
    hi = clean_render(model, truth, 0, "case")
    return model, truth, hi


def _perturbed(setup, axis, level):
    model, truth, hi = setup
    return perturb(model, hi, truth, Perturbation(axis, level), 0, "case", model.diagonal)


def test_clean_render_holds_thousands_of_points_on_two_parts(setup):
    model, truth, hi = setup
    assert len(hi.points) > 4096
    assert len(np.unique(hi.labels)) >= 2
    clean = _perturbed(setup, "depth_noise", 0.0)
    assert len(clean.points) == 2048 and clean.init_root_pose is not None


def test_each_axis_changes_what_it_says(setup):
    model, truth, hi = setup
    clean = _perturbed(setup, "depth_noise", 0.0)
    again = _perturbed(setup, "depth_noise", 0.0)
    np.testing.assert_array_equal(clean.points, again.points)  # deterministic
    for axis in ("outliers", "random_flips", "boundary_flips"):
        np.testing.assert_array_equal(_perturbed(setup, axis, 0.0).points, clean.points)
    noisy = _perturbed(setup, "depth_noise", 0.01)
    ratio = np.linalg.norm(noisy.points, axis=1) / np.linalg.norm(clean.points, axis=1)
    assert np.std((ratio - 1) * clean.points[:, 2]) == pytest.approx(0.01 * model.diagonal, rel=0.15)
    for level in (0.1, 0.3):
        flipped = _perturbed(setup, "random_flips", level)
        np.testing.assert_array_equal(flipped.points, clean.points)
        assert np.mean(flipped.labels != clean.labels) == pytest.approx(level, abs=0.002)
    boundary = _perturbed(setup, "boundary_flips", 0.1)
    changed = boundary.labels != clean.labels
    assert 0.05 < changed.mean() <= 0.1 + 1 / 2048
    # the flipped points are those nearest to another part: closer to it than the unflipped ones
    from scipy.spatial import cKDTree

    part_of = np.array([model.part_of_link[n] for n in clean.link_names])[clean.labels]
    d = np.array([cKDTree(clean.points[part_of != p]).query(x)[0] for x, p in zip(clean.points, part_of)])
    assert d[changed].max() <= np.quantile(d[~changed], 0.2)
    outliers = _perturbed(setup, "outliers", 0.25)
    assert len(outliers.points) == 2048
    far = cKDTree(hi.points).query(outliers.points)[0] > 0.02 * model.diagonal
    assert 0.15 < far.mean() <= 0.25 + 1 / 2048
    occluded = _perturbed(setup, "occlusion", 0.4)
    assert len(occluded.points) == pytest.approx(0.6 * 2048, abs=2)
    assert len(_perturbed(setup, "points", 64).points) == 64
    assert len(_perturbed(setup, "points", 10**6).points) == len(hi.points)
    camera_T_root = truth.camera_T_link[model.root_link]
    for angle in (0.0, 45.0, 90.0):
        init = _perturbed(setup, "init_error", angle).init_root_pose
        assert rotation_error_deg(init, camera_T_root) == pytest.approx(angle, abs=1e-6)
        assert np.linalg.norm(init[:3, 3] - camera_T_root[:3, 3]) == pytest.approx(0.025 * model.diagonal)
    combined = _perturbed(setup, "combined", 1.0)
    assert len(combined.points) == 2048


def test_parse_method_and_bad_axes():
    assert parse_method("icp+gtsam") == ("icp+gtsam", {})
    assert parse_method("icp+gtsam[kernel_scale=1e9;robust_kernel=none;max_outer=3;x=true;y=abc]") == (
        "icp+gtsam", {"kernel_scale": 1e9, "robust_kernel": None, "max_outer": 3, "x": True, "y": "abc"})
    with pytest.raises(ConfigError):
        parse_method("icp+gtsam[kernel_scale]")
    with pytest.raises(ConfigError, match="expected one of"):
        Perturbation("weather", 0.1)
    assert set(AXES) >= {"depth_noise", "outliers", "boundary_flips", "random_flips", "occlusion", "points", "init_error"}


def _record(method, axis, level, case, success, status="ok"):
    return {"method": method, "axis": axis, "level": level, "case": case, "status": status, "n_points": 2048,
            "part_success_5deg_5cm": success, "part_success_5deg_5pct": success, "rot_err_deg": 1.0 - success,
            "trans_err_m": 0.01}


def test_summary_target_and_plots(tmp_path):
    records = [_record("m", "depth_noise", 0.0, c, 1.0) for c in "ab"]
    records += [_record("m", "combined", 1.0, "a", 1.0), _record("m", "combined", 1.0, "b", 0.5)]
    records += [_record("m", "outliers", 0.5, "a", 0.0, status="failed")]
    rows = {(r["axis"], r["level"]): r for r in summarise(records)}
    assert rows[("combined", 0.0)]["part_success_5deg_5cm"] == 1.0  # the clean records stand at level 0
    assert rows[("combined", 1.0)]["part_success_5deg_5cm"] == 0.75
    assert rows[("outliers", 0.5)]["failed"] == 1 and np.isnan(rows[("outliers", 0.5)]["rot_err_deg"])
    check = target_check(summarise(records), method="m")
    assert check["ratio"] == 0.75 and not check["met"]
    assert target_check(summarise(records), method="m", keep=0.7)["met"]
    written = write_curves(records, tmp_path)
    assert (tmp_path / "curves.csv").read_text().startswith("method,axis,level")
    assert written["combined"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # no depth-noise levels were run: the clean records serve the other axes only
    assert "depth_noise" not in written and not any(r["axis"] == "depth_noise" for r in summarise(records))
    # strict JSON: the failed point's mean error is null, not NaN
    import json

    summary = json.loads((tmp_path / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    failed = [r for r in summary["rows"] if r["axis"] == "outliers" and r["level"] == 0.5]
    assert failed[0]["rot_err_deg"] is None


def test_a_robustness_run_resumes_only_under_the_same_settings(tmp_path_factory, tmp_path):
    from _eval_helpers import tiny_split
    from artpose.errors import ConfigError
    from evaluation.robustness import run_robustness

    split = tiny_split(tmp_path_factory)
    run = dict(axes=["outliers"], per_category=1, categories=["oven"])
    first = run_robustness(split, ["icp"], tmp_path / "run", **run)
    assert first and all(r["seed"] == 0 for r in first)
    with pytest.raises(ConfigError, match="seed"):
        run_robustness(split, ["icp"], tmp_path / "run", seed=1, **run)
    again = run_robustness(split, ["icp"], tmp_path / "run", seed=1, fresh=True, **run)
    assert all(r["seed"] == 1 for r in again)


def test_robust_weighting_keeps_icp_gtsam_on_20pct_outliers_and_10pct_flips(tmp_path_factory, tmp_path):
    """The robustness target (``target_check``) in small: on the tiny split (one oven and one dishwasher view) icp+gtsam
    keeps at least 90 % of its clean part success at 20 % outliers + 10 % random label flips,
    and the same method with its robust parts switched off (no Geman-McClure scale, no
    relabelling, no ICP kernel) does not: the robust weighting does it, not luck."""
    from _eval_helpers import tiny_split
    from evaluation.robustness import run_robustness

    split = tiny_split(tmp_path_factory)
    plain = "icp+gtsam[kernel_scale=1e9;relabel_margin=0;robust_kernel=none]"
    records = run_robustness(split, ["icp+gtsam", plain], tmp_path / "run", axes=["combined"], per_category=1)
    rows = summarise(records)
    robust, ablated = target_check(rows, "icp+gtsam"), target_check(rows, plain)
    assert robust["cases"] == 2 and robust["clean"] >= 0.75
    assert robust["met"], robust
    assert ablated["perturbed"] < robust["perturbed"] - 0.25, ablated


def test_the_extremes_table_has_the_clean_level_and_the_hardest_level_of_every_axis():
    from evaluation.robustness_curves import format_extremes, format_tables

    def row(axis, level, success):
        return {"method": "m", "axis": axis, "level": level, "cases": 2, "failed": 0, "part_success_5deg_5cm": success}

    rows = [row("outliers", 0.0, 1.0), row("outliers", 0.5, 0.25), row("points", 64, 0.5), row("points", 2048, 1.0)]
    table = format_extremes(rows)
    assert table.splitlines()[0] == "| method | clean | outliers 0.5 | points 64 |"
    assert table.splitlines()[2] == "| m | 1.00 | 0.25 | 0.50 |"
    assert format_tables(rows).index(table) < format_tables(rows).index("### outliers")
