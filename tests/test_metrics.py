"""Metrics, statistics and protocols: known errors in, the same numbers out."""
from __future__ import annotations

import numpy as np
import pytest

from artpose.geometry import axis_angle_matrix, make_pose, rotation_error_deg
from artpose.observation import GroundTruth
from evaluation.metrics import (SUCCESS_THRESHOLDS, MetricsError, ModelReference, score_estimate, success_key,
                                wrap_angle)
from evaluation.protocols import Protocol, case_rng, parse_protocols
from evaluation.stats import Statistics, summarize_records


@pytest.fixture(scope="module")
def setup(quirks_model):
    model = quirks_model
    q = np.array([0.7, 0.004, 1.0])
    camera_T_base = make_pose(axis_angle_matrix(np.array([0.0, 0.6, 0.8]), 0.9), np.array([0.1, -0.2, 2.0]))
    truth = GroundTruth({n: camera_T_base @ T for n, T in model.forward_kinematics(q).items()}, model.joint_dict(q))
    return model, ModelReference(model), truth, q


def _moved_root(reference, truth, link, delta_part):
    est = dict(truth.camera_T_link)
    est[link] = truth.camera_T_link[link] @ delta_part
    return est


def test_perfect_estimate_has_zero_errors_and_succeeds(setup):
    model, ref, truth, q = setup
    metrics = score_estimate(ref, truth.camera_T_link, truth.joints, truth)
    assert [p.index for p in metrics.parts] == [0, 1, 3]  # part 2 is a helper link without geometry
    for p in metrics.parts:
        assert p.rot_err_deg < 1e-5 and p.trans_err_m < 1e-9 and p.add_m < 1e-9
    assert all(metrics.success.values())
    assert len(metrics.joints) == 3  # the helper part's joint still counts
    assert all(j.value < 1e-9 for j in metrics.joints)


def test_rotation_about_the_part_centre_gives_rotation_error_only(setup):
    model, ref, truth, q = setup
    centre = ref.centre[0]
    rot = make_pose(axis_angle_matrix(np.array([1.0, 0.0, 0.0]), np.radians(10.0)))
    delta = make_pose(None, centre) @ rot @ make_pose(None, -centre)
    metrics = score_estimate(ref, _moved_root(ref, truth, "base", delta), truth.joints, truth)
    root = metrics.parts[0]
    assert root.rot_err_deg == pytest.approx(10.0, abs=1e-6)
    assert root.trans_err_m == pytest.approx(0.0, abs=1e-9)
    assert root.add_m > 0.0
    assert not root.success[success_key(5.0, 0.05)]
    assert metrics.parts[1].rot_err_deg < 1e-5  # other parts untouched


def test_translation_error_in_metres_and_diagonal_fraction(setup):
    model, ref, truth, q = setup
    delta = make_pose(None, np.array([0.0, 0.03, 0.0]))
    metrics = score_estimate(ref, _moved_root(ref, truth, "link_0", delta), truth.joints, truth)
    part = metrics.parts[1]
    assert part.trans_err_m == pytest.approx(0.03, abs=1e-9)
    assert part.trans_err_frac == pytest.approx(0.03 / model.diagonal)
    assert part.add_m == pytest.approx(0.03, abs=1e-9)
    assert part.success[success_key(5.0, 0.05)] and not part.success[success_key(2.0, 0.02)]
    assert metrics.success[success_key(5.0, 0.05)] and not metrics.success[success_key(2.0, 0.02)]


def test_joint_errors_wrap_angles_and_use_metres_for_prismatic(setup):
    model, ref, truth, q = setup
    joints = dict(truth.joints)
    joints["joint_2"] = truth.joints["joint_2"] + 2 * np.pi - 0.1  # continuous: 0.1 rad away
    joints["joint_1"] = truth.joints["joint_1"] + 0.002
    metrics = score_estimate(ref, truth.camera_T_link, joints, truth)
    by_name = {j.name: j for j in metrics.joints}
    assert by_name["joint_2"].joint_err_deg == pytest.approx(np.degrees(0.1))
    assert by_name["joint_1"].joint_err_m == pytest.approx(0.002) and by_name["joint_1"].joint_err_deg is None
    assert by_name["joint_0"].joint_err_deg == pytest.approx(0.0)
    assert float(wrap_angle(np.pi + 0.5)) == pytest.approx(-np.pi + 0.5)


def test_missing_link_or_joint_raises(setup):
    model, ref, truth, q = setup
    est = {k: v for k, v in truth.camera_T_link.items() if k != "link_0"}
    with pytest.raises(MetricsError, match="link_0"):
        score_estimate(ref, est, truth.joints, truth)
    with pytest.raises(MetricsError, match="joint_1"):
        score_estimate(ref, truth.camera_T_link, {"joint_0": 0.0, "joint_2": 0.0}, truth)


@pytest.mark.parametrize("block", [np.diag([1.0, 1.0, -1.0]), 0.5 * np.eye(3)], ids=["mirrored", "scaled"])
def test_non_rigid_estimate_raises(setup, block):
    model, ref, truth, q = setup
    est = dict(truth.camera_T_link)
    est["base"] = truth.camera_T_link["base"].copy()
    est["base"][:3, :3] = block @ est["base"][:3, :3]
    with pytest.raises(MetricsError, match="rigid"):
        score_estimate(ref, est, truth.joints, truth)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), "open"])
def test_non_finite_joint_estimate_raises(setup, value):
    model, ref, truth, q = setup
    joints = {**truth.joints, "joint_0": value}
    with pytest.raises(MetricsError, match="joint_0"):
        score_estimate(ref, truth.camera_T_link, joints, truth)


def test_truth_with_root_only_is_completed_by_kinematics(setup):
    model, ref, truth, q = setup
    partial = GroundTruth({"base": truth.camera_T_link["base"]}, truth.joints)
    metrics = score_estimate(ref, truth.camera_T_link, truth.joints, partial)
    assert max(p.rot_err_deg for p in metrics.parts) < 1e-5
    assert max(p.trans_err_m for p in metrics.parts) < 1e-9


def test_statistics_of_known_values():
    st = Statistics.of([1.0, 2.0, 3.0, 4.0, None, float("nan")])
    assert st.n == 4 and st.mean == pytest.approx(2.5) and st.median == pytest.approx(2.5)
    assert st.min == 1.0 and st.max == 4.0 and st.p90 == pytest.approx(3.7)
    empty = Statistics.of([])
    assert empty.n == 0 and empty.to_json()["mean"] is None


def _rec(method, case, status="ok", rot=(1.0, 2.0), ok=True, category="oven"):
    parts = [{"index": i, "frame_link": f"l{i}", "rot_err_deg": r, "trans_err_m": 0.01, "trans_err_frac": 0.01,
              "add_m": 0.01, "success": {"success_5deg_5cm": ok}} for i, r in enumerate(rot)]
    return {"method": method, "protocol": "refine", "case": case, "category": category, "status": status,
            "time_s": 0.5 if status == "ok" else None, "parts": parts if status == "ok" else [],
            "joints": [{"index": 0, "joint_err_deg": 3.0}] if status == "ok" else [],
            "success": {"success_5deg_5cm": ok} if status == "ok" else {}}


def test_summary_counts_failures_against_success_and_keeps_part_columns():
    records = [_rec("a", "c1", rot=(1.0, 3.0)), _rec("a", "c2", rot=(3.0, 5.0), ok=False), _rec("a", "c3", status="failed")]
    cell = summarize_records(records)["refine"]["oven"]["a"]
    assert cell["n_cases"] == 3 and cell["n_failed"] == 1
    assert [p["index"] for p in cell["parts"]] == [0, 1]
    assert cell["parts"][0]["rot_err_deg"]["mean"] == pytest.approx(2.0)
    assert cell["parts"][1]["rot_err_deg"]["mean"] == pytest.approx(4.0)
    assert cell["success_rate"]["success_5deg_5cm"] == pytest.approx(1 / 3)
    assert cell["joints"][0]["unit"] == "deg"
    pooled = summarize_records(records)["refine"]["all"]["a"]
    assert [p["index"] for p in pooled["parts"]] == [0]


def test_a_cell_where_every_case_failed_has_zero_success_rates():
    cell = summarize_records([_rec("a", "c1", status="failed"), _rec("a", "c2", status="failed")])["refine"]["oven"]["a"]
    assert cell["success_rate"] == {**{success_key(a, t): 0.0 for a, t in SUCCESS_THRESHOLDS}, "success_5deg_5pct": 0.0}
    pooled = summarize_records([_rec("a", "c1", status="failed")])["refine"]["all"]["a"]
    assert pooled["success_rate"][success_key(5.0, 0.05)] == 0.0


def test_refine_perturbation_depends_on_seed_and_case_only():
    truth = make_pose(axis_angle_matrix(np.array([0.0, 0.0, 1.0]), 0.3), np.array([0.0, 0.0, 2.0]))
    proto = Protocol("refine", 30.0, 0.05, seed=7)
    a = proto.initial_root_pose("oven_000_v00", truth, 1.0)
    assert np.array_equal(a, Protocol("refine", 30.0, 0.05, seed=7).initial_root_pose("oven_000_v00", truth, 1.0))
    assert not np.allclose(a, proto.initial_root_pose("oven_000_v01", truth, 1.0))
    assert not np.allclose(a, Protocol("refine", 30.0, 0.05, seed=8).initial_root_pose("oven_000_v00", truth, 1.0))
    errs = [Protocol("refine", 30.0, 0.05, seed=s).initial_root_pose("c", truth, 2.0) for s in range(40)]
    rot = [float(rotation_error_deg(e, truth)) for e in errs]
    trans = [float(np.linalg.norm(e[:3, 3] - truth[:3, 3])) for e in errs]
    assert max(rot) <= 30.0 + 1e-9 and max(rot) > 15.0
    assert max(trans) <= 0.1 + 1e-12 and max(trans) > 0.05
    assert Protocol("global").initial_root_pose("c", truth, 1.0) is None
    assert case_rng(0, "x").random() == case_rng(0, "x").random()


def test_protocol_names_are_checked():
    from artpose.errors import ConfigError

    assert parse_protocols("both") == ["refine", "global"]
    with pytest.raises(ConfigError):
        parse_protocols("refine,sideways")
    with pytest.raises(ConfigError):
        Protocol("sideways")


def test_the_relative_success_threshold_follows_the_object_size(setup):
    """5 cm is a tenth of scissors and a twentieth of a dishwasher: 5 deg / 5 % of the diagonal is
    scored beside 5 deg / 5 cm, per part and per case."""
    model, ref, truth, q = setup
    for frac, relative in ((0.045, True), (0.055, False)):
        shift = frac * ref.diagonal_m
        metrics = score_estimate(ref, _moved_root(ref, truth, "link_0", make_pose(None, np.array([shift, 0.0, 0.0]))),
                                 truth.joints, truth)
        part = metrics.parts[1]
        assert part.success["success_5deg_5pct"] is relative
        assert part.success[success_key(5.0, 0.05)] is (shift <= 0.05)
        assert metrics.success["success_5deg_5pct"] is relative


def test_records_made_before_a_threshold_existed_give_it_no_rate():
    """Records made before success_5deg_5pct existed lack it; counted as failures they would show 0 %."""
    old = [_rec("a", "c1"), _rec("a", "c2")]  # only success_5deg_5cm, as such records hold
    new = [dict(r, success={**r["success"], "success_5deg_5pct": True}) for r in old]
    assert "success_5deg_5pct" not in summarize_records(old)["refine"]["oven"]["a"]["success_rate"]
    assert summarize_records(new)["refine"]["oven"]["a"]["success_rate"]["success_5deg_5pct"] == 1.0
    mixed = summarize_records([old[0], new[1]])["refine"]["oven"]["a"]["success_rate"]
    assert "success_5deg_5pct" not in mixed and mixed["success_5deg_5cm"] == 1.0
    from evaluation.report import format_table

    row = next(line for line in format_table(summarize_records(old), "refine").splitlines() if "| a |" in line)
    assert row.split("|")[6:8] == [" 100% ", " — "]


def test_global_up_gives_no_init_and_the_true_up_tilted_by_the_setting():
    from artpose.observation import Observation

    truth = make_pose(axis_angle_matrix(np.array([1.0, 0.0, 0.0]), 1.2), np.array([0.0, 0.0, 2.0]))
    true_up = truth[:3, :3] @ [0.0, 0.0, 1.0]
    observation = Observation(np.random.default_rng(0).normal(size=(20, 3)), np.zeros(20, int), ["base"])
    proto = Protocol("global-up", seed=3, up_tilt_deg=4.0)
    seen = proto.prepare("oven_000_v00", observation, truth, 1.0)
    assert seen.init_root_pose is None and seen.model_up is None and proto.needs_global_mode
    assert np.degrees(np.arccos(np.clip(seen.up @ true_up, -1, 1))) == pytest.approx(4.0, abs=1e-6)
    again = Protocol("global-up", seed=3, up_tilt_deg=4.0).prepare("oven_000_v00", observation, truth, 1.0)
    assert np.array_equal(seen.up, again.up)
    assert not np.allclose(seen.up, proto.prepare("oven_000_v01", observation, truth, 1.0).up)
    withheld = Protocol("global-up", labels="none").prepare("c", observation, truth, 1.0)
    assert withheld.labels is None and withheld.up is not None
    assert Protocol("global").prepare("c", observation, truth, 1.0).up is None
    assert "up_tilt_deg" in proto.to_json() and "up_tilt_deg" not in Protocol("global").to_json()
    assert parse_protocols("all") == ["refine", "global", "global-up"]
    assert parse_protocols("global,global-up") == ["global", "global-up"]
    from artpose.errors import ConfigError

    with pytest.raises(ConfigError, match="up_tilt_deg: expected a number of degrees in"):
        Protocol("global-up", up_tilt_deg=-1.0)
