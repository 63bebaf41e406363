"""Ray-cast observations: geometry of the hits, labels, self-occlusion, noise, seeds, viewpoints."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from artpose.errors import ConfigError, ObservationError
from artpose.geometry import invert_pose, make_pose, transform_points
from artpose.model import ArticulatedObject, Joint, JointType, Link, Mesh
from artpose.render import Camera, RaycastScene, RenderNoise, look_at, render, sample_viewpoint

BASE_HALF = 0.5
CHILD_HALF = 0.15


def _box(half: float) -> Mesh:
    box = trimesh.creation.box(extents=[2 * half] * 3)
    return Mesh(np.asarray(box.vertices, dtype=float), np.asarray(box.faces, dtype=np.int64))


@pytest.fixture(scope="module")
def two_boxes() -> ArticulatedObject:
    """A 1 m base box and a 0.3 m child box 1 m along +x on a revolute joint about z (through the
    base centre), plus a helper link without geometry."""
    joint = Joint("hinge", JointType.REVOLUTE, "base", "child", make_pose(None, [0.0, 0.0, 0.0]),
                  np.array([0.0, 0.0, 1.0]), -np.pi, np.pi)
    helper = Joint("fix", JointType.FIXED, "base", "helper", np.eye(4), np.array([1.0, 0.0, 0.0]))
    child_mesh = _box(CHILD_HALF).transformed(make_pose(None, [1.0, 0.0, 0.0]))
    links = [Link("base", _box(BASE_HALF)), Link("child", child_mesh), Link("helper")]
    return ArticulatedObject("two_boxes", links, [joint, helper])


def _box_residual(points_link: np.ndarray, half: float, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Distance of points from the surface of an axis-aligned cube (points outside or on it)."""
    return np.abs(np.abs(points_link - np.asarray(centre)).max(axis=1) - half)


def test_points_lie_on_the_posed_surface_of_their_link(two_boxes):
    q = np.array([0.7])
    camera_T_base = look_at([2.5, -3.0, 1.5], [0.3, 0.0, 0.0])
    rendered = render(two_boxes, q, camera_T_base, rng=0)
    obs, gt = rendered.observation, rendered.ground_truth
    assert obs.link_names == two_boxes.link_names
    names = np.array(obs.link_names)[obs.labels]
    assert set(names) == {"base", "child"}
    for link, half, centre in (("base", BASE_HALF, (0, 0, 0)), ("child", CHILD_HALF, (1.0, 0, 0))):
        points_link = transform_points(invert_pose(gt.camera_T_link[link]), obs.points[names == link])
        assert _box_residual(points_link, half, centre).max() < 1e-4
        assert gt.meta["visible_points"][link] == int(np.sum(names == link))
    assert gt.joints == {"hinge": pytest.approx(0.7)}
    assert set(gt.camera_T_link) == set(two_boxes.link_names)
    # every point is in front of the camera
    assert obs.points[:, 2].min() > 0


def test_self_occlusion_hides_the_part_behind(two_boxes):
    q = np.zeros(1)
    scene = RaycastScene(two_boxes, q)
    hidden = render(two_boxes, q, look_at([-3.0, 0.0, 0.0], [0.0, 0.0, 0.0]), scene=scene, rng=0)
    seen = render(two_boxes, q, look_at([3.0, 0.0, 0.0], [0.0, 0.0, 0.0]), scene=scene, rng=0)
    assert hidden.ground_truth.meta["visible_pixels"]["child"] == 0
    assert seen.ground_truth.meta["visible_pixels"]["child"] > 100
    # from behind the child the base face at x = -0.5 is hidden: only x = +0.5 is seen
    base_seen = seen.observation.points_of_link("base")
    base_in_base = transform_points(invert_pose(seen.ground_truth.camera_T_link["base"]), base_seen)
    assert base_in_base[:, 0].min() > BASE_HALF - 1e-4


def test_window_cast_equals_full_image_cast(two_boxes, monkeypatch):
    scene = RaycastScene(two_boxes, np.array([1.2]))
    camera = Camera()
    camera_T_base = look_at([1.0, -2.5, 2.0], [0.4, 0.0, 0.0])
    windowed = scene.cast(camera_T_base, camera)
    monkeypatch.setattr(RaycastScene, "pixel_window", lambda self, T, cam: (0, cam.width, 0, cam.height))
    full = scene.cast(camera_T_base, camera)
    assert len(windowed.pixel_index) > 1000
    np.testing.assert_array_equal(windowed.pixel_index, full.pixel_index)
    np.testing.assert_array_equal(windowed.link_index, full.link_index)
    np.testing.assert_allclose(windowed.points_camera, full.points_camera, atol=1e-6)
    depth = windowed.depth_image(camera)
    assert depth.shape == (240, 320) and np.count_nonzero(depth) == len(windowed.pixel_index)
    # a pixel's point projects back onto that pixel
    v, u = np.divmod(windowed.pixel_index, camera.width)
    p = windowed.points_camera
    np.testing.assert_allclose(camera.fx * p[:, 0] / p[:, 2] + camera.cx, u + 0.5, atol=1e-3)
    np.testing.assert_allclose(camera.fy * p[:, 1] / p[:, 2] + camera.cy, v + 0.5, atol=1e-3)


def test_same_seed_same_observation_and_the_cap_holds(two_boxes):
    camera_T_base = look_at([2.0, -2.0, 1.0], [0.3, 0.0, 0.0])
    noise = RenderNoise(depth_sigma_diag=0.003, outlier_fraction=0.05, label_flip_near_boundary=0.5)
    a = render(two_boxes, [0.3], camera_T_base, rng=5, noise=noise, max_points=500).observation
    b = render(two_boxes, [0.3], camera_T_base, rng=5, noise=noise, max_points=500).observation
    c = render(two_boxes, [0.3], camera_T_base, rng=6, noise=noise, max_points=500).observation
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert len(a.points) == 500
    assert not np.array_equal(a.points, c.points)


@pytest.mark.parametrize("max_points, outlier_fraction", [(1, 0.6), (2, 0.9), (3, 0.99), (10, 0.95)])
def test_outliers_never_push_the_count_past_the_cap(two_boxes, max_points, outlier_fraction):
    camera_T_base = look_at([2.0, -2.0, 1.0], [0.3, 0.0, 0.0])
    rendered = render(two_boxes, [0.3], camera_T_base, rng=0, noise=RenderNoise(outlier_fraction=outlier_fraction),
                      max_points=max_points)
    n_out = rendered.ground_truth.meta["outliers"]
    assert len(rendered.observation.points) == max_points
    assert n_out < max_points  # at least one surface point, whose labels the outliers take


def test_depth_noise_moves_points_along_their_rays(two_boxes):
    q = np.array([0.4])
    camera_T_base = look_at([2.0, -2.5, 1.2], [0.4, 0.0, 0.0])
    clean = render(two_boxes, q, camera_T_base, rng=1, max_points=3000)
    noisy = render(two_boxes, q, camera_T_base, rng=1, max_points=3000, noise=RenderNoise(depth_sigma_diag=0.004))
    # the same seed keeps the same pixels, so the points pair up
    a, b = clean.observation.points, noisy.observation.points
    sigma = 0.004 * noisy.ground_truth.meta["diagonal_m"]
    dz = b[:, 2] - a[:, 2]
    assert 0.9 * sigma < dz.std() < 1.1 * sigma and abs(dz.mean()) < 0.1 * sigma
    # along the ray: the pixel's direction (x/z, y/z) is unchanged
    np.testing.assert_allclose(b[:, :2] / b[:, 2:], a[:, :2] / a[:, 2:], atol=1e-9)


def test_metric_depth_noise_grows_with_the_square_of_the_depth(two_boxes):
    """depth_sigma_m + depth_sigma_z2 * z^2, in metres whatever the object's size (a depth camera's),
    beside the relative depth_sigma_diag; its fields stay out of the settings while it is off."""
    q = np.array([0.4])
    dz = {}
    for distance in (1.0, 3.0):
        camera_T_base = look_at(np.array([2.0, -2.5, 1.2]) * distance, [0.4, 0.0, 0.0])
        clean = render(two_boxes, q, camera_T_base, rng=1, max_points=3000)
        noisy = render(two_boxes, q, camera_T_base, rng=1, max_points=3000,
                       noise=RenderNoise(depth_sigma_m=0.001, depth_sigma_z2=0.002))
        a, b = clean.observation.points, noisy.observation.points
        np.testing.assert_allclose(b[:, :2] / b[:, 2:], a[:, :2] / a[:, 2:], atol=1e-9)
        dz[distance] = ((b[:, 2] - a[:, 2]) / (0.001 + 0.002 * a[:, 2] ** 2)).std(), np.median(a[:, 2])
    for distance, (normalised_std, depth) in dz.items():
        assert 0.9 < normalised_std < 1.1, (distance, normalised_std)
    assert dz[3.0][1] > 2.5 * dz[1.0][1]  # the far view is ~3x as deep, so ~5-9x as noisy
    assert "depth_sigma_m" not in RenderNoise.default().to_json()
    assert RenderNoise(depth_sigma_z2=0.002).to_json()["depth_sigma_z2"] == 0.002
    with pytest.raises(ConfigError, match="expected finite depth_sigma_m >= 0"):
        RenderNoise(depth_sigma_m=-0.001)
    camera_T_base = look_at([2.0, -2.5, 1.2], [0.4, 0.0, 0.0])  # a std of metres: no point behind the camera
    wild = render(two_boxes, q, camera_T_base, rng=1, max_points=3000, noise=RenderNoise(depth_sigma_m=2.0))
    clean = render(two_boxes, q, camera_T_base, rng=1, max_points=3000)
    assert (wild.observation.points[:, 2] >= 0.5 * clean.observation.points[:, 2] - 1e-9).all()


def test_outliers_fill_the_grown_box(two_boxes):
    q = np.array([0.4])
    camera_T_base = look_at([2.0, -2.5, 1.2], [0.4, 0.0, 0.0])
    rendered = render(two_boxes, q, camera_T_base, rng=1, max_points=2000, noise=RenderNoise(outlier_fraction=0.1))
    gt = rendered.ground_truth
    n_out = gt.meta["outliers"]
    assert n_out == 200 and len(rendered.observation.points) == 2000
    points_base = transform_points(invert_pose(gt.camera_T_link["base"]), rendered.observation.points)
    surface, outliers = points_base[:-n_out], points_base[-n_out:]
    surface_child = transform_points(invert_pose(gt.camera_T_link["child"]), rendered.observation.points[:-n_out])
    on_box = (_box_residual(surface, BASE_HALF) < 1e-4) | (_box_residual(surface_child, CHILD_HALF, (1.0, 0.0, 0.0)) < 1e-4)
    assert on_box.all()
    assert np.median(_box_residual(outliers, BASE_HALF)) > 0.05
    margin = 0.1 * gt.meta["diagonal_m"]
    lo, hi = RaycastScene(two_boxes, q).bbox_min_base - margin, RaycastScene(two_boxes, q).bbox_max_base + margin
    assert np.all((outliers >= lo - 1e-9) & (outliers <= hi + 1e-9))


def test_flipped_labels_sit_at_the_boundary_between_touching_parts():
    # a child box glued to the base's +x face (x from 0.5 to 0.8)
    joint = Joint("slide", JointType.PRISMATIC, "base", "child", np.eye(4), np.array([1.0, 0.0, 0.0]), 0.0, 0.1)
    links = [Link("base", _box(BASE_HALF)), Link("child", _box(CHILD_HALF).transformed(make_pose(None, [0.65, 0.0, 0.0])))]
    model = ArticulatedObject("touching", links, [joint])
    camera_T_base = look_at([2.0, -3.0, 1.5], [0.5, 0.0, 0.0])
    clean = render(model, [0.0], camera_T_base, rng=2, max_points=3000)
    noisy = render(model, [0.0], camera_T_base, rng=2, max_points=3000, noise=RenderNoise(label_flip_near_boundary=1.0))
    # the same seed keeps the same pixels: the labels pair up
    np.testing.assert_array_equal(clean.observation.points, noisy.observation.points)
    wrong = clean.observation.labels != noisy.observation.labels
    assert wrong.sum() == noisy.ground_truth.meta["labels_flipped"] > 10
    assert clean.ground_truth.meta["labels_flipped"] == 0
    # every wrong label sits within 2 pixels of a pixel that shows the other part, none mid-face
    camera = Camera()
    hits = clean.hits
    uv_hits = np.stack(np.divmod(hits.pixel_index, camera.width), axis=1)
    p = noisy.observation.points[wrong]
    uv_wrong = np.stack([camera.fy * p[:, 1] / p[:, 2] + camera.cy - 0.5, camera.fx * p[:, 0] / p[:, 2] + camera.cx - 0.5], 1)
    true_wrong = clean.observation.labels[wrong]
    for uv, true_link in zip(uv_wrong, true_wrong):
        other_part = uv_hits[hits.link_index != true_link]
        assert np.abs(other_part - uv).max(axis=1).min() <= 2.0 + 1e-3
    assert wrong.sum() < 0.2 * len(wrong)
    # the contact plane x = 0.5 is one of those boundaries
    points_base = transform_points(invert_pose(noisy.ground_truth.camera_T_link["base"]), noisy.observation.points)
    assert np.sum(np.abs(points_base[wrong, 0] - 0.5) < 0.05) > 5


def test_sample_viewpoint_looks_at_the_centre_from_the_ranges():
    rng = np.random.default_rng(3)
    centre = np.array([0.2, -0.1, 0.4])
    for _ in range(20):
        camera_T_base, values = sample_viewpoint(rng, centre, 2.0, (1.5, 2.5), (10.0, 60.0), (0.0, 360.0))
        base_T_camera = invert_pose(camera_T_base)
        eye = base_T_camera[:3, 3]
        assert 3.0 <= np.linalg.norm(eye - centre) <= 5.0
        assert values["distance_m"] == pytest.approx(np.linalg.norm(eye - centre))
        forward = base_T_camera[:3, 2]
        np.testing.assert_allclose(forward, (centre - eye) / np.linalg.norm(centre - eye), atol=1e-9)
        elevation = np.degrees(np.arcsin((eye - centre)[2] / np.linalg.norm(eye - centre)))
        assert 10.0 - 1e-6 <= elevation <= 60.0 + 1e-6
        assert base_T_camera[:3, 1] @ [0, 0, 1] < 0  # image y points down
        np.testing.assert_allclose(camera_T_base @ base_T_camera, np.eye(4), atol=1e-9)
    with pytest.raises(ConfigError):
        sample_viewpoint(rng, centre, 2.0, (2.5, 1.5))


def test_bad_inputs_raise(two_boxes):
    with pytest.raises(ObservationError, match="in view"):
        render(two_boxes, [0.0], look_at([-3.0, 0.0, 0.0], [-6.0, 0.0, 0.0]))
    with pytest.raises(ConfigError):
        RenderNoise(outlier_fraction=1.5)
    with pytest.raises(ConfigError):
        Camera(fx=-1.0)
    scene = RaycastScene(two_boxes, [0.1])
    with pytest.raises(ConfigError, match="same model"):
        render(two_boxes, [0.2], look_at([3.0, 0.0, 0.0], [0.0, 0.0, 0.0]), scene=scene)
    with pytest.raises(ConfigError):
        render(two_boxes, [0.1], look_at([3.0, 0.0, 0.0], [0.0, 0.0, 0.0]), max_points=0)


def test_quirks_model_renders_with_labels_of_geometric_links(quirks_model):
    rng = np.random.default_rng(0)
    q = quirks_model.sample_configuration(rng)
    scene = RaycastScene(quirks_model, q)
    camera_T_base, _ = sample_viewpoint(rng, scene.centre_base, scene.diagonal)
    obs = render(quirks_model, q, camera_T_base, rng=rng, scene=scene).observation
    seen = {obs.link_names[i] for i in np.unique(obs.labels)}
    assert seen <= {n for n in quirks_model.link_names if not quirks_model.links[n].mesh.is_empty}
    assert len(obs.points) == 2048


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1))
def test_any_view_gives_points_on_their_links_surfaces(two_boxes, seed):
    rng = np.random.default_rng(seed)
    q = two_boxes.sample_configuration(rng)
    scene = RaycastScene(two_boxes, q)
    camera_T_base, _ = sample_viewpoint(rng, scene.centre_base, scene.diagonal, elevation_range=(-80.0, 80.0))
    rendered = render(two_boxes, q, camera_T_base, rng=rng, scene=scene, max_points=300)
    obs, gt = rendered.observation, rendered.ground_truth
    names = np.array(obs.link_names)[obs.labels]
    for link, half, centre in (("base", BASE_HALF, (0, 0, 0)), ("child", CHILD_HALF, (1.0, 0, 0))):
        points_link = transform_points(invert_pose(gt.camera_T_link[link]), obs.points[names == link])
        assert np.all(_box_residual(points_link, half, centre) < 1e-4)
    assert len(obs.points) == min(300, sum(gt.meta["visible_pixels"].values()))
