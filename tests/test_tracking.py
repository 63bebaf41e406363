"""Sequences (`artpose data make --sequences`), the Tracker and `artpose track`, and the tracking
evaluation (`artpose evaluate-track`, the benchmarks page's tracking section)."""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from artpose.cli import app, main
from artpose.errors import OutputError
from artpose.geometry import axis_angle_matrix, make_pose, rotation_error_deg
from artpose.observation import GroundTruth, Observation, load_observation
from artpose.sequences import SequenceMotion, load_sequences, make_sequences
from artpose.tracking import Tracker, fit_residual

FRAMES = 8
SETTINGS = dict(categories=["laptop"], instances=1, sequences=1, seed=0, motion=SequenceMotion(frames=FRAMES),
                max_points=512)


@pytest.fixture(scope="module")
def sequence_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq") / "laptop"
    make_sequences(out, **SETTINGS)
    return out


@pytest.fixture(scope="module")
def sequence(sequence_dir):
    from artpose.data import load_model_cached

    (seq,) = load_sequences(sequence_dir, "test")
    model = load_model_cached(str(seq.model_path))
    return (seq, model, [load_observation(p) for p in seq.observation_paths],
            [GroundTruth.load(p) for p in seq.ground_truth_paths])


def _part_errors(model, estimate, truth) -> list[float]:
    return [float(rotation_error_deg(estimate.camera_T_link[p.frame_link], truth.camera_T_link[p.frame_link]))
            for p in model.parts if not p.mesh.is_empty]


def _files(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_sequence_moves_smoothly_and_every_frame_has_its_truth(sequence_dir, sequence):
    seq, model, observations, truths = sequence
    manifest = json.loads((sequence_dir / "manifest.json").read_text())
    assert [s["id"] for s in manifest["sequences"]] == [seq.id] and len(manifest["cases"]) == FRAMES
    assert seq.frame_ids == tuple(f"{seq.id}_f{k:04d}" for k in range(FRAMES))
    assert [t.meta["frame"] for t in truths] == list(range(FRAMES))
    assert all(0 < len(o.points) <= 512 and o.labels is not None for o in observations)
    (joint,) = model.movable_joints
    states = np.array([t.joints[joint.name] for t in truths])
    assert np.all(np.abs(np.diff(states)) <= 0.02 * np.ptp(joint.range) + 1e-9)
    assert np.ptp(states) > 0  # the joint moves
    cameras = [np.asarray(t.meta["camera_T_base"]) for t in truths]
    steps = [rotation_error_deg(a, b) for a, b in zip(cameras, cameras[1:])]
    assert 0.1 < min(steps) and max(steps) < 2.0  # about a degree per frame


def test_sequences_resume_to_the_same_bytes_and_refuse_other_settings(sequence_dir, tmp_path):
    out = tmp_path / "resumed"

    def interrupt(done, total, case_id):
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        make_sequences(out, **SETTINGS, progress=interrupt)
    assert not (out / "manifest.json").exists()
    make_sequences(out, **SETTINGS)
    assert _files(out) == _files(sequence_dir)
    with pytest.raises(OutputError, match="other settings"):
        make_sequences(out, **{**SETTINGS, "motion": SequenceMotion(frames=FRAMES + 1)})


def test_the_data_make_cli_writes_sequences(tmp_path):
    out = tmp_path / "cli"
    result = CliRunner().invoke(app, ["data", "make", "--out", str(out), "--categories", "laptop", "--instances", "1",
                                      "--sequences", "1", "--frames", "3", "--max-points", "200"])
    assert result.exit_code == 0, result.output
    assert "1 sequences, 3 cases" in result.output
    assert len(load_sequences(out, "test")[0].frame_ids) == 3


def _init(model, truth, angle_deg=10.0, offset=0.02):
    root = np.asarray(truth.camera_T_link[model.root_link], dtype=float)
    turn = make_pose(axis_angle_matrix(np.array([0.0, 0.6, 0.8]), np.radians(angle_deg)), [offset, 0.0, 0.0])
    return root @ turn


def test_the_tracker_follows_a_smooth_sequence(sequence):
    seq, model, observations, truths = sequence
    tracker = Tracker(model, init=_init(model, truths[0]))
    frames = tracker.track(observations)
    assert [f.start for f in frames] == ["init"] + ["previous"] * (FRAMES - 1)
    assert not any(f.lost or f.reinitialised for f in frames)
    for frame, truth in zip(frames, truths):
        assert max(_part_errors(model, frame.estimate, truth)) < 3.0
        (joint,) = model.movable_joints
        assert abs(frame.estimate.joints[joint.name] - truth.joints[joint.name]) < np.radians(3)
        assert frame.residual_m < 0.007 * model.diagonal and frame.estimate.time_s > 0


def _jumped(observation, truth, angle_deg=120.0):
    """The frame with the object turned ``angle_deg`` about the camera's view axis through its centre."""
    centre = observation.points.mean(axis=0)
    jump = make_pose(axis_angle_matrix(np.array([0.0, 0.0, 1.0]), np.radians(angle_deg)), [0.0, 0.0, 0.0])
    jump[:3, 3] = centre - jump[:3, :3] @ centre
    moved = Observation(observation.points @ jump[:3, :3].T + jump[:3, 3], observation.labels, observation.link_names)
    return moved, GroundTruth({k: jump @ v for k, v in truth.camera_T_link.items()}, truth.joints)


def test_a_lost_frame_is_refined_again_at_the_full_budget(sequence):
    seq, model, observations, truths = sequence
    tracker = Tracker(model, init=_init(model, truths[0]))
    for observation in observations[:3]:
        tracker.step(observation)
    moved, truth = _jumped(observations[3], truths[3])
    frame = tracker.step(moved)
    assert frame.lost and not frame.reinitialised and "refined_residual_m" in frame.extras
    assert max(_part_errors(model, frame.estimate, truth)) < 5.0
    assert frame.residual_m == pytest.approx(fit_residual(model, frame.estimate, moved))
    assert frame.residual_m < 0.007 * model.diagonal


def test_a_lost_track_is_re_initialised(sequence):
    seq, model, observations, truths = sequence
    # a per-frame method that keeps the root where the last frame left it cannot follow a jump
    fixed = {"min_root_points": 10**9, "children.refine_root": False}
    root = np.asarray(truths[0].camera_T_link[model.root_link], dtype=float)
    tracker = Tracker(model, "icp+gtsam", fixed, init=root)
    assert not tracker.step(observations[0]).lost
    moved, truth = _jumped(observations[1], truths[1])
    frame = tracker.step(moved)
    assert frame.lost and frame.reinitialised and frame.extras["refined_residual_m"] > 0.007 * model.diagonal
    assert max(_part_errors(model, frame.estimate, truth)) < 5.0
    assert frame.residual_m == pytest.approx(fit_residual(model, frame.estimate, moved))
    assert frame.residual_m < 0.007 * model.diagonal
    follow = tracker.step(_jumped(observations[2], truths[2])[0])  # the track goes on from the re-initialised pose
    assert not follow.lost and follow.start == "previous"


def test_track_writes_one_file_per_frame_or_one_tracks_file(sequence_dir, sequence, tmp_path):
    seq, model, _, truths = sequence
    np.save(tmp_path / "init.npy", _init(model, truths[0]))
    folder = seq.observation_paths[0].parent
    result = CliRunner().invoke(app, ["track", str(seq.model_path), str(folder), "--init", str(tmp_path / "init.npy"),
                                      "--output-dir", str(tmp_path / "frames")])
    assert result.exit_code == 0, result.output
    written = sorted(p.name for p in (tmp_path / "frames").iterdir())
    assert written == [f"f{k:04d}.json" for k in range(FRAMES)]
    for name in written:
        data = json.loads((tmp_path / "frames" / name).read_text())
        assert set(data["camera_T_link"]) == set(model.link_names) and set(data["joints"]) == set(model.joint_names)
        assert data["track"]["frame"] == int(name[1:5]) and data["track"]["lost"] is False
    result = CliRunner().invoke(app, ["track", str(seq.model_path), *map(str, seq.observation_paths[:3]), "--init",
                                      str(tmp_path / "init.npy"), "--output", str(tmp_path / "tracks.json")])
    assert result.exit_code == 0, result.output
    tracks = json.loads((tmp_path / "tracks.json").read_text())
    assert tracks["n_frames"] == 3 and tracks["lost_frames"] == 0 and tracks["fps"] > 0
    assert [f["input"] for f in tracks["frames"]] == [str(p) for p in seq.observation_paths[:3]]


@pytest.mark.parametrize("args, expected", [
    (["{empty}"], "found none"),
    (["{tmp}/missing.npz"], "found nothing there"),
    (["{frame}", "--output", "{tmp}/a.json", "--output-dir", "{tmp}/d"], "got both"),
    (["{frame}", "--output", "{tmp}"], "found a folder"),
    (["{frame}", "--init", "{tmp}/skew.npy"], "rigid"),
    (["{frame}", "--method", "no-such-method"], "no-such-method"),
    (["{frame}", "--reinit", "icp+gtsam"], "expected a global method"),
    (["{other}"], "link"),
])
def test_bad_track_input_is_one_line_and_exit_code_2(sequence, tmp_path, monkeypatch, capsys, args, expected):
    seq, model, observations, _ = sequence
    (tmp_path / "empty").mkdir()
    np.save(tmp_path / "skew.npy", np.diag([2.0, 1.0, 1.0, 1.0]))
    Observation(observations[0].points, np.zeros(len(observations[0].points), int), ["not_a_link"]).save(
        tmp_path / "other.npz")
    argv = [a.format(empty=tmp_path / "empty", tmp=tmp_path, frame=seq.observation_paths[0],
                     other=tmp_path / "other.npz") for a in args]
    monkeypatch.setattr(sys, "argv", ["artpose", "track", str(seq.model_path), *argv])
    with pytest.raises(SystemExit) as exit_info:
        main()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("artpose: error:") and expected in err and "\n" not in err
    assert not (tmp_path / "a.json").exists() and not (tmp_path / "d").exists()


def test_tracks_are_scored_against_the_refine_protocol_and_reach_the_page(sequence_dir, tmp_path_factory, tmp_path):
    from _eval_helpers import register_test_methods, tiny_split
    from evaluation.benchmark import evaluate_split
    from evaluation.benchmarks_page import write_benchmarks_page
    from evaluation.tracks import evaluate_tracks

    run = evaluate_tracks(sequence_dir, ["icp+gtsam"], tmp_path / "track", refine="icp+gtsam")
    assert [(r["kind"], r["status"], len(r["frames"])) for r in run.records] == [("track", "ok", FRAMES),
                                                                                ("refine", "ok", FRAMES)]
    cell = run.summary["track"]["all"]["icp+gtsam"]
    assert cell["n_frames"] == FRAMES and cell["lost_frames"] == 0 and cell["fps"] > 0
    assert cell["part_rot_err_deg"] < 3.0
    assert run.summary["ratio"]["icp+gtsam"]["part_rot_err_deg"] > 0
    again = evaluate_tracks(sequence_dir, ["icp+gtsam"], tmp_path / "track", refine="icp+gtsam")
    assert again.n_new == 0 and again.summary == run.summary  # resumed: nothing run twice
    register_test_methods()
    bench = tmp_path_factory.mktemp("bench")
    evaluate_split(tiny_split(tmp_path_factory), ["test-init"], bench, protocols=("refine",), worst_k=0, workers=1)
    page = write_benchmarks_page(bench, tmp_path / "page.md", track_runs=[tmp_path / "track"])
    text = page.read_text()
    assert "## Tracking: track" in text and "artpose evaluate-track" in text and "| laptop | icp+gtsam | track |" in text
