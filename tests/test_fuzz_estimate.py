"""Fuzzing ``artpose.estimate``: on hostile observations (bad shapes, dtypes, NaN/inf, empty clouds,
odd labels and link names, non-rigid or NaN inits) and on valid but weird ones (a few points, one
label, duplicated points, huge or tiny coordinates, shuffled link names), of the quirks fixture, a
procedural laptop and small random models, it raises nothing but ArtposeError, and every estimate
it returns has a finite rigid pose for every link and joint states within their limits. A valid
observation with an init must be estimated; without one, the (refining) methods must say so.

ARTPOSE_FUZZ_EXAMPLES sets the budget (small by default; e.g. ``ARTPOSE_FUZZ_EXAMPLES=400
pytest tests/test_fuzz_estimate.py`` for the longer on-demand run).
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import artpose
from artpose.errors import ArtposeError, RegistrationError
from artpose.geometry import is_rigid, make_pose, random_rotation, transform_points
from artpose.observation import Observation, npz_bytes
from artpose.urdf import load_model

EXAMPLES = max(1, int(os.environ.get("ARTPOSE_FUZZ_EXAMPLES", "60")) // 3)
METHODS = ("icp+gtsam", "icp+energy", "kiss-icp+gtsam")
BOX_OBJ = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n" \
          "f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n"
_MODELS: dict[str, object] = {}


# ---------------------------------------------------------------- models
def _random_model_urdf(draw) -> str:
    """A chain or small tree of 2-4 box links: random joint types, axes, limits (lower may equal
    upper), origins and mesh scales (from millimetres to metres)."""
    n = draw(st.integers(2, 4))
    scale = draw(st.sampled_from([0.01, 0.1, 1.0, 3.0]))
    links = []
    for i in range(n):
        s = [scale * draw(st.sampled_from([0.2, 1.0, 2.0])) for _ in range(3)]
        links.append(f'<link name="l{i}"><visual><geometry><mesh filename="box.obj" scale="{s[0]} {s[1]} {s[2]}"/>'
                     f'</geometry></visual></link>')
    joints = []
    for i in range(1, n):
        parent = draw(st.integers(0, i - 1))
        kind = draw(st.sampled_from(["revolute", "prismatic", "continuous", "fixed"]))
        axis = draw(st.sampled_from(["0 0 1", "1 0 0", "0 1 0", "1 1 0", "0.3 -0.2 0.9"]))
        lower = draw(st.sampled_from([-1.0, 0.0, 0.5]))
        upper = lower + draw(st.sampled_from([0.0, 0.2, 1.5]))
        xyz = " ".join(str(scale * draw(st.sampled_from([0.0, 1.0, -0.5]))) for _ in range(3))
        joints.append(f'<joint name="j{i}" type="{kind}"><parent link="l{parent}"/><child link="l{i}"/>'
                      f'<origin xyz="{xyz}" rpy="0 0 {draw(st.sampled_from([0.0, 1.0]))}"/><axis xyz="{axis}"/>'
                      f'<limit lower="{lower}" upper="{upper}"/></joint>')
    return f'<?xml version="1.0"?><robot name="fuzz">{"".join(links)}{"".join(joints)}</robot>'


@st.composite
def models(draw, quirks_dir: Path):
    kind = draw(st.sampled_from(["quirks", "laptop", "random"]))
    if kind == "quirks":
        key = "quirks"
        if key not in _MODELS:
            _MODELS[key] = load_model(quirks_dir)
        return _MODELS[key]
    if kind == "laptop":
        if "laptop" not in _MODELS:
            from artpose.shapes import make_instance

            _MODELS["laptop"] = load_model(make_instance("laptop", 0, Path(tempfile.mkdtemp()) / "laptop"))
        return _MODELS["laptop"]
    text = _random_model_urdf(draw)
    if text not in _MODELS:
        folder = Path(tempfile.mkdtemp())
        (folder / "box.obj").write_text(BOX_OBJ)
        (folder / "mobility.urdf").write_text(text)
        try:
            _MODELS[text] = load_model(folder)
        except ArtposeError as exc:  # a drawn model the reader refuses is fine, but must say why
            _MODELS[text] = exc
    return _MODELS[text]


# ---------------------------------------------------------------- observations
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


@st.composite
def hostile_arrays(draw, names: list[str]) -> dict:
    """Arrays that break the contract one or several ways at once."""
    m = draw(st.integers(0, 40))
    shape = draw(st.sampled_from([(m, 3), (m, 3), (m, 2), (m,), (m, 3, 1), (3, m)]))
    points = np.array(draw(st.lists(FLOATS, min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))).reshape(shape)
    with np.errstate(invalid="ignore", over="ignore"):
        points = points.astype(draw(st.sampled_from([np.float64, np.float32, np.complex128, np.int64, np.float16])))
    labels = np.array(draw(st.lists(st.integers(-3, len(names) + 2), min_size=0, max_size=45)))
    if draw(st.booleans()):
        labels = labels.astype(draw(st.sampled_from([np.float64, np.int8, np.uint8, bool])))
    link_names = draw(st.sampled_from([names, names[::-1], names + ["ghost"], names[:1] * 2, [], ["a", "b", "c"]]))
    init = draw(st.sampled_from([None, "nan", "scaled", "shape", "mirror", "ok"]))
    return {"points": points, "labels": labels, "link_names": link_names, "init": init}


def _init(kind, rng, centre) -> np.ndarray | None:
    if kind is None:
        return None
    pose = make_pose(random_rotation(rng, np.pi), centre)
    if kind == "nan":
        pose[1, 2] = np.nan
    elif kind == "scaled":
        pose[:3, :3] *= 1.01
    elif kind == "shape":
        pose = pose[:3]
    elif kind == "mirror":
        pose[:3, 0] *= -1
    return pose


@st.composite
def weird_valid_arrays(draw, model) -> dict:
    """Contract-abiding but odd: few points, one label, duplicates, huge or tiny coordinates,
    shuffled or partial link names, inits from near the truth to far off."""
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    n = draw(st.sampled_from([1, 2, 3, 7, 30, 300]))
    q = model.sample_configuration(rng)
    base_points, part_index = model.sample_surface(n, seed=int(rng.integers(1 << 30)), q=q)
    offset = draw(st.sampled_from([0.0, 1.0, 1e3, 1e6, -1e6]))
    camera_T_base = make_pose(random_rotation(rng, np.pi), [0.0, 0.0, 2.0 * model.diagonal + offset])
    points = transform_points(camera_T_base, base_points)
    trick = draw(st.sampled_from(["none", "duplicate", "one point", "noise", "tiny"]))
    if trick == "duplicate":
        points = np.repeat(points[:1], len(points), axis=0)
    elif trick == "one point":
        points[:] = points.mean(0)
    elif trick == "noise":
        points = points + rng.normal(0.0, 0.2 * model.diagonal, points.shape)
    elif trick == "tiny":
        points = points * 1e-6
    names = list(model.link_names)
    order = draw(st.sampled_from(["model", "shuffled", "frames only"]))
    frame_names = [p.frame_link for p in model.parts]
    link_names = {"model": names, "shuffled": list(rng.permutation(names)), "frames only": frame_names}[order]
    label_kind = draw(st.sampled_from(["true", "one", "random"]))
    true_links = [model.parts[p].frame_link for p in part_index]
    if label_kind == "true":
        labels = np.array([link_names.index(t) for t in true_links])
    elif label_kind == "one":
        labels = np.full(n, draw(st.integers(0, len(link_names) - 1)))
    else:
        labels = rng.integers(0, len(link_names), n)
    truth = camera_T_base @ model.forward_kinematics(q)[model.root_link]
    init_kind = draw(st.sampled_from(["truth", "near", "far", "none"]))
    init = {"truth": truth, "near": truth @ make_pose(random_rotation(rng, 0.3), rng.normal(0, 0.02, 3)),
            "far": make_pose(random_rotation(rng, np.pi), truth[:3, 3] + rng.normal(0, model.diagonal, 3)),
            "none": None}[init_kind]
    return {"points": points, "labels": labels, "link_names": link_names, "init": init}


def _check_estimate(model, result) -> None:
    assert set(result.camera_T_link) == set(model.link_names)
    for name, pose in result.camera_T_link.items():
        assert is_rigid(np.asarray(pose), tol=1e-6), f"{name}: not a finite rigid pose\n{pose}"
    assert set(result.joints) == set(model.joint_names)
    for joint in model.movable_joints:
        value = result.joints[joint.name]
        assert np.isfinite(value), f"{joint.name}: {value}"
        if joint.type.value in ("revolute", "prismatic"):
            lo, hi = joint.range
            assert lo - 1e-6 <= value <= hi + 1e-6, f"{joint.name}={value} outside [{lo}, {hi}]"


def _estimate(model, arrays, method, as_file: bool, tmp: Path):
    """``artpose.estimate`` of the arrays, given as an OBS.npz file or as an Observation."""
    init = arrays["init"]
    if as_file:
        data = {"points": arrays["points"], "labels": arrays["labels"],
                "link_names": np.array(arrays["link_names"], dtype=str)}
        if init is not None:
            data["init_root_pose"] = init
        path = tmp / "obs.npz"
        path.write_bytes(npz_bytes(data))
        observation = path
    else:
        observation = Observation(arrays["points"], arrays["labels"], arrays["link_names"], init)
    return artpose.estimate(model, observation, method=method)


def _estimate_or_artpose_error(model, arrays, method, as_file: bool, tmp: Path) -> None:
    try:
        result = _estimate(model, arrays, method, as_file, tmp)
    except ArtposeError as exc:
        assert str(exc), "an ArtposeError must say what was expected"
        event(f"raised {type(exc).__name__}")
        return
    event("estimated")
    _check_estimate(model, result)


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                       HealthCheck.too_slow])
@given(data=st.data())
def test_hostile_observations_raise_only_artpose_errors(quirks_dir, tmp_path, data):
    model = data.draw(models(quirks_dir))
    if isinstance(model, ArtposeError):
        return
    arrays = data.draw(hostile_arrays(list(model.link_names)))
    rng = np.random.default_rng(0)
    arrays["init"] = _init(arrays["init"], rng, [0.0, 0.0, 1.0])
    _estimate_or_artpose_error(model, arrays, data.draw(st.sampled_from(METHODS)), data.draw(st.booleans()), tmp_path)


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                       HealthCheck.too_slow])
@given(data=st.data())
def test_weird_valid_observations_give_rigid_poses_within_limits(quirks_dir, tmp_path, data):
    model = data.draw(models(quirks_dir))
    if isinstance(model, ArtposeError):
        assert "expected" in str(model)
        return
    arrays = data.draw(weird_valid_arrays(model))
    method, as_file = data.draw(st.sampled_from(METHODS)), data.draw(st.booleans())
    # the observation is valid, so the one thing allowed to stop an estimate is the missing init every
    # method here (all refine a root pose) needs; with an init, however weird the points, labels or
    # init, the method must return an estimate (the unmutated code does on every draw)
    if arrays["init"] is None:
        with pytest.raises(RegistrationError, match="init_root_pose"):
            _estimate(model, arrays, method, as_file, tmp_path)
        event("refused: no init")
        return
    try:
        result = _estimate(model, arrays, method, as_file, tmp_path)
    except ArtposeError as exc:
        raise AssertionError(f"{method} refused a valid observation with an init: {type(exc).__name__}: {exc}") from exc
    event("estimated")
    _check_estimate(model, result)


def test_the_checks_can_fail(quirks_model):
    """The estimate checks above reject a non-rigid pose and a joint beyond its limit."""
    from artpose.pipeline import Estimate

    good = {n: np.eye(4) for n in quirks_model.link_names}
    joints = {n: 0.0 for n in quirks_model.joint_names}
    limited = next(j for j in quirks_model.movable_joints if j.type.value in ("revolute", "prismatic"))
    _check_estimate(quirks_model, Estimate("x", good, {**joints, limited.name: limited.range[0]}))
    with pytest.raises(AssertionError):
        _check_estimate(quirks_model, Estimate("x", {**good, quirks_model.root_link: np.diag([1.0, 1.0, 2.0, 1.0])}, joints))
    with pytest.raises(AssertionError):
        _check_estimate(quirks_model, Estimate("x", good, {**joints, limited.name: limited.range[1] + 0.1}))
