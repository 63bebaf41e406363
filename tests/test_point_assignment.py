"""Estimation without part labels: the point assignment, point_links in OUT.json, the evaluator's
labels switch and point_accuracy, and a regression on one test case per category of a small split
made like the built-in one (seed 0, one instance and one view per category)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from artpose.errors import ArtposeError
from artpose.observation import Observation

@pytest.fixture(scope="module")
def split_dir(tmp_path_factory) -> Path:
    from artpose.data import make_split

    out = tmp_path_factory.mktemp("unlabelled") / "split"
    make_split(out, None, instances=1, views=1, seed=0)
    return out


@pytest.fixture(scope="module")
def cases(split_dir):
    """One test case per category."""
    from artpose.data import load_split

    chosen: dict[str, object] = {}
    for case in load_split(split_dir, split="test"):
        chosen.setdefault(case.category, case)
    return list(chosen.values())


def test_assignment_at_the_true_pose_labels_most_points_and_rejects_far_ones(cases):
    from artpose.kinematics.samples import part_samples
    from artpose.point_assignment import assign_points

    case = cases[0]
    model, obs, truth = case.load_model(), case.load_observation(), case.load_ground_truth()
    poses = [truth.camera_T_link[p.frame_link] for p in model.parts]
    far = obs.points.mean(0) + 10 * model.diagonal
    points = np.vstack([obs.points, far])
    a = assign_points(points, part_samples(model, 6000), poses, 0.03 * model.diagonal, 0.01 * model.diagonal)
    truth_part = np.array([model.part_of_link[obs.link_names[label]] for label in obs.labels])
    assert a.part[-1] == -1 and a.point_links(model)[-1] is None
    assert np.mean(a.part[:-1] == truth_part) > 0.93


def test_unlabelled_estimate_writes_point_links_and_labelled_does_not(cases, tmp_path):
    from artpose.pipeline import estimate_files

    case = cases[0]
    obs = case.load_observation()
    truth = case.load_ground_truth()
    model = case.load_model()
    init = truth.camera_T_link[model.root_link]
    Observation(obs.points, obs.labels, obs.link_names, init).save(tmp_path / "labelled.npz")
    Observation(obs.points, None, None, init).save(tmp_path / "bare.npz")
    estimate_files(case.model_path, [tmp_path / "labelled.npz", tmp_path / "bare.npz"], "icp+gtsam",
                   output_dir=tmp_path / "out")
    labelled = json.loads((tmp_path / "out" / "labelled.json").read_text())
    bare = json.loads((tmp_path / "out" / "bare.json").read_text())
    assert "point_links" not in labelled
    assert len(bare["point_links"]) == len(obs.points)
    frames = {p.frame_link for p in model.parts}
    assert set(bare["point_links"]) <= frames | {None}


def test_methods_that_need_labels_say_so(cases):
    from artpose import estimate

    case = cases[0]
    obs = case.load_observation()
    bare = Observation(obs.points, None, None, None)
    with pytest.raises(ArtposeError, match="needs labels"):
        estimate(case.model_path, bare, method="dense")


def test_protocol_withholds_labels_and_point_accuracy_counts_outliers_as_wrong(cases):
    from artpose.urdf import load_model
    from evaluation.metrics import point_accuracy
    from evaluation.protocols import Protocol

    case = cases[0]
    model, obs = load_model(case.model_path), case.load_observation()
    seen = Protocol("refine", labels="none").prepare(case.id, obs, np.eye(4), 1.0)
    assert seen.labels is None and seen.init_root_pose is not None
    assert "labels" not in Protocol("refine").to_json()
    links = [model.parts[model.part_of_link[obs.link_names[label]]].frame_link for label in obs.labels]
    assert point_accuracy(model, obs, links) == 1.0
    links[0] = None
    assert point_accuracy(model, obs, links) < 1.0


def test_icp_gtsam_without_labels_holds_its_accuracy_on_one_case_per_category(cases):
    """Refine protocol, labels withheld, icp+gtsam on one test case per category; the bounds sit
    below what the method reaches there (6 of 7, 97 % of the points)."""
    from evaluation.metrics import ModelReference, point_accuracy, relative_success_key, score_estimate
    from evaluation.protocols import Protocol
    from artpose.registry import get_method

    method = get_method("icp+gtsam")
    successes, accuracies = [], []
    for case in cases:
        model, obs, truth = case.load_model(), case.load_observation(), case.load_ground_truth()
        reference = ModelReference(model)
        seen = Protocol("refine", labels="none").prepare(case.id, obs, truth.camera_T_link[model.root_link],
                                                         reference.diagonal_m)
        result = method.estimate(model, seen)
        metrics = score_estimate(reference, result.camera_T_link, result.joints, truth, obs)
        successes.append(metrics.success[relative_success_key(5.0, 0.05)])
        accuracies.append(point_accuracy(model, obs, result.point_links))
    assert sum(successes) >= len(successes) - 2  # it misses one of the seven (the washing machine)
    assert np.mean(accuracies) >= 0.93  # it labels about 97 % of the points


def test_evaluate_labels_none_reports_point_accuracy(split_dir, tmp_path):
    from typer.testing import CliRunner

    from artpose.cli import app

    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["evaluate", str(split_dir), "--methods", "icp+gtsam", "--categories", "laptop",
                                      "--per-category", "1", "--labels", "none", "--backend", "serial",
                                      "--worst", "0", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "points labelled" in result.output
    record = json.loads((out / "results.jsonl").read_text().splitlines()[0])
    assert record["status"] == "ok" and record["point_accuracy"] > 0.9
    assert len(record["estimate"]["point_links"]) > 0
    bad = CliRunner().invoke(app, ["evaluate", str(split_dir), "--methods", "icp+gtsam", "--labels", "some"])
    assert bad.exit_code != 0
