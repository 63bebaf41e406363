"""The registration MDP: gymnasium compliance, seeding, reward of Eq. 2, expert, batched chamfer,
the vector environment."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from artpose.errors import ArtposeError, ConfigError, DataError
from artpose.geometry import chamfer_distance, perturb_pose, rotation_error_deg, transform_points
from artpose.mdp import (
    ENV_ID, NUM_ACTIONS, STOP, ChamferScorer, Expert, MagnitudeSchedule, RegistrationEnv, RegistrationState,
    action_delta, apply_action, candidate_poses, demo_pair, pose_distance, step_reward,
)


@pytest.fixture(scope="module")
def pair():
    return demo_pair(seed=1, num_source=512, num_target=256)


def small_env(pair, **kw):
    kw.setdefault("num_points", 64)
    return RegistrationEnv(pair.source, pair.target, pair.true_target_T_source, **kw)


def test_check_env_passes(pair):
    check_env(small_env(pair), skip_render_check=True)


def test_gymnasium_make_after_import():
    env = gym.make(ENV_ID, num_points=32, max_steps=10)
    obs, info = env.reset(seed=0)
    assert obs["source"].shape == (32, 3) and obs["target"].shape == (32, 3)
    assert env.observation_space.contains(obs)
    assert info["rotation_error_deg"] <= 30.0 + 1e-9


def test_same_seed_same_episode_different_seed_differs(pair):
    runs = []
    for seed in (7, 7, 8):
        env = small_env(pair)
        obs, _ = env.reset(seed=seed)
        trace = [obs["source"].copy()]
        for action in (0, 7, 3, STOP, 10):
            obs, reward, *_ = env.step(action)
            trace += [obs["source"].copy(), np.float32(reward)]
        runs.append(trace)
    assert all(np.array_equal(a, b) for a, b in zip(runs[0], runs[1]))
    assert not np.array_equal(runs[0][0], runs[2][0])


@pytest.mark.parametrize("eta", [0.5, 0.2])
def test_reward_sign_follows_chamfer(pair, eta):
    env = small_env(pair, eta=eta)
    env.reset(seed=3)
    for _ in range(6):
        before = env.chamfer
        cands = env.candidate_chamfers()
        for action in (int(np.argmin(cands)), int(np.argmax(cands))):
            probe = small_env(pair, eta=eta)
            probe.reset(seed=3)
            probe.state, probe.chamfer = env.state, before
            _, reward, *_ = probe.step(action)
            expected = eta if cands[action] < before else -eta
            assert reward == pytest.approx(expected)
        env.step(int(np.argmin(cands)))
    _, reward, *_ = env.step(STOP)
    assert reward == pytest.approx(-eta)
    assert step_reward(0, 1.0, 0.5, eta) == eta and step_reward(0, 0.5, 1.0, eta) == -eta
    assert step_reward(0, 0.5, 0.5, eta) == -eta


def test_stop_refines_then_terminates_and_budget_truncates(pair):
    schedule = MagnitudeSchedule(rotation_deg=(4.0, 1.0), translation_frac=(0.01, 0.002))
    env = small_env(pair, schedule=schedule, max_steps=5)
    obs, _ = env.reset(seed=0)
    assert obs["level"] == 0
    obs, _, terminated, truncated, info = env.step(STOP)
    assert obs["level"] == 1 and info["level"] == 1 and not terminated
    _, _, terminated, truncated, _ = env.step(STOP)
    assert terminated and not truncated
    env.reset(seed=0)
    flags = [env.step(0)[3] for _ in range(5)]
    assert flags == [False] * 4 + [True]


def test_candidates_match_action_delta(pair):
    steps = MagnitudeSchedule().scaled(pair.diagonal)
    pivot = pair.source.mean(axis=0)
    pose = perturb_pose(pair.true_target_T_source, np.random.default_rng(0), 0.5, 0.05)
    cands = candidate_poses(pose, 2, steps, pivot)
    centre = transform_points(pose, pivot[None])[0]
    for action in range(12):
        np.testing.assert_allclose(cands[action], action_delta(action, 2, steps, centre) @ pose, atol=1e-12)
    # rotations keep the moved centroid fixed; translations move it by the step length
    moved = transform_points(cands, pivot[None])[:, 0]
    np.testing.assert_allclose(moved[:6], np.broadcast_to(centre, (6, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(moved[6:] - centre, axis=1), steps.translation_m[2], rtol=1e-9)
    np.testing.assert_allclose(rotation_error_deg(cands[:6], pose), MagnitudeSchedule().rotation_deg[2], rtol=1e-6)


def test_apply_action_moves_exactly_as_the_candidates(pair):
    """apply_action computes one move alone; it must be the candidate pose bit for bit, since the
    greedy agent scores candidate_poses and then applies the chosen action."""
    steps = MagnitudeSchedule().scaled(pair.diagonal)
    pivot = pair.source.mean(axis=0)
    rng = np.random.default_rng(3)
    for trial in range(200):
        pose = perturb_pose(pair.true_target_T_source, rng, 1.0, 0.2)
        level = int(rng.integers(0, steps.num_levels))
        cands = candidate_poses(pose, level, steps, pivot)
        for action in range(12):
            moved = apply_action(RegistrationState(pose, level, 5), action, steps, pivot)
            assert np.array_equal(moved.target_T_source, cands[action])
            assert (moved.level, moved.step, moved.done) == (level, 6, False)


@pytest.mark.parametrize("mode", ["target-to-source", "two-sided"])
def test_batched_chamfer_equals_per_candidate(pair, mode):
    steps = MagnitudeSchedule().scaled(pair.diagonal)
    pose = perturb_pose(pair.true_target_T_source, np.random.default_rng(1), 0.3, 0.03)
    cands = candidate_poses(pose, 0, steps, pair.source.mean(axis=0))
    scores = ChamferScorer(pair.source, pair.target, mode)(cands)
    expected = [chamfer_distance(transform_points(c, pair.source), pair.target, mode) for c in cands]
    np.testing.assert_allclose(scores, expected, rtol=1e-10)


def test_expert_action_reduces_pose_error(pair):
    steps = MagnitudeSchedule().scaled(pair.diagonal)
    expert = Expert(pair.true_target_T_source, pair.source, steps)
    rng = np.random.default_rng(4)
    for _ in range(10):
        pose = perturb_pose(pair.true_target_T_source, rng, np.radians(30), 0.05 * pair.diagonal)
        state = RegistrationState(pose, level=int(rng.integers(3)))
        action = expert.action(state)
        assert action != STOP
        after = apply_action(state, action, steps, expert.pivot_source)
        truth = pair.true_target_T_source
        assert pose_distance(after.target_T_source, truth, expert.points) < pose_distance(pose, truth, expert.points)
        costs = expert.costs(state)
        assert costs.shape == (NUM_ACTIONS,) and int(np.argmin(costs)) == action
    # at the truth no move gets closer: the expert refines
    assert expert.action(RegistrationState(pair.true_target_T_source.copy())) == STOP
    assert expert.labels(RegistrationState(pair.true_target_T_source.copy())) == (6, 6)


def test_expert_rollout_closes_30_degrees(pair):
    env = small_env(pair, max_steps=300)
    _, info = env.reset(seed=11, options={"init_target_T_source": perturb_pose(
        pair.true_target_T_source, np.random.default_rng(5), np.radians(30), 0.05 * pair.diagonal)})
    start = info["rotation_error_deg"]
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(env.expert_action())
    assert terminated and start > 10.0
    assert info["rotation_error_deg"] < 1.0
    assert info["translation_error_m"] < 0.005 * pair.diagonal


def test_bad_inputs_raise(pair):
    nan_source = pair.source.copy()
    nan_source[3, 1] = np.nan
    with pytest.raises(ArtposeError, match="finite"):
        RegistrationEnv(nan_source, pair.target, pair.true_target_T_source)
    with pytest.raises(ArtposeError, match="points"):
        RegistrationEnv(np.zeros((0, 3)), pair.target, pair.true_target_T_source)
    sheared = pair.true_target_T_source.copy()
    sheared[0, 1] += 0.3
    with pytest.raises(ArtposeError, match="rigid"):
        RegistrationEnv(pair.source, pair.target, sheared)
    with pytest.raises(ArtposeError, match="together"):
        RegistrationEnv(pair.source, pair.target)
    with pytest.raises(ArtposeError, match="chamfer_mode"):
        small_env(pair, chamfer_mode="one-sided")
    with pytest.raises(ConfigError, match="expected equally long, non-empty rotation_deg and translation_frac, got 2 and 1"):
        MagnitudeSchedule(rotation_deg=(1.0, 0.5), translation_frac=(0.01,))
    env = small_env(pair)
    env.reset(seed=0)
    for bad in (13, -1, 2.7, 3.0, True, np.float64(2.0), np.array(2.0), None, "x"):  # 2.7 is not action 2, 3.0 not 3
        with pytest.raises(ArtposeError, match="action"):
            env.step(bad)
    env.step(np.int64(2))  # a numpy integer is an action
    env.step(np.array(3))  # and a 0-d integer array (what a vector environment hands each copy)
    for bad_option in ({"eta": -0.5}, {"scorer_points": 0}, {"render_mode": "human"}):
        with pytest.raises(ConfigError, match=next(iter(bad_option))):
            small_env(pair, **bad_option)
    assert env.render() is None


def test_gymnasiums_episode_statistics_wrappers_run_to_the_end(pair):
    """info must leave the key "episode" to RecordEpisodeStatistics, which asserts or refuses when
    the environment puts its episode id there."""
    from gymnasium.vector import SyncVectorEnv
    from gymnasium.wrappers import RecordEpisodeStatistics
    from gymnasium.wrappers.vector import RecordEpisodeStatistics as VectorRecordEpisodeStatistics

    env = RecordEpisodeStatistics(gym.make(ENV_ID, num_points=32, max_steps=5))
    _, info = env.reset(seed=0)
    assert "episode" not in info and info["episode_id"]
    for _ in range(5):
        _, _, terminated, truncated, info = env.step(0)
    assert truncated and info["episode"]["l"] == 5
    vector = VectorRecordEpisodeStatistics(SyncVectorEnv([lambda: gym.make(ENV_ID, num_points=32, max_steps=4)] * 2))
    vector.reset(seed=0)
    ended = []
    for _ in range(4):
        _, _, _, truncated, info = vector.step(np.array([0, 0]))
        ended.append("episode" in info)
    assert ended == [False, False, False, True] and truncated.all() and list(info["episode"]["l"]) == [4, 4]


def test_a_stray_target_point_stays_inside_the_observation_space(pair, caplog):
    """It is clipped onto the box, and said so: info counts the clipped points, a warning names them once."""
    centre = pair.target.mean(axis=0)
    stray = np.vstack([pair.target, centre + [0.0, 0.0, 20 * pair.diagonal], centre - [0.0, 30 * pair.diagonal, 0.0]])
    env = RegistrationEnv(pair.source, stray, pair.true_target_T_source, num_points=len(stray))
    with caplog.at_level("WARNING", logger="artpose.mdp"):
        obs, info = env.reset(seed=0)
        _, _, _, _, info_step = env.step(0)
    assert env.observation_space.contains(obs)
    assert np.abs(obs["target"]).max() == pytest.approx(env.observation_space["target"].high.max())
    assert info["clipped_points"] == 2 and info_step["clipped_points"] == 2
    assert [r.message for r in caplog.records if "clipped" in r.message] == [
        "RegistrationEnv: 2 points of the source and target clouds lie more than 16 diagonals from the target "
        "centroid and were clipped to the observation box (info['clipped_points'] counts them per step)"]
    _, info = RegistrationEnv(pair.source, pair.target, pair.true_target_T_source).reset(seed=0)
    assert info["clipped_points"] == 0


def test_split_episodes_sample_root_parts(tmp_path_factory):
    from artpose.data import make_split

    split_dir = tmp_path_factory.mktemp("split")
    make_split(split_dir, categories=["drawer"], instances=3, views=1, max_points=256)
    env = gym.make(ENV_ID, split_dir=split_dir, split="train", num_points=32, max_steps=150)
    _, info = env.reset(seed=2)
    assert info["episode_id"].startswith("drawer_") and info["rotation_error_deg"] <= 30.0 + 1e-9
    start = info["pose_distance_m"]
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(env.unwrapped.expert_action())
    assert info["pose_distance_m"] < 0.1 * start
    with pytest.raises(DataError, match="expected cases in split 'val', found none"):
        RegistrationEnv(split_dir=split_dir, split="val")  # no val instance among 3


@pytest.mark.parametrize("count,n,short", [(50, 20, False), (20, 50, True), (20, 50, False), (30, 30, True)])
def test_subsample_keeps_the_rows_subsample_rows_draws(count, n, short):
    from artpose.actions import subsample, subsample_rows

    points = np.random.default_rng(0).normal(size=(count, 3))
    rows = subsample_rows(count, n, np.random.default_rng(4), short)
    got = subsample(points, n, np.random.default_rng(4), short)
    assert np.array_equal(got, points[rows]) and len(got) == (n if short or count > n else count)
    assert count <= n or (np.all(np.diff(rows) > 0) and len(set(rows)) == n)


def test_the_expert_and_the_reward_are_the_cores(pair):
    """The environment's expert labels and rewards come from artpose.actions (which the learned
    policy's training episodes call too): head_labels / best_action of expert_costs, ChamferReward."""
    from artpose.actions import ChamferReward
    from artpose.expert import best_action, expert_costs, head_labels

    env = small_env(pair)
    env.reset(seed=4)
    env.action_space.seed(0)
    for _ in range(12):
        costs = expert_costs(env.state, env.expert.true_target_T_source, env.steps, env.pivot_source, env.expert.points)
        assert np.array_equal(env.expert.costs(env.state), costs)
        assert env.expert.labels(env.state) == head_labels(costs) and env.expert_action() == best_action(costs)
        action = int(env.action_space.sample()) if env.state.level < 2 else env.expert_action()
        tracker = ChamferReward(env.scorer, env.state.target_T_source, env.eta)
        tracker.chamfer = env.chamfer
        _, reward, terminated, truncated, info = env.step(action)
        assert reward == tracker.step(action == STOP, info["target_T_source"]) and info["chamfer_m"] == tracker.chamfer
        if terminated or truncated:
            break
    rot, trans = head_labels(np.array([3.0] * 6 + [1.0] + [3.0] * 5 + [2.0]))
    assert (rot, trans) == (6, 0)  # no rotation gets closer than staying; translation 0 does


def _vector_specs(pair, seeds, with_expert=True):
    """EpisodeSpecs of the one-action environment's episodes (its scorer, step sizes, pivot and
    expert) after reset(seed) for each seed."""
    from dataclasses import replace

    specs = []
    for seed in seeds:
        env = small_env(pair)
        env.reset(seed=seed)
        spec = env.episode_spec()
        assert spec.expert is env.expert and spec.scorer is env.scorer and spec.steps is env.steps
        assert np.array_equal(spec.init_target_T_source, env.state.target_T_source)
        specs.append(spec if with_expert else replace(spec, expert=None))
    return specs


def test_vector_env_steps_the_same_mdp_as_the_one_action_environment(pair):
    """A step of the vector environment is its episodes' paired actions taken in turn in the MDP
    (artpose.actions.transition), rewarded by Eq. 2 on the pose after both; its labels are the expert's."""
    from artpose.actions import ChamferReward, apply_actions, paired_actions
    from artpose.mdp import BatchSettings, RegistrationVectorEnv

    specs = _vector_specs(pair, (3, 4, 5))
    env = RegistrationVectorEnv(3, BatchSettings(max_steps=12, labels=True, soft_temperature=0.25))
    obs, info = env.reset(options={"episodes": specs})
    assert env.observation_space.contains(obs) and obs["target_T_source"].shape == (3, 4, 4)
    states = [RegistrationState(s.init_target_T_source.copy()) for s in specs]
    rewards = [ChamferReward(s.scorer, s.init_target_T_source, 0.5) for s in specs]
    rng = np.random.default_rng(0)
    for _ in range(12):
        for i, (spec, state) in enumerate(zip(specs, states)):
            assert tuple(info["expert_label"][i]) == spec.expert.labels(state)
            soft = spec.expert.soft_labels(state, 0.25)
            assert all(np.array_equal(info["expert_soft"][i, k], soft[k]) for k in (0, 1))
        actions = env.action_space.sample()
        actions[0] = (6, 6)  # stop
        actions[1] = tuple(info["expert_label"][1])
        obs, reward, terminated, truncated, info = env.step(actions)
        for i, spec in enumerate(specs):
            taken = paired_actions(*actions[i])
            states[i] = apply_actions(states[i], taken, spec.steps, spec.pivot_source)
            assert np.array_equal(obs["target_T_source"][i], states[i].target_T_source)
            assert obs["level"][i] == states[i].level and obs["step"][i] == _ + 1
            assert reward[i] == rewards[i].step(taken == [STOP], states[i].target_T_source)
        if terminated.any():
            break
    # eight stops: the last, at the finest level, ends the first episode
    assert terminated[0] and not terminated[1:].any() and obs["level"][0] == 7
    assert paired_actions(2, 4) == [2, 10] and paired_actions(6, 0) == [6] and paired_actions(6, 6) == [STOP]


def test_vector_env_level_budget_truncation_and_ended_episodes(pair):
    from artpose.mdp import BatchSettings, RegistrationVectorEnv

    env = RegistrationVectorEnv(2, BatchSettings(max_steps=5, level_budget=2))
    obs, info = env.reset(options={"episodes": _vector_specs(pair, (1, 2), with_expert=False)})
    assert "expert_label" not in info and not info["forced"].any()
    move = np.array([[0, 0], [1, 1]])
    levels, forced_seen = [], []
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(move)
        levels.append(obs["level"].tolist())
        forced_seen.append(info["forced"].tolist())
    # two moves at a level, then the budget's stop refines (the action is overridden)
    assert levels == [[0, 0], [0, 0], [1, 1], [1, 1], [1, 1]]
    assert forced_seen[:3] == [[False, False], [True, True], [False, False]]
    assert truncated.all() and not terminated.any() and obs["step"].tolist() == [5, 5]
    pose = obs["target_T_source"].copy()
    obs, reward, terminated, truncated, info = env.step(move)  # ended episodes stay as they ended
    assert np.array_equal(obs["target_T_source"], pose) and not reward.any() and truncated.all()
    for bad in (np.array([[0, 7], [0, 0]]), np.zeros((3, 2), dtype=int), np.zeros((2, 2))):
        with pytest.raises(ConfigError, match="actions"):
            env.step(bad)
    with pytest.raises(ConfigError, match="episodes"):
        env.reset(options={"episodes": _vector_specs(pair, (1,))})
    with pytest.raises(ConfigError, match="expert"):
        RegistrationVectorEnv(2, BatchSettings(labels=True)).reset(
            options={"episodes": _vector_specs(pair, (1, 2), with_expert=False)})
    with pytest.raises(ConfigError, match="reset"):
        RegistrationVectorEnv(1).step(np.zeros((1, 2), dtype=int))
