"""`artpose train` end to end at a tiny budget, resume, and the registered reaper methods."""
from __future__ import annotations

import csv

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from artpose.cli import app


@pytest.fixture(scope="module")
def split_dir(tmp_path_factory):
    from artpose.data import make_split

    out = tmp_path_factory.mktemp("reaper_split")
    make_split(out, ["oven"], instances=2, views=2, seed=0, max_points=256)
    return out


def test_train_writes_checkpoint_curves_and_resumes(split_dir, tmp_path):
    from policies.checkpoint import load_checkpoint

    out = tmp_path / "run"
    args = ["train", "--config", "tiny", "--data", str(split_dir), "--out", str(out), "--imitation-steps", "12",
            "--rl-steps", "1", "--set", "lr_final_frac=0.5", "--export", str(tmp_path / "ship.pt")]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    for name in ("checkpoint.pt", "policy.pt", "curves.csv", "curves.png"):
        assert (out / name).is_file()
    rows = list(csv.DictReader((out / "curves.csv").open()))
    assert any(r["imitation/loss"] for r in rows) and rows[-1]["phase"] == "final"
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt.optimizer is not None and ckpt.phase == "rl" and ckpt.step == 1
    shipped = load_checkpoint(tmp_path / "ship.pt")
    assert shipped.optimizer is None and "artpose train" in shipped.meta["command"]
    assert shipped.config.lr_final_frac == 0.5 and "--set lr_final_frac=0.5" in shipped.meta["command"]
    # resume with one more PPO iteration continues from the saved state
    again = CliRunner().invoke(app, [*args[:-2], "--rl-steps", "2", "--resume"])
    assert again.exit_code == 0, again.output
    resumed = load_checkpoint(out / "checkpoint.pt")
    assert resumed.step == 2
    # ... and ends with the weights of an uninterrupted run (PPO's sampling is seeded per iteration)
    whole = tmp_path / "whole"
    args_whole = [a if a != str(out) else str(whole) for a in args[:-2]]
    assert CliRunner().invoke(app, [*args_whole, "--rl-steps", "2"]).exit_code == 0
    uninterrupted = load_checkpoint(whole / "checkpoint.pt")
    for name, tensor in uninterrupted.policy.state_dict().items():
        assert torch.equal(tensor, resumed.policy.state_dict()[name]), name


@pytest.mark.parametrize("soft, stop_at, saved_at", [(0.25, 7, 5), (0.0, 11, 10), (0.25, 17, 16)])
def test_imitation_interrupted_and_resumed_ends_as_an_uninterrupted_run(split_dir, tmp_path, soft, stop_at, saved_at):
    """The checkpoint keeps the DAgger buffer (its contexts made again from their rounds' generator
    states) and, within a round, the round's generator: a run stopped at step 7 or 11 (resumed from
    the mid-round checkpoints at 5 and 10) or 17 (from the end of round 2 at 16) ends with the weights
    and curves of one that never stopped."""
    from policies.checkpoint import load_checkpoint, save_checkpoint
    from policies.config import get_config
    from policies.training import train

    cfg = get_config("tiny", imitation_steps=24, dagger_rounds=3, episodes_per_round=4, rl_steps=1,
                     checkpoint_every=5, soft_label_temperature=soft)

    class Stop(Exception):
        pass

    def stop(phase, step, total, stats):
        if phase == "imitation" and step == stop_at:
            raise Stop

    whole = train(cfg, split_dir, tmp_path / "whole")
    with pytest.raises(Stop):
        train(cfg, split_dir, tmp_path / "cut", progress=stop)
    saved = load_checkpoint(tmp_path / "cut" / "checkpoint.pt")
    assert saved.phase == "imitation" and saved.step == saved_at
    assert saved.extra["imitation"]["buffer"]["pose"].shape[1:] == (4, 4)
    assert ("rng" in saved.extra["imitation"]) == (saved.step % 8 != 0)
    resumed = train(cfg, split_dir, tmp_path / "cut", resume=True)
    assert (tmp_path / "cut" / "curves.csv").read_text() == (tmp_path / "whole" / "curves.csv").read_text()
    expected = load_checkpoint(whole.policy).policy.state_dict()
    for name, tensor in load_checkpoint(resumed.policy).policy.state_dict().items():
        assert torch.equal(tensor, expected[name]), name
    if stop_at != 7:
        return
    # a checkpoint without the buffer (an older artpose) still resumes: the round is collected again
    save_checkpoint(tmp_path / "cut" / "checkpoint.pt", saved.policy, step=saved.step, phase=saved.phase,
                    optimizer=_adam_state(saved), meta=saved.meta, extra={"curves": saved.extra["curves"]})
    again = train(cfg, split_dir, tmp_path / "cut", resume=True)
    assert load_checkpoint(again.checkpoint).phase == "rl"


def test_a_resumed_buffer_must_be_whole_and_from_the_same_problems(split_dir, tmp_path, caplog):
    """A damaged buffer is a CheckpointError naming the file; one made on other training problems
    (the buffer refers to them by position) is dropped with a warning and the round collected again."""
    from artpose.errors import CheckpointError
    from policies.checkpoint import load_checkpoint, save_checkpoint
    from policies.config import get_config
    from policies.training import train

    cfg = get_config("tiny", imitation_steps=12, dagger_rounds=2, episodes_per_round=2, rl_steps=0, checkpoint_every=4)
    out = tmp_path / "run"

    class Stop(Exception):
        pass

    def stop(phase, step, total, stats):
        if step == 9:
            raise Stop

    with pytest.raises(Stop):
        train(cfg, split_dir, out, progress=stop)
    ckpt = load_checkpoint(out / "checkpoint.pt")  # step 8, within the second round
    saved = {**ckpt.extra["imitation"]}
    assert ckpt.step == 8 and saved["problems"] and saved["buffer"]["pose"].shape[1:] == (4, 4) and saved["rng"]

    def rewrite(imitation):
        save_checkpoint(out / "checkpoint.pt", ckpt.policy, step=8, phase="imitation", optimizer=_adam_state(ckpt),
                        meta=ckpt.meta, extra={"curves": ckpt.extra["curves"], "imitation": imitation})

    rewrite({**saved, "buffer": {**saved["buffer"], "rounds": [{"episodes": 2}]}})  # a round without its generator
    with pytest.raises(CheckpointError, match="checkpoint.pt: expected a DAgger buffer"):
        train(cfg, split_dir, out, resume=True)
    for other in ({"problems": ["another case"] + saved["problems"][1:]},  # another case, or
                  {"problems_sha256": "0" * 64}):  # the same names over other clouds (a split made again)
        rewrite({**saved, **other})
        caplog.clear()
        with caplog.at_level("WARNING", logger="policies.training"):
            result = train(cfg, split_dir, out, resume=True)
        assert "made on other training problems" in caplog.text
        assert load_checkpoint(result.checkpoint).phase == "rl"
    # a resume whose config would make other contexts or labels (here soft labels after hard ones,
    # which np.stack could not even batch together) collects the round again
    from dataclasses import replace

    rewrite(saved)
    caplog.clear()
    with caplog.at_level("WARNING", logger="policies.training"):
        result = train(replace(cfg, soft_label_temperature=0.5), split_dir, out, resume=True)
    assert "made with other soft_label_temperature" in caplog.text
    assert load_checkpoint(result.checkpoint).phase == "rl"


def _adam_state(ckpt):
    optimizer = torch.optim.Adam(ckpt.policy.parameters())
    optimizer.load_state_dict(ckpt.optimizer)
    return optimizer


def test_train_flags_and_set_overrides_combine_and_a_resume_records_this_runs_config(split_dir, tmp_path):
    from policies.checkpoint import load_checkpoint

    out = tmp_path / "run"
    base = ["train", "--config", "tiny", "--data", str(split_dir), "--out", str(out), "--imitation-steps", "4"]
    result = CliRunner().invoke(app, [*base, "--set", "rl_steps=1", "--set", "seed=3"])
    assert result.exit_code == 0, result.output
    first = load_checkpoint(out / "policy.pt")
    assert first.config.rl_steps == 1 and first.config.seed == 3
    # a flag wins over --set of the same field; the resumed run records its own config and one final row
    again = CliRunner().invoke(app, [*base, "--set", "rl_steps=5", "--rl-steps", "2", "--set", "seed=3",
                                     "--set", "level_budget=2", "--resume"])
    assert again.exit_code == 0, again.output
    resumed = load_checkpoint(out / "policy.pt")
    assert resumed.config.rl_steps == 2 and resumed.config.level_budget == 2
    phases = [r["phase"] for r in csv.DictReader((out / "curves.csv").open())]
    assert phases.count("final") == 1 and phases[-1] == "final" and phases.count("rl") == 2


def test_train_refuses_output_paths_it_cannot_write_before_training(split_dir, tmp_path):
    from artpose.errors import DataError, OutputError

    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    base = ["train", "--config", "tiny", "--data", str(split_dir), "--imitation-steps", "4", "--rl-steps", "0"]
    result = CliRunner().invoke(app, [*base, "--out", str(tmp_path / "afile")])
    assert isinstance(result.exception, OutputError) and "found a file" in str(result.exception)
    result = CliRunner().invoke(app, [*base, "--out", str(tmp_path / "run"), "--export", str(tmp_path / "adir")])
    assert isinstance(result.exception, OutputError) and not (tmp_path / "run").exists()
    result = CliRunner().invoke(app, [*base, "--out", str(tmp_path / "none"), "--data", str(tmp_path / "nothing")])
    assert result.exit_code != 0 and not (tmp_path / "none").exists()
    assert isinstance(result.exception, DataError), repr(result.exception)
    assert "expected a benchmark folder with manifest.json" in str(result.exception)


def test_train_rejects_an_unknown_preset(tmp_path):
    from artpose.cli import main  # noqa: F401  (the error path goes through main)
    from artpose.errors import ConfigError

    result = CliRunner().invoke(app, ["train", "--config", "huge", "--out", str(tmp_path)])
    assert isinstance(result.exception, ConfigError), repr(result.exception)
    assert "preset 'huge': expected one of ['default', 'paper', 'pointnet', 'reaper-default', 'reaper-pca', 'tiny']" in str(result.exception)


def test_reaper_methods_are_registered_and_estimate(split_dir, tmp_path):
    from artpose.data import load_split
    from artpose.geometry import is_rigid, perturb_pose
    from artpose.observation import Observation
    from artpose.registry import list_methods
    from policies.checkpoint import save_checkpoint
    from policies.config import get_config
    from policies.model import ReaperPolicy

    names = {m.name for m in list_methods()}
    assert {"reaper", "reaper+gtsam", "reaper+energy", "reaper-fast"} <= names
    ckpt = save_checkpoint(tmp_path / "tiny.pt", ReaperPolicy(get_config("tiny")))
    case = load_split(split_dir, "test")[0]
    model, obs, truth = case.load_model(), case.load_observation(), case.load_ground_truth()
    root = model.root_part.frame_link
    init = perturb_pose(np.asarray(truth.camera_T_link[root]), np.random.default_rng(0), 0.1, 0.01)
    obs = Observation(obs.points, obs.labels, obs.link_names, init)
    import artpose
    from artpose.kinematics.energy import EnergySolver
    from artpose.kinematics.gtsam_solver import GtsamJointSolver
    from artpose.pipeline import Estimator
    from artpose.registry import get_method
    from policies.registrar import ReaperRegistrar

    solvers = {"reaper": GtsamJointSolver, "reaper+gtsam": GtsamJointSolver, "reaper+energy": EnergySolver,
               "reaper-fast": GtsamJointSolver}
    estimates = {}
    for method, solver in solvers.items():
        runner = get_method(method, checkpoint=ckpt, max_steps=4)
        assert isinstance(runner, Estimator) and isinstance(runner.root_registrar, ReaperRegistrar)
        assert type(runner.child_solver) is solver, (method, runner.child_solver)
        assert runner.name == method
        est = artpose.estimate(model, obs, method=method, checkpoint=ckpt, max_steps=4)
        assert est.method == method
        assert set(est.camera_T_link) == set(model.link_names)
        assert all(is_rigid(T, 1e-5) for T in est.camera_T_link.values())
        estimates[method] = est
    # reaper is reaper+gtsam under another name
    alias, gtsam = estimates["reaper"], estimates["reaper+gtsam"]
    assert alias.joints == gtsam.joints and alias.unobserved_parts == gtsam.unobserved_parts
    assert all(np.array_equal(alias.camera_T_link[k], gtsam.camera_T_link[k]) for k in model.link_names)
