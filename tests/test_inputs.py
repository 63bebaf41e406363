"""Observation inputs (artpose.inputs): point cloud files, depth images with intrinsics, masks and
label images, label and init files, arrays and Open3D clouds give the same Observation, and so the
same estimate, as the equivalent .npz; each input's faults raise an ObservationError saying what was
expected. The scene: a procedural laptop ray cast by artpose.render into a small depth image."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import artpose
from _input_helpers import o3d_cloud, write_cloud, write_png
from artpose.errors import ConfigError, ObservationError
from artpose.geometry import make_pose
from artpose.inputs import Intrinsics, as_observation, parse_intrinsics, read_input
from artpose.observation import Observation, load_observation

METHOD = "icp+gtsam"


class Scene:
    """One rendered view: the model, its depth image (metres, float32), label image, the
    renderer's points and labels, the intrinsics that back-project its pixels, and an init."""

    def __init__(self, folder: Path):
        from artpose.render import Camera, RaycastScene, sample_viewpoint
        from artpose.shapes import make_instance
        from artpose.urdf import load_model

        self.model_dir = make_instance("laptop", 0, folder / "laptop")
        self.model = load_model(self.model_dir)
        q = np.array([np.mean(j.range) for j in self.model.movable_joints])
        raycast = RaycastScene(self.model, q)
        camera_T_base, _ = sample_viewpoint(np.random.default_rng(3), raycast.centre_base, raycast.diagonal)
        self.camera = Camera(width=96, height=72, fx=90.0, fy=90.0, cx=48.0, cy=36.0)
        hits = raycast.cast(camera_T_base, self.camera)
        self.depth = hits.depth_image(self.camera)
        label_image = np.zeros(self.depth.size, dtype=np.uint8)
        label_image[hits.pixel_index] = hits.link_index
        self.label_image = label_image.reshape(self.depth.shape)
        self.points, self.labels = hits.points_camera, hits.link_index
        # the renderer's pixel (u, v) looks through (u + 0.5, v + 0.5): the principal point half a pixel less
        c = self.camera
        self.intrinsics = f"{c.fx},{c.fy},{c.cx - 0.5},{c.cy - 0.5}"
        root = self.model.root_part.frame_link
        turn = make_pose(np.array([[np.cos(0.15), -np.sin(0.15), 0], [np.sin(0.15), np.cos(0.15), 0], [0, 0, 1]]))
        self.truth_root = camera_T_base @ raycast.base_T_link[root]
        self.init = self.truth_root @ turn @ make_pose(None, [0.01, -0.005, 0.0])


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Scene:
    return Scene(tmp_path_factory.mktemp("scene"))


@pytest.fixture(scope="module")
def reference(scene, tmp_path_factory):
    """The renderer's points (float32, as an .npz keeps them) as an .npz with labels and init, and
    its estimate."""
    path = tmp_path_factory.mktemp("ref") / "view.npz"
    Observation(scene.points.astype(np.float32), scene.labels, scene.model.link_names, scene.init).save(path)
    return path, artpose.estimate(scene.model, path, method=METHOD)


def _same_estimate(a, b, atol: float = 1e-12) -> None:
    """Equal poses and joint states (by default within 1e-12: several threads may reorder sums)."""
    assert set(a.camera_T_link) == set(b.camera_T_link)
    for link in a.camera_T_link:
        np.testing.assert_allclose(a.camera_T_link[link], b.camera_T_link[link], rtol=0, atol=atol, err_msg=link)
    np.testing.assert_allclose([a.joints[k] for k in sorted(a.joints)], [b.joints[k] for k in sorted(b.joints)],
                               rtol=0, atol=atol)


def _pose_gap(a, b) -> tuple[float, float]:
    """Largest rotation (degrees) and translation (metres) gap over the links of two estimates."""
    rotation, translation = 0.0, 0.0
    for link, pose in a.camera_T_link.items():
        other = b.camera_T_link[link]
        cos = (np.trace(pose[:3, :3].T @ other[:3, :3]) - 1) / 2
        rotation = max(rotation, float(np.degrees(np.arccos(np.clip(cos, -1, 1)))))
        translation = max(translation, float(np.linalg.norm(pose[:3, 3] - other[:3, 3])))
    return rotation, translation


# ---------------------------------------------------------------- the same points, the same estimate
@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_point_cloud_files_estimate_as_the_npz(suffix, scene, reference, tmp_path):
    npz, expected = reference
    points = load_observation(npz).points
    cloud, labels, init = write_cloud(tmp_path / f"view{suffix}", points), tmp_path / "labels.npy", tmp_path / "init.npy"
    np.save(labels, scene.labels)
    np.save(init, scene.init)
    observation = read_input(cloud, scene.model.link_names, labels=labels, init=init)
    assert np.array_equal(observation.points, points) and np.array_equal(observation.labels, scene.labels)
    _same_estimate(artpose.estimate(scene.model, cloud, labels=labels, init=init, method=METHOD), expected)


@pytest.mark.parametrize("suffix", [".xyz", ".pts"])
def test_text_point_clouds_estimate_as_the_npz_within_their_digits(suffix, scene, reference, tmp_path):
    npz, expected = reference
    cloud = write_cloud(tmp_path / f"view{suffix}", load_observation(npz).points)
    observation = read_input(cloud, scene.model.link_names, labels=scene.labels)
    np.testing.assert_allclose(observation.points, load_observation(npz).points, rtol=0, atol=1e-9)
    _same_estimate(artpose.estimate(scene.model, cloud, labels=scene.labels, init=scene.init, method=METHOD),
                   expected, atol=1e-6)


def test_arrays_and_open3d_clouds_estimate_as_the_npz(scene, reference):
    import open3d as o3d

    npz, expected = reference
    points = load_observation(npz).points
    tensor = o3d.t.geometry.PointCloud(o3d.core.Tensor(points.astype(np.float32)))
    for given in (points, points.tolist(), o3d_cloud(points), tensor):
        observation = as_observation(given, scene.model.link_names, labels=scene.labels, init=scene.init)
        assert np.array_equal(observation.points, points) and observation.points.dtype == np.float64
        result = artpose.estimate(scene.model, given, labels=scene.labels, init=scene.init, method=METHOD)
        _same_estimate(result, expected)
    # an Observation keeps its own labels and init unless others are given
    observation = load_observation(npz)
    _same_estimate(artpose.estimate(scene.model, observation, method=METHOD), expected)
    moved = Observation(observation.points, observation.labels, observation.link_names, np.eye(4))
    _same_estimate(artpose.estimate(scene.model, moved, init=scene.init, method=METHOD), expected)


def test_depth_npy_back_projects_to_the_renderer_points(scene, reference, tmp_path):
    depth, label_image = tmp_path / "depth.npy", write_png(tmp_path / "labels.png", scene.label_image)
    np.save(depth, scene.depth)
    observation = read_input(depth, scene.model.link_names, intrinsics=scene.intrinsics, labels=label_image,
                             init=scene.init)
    np.testing.assert_allclose(observation.points, scene.points, rtol=0, atol=1e-6)  # float32 depth and rays
    assert np.array_equal(observation.labels, scene.labels)
    npz, expected = reference
    _same_estimate(artpose.estimate(scene.model, depth, labels=label_image, init=scene.init, method=METHOD,
                                    intrinsics=scene.intrinsics), expected, atol=1e-6)
    # the same points handed over as an array give the same estimate
    _same_estimate(artpose.estimate(scene.model, observation, method=METHOD),
                   artpose.estimate(scene.model, observation.points, labels=observation.labels,
                                    init=scene.init, method=METHOD))


def test_depth_png_in_millimetres_round_trips_within_the_quantisation(scene, reference, tmp_path):
    depth = write_png(tmp_path / "depth.png", np.round(scene.depth * 1000).astype(np.uint16))
    mask = write_png(tmp_path / "mask.png", (scene.depth > 0).astype(np.uint8) * 255)
    init = tmp_path / "init.json"
    init.write_text(json.dumps({"init_root_pose": scene.init.tolist()}))
    labels = tmp_path / "labels.npy"
    np.save(labels, scene.label_image.astype(np.int64))
    observation = read_input(depth, scene.model.link_names, intrinsics=scene.intrinsics, mask=mask, labels=labels,
                             init=init)
    assert np.array_equal(observation.labels, scene.labels)
    assert np.abs(observation.points[:, 2] - scene.points[:, 2]).max() <= 0.0005 + 1e-6  # half a millimetre
    result = artpose.estimate(scene.model, depth, labels=labels, init=init, method=METHOD,
                              intrinsics=scene.intrinsics, mask=mask)
    rotation, translation = _pose_gap(result, reference[1])
    assert rotation < 0.2 and translation < 0.001, (rotation, translation)


def test_a_mask_keeps_only_its_pixels_in_row_major_order(scene, tmp_path):
    depth = tmp_path / "depth.npy"
    np.save(depth, scene.depth)
    mask = np.zeros(scene.depth.shape, dtype=bool)
    mask[:, : scene.depth.shape[1] // 2] = True
    labels = scene.label_image
    observation = read_input(depth, scene.model.link_names, intrinsics=scene.intrinsics, mask=mask, labels=labels)
    keep = (scene.depth > 0) & mask
    assert len(observation.points) == keep.sum() > 0
    np.testing.assert_allclose(observation.points[:, 2], scene.depth[keep], rtol=0, atol=0)
    assert np.array_equal(observation.labels, labels[keep])


def test_npz_labels_and_init_override(scene, reference, tmp_path):
    npz, expected = reference
    observation = read_input(npz, scene.model.link_names)
    assert observation.init_root_pose is not None
    init = tmp_path / "init.json"
    init.write_text(json.dumps(np.eye(4).tolist()))
    changed = read_input(npz, scene.model.link_names, init=init, labels=np.zeros(len(scene.labels), int))
    assert np.array_equal(changed.init_root_pose, np.eye(4)) and not changed.labels.any()
    assert changed.link_names == scene.model.link_names


# ---------------------------------------------------------------- intrinsics
def test_intrinsics_forms(tmp_path):
    assert parse_intrinsics("500,510,320.5,240") == Intrinsics(500.0, 510.0, 320.5, 240.0)
    assert parse_intrinsics([500, 510, 320, 240]) == Intrinsics(500.0, 510.0, 320.0, 240.0)
    path = tmp_path / "camera.json"
    path.write_text(json.dumps({"fx": 500, "fy": 510, "cx": 320, "cy": 240, "width": 640, "height": 480}))
    assert parse_intrinsics(path) == Intrinsics(500.0, 510.0, 320.0, 240.0, 640, 480)
    path.write_text(json.dumps({"K": [[500, 0, 320], [0, 510, 240], [0, 0, 1]]}))
    assert parse_intrinsics(str(path)) == Intrinsics(500.0, 510.0, 320.0, 240.0)
    path.write_text(json.dumps({"K": [500, 0, 320, 0, 510, 240, 0, 0, 1]}))  # row-major, as ROS writes it
    assert parse_intrinsics(path) == Intrinsics(500.0, 510.0, 320.0, 240.0)
    import open3d as o3d  # Open3D's own JSON: intrinsic_matrix column-major

    o3d.io.write_pinhole_camera_intrinsic(str(path), o3d.camera.PinholeCameraIntrinsic(640, 480, 500, 510, 320, 240))
    assert parse_intrinsics(path) == Intrinsics(500.0, 510.0, 320.0, 240.0, 640, 480)


@pytest.mark.parametrize("value, expected", [
    ("500,510,320", "fx,fy,cx,cy"),
    ("-500,510,320,240", "positive fx"),
    ("500,0,320,240", "positive fx"),
    ("500,510,-3,240", "non-negative cx"),
    ("500,nan,320,240", "finite numbers"),
    ("500,abc,320,240", "expected a number"),
    ({"fx": 500}, "expected intrinsics keys"),
    ({"K": [[500, 1, 320], [0, 510, 240], [0, 0, 1]]}, "pinhole camera matrix"),
    ({"K": [1, 2]}, "3x3 camera matrix"),
    ({"fx": 5, "fy": 5, "cx": 1, "cy": 1, "width": 6.5}, "integer width"),
])
def test_bad_intrinsics(value, expected):
    with pytest.raises(ObservationError, match="expected") as info:
        parse_intrinsics(value)
    assert expected in str(info.value)


# ---------------------------------------------------------------- faults of each form
DEPTH_MM = np.full((8, 10), 1000, dtype=np.uint16)
GOOD = "100,100,5,4"


def _faults(tmp: Path) -> dict:
    """name -> (read_input keyword arguments, text the message must hold)"""
    points = np.random.default_rng(0).normal(size=(64, 3)) * 0.1 + [0, 0, 1]
    nan_points = points.copy()
    nan_points[3] = np.nan
    depth = write_png(tmp / "depth.png", DEPTH_MM)
    zeros_labels = tmp / "zeros.npy"
    np.save(zeros_labels, np.zeros(64, int))
    bent = np.eye(4)
    bent[:3, :3] *= 1.5
    np.save(tmp / "bent.npy", bent)
    (tmp / "three.json").write_text(json.dumps(np.eye(3).tolist()))
    (tmp / "empty.ply").write_bytes(b"")
    (tmp / "header.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                                    "property float z\nend_header\n")
    np.save(tmp / "short.npy", np.zeros(10, int))
    np.save(tmp / "mm.npy", DEPTH_MM.astype(np.float64))
    return {
        "ply without points": (dict(path=tmp / "header.ply", labels=zeros_labels), "at least one point"),
        "empty ply file": (dict(path=tmp / "empty.ply", labels=zeros_labels), "empty file"),
        "missing ply": (dict(path=tmp / "missing.ply"), "expected a point cloud file, found nothing"),
        "ply with NaN": (dict(path=write_cloud(tmp / "nan.ply", nan_points), labels=zeros_labels), "finite coordinates"),
        "labels of another length": (dict(path=write_cloud(tmp / "cloud.ply", points), labels=tmp / "short.npy"),
                                     "expected 64 labels"),
        "label out of range": (dict(path=write_cloud(tmp / "cloud.ply", points), labels=np.full(64, 7)), "values in [0, "),
        "init not rigid": (dict(path=write_cloud(tmp / "cloud.ply", points), labels=zeros_labels, init=tmp / "bent.npy"),
                           "rigid 4x4"),
        "init 3x3": (dict(path=write_cloud(tmp / "cloud.ply", points), labels=zeros_labels, init=tmp / "three.json"),
                     "rigid 4x4"),
        "depth all zeros": (dict(path=write_png(tmp / "zeros.png", np.zeros((8, 10), np.uint16)), intrinsics=GOOD,
                                 labels=np.zeros((8, 10), int)), "valid depth"),
        "mask of another size": (dict(path=depth, intrinsics=GOOD, mask=write_png(tmp / "mask.png", np.ones((8, 9), np.uint8))),
                                 "mask of the depth image's size 8x10"),
        "label image of another size": (dict(path=depth, intrinsics=GOOD, labels=np.zeros((7, 10), int)),
                                        "label image of the depth image's size 8x10"),
        "missing intrinsics": (dict(path=depth, labels=np.zeros((8, 10), int)), "--intrinsics"),
        "negative intrinsics": (dict(path=depth, intrinsics="-100,100,5,4"), "positive fx"),
        "intrinsics of another image size": (dict(path=depth, intrinsics={"fx": 9, "fy": 9, "cx": 5, "cy": 4,
                                                                          "width": 640}), "width of 640"),
        "depth npy in millimetres": (dict(path=tmp / "mm.npy", intrinsics=GOOD), "--depth-scale"),
        "depth png in metres": (dict(path=write_png(tmp / "m.png", np.ones((8, 10), np.uint16)), intrinsics=GOOD),
                                "--depth-scale"),
        "depth png of 8 bits": (dict(path=write_png(tmp / "d8.png", np.ones((8, 10), np.uint8)), intrinsics=GOOD),
                                "16-bit depth PNG"),
        "depth png in colour": (dict(path=write_png(tmp / "rgb.png", np.ones((8, 10, 3), np.uint8)), intrinsics=GOOD),
                                "single-channel depth image"),
        "intrinsics with a cloud": (dict(path=write_cloud(tmp / "cloud.ply", points), labels=zeros_labels, intrinsics=GOOD),
                                    "only with a depth image"),
        "unknown suffix": (dict(path=tmp / "scan.txt"), "a point cloud file (.ply"),
    }


FAULT_NAMES = [
    "ply without points", "empty ply file", "missing ply", "ply with NaN",
    "labels of another length", "label out of range", "init not rigid", "init 3x3", "depth all zeros",
    "mask of another size", "label image of another size", "missing intrinsics", "negative intrinsics",
    "intrinsics of another image size", "depth npy in millimetres", "depth png in metres", "depth png of 8 bits",
    "depth png in colour", "intrinsics with a cloud", "unknown suffix"]


@pytest.fixture(scope="module")
def faults(tmp_path_factory):
    made = _faults(tmp_path_factory.mktemp("faults"))
    assert sorted(made) == sorted(FAULT_NAMES)
    return made


@pytest.mark.parametrize("name", FAULT_NAMES)
def test_each_fault_is_an_observation_error_saying_what_was_expected(name, faults):
    kwargs, expected = faults[name]
    kwargs = dict(kwargs)
    path = kwargs.pop("path")
    with pytest.raises(ObservationError, match="expected") as info:
        read_input(path, ["base", "link_0"], **kwargs)
    assert expected in str(info.value)


def test_depth_scale_fixes_a_wrong_unit_and_must_be_positive(tmp_path):
    depth = tmp_path / "mm.npy"
    np.save(depth, DEPTH_MM.astype(np.float64))
    observation = read_input(depth, ["base"], intrinsics=GOOD, depth_scale=0.001, labels=np.zeros((8, 10), int))
    assert np.allclose(observation.points[:, 2], 1.0) and len(observation.points) == 80
    with pytest.raises(ConfigError, match="positive number of metres"):
        read_input(depth, ["base"], intrinsics=GOOD, depth_scale=-1.0)


def test_python_forms_without_labels_are_assigned_and_bad_points_are_refused(scene):
    unlabelled = artpose.estimate(scene.model, scene.points, init=scene.init, method=METHOD)
    assert len(unlabelled.point_links) == len(scene.points)
    assert set(unlabelled.point_links) - {None} <= set(scene.model.link_names)
    assert "point_links" in unlabelled.to_json()
    with pytest.raises(ObservationError, match="shape"):
        artpose.estimate(scene.model, scene.points[:, :2], labels=scene.labels, method=METHOD)
    with pytest.raises(ObservationError, match="at least one point"):
        artpose.estimate(scene.model, o3d_cloud(np.zeros((0, 3))), labels=np.zeros(0, int), method=METHOD)
    import open3d as o3d

    with pytest.raises(ObservationError, match="no positions"):
        artpose.estimate(scene.model, o3d.t.geometry.PointCloud(), labels=np.zeros(0, int), method=METHOD)


def test_a_cloud_file_without_labels_is_an_unlabelled_observation_and_gets_point_links(scene, tmp_path):
    from typer.testing import CliRunner

    from artpose.cli import app

    cloud = write_cloud(tmp_path / "cloud.ply", scene.points)
    observation = read_input(cloud, scene.model.link_names)
    assert observation.labels is None and not observation.has_labels
    np.save(tmp_path / "init.npy", scene.init)
    out = tmp_path / "out.json"
    result = CliRunner().invoke(app, ["estimate", str(scene.model_dir), str(cloud), "--init", str(tmp_path / "init.npy"),
                                      "-m", METHOD, "--output", str(out)])
    assert result.exit_code == 0, result.output
    assert len(json.loads(out.read_text())["point_links"]) == len(scene.points)


def test_up_and_model_up_reach_the_observation_and_leave_other_methods_unchanged(scene, reference, tmp_path):
    """``up`` / ``model_up`` given as strings or arrays replace the file's own, survive a label
    override, and a method without a gravity-aware mode estimates exactly as without them."""
    npz, expected = reference
    observation = read_input(npz, scene.model.link_names, up="0,-2,0", model_up=[0, 0, 1])
    np.testing.assert_allclose(observation.up, [0.0, -1.0, 0.0])
    np.testing.assert_allclose(observation.model_up, [0.0, 0.0, 1.0])
    observation.save(tmp_path / "up.npz")
    relabelled = read_input(tmp_path / "up.npz", scene.model.link_names, labels=scene.labels)
    np.testing.assert_allclose(relabelled.up, [0.0, -1.0, 0.0])
    _same_estimate(artpose.estimate(scene.model, npz, up=(0.0, -1.0, 0.0), model_up="0,0,1", method=METHOD), expected)
