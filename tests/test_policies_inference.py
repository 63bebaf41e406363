"""The greedy step (policies.inference) against the network's own forward pass."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from artpose.mdp import demo_pair
from policies.config import get_config
from policies.context import ContextOptions, make_context
from policies.problems import Problem, perturbed_inits
from policies.rollout import RolloutSettings, run_episodes
from policies.inference import GreedyStep
from policies.model import ReaperPolicy


@pytest.mark.parametrize("preset,residual", [("tiny", True), ("tiny", False), ("pointnet", True)])
def test_greedy_step_gives_the_networks_logits_and_skips_the_value_head(preset, residual):
    torch.manual_seed(0)
    config = get_config(preset, residual=residual, num_points=64) if preset == "tiny" else get_config(preset)
    policy = ReaperPolicy(config).eval()
    n = config.num_points
    rng = torch.Generator().manual_seed(1)
    source, target = torch.rand(1, n, 3, generator=rng), torch.rand(1, n, 3, generator=rng)
    level = torch.tensor([2])
    res = torch.rand(1, n + 1, 13, generator=rng) if residual else None
    step = GreedyStep(policy)
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # no deprecated path (TorchScript) runs
        target_features, _ = policy.encode(target)
        _, idx = policy.encode(source)
        eager = policy.heads_from_features(policy.encode(source, idx or None)[0], target_features, level, res)
        for _ in range(4):
            rotation, translation = step(source, idx or None, target_features, level, res)
            assert torch.equal(rotation, eager.rotation_logits) and torch.equal(translation, eager.translation_logits)
        assert policy.heads_from_features(policy.encode(source, idx or None)[0], target_features, level, res,
                                          with_value=False).value is None


def _tiny_policy_and_problems():
    """An untrained tiny policy, three demo problems and their perturbed initial poses."""
    torch.manual_seed(0)
    config = get_config("tiny")
    policy = ReaperPolicy(config).eval()
    problems = []
    for seed in range(3):
        d = demo_pair(seed, num_source=512, num_target=256)
        problems.append(Problem(d.source, d.target, d.true_target_T_source, object_diagonal=d.diagonal))
    return config, policy, problems, perturbed_inits(problems, np.random.default_rng(5), 25.0, 0.05)


def test_greedy_step_episodes_take_the_networks_actions():
    config, policy, problems, inits = _tiny_policy_and_problems()

    def episodes(step_fn):
        contexts = [make_context(p, config.num_points, np.random.default_rng(i)) for i, p in enumerate(problems)]
        return run_episodes(policy, contexts, inits, RolloutSettings(12, level_budget=2), step_fn=step_fn)

    class Counting(GreedyStep):
        calls = {"encode": 0, "heads": 0}

        def encode(self, *args):
            self.calls["encode"] += 1
            return super().encode(*args)

        def heads(self, *args):
            self.calls["heads"] += 1
            return super().heads(*args)

    eager, stepped = episodes(None), episodes(GreedyStep(policy))
    assert eager.steps_taken == stepped.steps_taken and sum(eager.steps_taken) > 3
    # alone, an episode's step after a stop (pose unchanged) reuses the source embedding, and a stop
    # the level budget forces calls no network at all
    context = make_context(problems[0], config.num_points, np.random.default_rng(0))
    alone = run_episodes(policy, [context], inits[:1], RolloutSettings(12, level_budget=2), step_fn=Counting(policy))
    recorded = run_episodes(policy, [make_context(problems[0], config.num_points, np.random.default_rng(0))], inits[:1],
                            RolloutSettings(12, level_budget=2, record=True))
    assert np.array_equal(alone.final[0].target_T_source, eager.final[0].target_T_source)
    assert np.array_equal(recorded.final[0].target_T_source, eager.final[0].target_T_source)
    forced = sum(r.forced for r in recorded.records)
    assert forced > 0 and len(recorded.records) == alone.steps_taken[0]
    assert 0 < Counting.calls["encode"] < Counting.calls["heads"] == alone.steps_taken[0] - forced
    for a, b in zip(eager.final, stepped.final):
        assert np.array_equal(a.target_T_source, b.target_T_source) and a.level == b.level
    with pytest.raises(ValueError, match="greedy episodes"):
        run_episodes(policy, [make_context(problems[0], config.num_points, np.random.default_rng(0))], inits[:1],
                     RolloutSettings(3, mode="sample"), step_fn=GreedyStep(policy))


def test_mean_pose_averages_rotations_and_translations():
    from artpose.geometry import axis_angle_matrix, is_rigid
    from policies.registrar import mean_pose

    a, b = np.eye(4), np.eye(4)
    a[:3, :3], b[:3, :3] = axis_angle_matrix([0, 0, 1], 0.2), axis_angle_matrix([0, 0, 1], -0.2)
    a[:3, 3], b[:3, 3] = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]
    mean = mean_pose([a, b])
    assert is_rigid(mean, 1e-9) and np.allclose(mean[:3, :3], np.eye(3)) and np.allclose(mean[:3, 3], [0.5, 0.5, 0.0])
    assert np.allclose(mean_pose([a, a, a]), a)


def test_ensemble_registrar_averages_its_episodes(tmp_path):
    from artpose.actions import ChamferScorer
    from artpose.errors import ConfigError
    from artpose.geometry import is_rigid
    from policies.checkpoint import save_checkpoint
    from policies.registrar import ReaperRegistrar, mean_pose

    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "tiny.pt", ReaperPolicy(get_config("tiny")))
    d = demo_pair(0, num_source=512, num_target=256)
    init = perturbed_inits([Problem(d.source, d.target, d.true_target_T_source)], np.random.default_rng(3), 15.0, 0.03)[0]
    single = ReaperRegistrar(checkpoint=path, max_steps=12).register(d.source, d.target, init)
    three = ReaperRegistrar(checkpoint=path, max_steps=12, ensemble=3).register(d.source, d.target, init)
    poses = three.extras["episode_poses"]
    assert len(poses) == 3 and all(is_rigid(p, 1e-6) for p in poses) and is_rigid(single.target_T_source, 1e-6)
    candidates = np.stack([*poses, mean_pose(poses)])
    scores = ChamferScorer(d.source, d.target)(candidates)
    assert np.allclose(three.target_T_source, candidates[int(np.argmin(scores))]) and is_rigid(three.target_T_source, 1e-6)
    assert np.allclose(three.extras["hypothesis_chamfers"], scores) and three.extras["chosen"]
    with pytest.raises(ConfigError, match="ensemble"):
        ReaperRegistrar(checkpoint=path, ensemble=0)


def test_source_embedded_once_calls_the_encoder_once_per_episode_batch(tmp_path):
    from artpose.errors import ConfigError
    from policies.checkpoint import save_checkpoint
    from policies.registrar import ReaperRegistrar

    config, policy, problems, inits = _tiny_policy_and_problems()

    class Counting(GreedyStep):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.encodes = 0
            self.features = []  # the source embeddings the heads got

        def encode(self, *args):
            self.encodes += 1
            return super().encode(*args)

        def heads(self, source_features, *args):
            self.features.append(source_features.clone())
            return super().heads(source_features, *args)

    def episodes(step_fn, embedding):
        contexts = [make_context(p, config.num_points, np.random.default_rng(i)) for i, p in enumerate(problems)]
        settings = RolloutSettings(12, level_budget=2, keep_trajectories=True, source_embedding=embedding)
        return run_episodes(policy, contexts, inits, settings, step_fn=step_fn)

    once, every = Counting(policy), Counting(policy)
    initial, current = episodes(once, "initial"), episodes(every, "current")
    assert once.encodes == 1 < every.encodes  # the targets and the sources in one batch, once
    assert sum(initial.steps_taken) > 3
    for a, b in zip(initial.trajectories, current.trajectories):  # the first step sees the same embedding
        assert len(a) > 1 and len(b) > 1 and np.array_equal(a[1], b[1])

    def rows_of_first(calls):  # whether every call's rows are rows of the first call (the initial poses')
        return all(any(torch.equal(row, start) for start in calls[0]) for f in calls[1:] for row in f)

    assert len(once.features) > 1 and rows_of_first(once.features) and not rows_of_first(every.features)
    eager = episodes(None, "initial")  # the eager modules take the same actions
    for a, b in zip(initial.final, eager.final):
        assert np.array_equal(a.target_T_source, b.target_T_source) and a.level == b.level
    with pytest.raises(ValueError, match="source_embedding"):
        episodes(None, "final")

    path = save_checkpoint(tmp_path / "tiny.pt", policy)
    d = demo_pair(0, num_source=512, num_target=256)
    registrar = ReaperRegistrar(checkpoint=path, max_steps=12, source_embedding="initial", ensemble=2)
    result = registrar.register(d.source, d.target, inits[0])
    assert result.iterations > 0 and len(result.extras["episode_poses"]) == 2 and "source_embedding='initial'" in repr(registrar)
    with pytest.raises(ConfigError, match="source_embedding"):
        ReaperRegistrar(checkpoint=path, source_embedding="final")


def _box_problem(seed: int = 0):
    """Points on a 0.4 x 0.3 x 0.2 m box with their exact normals, and a partial, noisy view of it
    (the three faces towards the camera) at a known pose."""
    rng = np.random.default_rng(seed)
    half = np.array([0.2, 0.15, 0.1])
    axis = rng.integers(0, 3, 6000)
    sign = rng.choice([-1.0, 1.0], 6000)
    points = rng.uniform(-half, half, (6000, 3))
    points[np.arange(6000), axis] = sign * half[axis]
    normals = np.zeros((6000, 3))
    normals[np.arange(6000), axis] = sign
    from artpose.geometry import rotvec_to_matrix

    truth = np.eye(4)
    truth[:3, :3] = rotvec_to_matrix(np.array([0.3, -0.5, 0.2]))
    truth[:3, 3] = [0.05, -0.02, 0.9]
    seen = points[(sign < 0) & (axis < 3)][:800]
    target = seen @ truth[:3, :3].T + truth[:3, 3] + rng.normal(0.0, 0.0005, seen.shape)
    return Problem(points, target, truth), normals


def test_polish_pose_closes_a_small_error_and_stops_at_its_tolerance():
    from artpose.geometry import rotation_error_deg, rotvec_to_matrix
    from policies.context import dense_copy
    from policies.polish import polish_pose

    problem, normals = _box_problem()
    rng = np.random.default_rng(0)
    context = make_context(problem, 256, rng, ContextOptions(residual_points=512),
                           dense=dense_copy(problem.source, 6000, rng, normals))
    start = problem.target_T_source.copy()
    start[:3, :3] = rotvec_to_matrix(np.radians(2.0) * np.array([0.6, 0.0, 0.8])) @ start[:3, :3]
    start[:3, 3] += [0.004, -0.003, 0.002]
    assert rotation_error_deg(start, problem.target_T_source) > 1.9
    pose, iterations = polish_pose(context, start, 20)
    assert 1 < iterations < 20  # it stopped once the step fell below the tolerance
    assert rotation_error_deg(pose, problem.target_T_source) < 0.1
    assert np.linalg.norm(pose[:3, 3] - problem.target_T_source[:3, 3]) < 1e-3
    assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12) and np.array_equal(pose[3], [0, 0, 0, 1])
    one, ran = polish_pose(context, start, 1)
    assert ran == 1 and rotation_error_deg(one, problem.target_T_source) < rotation_error_deg(start, problem.target_T_source)
    same, none = polish_pose(context, start, 0)
    assert none == 0 and np.array_equal(same, start)


def test_registrar_polish_refines_the_episode_pose(tmp_path):
    from artpose.errors import ConfigError
    from artpose.geometry import rotation_error_deg, rotvec_to_matrix
    from artpose.registry import get_method
    from policies.checkpoint import save_checkpoint
    from policies.registrar import ReaperRegistrar

    config, policy, problems, inits = _tiny_policy_and_problems()
    path = save_checkpoint(tmp_path / "tiny.pt", policy)
    d = demo_pair(0, num_source=512, num_target=256)
    truth = d.true_target_T_source  # 3 deg off and one step of the untrained policy, then the polish
    start = truth.copy()
    start[:3, :3] = rotvec_to_matrix(np.radians(3.0) * np.array([0.0, 0.6, 0.8])) @ truth[:3, :3]
    plain = ReaperRegistrar(checkpoint=path, max_steps=1).register(d.source, d.target, start)
    polished = ReaperRegistrar(checkpoint=path, max_steps=1, polish=5).register(d.source, d.target, start)
    assert "polish_iterations" not in plain.extras and 1 <= polished.extras["polish_iterations"] <= 5
    assert np.array_equal(polished.trajectory[-2], plain.target_T_source)  # the same episode, then the polish
    assert np.array_equal(polished.trajectory[-1], polished.target_T_source)
    moved = rotation_error_deg(plain.target_T_source, truth)
    assert moved > 1.0 and rotation_error_deg(polished.target_T_source, truth) < 0.6 * moved
    assert polished.chamfer_m < plain.chamfer_m
    for bad in (-1, True, 2.5):
        with pytest.raises(ConfigError, match="polish"):
            ReaperRegistrar(checkpoint=path, polish=bad)
    with pytest.raises(ConfigError, match="polish_sigma"):
        ReaperRegistrar(checkpoint=path, polish=2, polish_sigma=0.0)
    registrar = get_method("reaper", checkpoint=str(path), levels=4, polish=3, polish_sigma=0.01).root_registrar
    assert (registrar.levels, registrar.polish, registrar.polish_sigma) == (4, 3, 0.01) and "polish=3" in repr(registrar)


def test_greedy_step_follows_weights_changed_in_place():
    torch.manual_seed(0)
    config = get_config("tiny", num_points=64)
    policy = ReaperPolicy(config).eval()
    rng = torch.Generator().manual_seed(1)
    source, target = torch.rand(1, 64, 3, generator=rng), torch.rand(1, 64, 3, generator=rng)
    level, res = torch.tensor([1]), torch.rand(1, 65, 13, generator=rng)
    step = GreedyStep(policy)
    with torch.inference_mode():
        _, idx = policy.encode(source)
        before = step(source, idx, policy.encode(target)[0], level, res)
        with torch.no_grad():
            for p in policy.parameters():
                p.mul_(1.5)
        target_features = policy.encode(target)[0]
        eager = policy.heads_from_features(policy.encode(source, idx)[0], target_features, level, res)
        after = step(source, idx, target_features, level, res)  # an optimiser step or load_state_dict alike
    assert not torch.equal(before[0], eager.rotation_logits)
    assert torch.equal(after[0], eager.rotation_logits) and torch.equal(after[1], eager.translation_logits)
