"""`artpose estimate MODEL OBS.npz ... --method NAME [--output OUT.json | --output-dir DIR]` and
`artpose methods`, as the estimate contract says (artpose.pipeline, artpose.observation)."""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from artpose.cli import app, main
from kinematics_helpers import synthetic_observation


@pytest.fixture(scope="module")
def observations(quirks_model, tmp_path_factory):
    folder = tmp_path_factory.mktemp("obs")
    paths = []
    for seed in range(2):
        obs, _ = synthetic_observation(quirks_model, np.array([0.6, 0.003, 0.4]), seed=seed, n_per_part=150,
                                       init_error=(np.radians(10), 0.02))
        obs.save(folder / f"view{seed}.npz")
        paths.append(folder / f"view{seed}.npz")
    obs.init_root_pose = None
    obs.save(folder / "noinit.npz")
    return paths, folder / "noinit.npz"


def _check_contract(data, model):
    assert set(data) >= {"method", "camera_T_link", "joints", "time_s"}
    assert set(data["camera_T_link"]) == set(model.link_names)
    assert all(np.asarray(v).shape == (4, 4) for v in data["camera_T_link"].values())
    assert set(data["joints"]) == set(model.joint_names)
    assert 0 < data["time_s"] < 60


def test_estimate_one_observation_to_a_file(quirks_dir, quirks_model, observations, tmp_path):
    out = tmp_path / "out.json"
    result = CliRunner().invoke(app, ["estimate", str(quirks_dir), str(observations[0][0]), "--method", "icp+energy",
                                      "--output", str(out)])
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    _check_contract(data, quirks_model)
    assert data["method"] == "icp+energy"


def test_estimate_several_to_a_folder_and_one_to_stdout(quirks_dir, quirks_model, observations, tmp_path):
    result = CliRunner().invoke(app, ["estimate", str(quirks_dir / "mobility.urdf"), *map(str, observations[0]),
                                      "--method", "icp", "--output-dir", str(tmp_path / "est")])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "est").iterdir()) == ["view0.json", "view1.json"]
    for path in (tmp_path / "est").iterdir():
        _check_contract(json.loads(path.read_text()), quirks_model)
    printed = CliRunner().invoke(app, ["estimate", str(quirks_dir), str(observations[0][1]), "-m", "icp+gtsam"])
    assert printed.exit_code == 0, printed.output
    _check_contract(json.loads(printed.stdout), quirks_model)


@pytest.mark.parametrize("args, expected", [
    (["{noinit}", "--method", "icp"], "refines an initial root pose"),
    (["{obs}", "--method", "icp+nothing"], "expected a registered method"),
    (["{obs}", "{obs2}", "--output", "{tmp}/o.json"], "expected one observation"),
    (["{tmp}/missing.npz"], "expected an observation .npz file"),
    (["{obs}", "-m", "icp[bogus=1]"], "unknown 'bogus'"),
    (["{obs}", "--output", "{tmp}"], "found a folder"),
])
def test_bad_input_is_one_line_and_exit_code_2(quirks_dir, observations, tmp_path, monkeypatch, capsys, args, expected):
    (obs, obs2), noinit = observations
    argv = [a.format(noinit=noinit, obs=obs, obs2=obs2, tmp=tmp_path) for a in args]
    monkeypatch.setattr(sys, "argv", ["artpose", "estimate", str(quirks_dir), *argv])
    with pytest.raises(SystemExit) as exit_info:
        main()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("artpose: error:") and expected in err


def test_methods_lists_the_combos_one_line_each():
    result = CliRunner().invoke(app, ["methods"])
    assert result.exit_code == 0
    lines = {line.split()[0]: line for line in result.stdout.splitlines()}
    for name in ("icp", "icp+gtsam", "icp+energy", "icp-p2p+energy", "kiss-icp", "greedy+energy", "fpfh-ransac+icp+gtsam"):
        assert name in lines
    assert "[refine+global]" in lines["fpfh-ransac+icp"] and "[refine]" in lines["greedy"]


@pytest.mark.parametrize("command", ["evaluate", "benchmark"])
def test_help_shows_the_variant_syntax_with_its_brackets(command):
    """Help texts are rich markup, where [...] is a tag: the variant syntax must survive it."""
    result = CliRunner().invoke(app, [command, "--help"], terminal_width=200)
    assert result.exit_code == 0
    assert "NAME[key=value;...]" in result.output


def test_up_and_model_up_options_reach_every_observation_and_leave_other_methods_unchanged(
        quirks_dir, observations, tmp_path, monkeypatch):
    """--up / --model-up apply to every INPUT (seen by the method as Observation.up / model_up,
    normalised); a method without a gravity-aware mode writes the same poses with them."""
    import artpose.pipeline as pipeline

    seen = []
    run_call = pipeline.MethodRun.__call__

    def recording(self, observation):
        seen.append((observation.up, observation.model_up))
        return run_call(self, observation)

    plain = CliRunner().invoke(app, ["estimate", str(quirks_dir), *map(str, observations[0]), "-m", "icp+gtsam",
                                     "--output-dir", str(tmp_path / "plain")])
    assert plain.exit_code == 0, plain.output
    monkeypatch.setattr(pipeline.MethodRun, "__call__", recording)
    given = CliRunner().invoke(app, ["estimate", str(quirks_dir), *map(str, observations[0]), "-m", "icp+gtsam",
                                     "--up", "0,-2,0", "--model-up", "0, 0, 1", "--output-dir", str(tmp_path / "up")])
    assert given.exit_code == 0, given.output
    assert len(seen) == 2
    for up, model_up in seen:
        np.testing.assert_allclose(up, [0.0, -1.0, 0.0])
        np.testing.assert_allclose(model_up, [0.0, 0.0, 1.0])
    for name in ("view0.json", "view1.json"):
        a, b = (json.loads((tmp_path / d / name).read_text()) for d in ("plain", "up"))
        for link in a["camera_T_link"]:  # within 1e-12: several threads may reorder sums
            np.testing.assert_allclose(a["camera_T_link"][link], b["camera_T_link"][link], rtol=0, atol=1e-12)
        assert a["joints"].keys() == b["joints"].keys()
        np.testing.assert_allclose(list(a["joints"].values()), list(b["joints"].values()), rtol=0, atol=1e-12)
