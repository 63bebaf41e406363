"""The bad-input catalogue: every malformed observation, model, checkpoint, output
location and method name is answered by an ArtposeError subclass whose message says what was
expected; through the CLI that is exactly one line on stderr starting with ``artpose: error:``,
exit code 2, and no output file.

The whole catalogue goes through ``artpose.cli.main`` in-process (stderr captured at the file
descriptor level, so stray warnings or tracebacks would show); three representative cases also
run as real ``artpose`` subprocesses, the honest check of "one line on stderr, exit 2".
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _input_helpers import write_cloud, write_png
from artpose.errors import CheckpointError, MethodNotFoundError, ModelError, ObservationError
from artpose.observation import Observation, npz_bytes

REPO = Path(__file__).resolve().parents[1]
ARTPOSE = Path(sys.executable).with_name("artpose")
BOX_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"


# ---------------------------------------------------------------- fixtures: one good model and observation
@pytest.fixture(scope="module")
def laptop(tmp_path_factory) -> Path:
    from artpose.shapes import make_instance

    return make_instance("laptop", 0, tmp_path_factory.mktemp("model") / "laptop")


@pytest.fixture(scope="module")
def good_arrays(laptop) -> dict[str, np.ndarray]:
    from artpose.geometry import make_pose
    from artpose.urdf import load_model

    model = load_model(laptop)
    points, parts = model.sample_surface(64, seed=0)
    names = list(model.link_names)
    labels = np.array([names.index(model.parts[p].frame_link) for p in parts])
    return {"points": points + [0.0, 0.0, 1.0], "labels": labels, "link_names": np.array(names),
            "init_root_pose": make_pose(None, [0.0, 0.0, 1.0])}


def _variant(good: dict, **changes) -> dict:
    out = dict(good)
    for key, value in changes.items():
        if value is None:
            out.pop(key)
        else:
            out[key] = value
    return out


def _bad_rotation() -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] *= 1.5
    return pose


def _nan_pose() -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = np.nan
    return pose


# name -> (function of the good arrays -> bytes of the file, text the message must hold)
OBSERVATIONS = {
    "missing labels": (lambda g: npz_bytes(_variant(g, labels=None)), "missing ['labels']"),
    "missing points and link_names": (lambda g: npz_bytes(_variant(g, points=None, link_names=None)), "expected keys"),
    "truncated file": (lambda g: npz_bytes(g)[: len(npz_bytes(g)) // 2], "readable .npz"),
    "not a zip": (lambda g: b"points,labels\n1,2\n", "readable .npz"),
    "empty file": (lambda g: b"", "readable .npz"),
    "points (M, 2)": (lambda g: npz_bytes(_variant(g, points=g["points"][:, :2])), "shape (M, 3)"),
    "points 1-D": (lambda g: npz_bytes(_variant(g, points=g["points"].ravel())), "shape (M, 3)"),
    "points of strings": (lambda g: npz_bytes(_variant(g, points=g["points"].astype(str))), "real float"),
    "points complex": (lambda g: npz_bytes(_variant(g, points=g["points"].astype(complex))), "real float"),
    "empty cloud": (lambda g: npz_bytes(_variant(g, points=np.zeros((0, 3)), labels=np.zeros(0, int))), "empty"),
    "NaN point": (lambda g: npz_bytes(_variant(g, points=np.where(np.arange(64)[:, None] == 3, np.nan, g["points"]))),
                  "finite coordinates"),
    "inf point": (lambda g: npz_bytes(_variant(g, points=np.where(np.arange(64)[:, None] == 5, np.inf, g["points"]))),
                  "finite coordinates"),
    "labels float": (lambda g: npz_bytes(_variant(g, labels=g["labels"].astype(float))), "integers"),
    "labels too short": (lambda g: npz_bytes(_variant(g, labels=g["labels"][:10])), "matching points"),
    "label above range": (lambda g: npz_bytes(_variant(g, labels=np.where(np.arange(64) == 0, 3, g["labels"]))),
                          "values in [0, 3)"),
    "negative label": (lambda g: npz_bytes(_variant(g, labels=np.where(np.arange(64) == 0, -1, g["labels"]))),
                       "values in [0, 3)"),
    "unknown link name": (lambda g: npz_bytes(_variant(g, link_names=np.array(["base", "link_1", "lid"]))),
                          "unknown ['lid']"),
    "duplicate link names": (lambda g: npz_bytes(_variant(g, link_names=np.array(["base", "link_1", "base"]))),
                             "unique names"),
    "link_names of numbers": (lambda g: npz_bytes(_variant(g, link_names=np.arange(3))), "strings"),
    "init not rigid": (lambda g: npz_bytes(_variant(g, init_root_pose=_bad_rotation())), "rigid 4x4"),
    "init with NaN": (lambda g: npz_bytes(_variant(g, init_root_pose=_nan_pose())), "rigid 4x4"),
    "init (3, 3)": (lambda g: npz_bytes(_variant(g, init_root_pose=np.eye(3))), "rigid 4x4"),
    "up of two numbers": (lambda g: npz_bytes(_variant(g, up=np.array([0.0, 1.0]))), "up: expected a direction of three"),
    "up all zeros": (lambda g: npz_bytes(_variant(g, up=np.zeros(3))), "up: expected a nonzero direction"),
    "up of strings": (lambda g: npz_bytes(_variant(g, up=np.array(["0", "1", "0"]))), "three real numbers"),
    "model_up with NaN": (lambda g: npz_bytes(_variant(g, model_up=np.array([0.0, np.nan, 1.0]))),
                          "model_up: expected a direction of three finite numbers"),
}


def _link(name, mesh="box.obj"):
    visual = f'<visual><geometry><mesh filename="{mesh}"/></geometry></visual>' if mesh else ""
    return f'<link name="{name}">{visual}</link>'


def _joint(name, parent, child, kind="revolute", extra='<limit lower="0" upper="1"/>', axis="0 0 1"):
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<axis xyz="{axis}"/>{extra}</joint>')


# name -> (URDF body, OBJ text, text the message must hold)
MODELS = {
    "cycle": (_link("r") + _link("a") + _link("b") + _joint("j1", "a", "b", "fixed") + _joint("j2", "b", "a", "fixed"),
              BOX_OBJ, "cycle"),
    "two roots": (_link("a") + _link("b"), BOX_OBJ, "exactly one root"),
    "missing mesh": (_link("a") + _link("b", "missing.obj") + _joint("j", "a", "b"), BOX_OBJ, "expected a file"),
    "empty mesh": (_link("a") + _link("b") + _joint("j", "a", "b"), "# nothing\nv 0 0 0\n", "empty"),
    "zero joint axis": (_link("a") + _link("b") + _joint("j", "a", "b", axis="0 0 0"), BOX_OBJ, "non-zero axis"),
    "limits not finite": (_link("a") + _link("b") + _joint("j", "a", "b", extra='<limit lower="0" upper="inf"/>'),
                          BOX_OBJ, "finite number"),
    "unknown joint type": (_link("a") + _link("b") + _joint("j", "a", "b", kind="screw"), BOX_OBJ, "expected type"),
    "unparsable number": (_link("a") + _link("b") + _joint("j", "a", "b", extra='<limit lower="0" upper="1.5x"/>'),
                          BOX_OBJ, "expected a number"),
    "not XML": ("<link name='a'>", BOX_OBJ, "well-formed"),
}


def _run_main(argv: list[str], capfd) -> tuple[int, str]:
    """``artpose ARGV`` through the CLI's real entry point, in-process; (exit code, stderr)."""
    from artpose import cli

    old = sys.argv
    sys.argv = ["artpose", *argv]
    try:
        try:
            cli.main()
            code = 0
        except SystemExit as exc:
            code = int(exc.code or 0)
    finally:
        sys.argv = old
    return code, capfd.readouterr().err


def _assert_one_error_line(code: int, err: str, expected: str, out: Path | None = None) -> None:
    lines = err.strip().splitlines()
    assert code == 2, f"exit code {code}, stderr {err!r}"
    assert len(lines) == 1, f"expected one stderr line, got {lines}"
    assert lines[0].startswith("artpose: error: "), lines[0]
    assert "expected" in lines[0] and expected in lines[0], lines[0]
    if out is not None:
        assert not out.exists(), f"{out} was written"
        assert not list(out.parent.glob(f".{out.name}.*")), "a temporary file was left behind"


# ---------------------------------------------------------------- observations
@pytest.mark.parametrize("name", list(OBSERVATIONS))
def test_bad_observation_through_the_cli(name, laptop, good_arrays, tmp_path, capfd):
    make, expected = OBSERVATIONS[name]
    obs, out = tmp_path / "obs.npz", tmp_path / "out.json"
    obs.write_bytes(make(good_arrays))
    code, err = _run_main(["estimate", str(laptop), str(obs), "--method", "icp+gtsam", "--output", str(out)], capfd)
    _assert_one_error_line(code, err, expected, out)


@pytest.mark.parametrize("name", list(OBSERVATIONS))
def test_bad_observation_through_the_library(name, laptop, good_arrays, tmp_path):
    import artpose

    make, expected = OBSERVATIONS[name]
    obs = tmp_path / "obs.npz"
    obs.write_bytes(make(good_arrays))
    with pytest.raises(ObservationError, match="expected") as info:
        artpose.estimate(laptop, obs, method="icp+gtsam")
    assert expected in str(info.value)


def test_bad_arrays_in_memory_raise_observation_error(good_arrays):
    g = good_arrays
    names = list(g["link_names"])
    with pytest.raises(ObservationError, match="finite"):
        Observation(np.full((4, 3), np.nan), np.zeros(4, int), names)
    with pytest.raises(ObservationError, match="rigid"):
        Observation(g["points"], g["labels"], names, _bad_rotation())
    with pytest.raises(ObservationError, match="unique"):
        Observation(g["points"], g["labels"], ["base", "base", "link_0"])


def test_good_observation_passes_the_same_path(laptop, good_arrays, tmp_path, capfd):
    """The control: the unmodified arrays estimate fine, so the failures above are the bad input's."""
    obs, out = tmp_path / "obs.npz", tmp_path / "out.json"
    obs.write_bytes(npz_bytes(good_arrays))
    code, err = _run_main(["estimate", str(laptop), str(obs), "--output", str(out)], capfd)
    assert code == 0, err
    assert out.is_file()


# ---------------------------------------------------------------- models
@pytest.mark.parametrize("name", list(MODELS))
def test_bad_model_through_the_cli(name, laptop, good_arrays, tmp_path, capfd):
    body, obj, expected = MODELS[name]
    model = tmp_path / "model"
    model.mkdir()
    (model / "box.obj").write_text(obj)
    (model / "mobility.urdf").write_text(f'<?xml version="1.0"?><robot name="t">{body}</robot>')
    obs, out = tmp_path / "obs.npz", tmp_path / "out.json"
    obs.write_bytes(npz_bytes(good_arrays))
    code, err = _run_main(["estimate", str(model), str(obs), "--output", str(out)], capfd)
    _assert_one_error_line(code, err, expected, out)
    with pytest.raises(ModelError, match=expected):
        from artpose.urdf import load_model

        load_model(model)


def test_missing_model_folder(tmp_path, good_arrays, capfd):
    obs = tmp_path / "obs.npz"
    obs.write_bytes(npz_bytes(good_arrays))
    code, err = _run_main(["estimate", str(tmp_path / "nothing"), str(obs)], capfd)
    _assert_one_error_line(code, err, "expected")


# ---------------------------------------------------------------- outputs and method names
def test_output_that_cannot_be_written(laptop, good_arrays, tmp_path, capfd):
    obs = tmp_path / "obs.npz"
    obs.write_bytes(npz_bytes(good_arrays))
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    code, err = _run_main(["estimate", str(laptop), str(obs), "--output", str(blocker / "out.json")], capfd)
    _assert_one_error_line(code, err, "writable location")
    code, err = _run_main(["estimate", str(laptop), str(obs), "--output-dir", str(blocker / "sub")], capfd)
    _assert_one_error_line(code, err, "writable location")
    assert blocker.read_text() == "not a folder"


def test_output_that_is_a_folder_is_refused_and_nothing_written(laptop, good_arrays, tmp_path, capfd):
    obs, folder = tmp_path / "obs.npz", tmp_path / "existing"
    obs.write_bytes(npz_bytes(good_arrays))
    folder.mkdir()
    code, err = _run_main(["estimate", str(laptop), str(obs), "--method", "icp", "--output", str(folder)], capfd)
    _assert_one_error_line(code, err, "found a folder")
    assert list(folder.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["existing", "obs.npz"]
    from artpose.errors import OutputError
    from artpose.observation import atomic_write_text

    with pytest.raises(OutputError, match="expected a file path, found a folder"):  # the writer itself
        atomic_write_text(folder, "{}")
    assert list(folder.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["existing", "obs.npz"]


@pytest.mark.parametrize("bad, expected", [("missing", "expected an observation .npz file"),
                                           ("noinit", "refines an initial root pose"),
                                           ("badlink", "unknown ['lid']")])
def test_a_bad_observation_among_several_fails_before_any_is_written(bad, expected, laptop, good_arrays, tmp_path,
                                                                     capfd):
    good, other, out = tmp_path / "good.npz", tmp_path / "other.npz", tmp_path / "out"
    good.write_bytes(npz_bytes(good_arrays))
    if bad == "noinit":
        other.write_bytes(npz_bytes(_variant(good_arrays, init_root_pose=None)))
    elif bad == "badlink":
        other.write_bytes(npz_bytes(_variant(good_arrays, link_names=np.array(["base", "link_1", "lid"]))))
    code, err = _run_main(["estimate", str(laptop), str(good), str(other), "--method", "icp", "--output-dir", str(out)],
                          capfd)
    _assert_one_error_line(code, err, expected)
    assert not out.exists() or list(out.iterdir()) == [], "an estimate was written before the bad observation failed"


def test_unknown_method_suggests_close_names(laptop, good_arrays, tmp_path, capfd):
    obs, out = tmp_path / "obs.npz", tmp_path / "out.json"
    obs.write_bytes(npz_bytes(good_arrays))
    code, err = _run_main(["estimate", str(laptop), str(obs), "--method", "icp+gtsm", "--output", str(out)], capfd)
    _assert_one_error_line(code, err, "icp+gtsam", out)
    from artpose.registry import get_method

    with pytest.raises(MethodNotFoundError, match="kiss-icp"):
        get_method("kiss_icp")


# ---------------------------------------------------------------- checkpoints
def test_checkpoints_of_another_version_or_architecture(tmp_path, laptop, good_arrays):
    torch = pytest.importorskip("torch")
    model_path, obs_path = laptop, tmp_path / "obs.npz"
    obs_path.write_bytes(npz_bytes(good_arrays))
    from policies.checkpoint import load_checkpoint, save_checkpoint
    from policies.config import get_config
    from policies.model import ReaperPolicy

    config = get_config("tiny")
    path = save_checkpoint(tmp_path / "good.pt", ReaperPolicy(config), step=1)
    assert load_checkpoint(path).step == 1  # control: the good one loads
    payload = torch.load(path, weights_only=True)
    for name, change, expected in [("version", {"version": 999}, "expected checkpoint version"),
                                   ("format", {"format": "something-else"}, "expected format")]:
        torch.save({**payload, **change}, tmp_path / f"{name}.pt")
        with pytest.raises(CheckpointError, match=expected):
            load_checkpoint(tmp_path / f"{name}.pt")
    other = get_config("tiny", head_hidden=config.head_hidden * 2 if isinstance(config.head_hidden, int)
                       else tuple(2 * h for h in config.head_hidden))
    with pytest.raises(CheckpointError, match="architecture"):
        load_checkpoint(path, expect=other)
    torch.save({**payload, "state_dict": {k: v[..., :1] for k, v in payload["state_dict"].items()}}, tmp_path / "w.pt")
    with pytest.raises(CheckpointError, match="expected weights"):
        load_checkpoint(tmp_path / "w.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match="expected a torch checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="expected a ReAPER checkpoint file, found nothing"):
        load_checkpoint(tmp_path / "missing.pt")
    # and through a method: reaper built on a checkpoint of another version
    import artpose

    with pytest.raises(CheckpointError, match="expected checkpoint version"):
        artpose.estimate(model_path, obs_path, method="reaper+gtsam", checkpoint=tmp_path / "version.pt")


# ---------------------------------------------------------------- real subprocesses (the honest check)
def test_real_processes_print_one_line_and_exit_2(laptop, good_arrays, tmp_path):
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(npz_bytes(good_arrays)[:200])
    out = tmp_path / "out.json"
    for argv, expected in [([str(laptop), str(truncated)], "readable .npz"),
                           ([str(laptop), str(truncated), "--method", "icp-gtsam"], "icp+gtsam")]:
        proc = subprocess.run([str(ARTPOSE), "estimate", *argv, "--output", str(out)], capture_output=True, text=True,
                              cwd=REPO, timeout=120)
        _assert_one_error_line(proc.returncode, proc.stderr, expected, out)
        assert proc.stdout == ""


# ---------------------------------------------------------------- other input forms: clouds, depth images, label and init files
def _input_files(folder: Path, good: dict) -> dict[str, Path]:
    """A good cloud, its labels and init, a good depth image (8 x 10 pixels at 1 m), and files with
    one fault each, written into ``folder``."""
    nan = good["points"].copy()
    nan[3] = np.nan
    bent = _bad_rotation()
    files = {"cloud": write_cloud(folder / "cloud.ply", good["points"]), "nan": write_cloud(folder / "nan.ply", nan),
             "labels": folder / "labels.npy", "short": folder / "short.npy", "init": folder / "init.npy",
             "bent": folder / "bent.json", "empty": folder / "empty.ply", "depth": folder / "depth.png",
             "zeros": write_png(folder / "zeros.png", np.zeros((8, 10), np.uint16)),
             "wide mask": write_png(folder / "wide_mask.png", np.ones((8, 11), np.uint8)),
             "label image": write_png(folder / "label_image.png", np.full((8, 10), good["labels"][0], np.uint8)),
             "small label image": write_png(folder / "small_labels.png", np.zeros((7, 10), np.uint8)),
             "mm npy": folder / "mm.npy", "metres png": write_png(folder / "metres.png", np.ones((8, 10), np.uint16))}
    np.save(files["labels"], good["labels"])
    np.save(files["short"], good["labels"][:10])
    np.save(files["init"], good["init_root_pose"])
    files["bent"].write_text(json.dumps(bent.tolist()))
    files["empty"].write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                              "property float z\nend_header\n")
    write_png(files["depth"], np.full((8, 10), 1000, np.uint16))
    np.save(files["mm npy"], np.full((8, 10), 1000.0))
    return files


INTRINSICS = "--intrinsics=100,100,5,4"
# name -> (arguments after MODEL, with {file} names of _input_files, text the message must hold)
INPUT_FORMS = {
    "ply with no points": (["{empty}", "--labels", "{labels}"], "at least one point"),
    "ply with a NaN point": (["{nan}", "--labels", "{labels}", "--init", "{init}"], "finite coordinates"),
    "labels of another length": (["{cloud}", "--labels", "{short}", "--init", "{init}"], "expected 64 labels"),
    "init not rigid": (["{cloud}", "--labels", "{labels}", "--init", "{bent}"], "rigid 4x4"),
    "depth all zeros": (["{zeros}", INTRINSICS, "--labels", "{label image}"], "valid depth"),
    "mask of another size": (["{depth}", INTRINSICS, "--mask", "{wide mask}"], "mask of the depth image's size"),
    "label image of another size": (["{depth}", INTRINSICS, "--labels", "{small label image}"],
                                    "label image of the depth image's size"),
    "missing intrinsics": (["{depth}", "--labels", "{label image}"], "--intrinsics fx,fy,cx,cy"),
    "negative intrinsics": (["{depth}", "--intrinsics=-100,100,5,4", "--labels", "{label image}"], "positive fx"),
    "depth npy in millimetres": (["{mm npy}", INTRINSICS, "--labels", "{label image}"], "--depth-scale"),
    "depth png in metres": (["{metres png}", INTRINSICS, "--labels", "{label image}"], "--depth-scale"),
    "depth scale not positive": (["{depth}", INTRINSICS, "--depth-scale", "0"], "positive number"),
    "intrinsics with a cloud": (["{cloud}", INTRINSICS, "--labels", "{labels}"], "only with a depth image"),
    "unknown suffix": (["{labels}.txt"], "a point cloud file"),
    "--up not numbers": (["{cloud}", "--labels", "{labels}", "--up", "0,up,1"], "up: expected a direction of three"),
    "--up of two numbers": (["{cloud}", "--labels", "{labels}", "--up", "0,1"], "three numbers X,Y,Z, got 2 numbers"),
    "--model-up zero": (["{cloud}", "--labels", "{labels}", "--model-up", "0,0,0"],
                        "model_up: expected a nonzero direction"),
    "--up infinite": (["{depth}", INTRINSICS, "--up", "0,inf,1"], "finite numbers"),
}


@pytest.fixture(scope="module")
def input_files(good_arrays, tmp_path_factory) -> dict[str, Path]:
    return _input_files(tmp_path_factory.mktemp("inputs"), good_arrays)


def _input_argv(args: list[str], files: dict[str, Path]) -> list[str]:
    return [a.format(**{k: str(v) for k, v in files.items()}) if "{" in a else a for a in args]


@pytest.mark.parametrize("name", list(INPUT_FORMS))
def test_bad_input_form_through_the_cli(name, laptop, input_files, tmp_path, capfd):
    args, expected = INPUT_FORMS[name]
    out = tmp_path / "out.json"
    code, err = _run_main(["estimate", str(laptop), *_input_argv(args, input_files), "--method", "icp+gtsam",
                           "--output", str(out)], capfd)
    _assert_one_error_line(code, err, expected, out)


def test_good_input_forms_pass_the_same_path(laptop, input_files, tmp_path, capfd):
    """The controls: the good cloud with its labels and init, and the good depth image with its label
    image, estimate fine, so the failures above are the faults'."""
    for args in (["{cloud}", "--labels", "{labels}", "--init", "{init}"],
                 ["{depth}", INTRINSICS, "--labels", "{label image}", "--init", "{init}"]):
        out = tmp_path / "out.json"
        code, err = _run_main(["estimate", str(laptop), *_input_argv(args, input_files), "--method", "icp+gtsam",
                               "--output", str(out)], capfd)
        assert code == 0, err
        assert out.is_file()
        out.unlink()


def test_a_bad_input_form_among_several_fails_before_any_is_written(laptop, input_files, tmp_path, capfd):
    out = tmp_path / "out"
    code, err = _run_main(["estimate", str(laptop), str(input_files["cloud"]), str(input_files["nan"]),
                           "--labels", str(input_files["labels"]), "--init", str(input_files["init"]),
                           "--method", "icp+gtsam", "--output-dir", str(out)], capfd)
    _assert_one_error_line(code, err, "finite coordinates")
    assert not out.exists() or list(out.iterdir()) == []


def test_a_malformed_ply_is_one_line_in_a_real_process(laptop, input_files, tmp_path):
    """Open3D's PLY reader writes to the process's stderr itself; that text ends up in the one line."""
    truncated = tmp_path / "truncated.ply"
    truncated.write_text("ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
                         "property float z\nend_header\n1 2 3\n")
    out = tmp_path / "out.json"
    proc = subprocess.run([str(ARTPOSE), "estimate", str(laptop), str(truncated), "--labels", str(input_files["labels"]),
                           "--output", str(out)], capture_output=True, text=True, cwd=REPO, timeout=120)
    _assert_one_error_line(proc.returncode, proc.stderr, "well-formed PLY", out)
    assert proc.stdout == ""


# ---------------------------------------------------------------- huge clouds
def test_huge_cloud_is_voxel_downsampled_per_label_with_a_warning(laptop, caplog):
    import artpose
    from artpose.pipeline import downsample_large
    from artpose.urdf import load_model

    model = load_model(laptop)
    points, parts = model.sample_surface(30_000, seed=1)
    names = list(model.link_names)
    labels = np.array([names.index(model.parts[p].frame_link) for p in parts])
    from artpose.geometry import make_pose

    obs = Observation(points + [0.0, 0.0, 1.0], labels, names, make_pose(None, [0.0, 0.0, 1.0]))
    assert downsample_large(obs, 30_000) is obs  # at or below the limit: untouched
    with caplog.at_level("WARNING", logger="artpose.pipeline"):
        small = downsample_large(obs, 2_000)
    assert "voxel-downsampled" in caplog.text
    assert 500 < len(small.points) <= 2_000
    assert set(np.unique(small.labels)) == set(np.unique(labels))
    # each centroid averages points of its own label only: it lies near that label's points
    from scipy.spatial import cKDTree

    for label in np.unique(labels):
        d_own = cKDTree(obs.points[obs.labels == label]).query(small.points[small.labels == label])[0]
        assert d_own.max() < 0.05 * model.diagonal
    np.testing.assert_array_equal(downsample_large(obs, 2_000).points, small.points)  # deterministic
    caplog.clear()
    with caplog.at_level("WARNING", logger="artpose.pipeline"):
        result = artpose.estimate(model, obs, method="icp+gtsam", max_observed_points=5_000)
    assert "voxel-downsampled" in caplog.text
    assert all(np.all(np.isfinite(T)) for T in result.camera_T_link.values())


def test_robustness_command_refuses_bad_methods_axes_and_a_folder_in_use(tmp_path_factory, tmp_path, capfd):
    import os

    from _eval_helpers import tiny_split

    code, err = _run_main(["robustness", "--methods", "icp+gtsm", "--out", str(tmp_path / "r")], capfd)
    _assert_one_error_line(code, err, "icp+gtsam")
    code, err = _run_main(["robustness", "--methods", "icp+gtsam", "--axes", "weather", "--out", str(tmp_path / "r")], capfd)
    _assert_one_error_line(code, err, "depth_noise")
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / ".lock").write_text(str(os.getpid()))  # a live process holds the folder
    code, err = _run_main(["robustness", "--methods", "icp+gtsam", "--data", str(tiny_split(tmp_path_factory)),
                           "--axes", "combined", "--out", str(busy)], capfd)
    _assert_one_error_line(code, err, "no other run is writing")
    assert not (busy / "results.jsonl").exists()
