"""Rendering cost of one partial observation.

Two ~20k-triangle objects: a UV sphere (19,880 triangles, one link) and a procedural washing
machine whose meshes are subdivided twice (4 x 4 more triangles per face, two parts). A 320 x 240
camera looks at each from a fixed viewpoint 2 diagonals away. Scene construction (once per joint
state: meshes posed, BVH built) is timed apart from the per-observation cost (ray casting, labels,
seeded subsampling to 2048 points, default noise, ground truth).
"""
from __future__ import annotations

import numpy as np
import pytest

from artpose.model import ArticulatedObject, Link, Mesh
from artpose.render import Camera, RaycastScene, RenderNoise, look_at, render

pytestmark = pytest.mark.benchmark(group="render")


def _sphere_object() -> ArticulatedObject:
    import open3d as o3d

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=0.5, resolution=71)
    mesh = Mesh(np.asarray(sphere.vertices), np.asarray(sphere.triangles, dtype=np.int64))
    return ArticulatedObject("sphere20k", [Link("base", mesh)], [])


def _subdivided_washing_machine(tmp_path_factory) -> ArticulatedObject:
    import trimesh

    from artpose.shapes import make_instance
    from artpose.urdf import load_model

    model = load_model(make_instance("washing_machine", 0, tmp_path_factory.mktemp("wm") / "wm"))
    for link in model.links.values():
        if not link.mesh.is_empty:
            vertices, faces = link.mesh.vertices, link.mesh.faces
            for _ in range(2):
                vertices, faces = trimesh.remesh.subdivide(vertices, faces)
            link.mesh = Mesh(vertices, faces)
    return ArticulatedObject(model.name, list(model.links.values()), list(model.joints.values()))


@pytest.fixture(scope="module", params=["sphere20k", "washing_machine_subdivided"])
def setting(request, tmp_path_factory):
    model = _sphere_object() if request.param == "sphere20k" else _subdivided_washing_machine(tmp_path_factory)
    q = model.zero_configuration() if model.num_joints == 0 else model.joint_ranges().mean(axis=1)
    scene = RaycastScene(model, q)
    eye = scene.centre_base + 2.0 * scene.diagonal * np.array([0.6, -0.7, 0.4]) / np.linalg.norm([0.6, -0.7, 0.4])
    camera_T_base = look_at(eye, scene.centre_base)
    triangles = sum(len(link.mesh.faces) for link in model.links.values())
    assert 19_000 <= triangles <= 26_000
    return model, q, scene, camera_T_base, triangles


def test_scene_build(benchmark, setting):
    model, q, _, _, triangles = setting
    benchmark.extra_info["triangles"] = triangles
    benchmark(RaycastScene, model, q)


def test_cast_only(benchmark, setting):
    _, _, scene, camera_T_base, triangles = setting
    benchmark.extra_info["triangles"] = triangles
    hits = benchmark(scene.cast, camera_T_base, Camera())
    benchmark.extra_info["pixels_hit"] = len(hits.pixel_index)
    assert len(hits.pixel_index) > 2048


def test_render_observation(benchmark, setting):
    model, q, scene, camera_T_base, triangles = setting
    benchmark.extra_info["triangles"] = triangles
    noise = RenderNoise.default()
    rendered = benchmark(render, model, q, camera_T_base, Camera(), 0, noise, 2048, scene)
    assert len(rendered.observation.points) == 2048


def test_render_observation_with_scene_build(benchmark, setting):
    model, q, _, camera_T_base, triangles = setting
    benchmark.extra_info["triangles"] = triangles
    rendered = benchmark(render, model, q, camera_T_base, Camera(), 0, RenderNoise.default(), 2048)
    assert len(rendered.observation.points) == 2048
