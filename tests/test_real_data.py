"""Benchmarks from PartNet-Mobility-format folders (`artpose data make --models`): finding the
models, the split rule and split files, the copy and its provenance, the messy parts of real objects,
and every downstream command on such a split. Folders are built in tmp_path from the procedural
writer, hand-written URDFs and the quirks fixture."""
from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from artpose.cli import app, main
from artpose.data import load_split
from artpose.errors import DataError, OutputError
from artpose.model_split import assign_splits, camera_for, find_models, make_model_split
from artpose.render import RenderNoise

pytest.importorskip("artpose.shapes")
from artpose.shapes import make_instance  # noqa: E402

TINY = dict(views=1, max_points=200, noise=RenderNoise.none())


def _box_obj(lo, hi) -> str:
    import trimesh

    box = trimesh.creation.box(bounds=[lo, hi])
    return "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in box.vertices) + \
        "".join(f"f {a} {b} {c}\n" for a, b, c in box.faces + 1)


def _write_object(folder: Path, links: dict[str, list[tuple[str, str]]], joints: list[str],
                  category: str | None = None) -> Path:
    """A PartNet-Mobility-like folder: ``links`` maps a link name to its (OBJ name, OBJ text) pieces
    (none: a link without a visual), ``joints`` are <joint> elements."""
    (folder / "textured_objs").mkdir(parents=True)
    link_xml = []
    for name, pieces in links.items():
        visuals = ""
        for file_name, text in pieces:
            (folder / "textured_objs" / file_name).write_text(text)
            visuals += f'<visual><geometry><mesh filename="textured_objs/{file_name}"/></geometry></visual>'
        link_xml.append(f'<link name="{name}">{visuals}</link>')
    (folder / "mobility.urdf").write_text(f'<robot name="{folder.name}">{"".join(link_xml)}{"".join(joints)}</robot>')
    if category is not None:
        (folder / "meta.json").write_text(json.dumps({"model_cat": category}))
    return folder


def _joint(name, parent, child, kind="prismatic", limit='<limit lower="0" upper="0.01"/>', axis="1 0 0"):
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<axis xyz="{axis}"/>{limit}</joint>')


@pytest.fixture(scope="module")
def download(tmp_path_factory) -> Path:
    """An unpacked download: <id>/mobility.urdf + meta.json (model_cat), 3 objects of 2 categories."""
    root = tmp_path_factory.mktemp("download") / "partnet"
    for name, category, seed in (("10211", "laptop", 1), ("10213", "laptop", 2), ("45135", "drawer", 3)):
        make_instance(category, seed, root / name)
    return root


@pytest.fixture(scope="module")
def made(download, tmp_path_factory):
    out = tmp_path_factory.mktemp("real") / "bench"
    result = CliRunner().invoke(app, ["data", "make", "--models", str(download), "--out", str(out),
                                      "--views", "1", "--max-points", "256", "--seed", "0"])
    assert result.exit_code == 0, result.output
    return out, result.output


def test_a_download_becomes_a_split_that_records_and_copies_its_models(made, download):
    out, output = made
    manifest = json.loads((out / "manifest.json").read_text())
    assert "3 cases" in output and "of 2 categories" in output
    assert manifest["config"]["categories"] == ["drawer", "laptop"]
    sources = manifest["config"]["sources"]
    assert sorted(sources) == ["10211", "10213", "45135"]
    for name, record in sources.items():
        source = download / name / "mobility.urdf"
        assert record["source"] == str(source.absolute())
        assert record["urdf_sha256"] == hashlib.sha256(source.read_bytes()).hexdigest()
        copied = out / "models" / name
        assert (copied / "mobility.urdf").read_bytes() == source.read_bytes()
        assert sorted(p.name for p in (copied / "textured_objs").iterdir()) == \
            sorted(p.name for p in (download / name / "textured_objs").iterdir())
    cases = load_split(out, None)
    assert {c.category for c in cases} == {"laptop", "drawer"}
    # every category has a test instance
    assert {c.category for c in cases if c.split == "test"} == {"laptop", "drawer"}
    assert all(c.load_model().category == c.category for c in cases)


def test_the_split_rule_is_seeded_per_category_and_a_split_file_reproduces_a_split(download, tmp_path):
    models = find_models([download])
    assert [(m.name, m.category) for m in models] == [("45135", "drawer"), ("10211", "laptop"), ("10213", "laptop")]
    split = assign_splits(models, seed=0)
    assert split == assign_splits(models, seed=0)
    assert sorted(split.values()) == ["test", "test", "train"]  # 2 laptops: 1 train, 1 test; 1 drawer: test
    seeds = {tuple(sorted(assign_splits(models, seed=s).items())) for s in range(8)}
    assert len(seeds) == 2  # the seed picks which laptop is tested
    split_file = tmp_path / "split.json"
    split_file.write_text(json.dumps({"train": ["10211", "45135"], "test": ["10213"]}))
    assert assign_splits(models, 0, split_file) == {"10211": "train", "45135": "train", "10213": "test"}
    split_file.write_text(json.dumps({"train": ["10211", "99999"], "test": ["nope"]}))
    with pytest.raises(DataError, match=r"split.json: names \['99999', 'nope'\] match no model"):
        assign_splits(models, 0, split_file)
    split_file.write_text(json.dumps({"train": ["10211"], "test": ["10211"]}))
    with pytest.raises(DataError, match="both train and test"):
        assign_splits(models, 0, split_file)
    split_file.write_text(json.dumps({"training": ["10211"]}))
    with pytest.raises(DataError, match="expected a JSON object mapping train, val, test"):
        assign_splits(models, 0, split_file)


def test_a_split_file_leaves_out_unlisted_models(download, tmp_path):
    split_file = tmp_path / "split.json"
    split_file.write_text(json.dumps({"test": ["45135"]}))
    manifest = make_model_split(tmp_path / "b", [download], split_file=split_file, **TINY)
    assert [(c["instance"], c["split"]) for c in manifest["cases"]] == [("45135", "test")]
    assert manifest["config"]["split_file"] == str(split_file)


def test_a_finished_split_is_kept_and_a_changed_model_refused(download, tmp_path, caplog):
    source = tmp_path / "dl"
    shutil.copytree(download, source)
    (source / ".cache").mkdir()  # hidden folders and folders of no object are left out
    (source / "readme").mkdir()
    first = make_model_split(tmp_path / "b", [source], **TINY)
    assert make_model_split(tmp_path / "b", [source], **TINY) == first
    assert "readme" in caplog.text and ".cache" not in caplog.text
    urdf = source / "10211" / "mobility.urdf"
    urdf.write_text(urdf.read_text().replace("<robot", "<!-- edited -->\n<robot", 1))
    with pytest.raises(OutputError, match="other settings"):
        make_model_split(tmp_path / "b", [source], **TINY)


def test_downstream_commands_work_on_the_split(made, tmp_path):
    out, _ = made
    runner = CliRunner()
    shown = runner.invoke(app, ["data", "show", str(out), "--split", "all", "--out", str(tmp_path / "p.png")])
    assert shown.exit_code == 0, shown.output
    assert "laptop" in shown.output and "drawer" in shown.output
    evaluated = runner.invoke(app, ["evaluate", str(out), "--methods", "icp+gtsam", "--out", str(tmp_path / "ev"),
                                    "--workers", "1", "--worst", "0"])
    assert evaluated.exit_code == 0, evaluated.output
    assert "| laptop | icp+gtsam |" in evaluated.output and "| drawer | icp+gtsam |" in evaluated.output
    bench = runner.invoke(app, ["benchmark", "--data", str(out), "--methods", "icp+gtsam", "--protocol", "refine",
                                "--out", str(tmp_path / "bm"), "--workers", "1"])
    assert bench.exit_code == 0, bench.output
    assert "| laptop | icp+gtsam |" in bench.output and "| drawer | icp+gtsam |" in bench.output
    baseline = tmp_path / "baseline.json"
    update = runner.invoke(app, ["regress", str(tmp_path / "bm"), "--baseline", str(baseline), "--update"])
    assert update.exit_code == 0 and baseline.is_file(), update.output
    check = runner.invoke(app, ["regress", str(tmp_path / "bm"), "--baseline", str(baseline)])
    assert check.exit_code == 0 and "0 regressed" in check.output, check.output


def test_train_runs_on_the_split(made, tmp_path):
    out, _ = made
    result = CliRunner().invoke(app, ["train", "--data", str(out), "--config", "tiny", "--out", str(tmp_path / "tr")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "tr" / "checkpoint.pt").is_file()


def test_categories_and_names_without_meta_json(tmp_path):
    a = make_instance("laptop", 4, tmp_path / "Laptop" / "7")
    (a / "meta.json").unlink()
    bare = make_instance("drawer", 5, tmp_path / "cabinets" / "x")
    (bare / "meta.json").unlink()
    (bare / "mobility.urdf").rename(bare / "my_drawer.urdf")
    models = find_models([a, bare / "my_drawer.urdf"])
    # a folder: the category is the folder above it; a bare .urdf: its own folder's name, named by its stem
    assert [(m.name, m.category) for m in models] == [("7", "Laptop"), ("my_drawer", "x")]
    manifest = make_model_split(tmp_path / "b", [a, bare / "my_drawer.urdf"], **TINY)
    assert sorted(c["instance"] for c in manifest["cases"]) == ["7", "my_drawer"]
    assert (tmp_path / "b" / "models" / "my_drawer" / "mobility.urdf").is_file()


def test_the_quirks_fixture_renders_with_joint_states_within_their_limits(quirks_dir, tmp_path):
    source = tmp_path / "cat" / "quirks"
    shutil.copytree(quirks_dir, source)
    (source / "mobility_v2.json").write_text("[]")  # present or absent, it is carried along
    manifest = make_model_split(tmp_path / "b", [source], views=6, max_points=200, noise=RenderNoise.none())
    assert (tmp_path / "b" / "models" / "quirks" / "mobility_v2.json").is_file()
    cases = load_split(tmp_path / "b", None)
    assert len(cases) == 6 == len(manifest["cases"])
    model = cases[0].load_model()
    states = np.array([model.configuration(c.load_ground_truth().joints) for c in cases])
    ranges = model.joint_ranges()
    assert np.all(states >= ranges[:, 0]) and np.all(states <= ranges[:, 1])
    continuous = [j.name for j in model.movable_joints].index("joint_2")  # no limit: drawn over [-pi, pi]
    assert np.ptp(states[:, continuous]) > 1.0


def test_messy_objects_work(tmp_path):
    """Dozens of OBJ pieces on one link, a movable link without a visual, a joint declared fixed,
    twelve movable joints, limits in reversed order, and a mesh piece of more than 200,000 faces."""
    import trimesh

    body = [(f"piece-{i}.obj", _box_obj([0.02 * i, 0, 0], [0.02 * i + 0.02, 0.3, 0.2])) for i in range(24)]
    buttons = {f"button_{i}": [(f"button-{i}.obj", _box_obj([0.04 * i, 0.3, 0.05], [0.04 * i + 0.03, 0.32, 0.08]))]
               for i in range(12)}
    joints = [_joint(f"j{i}", "body", f"button_{i}", axis="0 1 0") for i in range(12)]
    links = {"body": body, **buttons, "lens_cap": [("cap.obj", _box_obj([0.5, 0, 0.2], [0.55, 0.05, 0.25]))],
             "helper": []}
    joints += [_joint("cap", "body", "lens_cap", kind="fixed", limit=""),
               _joint("helper", "body", "helper", kind="revolute", limit='<limit lower="1" upper="-0.5"/>')]
    camera = _write_object(tmp_path / "dl" / "camera_1", links, joints, category="camera")
    sphere = trimesh.creation.icosphere(subdivisions=7, radius=0.1)
    assert len(sphere.faces) > 200_000
    text = "\n".join(["\n".join(f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in sphere.vertices),
                      "\n".join(f"f {a} {b} {c}" for a, b, c in sphere.faces + 1)]) + "\n"
    _write_object(tmp_path / "dl" / "ball_1", {"base": [("base.obj", _box_obj([-0.2, -0.2, -0.3], [0.2, 0.2, -0.1]))],
                                               "ball": [("ball.obj", text)]},
                  [_joint("spin", "base", "ball", kind="continuous", limit="", axis="0 0 1")], category="ball")
    manifest = make_model_split(tmp_path / "b", [tmp_path / "dl"], views=1, max_points=300, noise=RenderNoise.none())
    assert sorted(manifest["config"]["categories"]) == ["ball", "camera"]
    cases = {c.instance: c for c in load_split(tmp_path / "b", None)}
    model = cases["camera_1"].load_model()
    assert len(model.movable_joints) == 13 and len(model.parts) == 14  # the fixed cap joins the body
    gt = cases["camera_1"].load_ground_truth()
    assert len(gt.joints) == 13
    assert all(0.0 <= gt.joints[f"j{i}"] <= 0.01 for i in range(12))
    assert model.joints["helper"].range == (-0.5, 1.0) and -0.5 <= gt.joints["helper"] <= 1.0
    assert "helper" not in gt.meta["visible_points_part"]  # no geometry: never seen, never counted
    assert len(cases["ball_1"].load_observation().points) > 0


def test_max_points_reach_8192(tmp_path):
    assert (camera_for(2048).width, camera_for(8192).width, camera_for(8192).height) == (320, 640, 480)
    make_instance("drawer", 3, tmp_path / "dl" / "d")
    make_model_split(tmp_path / "b", [tmp_path / "dl"], views=1, max_points=8192, noise=RenderNoise.none())
    assert len(load_split(tmp_path / "b")[0].load_observation().points) == 8192


@pytest.mark.parametrize("fault, expected", [
    ("missing mesh", r"mesh 'textured_objs/gone.obj': expected a file"),
    ("bad meta.json", r"meta.json: expected a JSON object"),
    ("empty folder", r"expected mobility.urdf in it or in its folders"),
    ("not a urdf", r"notes.txt: expected a .urdf file"),
    ("mesh outside", r"expected every mesh inside the URDF's folder"),
])
def test_faulty_objects_are_refused_naming_the_file(tmp_path, fault, expected):
    box = [("box.obj", _box_obj([0, 0, 0], [0.1, 0.1, 0.1]))]
    links = {"a": box, "b": [("b.obj", _box_obj([0.2, 0, 0], [0.3, 0.1, 0.1]))]}
    limit = '<limit lower="0" upper="1"/>'
    folder = _write_object(tmp_path / "dl" / "obj", links, [_joint("j0", "a", "b", limit=limit)], category="thing")
    path = tmp_path / "dl"
    if fault == "missing mesh":
        (folder / "mobility.urdf").write_text((folder / "mobility.urdf").read_text().replace("b.obj", "gone.obj"))
    elif fault == "bad meta.json":
        (folder / "meta.json").write_text("{model_cat")
    elif fault == "empty folder":
        path = tmp_path / "empty"
        path.mkdir()
    elif fault == "not a urdf":
        path = tmp_path / "notes.txt"
        path.write_text("x")
    elif fault == "mesh outside":
        (tmp_path / "dl" / "shared.obj").write_text(box[0][1])
        (folder / "mobility.urdf").write_text((folder / "mobility.urdf").read_text()
                                              .replace("textured_objs/b.obj", "../shared.obj"))
    with pytest.raises(DataError, match=expected):
        make_model_split(tmp_path / "b", [path], **TINY)
    assert not (tmp_path / "b").exists()


def test_two_models_of_one_name_are_refused(download, tmp_path):
    shutil.copytree(download / "45135", tmp_path / "other" / "45135")
    with pytest.raises(DataError, match="one model per instance name.*45135"):
        find_models([download, tmp_path / "other"])


@pytest.mark.parametrize("argv, expected", [
    (["--models", "{tmp}/nothing", "--out", "{tmp}/b"], "found nothing"),
    (["--models", "{dl}", "--categories", "laptop", "--out", "{tmp}/b"], "either --models"),
    (["--split-file", "{tmp}/s.json", "--out", "{tmp}/b"], "expected --models too"),
    (["--out", "{tmp}/b", "{dl}"], "unexpected arguments"),
])
def test_bad_cli_input_is_one_line_and_exit_code_2(download, tmp_path, monkeypatch, capsys, argv, expected):
    argv = [a.format(tmp=tmp_path, dl=download) for a in argv]
    monkeypatch.setattr(sys, "argv", ["artpose", "data", "make", *argv])
    with pytest.raises(SystemExit) as exit_info:
        main()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("artpose: error:") and expected in err and "\n" not in err
    assert not (tmp_path / "b").exists()


def test_several_model_paths_follow_one_flag(download, tmp_path):
    result = CliRunner().invoke(app, ["data", "make", "--models", str(download / "10211"), str(download / "45135"),
                                      "--out", str(tmp_path / "b"), "--views", "1", "--max-points", "100"])
    assert result.exit_code == 0, result.output
    assert "2 cases" in result.output
