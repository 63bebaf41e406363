from __future__ import annotations

import numpy as np
import pytest

from artpose.errors import ObservationError
from artpose.observation import GroundTruth, Observation, ground_truth_path, load_observation


def make_obs(**over):
    rng = np.random.default_rng(0)
    kw = dict(points=rng.normal(size=(10, 3)), labels=np.arange(10) % 2, link_names=["base", "link_0"])
    kw.update(over)
    return Observation(**kw)


def test_round_trip(tmp_path):
    pose = np.eye(4)
    pose[:3, 3] = [0.1, 0.2, 0.3]
    obs = make_obs(init_root_pose=pose)
    obs.save(tmp_path / "a.npz")
    back = load_observation(tmp_path / "a.npz")
    np.testing.assert_allclose(back.points, obs.points, atol=1e-6)
    np.testing.assert_array_equal(back.labels, obs.labels)
    assert back.link_names == obs.link_names
    np.testing.assert_allclose(back.init_root_pose, pose)
    assert not list(tmp_path.glob(".*tmp")), "temporary files left behind"


def test_same_content_same_bytes(tmp_path):
    make_obs().save(tmp_path / "a.npz")
    make_obs().save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()


@pytest.mark.parametrize(
    "over, match",
    [
        (dict(points=np.zeros((0, 3)), labels=np.zeros(0, int)), "empty"),
        (dict(points=np.full((10, 3), np.nan)), "finite"),
        (dict(points=np.zeros((10, 2))), r"\(M, 3\)"),
        (dict(labels=np.arange(10) % 2 + 5), "indexing link_names"),
        (dict(labels=np.full(10, -1)), "indexing link_names"),
        (dict(labels=np.zeros(9, int)), "matching points"),
        (dict(labels=np.zeros(10)), "integers"),
        (dict(link_names=["a", "a"]), "unique"),
        (dict(init_root_pose=np.ones((4, 4))), "rigid"),
        (dict(init_root_pose=np.full((4, 4), np.nan)), "rigid"),
        (dict(points=np.array([["a", "b", "c"]] * 10)), "float"),
        (dict(init_root_pose=np.full((4, 4), "x")), "real numeric"),
        (dict(init_root_pose=np.eye(4).astype(str)), "real numeric"),
        (dict(init_root_pose=np.eye(4) + 0j), "real numeric"),
    ],
)
def test_bad_observations(over, match):
    with pytest.raises(ObservationError, match=match):
        make_obs(**over)


def test_bad_files(tmp_path):
    with pytest.raises(ObservationError, match="found nothing"):
        load_observation(tmp_path / "missing.npz")
    (tmp_path / "trunc.npz").write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(ObservationError, match="readable"):
        load_observation(tmp_path / "trunc.npz")
    np.savez(tmp_path / "nokeys.npz", labels=np.zeros(3, int))
    with pytest.raises(ObservationError, match="missing"):
        load_observation(tmp_path / "nokeys.npz")
    np.savez(tmp_path / "nonames.npz", points=np.zeros((3, 3)), labels=np.zeros(3, int))
    with pytest.raises(ObservationError, match=r"missing \['link_names'\]"):
        load_observation(tmp_path / "nonames.npz")
    np.savez(tmp_path / "names.npz", points=np.zeros((3, 3)), labels=np.zeros(3, int), link_names=np.zeros(2))
    with pytest.raises(ObservationError, match="strings"):
        load_observation(tmp_path / "names.npz")
    good = tmp_path / "good.npz"
    make_obs().save(good)
    data = good.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ObservationError):
        load_observation(tmp_path / "cut.npz")


def test_a_file_with_a_non_numeric_init_raises_the_observation_error(tmp_path):
    from artpose.observation import npz_bytes

    for name, init in (("text", np.full((4, 4), "x")), ("complex", np.eye(4) + 0j)):
        obs = make_obs()
        path = tmp_path / f"{name}.npz"
        path.write_bytes(npz_bytes({"points": obs.points, "labels": obs.labels,
                                    "link_names": np.array(obs.link_names), "init_root_pose": init}))
        with pytest.raises(ObservationError, match=f"{path}: init_root_pose: expected a real numeric"):
            load_observation(path)


def test_unknown_link_names():
    obs = make_obs(link_names=["base", "ghost"])
    with pytest.raises(ObservationError, match="ghost"):
        obs.check_against(["base", "link_0"])


def test_ground_truth_round_trip(tmp_path):
    gt = GroundTruth({"base": np.eye(4)}, {"joint_0": 0.5}, {"category": "oven"})
    path = ground_truth_path(tmp_path / "case.npz")
    assert path.name == "case.gt.json"
    gt.save(path)
    back = GroundTruth.load(path)
    np.testing.assert_allclose(back.camera_T_link["base"], np.eye(4))
    assert back.joints == {"joint_0": 0.5} and back.meta["category"] == "oven"


def test_an_observation_without_labels_loads_saves_and_says_what_needs_labels(tmp_path):
    np.savez(tmp_path / "points.npz", points=np.ones((3, 3)))
    obs = load_observation(tmp_path / "points.npz")
    assert obs.labels is None and obs.link_names == [] and not obs.has_labels
    obs.check_against(["base"])
    obs.save(tmp_path / "back.npz")
    with np.load(tmp_path / "back.npz") as data:
        assert sorted(data.files) == ["points"]
    with pytest.raises(ObservationError, match="needs labels"):
        obs.points_of_link("base")
    with pytest.raises(ObservationError, match="expected none without labels"):
        Observation(np.ones((3, 3)), None, ["base"])


def test_up_and_model_up_are_normalised_saved_and_loaded(tmp_path):
    obs = make_obs(up=[0.0, -2.0, 0.0], model_up=(1, 0, 1))
    np.testing.assert_allclose(obs.up, [0.0, -1.0, 0.0])
    np.testing.assert_allclose(obs.model_up, np.array([1.0, 0.0, 1.0]) / np.sqrt(2))
    obs.save(tmp_path / "up.npz")
    back = load_observation(tmp_path / "up.npz")
    np.testing.assert_allclose(back.up, obs.up)
    np.testing.assert_allclose(back.model_up, obs.model_up)
    make_obs().save(tmp_path / "none.npz")
    plain = load_observation(tmp_path / "none.npz")
    assert plain.up is None and plain.model_up is None
    # a copy made by dataclasses.replace keeps them, as downsampling and the protocols do
    from dataclasses import replace

    np.testing.assert_allclose(replace(obs, points=obs.points[:4], labels=obs.labels[:4]).up, obs.up)


@pytest.mark.parametrize("field, value, match", [
    ("up", [0.0, 0.0, 0.0], "up: expected a nonzero direction"),
    ("up", [0.0, 1.0], "up: expected a direction of three numbers X,Y,Z, got 2 numbers"),
    ("up", [0.0, np.nan, 1.0], "up: expected a direction of three finite numbers"),
    ("model_up", ["a", "b", "c"], "model_up: expected a direction of three real numbers"),
    ("model_up", np.eye(3), r"model_up: expected a direction of three numbers X,Y,Z, got shape \(3, 3\)"),
])
def test_bad_up_directions(field, value, match):
    with pytest.raises(ObservationError, match=match):
        make_obs(**{field: value})
