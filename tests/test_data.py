"""Benchmark splits: layout, split by instance, determinism to the byte, resuming, loading, summaries."""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from artpose.data import format_summary, load_split, make_split, split_counts, summarise_split, write_preview
from artpose.errors import ConfigError, DataError, OutputError
from artpose.geometry import is_rigid
from artpose.render import RenderNoise

SMALL = dict(instances=3, views=2, max_points=512)


def _fixture_factory(quirks_dir):
    """Instances that are copies of the quirks fixture (fast, and independent of artpose.shapes)."""
    def factory(category: str, seed: int, out_dir: Path) -> Path:
        target = Path(out_dir) / "instance"
        shutil.copytree(quirks_dir, target)
        return target
    return factory


def _digests(directory: Path) -> dict[str, str]:
    return {p.relative_to(directory).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def fixture_split(tmp_path_factory, quirks_dir):
    out = tmp_path_factory.mktemp("split") / "bench"
    manifest = make_split(out, ["cat_a", "cat_b"], seed=3, instance_factory=_fixture_factory(quirks_dir), **SMALL)
    return out, manifest


def test_split_counts():
    assert split_counts(8) == (5, 1, 2)
    assert split_counts(1) == (0, 0, 1)
    for n in range(1, 30):
        train, val, test = split_counts(n)
        assert train + val + test == n and test >= 1 and min(train, val) >= 0
        if n >= 3:
            assert train >= 1
    with pytest.raises(ConfigError):
        split_counts(0)


def test_layout_and_split_by_instance(fixture_split):
    out, manifest = fixture_split
    assert manifest["version"] == 1 and manifest["seed"] == 3
    assert len(manifest["cases"]) == 2 * 3 * 2
    assert json.loads((out / "manifest.json").read_text()) == manifest
    assert not (out / ".make-config.json").exists()
    splits_of_instance = {}
    for case in manifest["cases"]:
        assert (out / case["model"] / "mobility.urdf").is_file()
        assert (out / case["observation"]).is_file() and (out / case["ground_truth"]).is_file()
        assert case["observation"].startswith(case["split"] + "/")
        splits_of_instance.setdefault(case["instance"], set()).add(case["split"])
    # every instance lies in exactly one split; per category (2, 0, 1) instances as split_counts says
    assert all(len(s) == 1 for s in splits_of_instance.values())
    for category in ("cat_a", "cat_b"):
        per_split = [sum(1 for i, s in splits_of_instance.items() if i.startswith(category) and split in s)
                     for split in ("train", "val", "test")]
        assert tuple(per_split) == split_counts(3)
    train = {c.instance for c in load_split(out, "train")}
    test = {c.instance for c in load_split(out, "test")}
    assert train and test and not train & test


def test_cases_load_with_consistent_ground_truth(fixture_split):
    out, manifest = fixture_split
    cases = load_split(out, None)
    assert len(cases) == len(manifest["cases"])
    drawn = []
    for case in cases:
        model = case.load_model()
        observation = case.load_observation()
        gt = case.load_ground_truth()
        assert observation.link_names == model.link_names
        assert observation.init_root_pose is None
        assert 0 < len(observation.points) <= 512
        assert set(gt.camera_T_link) == set(model.link_names)
        assert all(is_rigid(T) for T in gt.camera_T_link.values())
        assert set(gt.joints) == set(model.joint_names)
        for joint in model.movable_joints:
            lo, hi = joint.range
            assert lo - 1e-9 <= gt.joints[joint.name] <= hi + 1e-9
        assert gt.meta["case"] == case.id and gt.meta["category"] == case.category
        assert gt.meta["instance"] == case.instance and gt.meta["camera"]["width"] == 320
        assert sum(gt.meta["visible_points"].values()) + gt.meta["outliers"] == len(observation.points)
        # forward kinematics of the stored joint state reproduces the stored link poses
        base_T = model.forward_kinematics(gt.joints)
        camera_T_base = gt.camera_T_link[model.root_link]
        for link, T in gt.camera_T_link.items():
            np.testing.assert_allclose(camera_T_base @ base_T[link], T, atol=1e-9)
        drawn.append(model.configuration(gt.joints))
    drawn = np.array(drawn)
    # joint states are drawn over the ranges, not left at zero
    assert np.all(drawn.std(axis=0)[:1] > 0.1)


def test_same_seed_same_bytes_other_seed_other_bytes(fixture_split, tmp_path, quirks_dir):
    out, _ = fixture_split
    again = tmp_path / "again"
    make_split(again, ["cat_a", "cat_b"], seed=3, instance_factory=_fixture_factory(quirks_dir), **SMALL)
    assert _digests(again) == _digests(out)
    other = tmp_path / "other"
    make_split(other, ["cat_a"], seed=4, instance_factory=_fixture_factory(quirks_dir), **SMALL)
    a, b = _digests(out), _digests(other)
    assert a["test/cat_a_000_v00.npz"] != b["test/cat_a_000_v00.npz"]


def test_resume_rebuilds_what_is_missing_and_refuses_other_settings(fixture_split, tmp_path, quirks_dir):
    out, _ = fixture_split
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    reference = _digests(copy)
    # as if interrupted: no manifest yet, one case and one model missing
    (copy / "manifest.json").unlink()
    (copy / "test" / "cat_b_000_v01.gt.json").unlink()
    shutil.rmtree(copy / "models" / "cat_a_002")
    (copy / ".make-config.json").write_text(json.dumps(json.loads((out / "manifest.json").read_text())["config"], indent=1, sort_keys=True) + "\n")
    with pytest.raises(DataError, match="interrupted"):
        load_split(copy)
    made = []
    make_split(copy, ["cat_a", "cat_b"], seed=3, instance_factory=_fixture_factory(quirks_dir), **SMALL,
               progress=lambda done, total, case_id: made.append((done, total)))
    assert made[-1] == (12, 12)
    assert _digests(copy) == reference
    # complete: a second call returns the manifest; other settings are refused
    make_split(copy, ["cat_a", "cat_b"], seed=3, instance_factory=_fixture_factory(quirks_dir), **SMALL)
    with pytest.raises(OutputError, match="other settings"):
        make_split(copy, ["cat_a", "cat_b"], seed=9, instance_factory=_fixture_factory(quirks_dir), **SMALL)
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "notes.txt").write_text("x")
    with pytest.raises(OutputError, match="empty"):
        make_split(stray, ["cat_a"], seed=3, instance_factory=_fixture_factory(quirks_dir), **SMALL)


def test_resume_removes_temporaries_an_interrupted_run_left(fixture_split, tmp_path, quirks_dir):
    """Killed while a model was being written (its temporary folder stays) and while a file was
    being written (its .tmp stays): resuming removes them, so the folder matches an uninterrupted run."""
    out, _ = fixture_split
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    reference = _digests(copy)
    (copy / "manifest.json").unlink()
    shutil.rmtree(copy / "models" / "cat_a_001")
    half = copy / "models" / ".cat_a_001.k3j2h1g0"
    (half / "instance").mkdir(parents=True)
    (half / "instance" / "mobility.urdf").write_text("<robot name='half")
    (copy / "models" / ".cat_b_000.abcd1234").mkdir()  # the model was renamed into place, its folder not yet removed
    (copy / "test" / ".cat_b_000_v01.gt.json.x8y7z6.tmp").write_text("{")
    (copy / ".manifest.json.q1w2e3.tmp").write_text("{")
    (copy / ".make-config.json").write_text(json.dumps(json.loads((out / "manifest.json").read_text())["config"], indent=1, sort_keys=True) + "\n")
    make_split(copy, ["cat_a", "cat_b"], seed=3, instance_factory=_fixture_factory(quirks_dir), **SMALL)
    assert _digests(copy) == reference
    assert sorted(p.name for p in copy.rglob(".*")) == []


def test_a_folder_written_again_in_the_same_process_serves_the_new_model(tmp_path):
    """The model cache is keyed by the URDF file's identity, not its path only: regenerating a
    folder with another seed renders, and loads, the model now on disk."""
    pytest.importorskip("artpose.shapes")
    from artpose.urdf import load_model

    out = tmp_path / "bench"
    make_split(out, ["laptop"], instances=1, views=1, seed=0, max_points=256)
    first = load_split(out)[0].load_model()
    shutil.rmtree(out)
    make_split(out, ["laptop"], instances=1, views=1, seed=1, max_points=256)
    case = load_split(out)[0]
    on_disk = load_model(case.model_path)
    assert on_disk.movable_joints[0].range != first.movable_joints[0].range  # another instance indeed
    assert case.load_model().movable_joints[0].range == on_disk.movable_joints[0].range
    np.testing.assert_array_equal(case.load_model().parts[0].mesh.vertices, on_disk.parts[0].mesh.vertices)
    # and the observation was rendered from it: its points lie on the on-disk model's links
    trimesh = pytest.importorskip("trimesh")
    from artpose.geometry import transform_points

    observation, truth = case.load_observation(), case.load_ground_truth()
    for index, name in enumerate(observation.link_names):
        mesh, points = on_disk.links[name].mesh, observation.points[observation.labels == index]
        if mesh.is_empty or len(points) < 20:
            continue
        posed = trimesh.Trimesh(transform_points(truth.camera_T_link[name], mesh.vertices), mesh.faces, process=False)
        assert np.median(trimesh.proximity.closest_point(posed, points)[1]) < 0.005 * on_disk.diagonal, name


def test_load_split_errors(fixture_split, tmp_path):
    out, _ = fixture_split
    with pytest.raises(DataError, match="manifest"):
        load_split(tmp_path)
    with pytest.raises(ConfigError):
        load_split(out, "training")
    with pytest.raises(DataError, match="not in this benchmark"):
        load_split(out, "test", categories=["laptop"])
    assert {c.category for c in load_split(out, "test", categories=["cat_b"])} == {"cat_b"}
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "manifest.json").write_text("{not json")
    with pytest.raises(DataError, match="JSON"):
        load_split(broken)


def test_summary_counts_parts_and_occlusion(fixture_split, tmp_path):
    out, manifest = fixture_split
    summary = summarise_split(out, None)
    overall = summary["overall"]
    assert overall["cases"] == 12 and overall["instances"] == 6
    # the quirks object has 4 parts, one of them a helper without geometry that is not counted
    assert overall["parts_per_object"] == 3.0
    assert overall["points_per_part_min"] <= overall["points_per_part_mean"] <= 512
    assert 0.0 <= overall["parts_unobserved_frac"] <= overall["parts_few_points_frac"] <= 1.0
    # the numbers agree with the observations' own labels (label noise moves few points)
    roots = []
    for case in load_split(out, None):
        observation, model = case.load_observation(), case.load_model()
        parts = np.array([model.part_of_link[n] for n in observation.link_names])[observation.labels]
        roots.append(np.sum(parts == 0))
    assert abs(np.mean(roots) - overall["root_points_mean"]) < 0.05 * overall["root_points_mean"]
    table = format_summary(summary)
    assert "cat_a" in table and "cat_b" in table and "all" in table
    png = write_preview(load_split(out)[0], tmp_path / "p.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_settings_raise(tmp_path, quirks_dir):
    factory = _fixture_factory(quirks_dir)
    with pytest.raises(ConfigError):
        make_split(tmp_path / "a", ["x", "x"], instance_factory=factory)
    with pytest.raises(ConfigError):
        make_split(tmp_path / "b", ["x"], views=0, instance_factory=factory)
    with pytest.raises(ConfigError):
        make_split(tmp_path / "c", None, instance_factory=factory)
    with pytest.raises(ConfigError, match="expected names from"):
        make_split(tmp_path / "d", ["teapot"])


@pytest.mark.parametrize("setting, match", [
    (dict(max_points=0), "max_points"), (dict(max_points=2.5), "max_points"), (dict(seed=-1), "seed"),
    (dict(distance_range=(2.0, 1.0)), "distance_range"), (dict(distance_range=(0.0, 1.0)), "distance_range"),
    (dict(elevation_range=(60.0, 10.0)), "elevation_range"), (dict(azimuth_range=(0.0, float("nan"))), "azimuth_range"),
])
def test_bad_settings_are_refused_before_anything_is_written(tmp_path, quirks_dir, setting, match):
    """A bad setting writes nothing, so the corrected command then runs (not refused as 'an
    unfinished benchmark made with other settings')."""
    factory = _fixture_factory(quirks_dir)
    out = tmp_path / "bench"
    with pytest.raises(ConfigError, match=match):
        make_split(out, ["cat_a"], instances=1, views=1, instance_factory=factory, **{"max_points": 64, **setting})
    assert not out.exists() or not any(out.iterdir())
    manifest = make_split(out, ["cat_a"], instances=1, views=1, max_points=64, instance_factory=factory)
    assert len(manifest["cases"]) == 1


def test_procedural_categories_make_a_deterministic_split(tmp_path):
    shapes = pytest.importorskip("artpose.shapes")
    categories = list(shapes.CATEGORIES)
    settings = dict(instances=1, views=1, max_points=256, seed=1, noise=RenderNoise.default())
    a = make_split(tmp_path / "a", categories, **settings)
    make_split(tmp_path / "b", categories, **settings)
    assert _digests(tmp_path / "a") == _digests(tmp_path / "b")
    assert {c["category"] for c in a["cases"]} == set(categories)
    for case in load_split(tmp_path / "a", "test"):
        observation = case.load_observation()
        assert len(observation.points) == 256
        # the root part (fixed to the URDF root link) is what the pipeline registers first
        assert case.load_ground_truth().meta["root_part"] == case.load_model().root_link
