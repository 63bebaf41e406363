"""artpose.pipeline.Estimator and the registered method combos: root registrar + child solver ->
every link's pose and every joint state, refine and global mode, parts without points."""
from __future__ import annotations

import numpy as np
import pytest

import artpose
from artpose.errors import ConfigError, RegistrationError
from artpose.geometry import matrix_to_rotvec, rotation_error_deg
from artpose.kinematics import EnergySolver, GtsamJointSolver
from artpose.pipeline import Estimate, Estimator, estimate_files
from artpose.registration import RegistrationResult
from artpose.registry import get_method, list_methods, method_spec
from kinematics_helpers import synthetic_observation

Q = np.array([0.9, 0.005, 1.2])


class KeepInit:
    """Stand-in local registrar: returns the init (counts its calls)."""

    name = "keep-init"
    needs_init = True

    def __init__(self):
        self.calls = 0

    def register(self, source, target, init=None):
        self.calls += 1
        return RegistrationResult(init, True, 0, 0.0, 0.0, 1.0, 0.0)


class FixedPose(KeepInit):
    """Stand-in global registrar: answers a fixed pose without any init."""

    name = "fixed"
    needs_init = False

    def __init__(self, pose):
        super().__init__()
        self.pose = pose

    def register(self, source, target, init=None):
        self.calls += 1
        return RegistrationResult(self.pose, True, 1, 0.0, 0.0, 1.0, 0.0)


@pytest.mark.parametrize("solver", [GtsamJointSolver(), EnergySolver()], ids=["gtsam", "energy"])
def test_estimator_gives_every_link_and_joint(quirks_model, solver):
    obs, truth = synthetic_observation(quirks_model, Q, seed=1, init_error=(np.radians(2), 0.005))
    registrar = KeepInit()
    result = Estimator(registrar, solver, "stand-in").estimate(quirks_model, obs)
    assert isinstance(result, Estimate) and registrar.calls == 1
    assert set(result.camera_T_link) == set(quirks_model.link_names)
    assert set(result.joints) == set(quirks_model.joint_names)
    assert result.time_s > 0 and result.unobserved_parts == []
    # fixed links follow their part; the door is where the truth says, up to the root's error
    door_err = rotation_error_deg(result.camera_T_link["link_0"], truth.camera_T_link["link_0"])
    assert door_err < rotation_error_deg(obs.init_root_pose, truth.camera_T_link["base"]) + 1.5
    base_T_link2 = np.linalg.inv(result.camera_T_link["base"]) @ result.camera_T_link["link_2"]
    np.testing.assert_allclose(base_T_link2, quirks_model.forward_kinematics()["link_2"], atol=1e-9)
    back = Estimate.from_json(result.to_json())
    assert back.joints == pytest.approx(result.joints) and back.unobserved_parts == result.unobserved_parts


def test_local_method_without_init_names_the_global_ones(quirks_model):
    obs, _ = synthetic_observation(quirks_model, Q, seed=1)
    obs.init_root_pose = None
    with pytest.raises(RegistrationError, match="fpfh-ransac\\+icp"):
        Estimator(KeepInit(), GtsamJointSolver(), "icp+gtsam").estimate(quirks_model, obs)


def test_global_registrar_runs_without_init(quirks_model):
    obs, truth = synthetic_observation(quirks_model, Q, seed=3)
    obs.init_root_pose = None
    root = truth.camera_T_link[quirks_model.root_link]
    registrar = FixedPose(root)
    result = Estimator(registrar, GtsamJointSolver(), "global").estimate(quirks_model, obs)
    assert registrar.calls == 1
    assert rotation_error_deg(result.camera_T_link["link_0"], truth.camera_T_link["link_0"]) < 1.0


def test_unseen_root_keeps_the_init_and_the_children_fix_it(quirks_model):
    obs, truth = synthetic_observation(quirks_model, Q, seed=2, drop_parts=(0,), init_error=(np.radians(8), 0.02))
    registrar = KeepInit()
    result = Estimator(registrar, GtsamJointSolver(), "x").estimate(quirks_model, obs)
    assert registrar.calls == 0  # too few root points to register
    assert result.unobserved_parts == ["base"]
    assert result.extras["root"].startswith("kept the init")
    # the door is seen (a plate: spun in its plane only its outline holds it); the root only up to
    # a turn about the hinge, which the door state absorbs: the root's error about any other axis is
    # small, while about the hinge it may be large
    assert rotation_error_deg(result.camera_T_link["link_0"], truth.camera_T_link["link_0"]) < 3.0
    hinge = quirks_model.movable_joints[0]
    hinge_axis = (truth.camera_T_link[hinge.parent] @ hinge.parent_T_joint)[:3, :3] @ hinge.axis
    error = matrix_to_rotvec(result.camera_T_link["base"][:3, :3] @ truth.camera_T_link["base"][:3, :3].T)
    assert np.degrees(np.linalg.norm(error - np.dot(error, hinge_axis) * hinge_axis)) < 1.5


def test_method_combos_are_registered():
    names = {s.name for s in list_methods()}
    for root in ("icp", "icp-p2p", "kiss-icp", "greedy", "fpfh-ransac+icp"):
        assert {root, f"{root}+gtsam", f"{root}+energy"} <= names
    assert method_spec("fpfh-ransac+icp").global_mode and not method_spec("icp+energy").global_mode
    assert "(= icp+gtsam)" in method_spec("icp").description


def test_estimate_with_a_registered_method(quirks_model):
    obs, truth = synthetic_observation(quirks_model, Q, seed=1, init_error=(np.radians(15), 0.03))
    result = artpose.estimate(quirks_model, obs, method="icp+gtsam")
    assert result.method == "icp+gtsam"
    assert rotation_error_deg(result.camera_T_link["base"], truth.camera_T_link["base"]) < 1.5
    assert abs(np.degrees(result.joints["joint_0"] - Q[0])) < 1.5
    # options go to the child solver or the registrar by name
    estimator = get_method("icp+gtsam", max_outer=2)
    assert estimator.child_solver.max_outer == 2 and estimator.name == "icp+gtsam"


def test_estimate_files_checks_its_outputs(quirks_dir, tmp_path):
    with pytest.raises(ConfigError, match="one of them"):
        estimate_files(quirks_dir, [tmp_path / "a.npz"], output=tmp_path / "o.json", output_dir=tmp_path)
    with pytest.raises(ConfigError, match="--output-dir"):
        estimate_files(quirks_dir, [tmp_path / "a.npz", tmp_path / "b.npz"], output=tmp_path / "o.json")
    with pytest.raises(ConfigError, match="distinct"):
        estimate_files(quirks_dir, [tmp_path / "x" / "a.npz", tmp_path / "y" / "a.npz"], output_dir=tmp_path)


def test_global_mode_with_an_unseen_root_registers_the_whole_object(quirks_model):
    obs, truth = synthetic_observation(quirks_model, Q, seed=3, drop_parts=(0,))
    obs.init_root_pose = None
    registrar = FixedPose(truth.camera_T_link[quirks_model.root_link])
    seen = {}

    def register(source, target, init=None):
        seen.update(source=len(source), target=len(target), init=init)
        return FixedPose.register(registrar, source, target, init)

    registrar.register = register
    result = Estimator(registrar, GtsamJointSolver(), "global").estimate(quirks_model, obs)
    assert seen == {"source": 1024, "target": len(obs.points), "init": None}
    assert result.extras["root"].startswith("registered the whole object")
    assert result.unobserved_parts == ["base"]


def test_estimator_gives_the_root_samples_normals_to_a_registrar_that_takes_them(quirks_model):
    class TakesNormals(KeepInit):
        uses_source_normals = True

        def register(self, source, target, init=None, source_normals=None):
            self.got = (source, source_normals)
            return super().register(source, target, init)

    obs, _ = synthetic_observation(quirks_model, Q, seed=1, init_error=(np.radians(2), 0.005))
    registrar, plain = TakesNormals(), KeepInit()
    Estimator(registrar, EnergySolver(), "stand-in", root_points=64).estimate(quirks_model, obs)
    Estimator(plain, EnergySolver(), "plain", root_points=64).estimate(quirks_model, obs)  # takes no normals: still works
    source, normals = registrar.got
    points, expected = quirks_model.root_part.mesh.sample_with_normals(64, np.random.default_rng(0))
    assert np.array_equal(source, points) and np.array_equal(normals, expected)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0) and plain.calls == 1


class Broken:
    """A method whose estimate breaks the contract in one way (``fault``)."""

    name = "broken"

    def __init__(self, fault):
        self.fault = fault

    def estimate(self, model, observation):
        poses = {link: np.eye(4) for link in model.link_names}
        joints = {name: 0.0 for name in model.joint_names}
        if self.fault == "unknown link":
            poses["not_" + model.link_names[0]] = poses.pop(model.link_names[0])
        elif self.fault == "ragged pose":
            poses[model.link_names[0]] = [[1.0, 0.0], [0.0]]
        elif self.fault == "extra link":
            poses["made_up"] = np.eye(4)
        elif self.fault == "no joints":
            joints = {}
        elif self.fault == "nan pose":
            poses[model.link_names[-1]] = np.full((4, 4), np.nan)
        elif self.fault == "scaled pose":
            poses[model.link_names[0]] = np.diag([2.0, 2.0, 2.0, 1.0])
        elif self.fault == "nan joint":
            joints[model.joint_names[0]] = float("nan")
        elif self.fault == "text joint":
            joints[model.joint_names[0]] = "0.1"
        return Estimate(self.name, poses, joints)


@pytest.mark.parametrize("fault,message", [
    ("unknown link", r"expected camera_T_link for exactly the model's \d+ names; missing \['base'\], unknown \['not_base'\]"),
    ("extra link", r"expected camera_T_link for exactly the model's \d+ names; missing \[\], unknown \['made_up'\]"),
    ("no joints", r"expected joints for exactly the model's \d+ names; missing \['joint_0'"),
    ("nan pose", "to be a finite rigid 4x4 transform"),
    ("ragged pose", r"expected camera_T_link\['base'\] to be a finite rigid 4x4 transform"),
    ("scaled pose", r"expected camera_T_link\['base'\] to be a finite rigid 4x4 transform"),
    ("nan joint", "expected a finite number as the state of joint 'joint_0', got nan"),
    ("text joint", "expected a finite number as the state of joint 'joint_0', got '0.1'"),
])
def test_a_result_that_breaks_the_estimate_contract_is_refused_before_it_is_written(quirks_model, quirks_dir, tmp_path,
                                                                                    monkeypatch, fault, message):
    """estimate() and `artpose estimate` refuse such results (no OUT.json with NaN, made-up links, no joints)."""
    from artpose.errors import EstimateError

    obs, _ = synthetic_observation(quirks_model, Q, seed=1)
    with pytest.raises(EstimateError, match=message):
        artpose.estimate(quirks_model, obs, method=Broken(fault))
    import artpose.registry as registry

    registry.list_methods()  # plugins in first, so the copy below holds them
    monkeypatch.setattr(registry, "_METHODS", dict(registry._METHODS))
    from artpose.registry import register_method

    register_method("unit-test-broken", lambda: Broken(fault), "breaks the contract (tests)")
    obs.save(tmp_path / "obs.npz")
    with pytest.raises(EstimateError, match="unit-test-broken: expected"):
        estimate_files(quirks_dir, [tmp_path / "obs.npz"], method="unit-test-broken", output=tmp_path / "out.json")
    assert not (tmp_path / "out.json").exists()


@pytest.mark.parametrize("pose", [np.full((4, 4), np.nan), np.diag([1.5, 1.5, 1.5, 1.0])], ids=["nan", "scaled"])
def test_a_registrar_that_returns_no_rigid_pose_is_named(quirks_model, pose):
    """A NaN or scaled root pose is refused, naming the registrar, before it reaches the child solver."""

    class Bad(KeepInit):
        name = "bad-root"

        def register(self, source, target, init=None):
            return RegistrationResult(pose, True, 0, 0.0, 0.0, 1.0, 0.0)

    obs, _ = synthetic_observation(quirks_model, Q, seed=1, init_error=(np.radians(2), 0.005))
    with pytest.raises(RegistrationError, match="root registrar 'bad-root' returned a pose that is not a finite rigid"):
        Estimator(Bad(), EnergySolver(), "bad+energy").estimate(quirks_model, obs)
