"""The greedy chamfer-descent agent: recovery on a synthetic partial cloud, MDP consistency, bad input."""
from __future__ import annotations

import numpy as np
import pytest

from artpose.actions import STOP, MagnitudeSchedule, RegistrationState, apply_action
from artpose.errors import ArtposeError
from artpose.geometry import perturb_pose, rotation_error_deg, transform_points
from artpose.mdp import demo_pair
from artpose.registration import Registrar
from baselines.greedy import GreedyAgent


@pytest.fixture(scope="module")
def pair():
    return demo_pair(seed=2, num_source=1024, num_target=512)


def perturbed(pair, seed):
    return perturb_pose(pair.true_target_T_source, np.random.default_rng(seed), np.radians(30), 0.05 * pair.diagonal)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_30_degree_perturbation_of_partial_cloud(pair, seed):
    init = perturbed(pair, seed)
    assert rotation_error_deg(init, pair.true_target_T_source) > 5.0
    result = GreedyAgent().register(pair.source, pair.target, init)
    assert result.converged and result.message == ""
    assert rotation_error_deg(result.target_T_source, pair.true_target_T_source) < 2.0
    centre = pair.source.mean(axis=0)
    err = np.linalg.norm(transform_points(result.target_T_source, centre[None])
                         - transform_points(pair.true_target_T_source, centre[None]))
    assert err < 0.03 * pair.diagonal


def test_trajectory_is_an_mdp_rollout_with_falling_chamfer(pair):
    agent = GreedyAgent(num_points=64)
    init = perturbed(pair, 3)
    result = agent.register(pair.source, pair.target, init)
    assert isinstance(agent, Registrar) and agent.needs_init
    chamfers = result.extras["chamfer_per_move_m"]
    assert np.all(np.diff(chamfers) < 0)
    actions = result.extras["actions"]
    assert actions[-1] == STOP and result.iterations == len(actions)
    assert actions.count(STOP) == agent.schedule.num_levels
    # replaying the actions through the core gives the same pose
    steps = agent.schedule.scaled(np.linalg.norm(pair.source.max(0) - pair.source.min(0)))
    state = RegistrationState(init)
    for action in actions:
        state = apply_action(state, action, steps, pair.source.mean(axis=0))
    assert state.done
    np.testing.assert_allclose(state.target_T_source, result.target_T_source, atol=1e-12)
    assert len(result.trajectory) == len(actions) - actions.count(STOP) + 1


def test_same_inputs_same_pose_and_budget_flag(pair):
    init = perturbed(pair, 4)
    a = GreedyAgent(num_points=64).register(pair.source, pair.target, init)
    b = GreedyAgent(num_points=64).register(pair.source, pair.target, init)
    np.testing.assert_array_equal(a.target_T_source, b.target_T_source)
    short = GreedyAgent(num_points=64, max_steps=3).register(pair.source, pair.target, init)
    assert not short.converged and "budget" in short.message and short.iterations == 3


def test_fitness_and_rmse_count_inliers_within_inlier_frac_of_the_scale(pair):
    """The reported scores count inliers within inlier_frac (2 %) x scale, applied once as documented;
    the threshold changes the scores only, never the pose."""
    from artpose.geometry import NearestNeighbours, bounding_box_diagonal
    from artpose.registration import alignment_scores

    init = perturbed(pair, 0)
    result = GreedyAgent().register(pair.source, pair.target, init)
    threshold = 0.02 * bounding_box_diagonal(pair.source)
    chamfer, rmse, fitness = alignment_scores(NearestNeighbours(pair.source), pair.target, result.target_T_source,
                                              threshold)
    assert result.fitness == pytest.approx(fitness) and result.inlier_rmse_m == pytest.approx(rmse)
    assert result.chamfer_m == pytest.approx(chamfer)
    assert result.fitness > 0.3  # a converged fit counts as one (inlier_frac applied twice would leave almost none)
    wider = GreedyAgent(inlier_frac=0.05).register(pair.source, pair.target, init)
    np.testing.assert_array_equal(wider.target_T_source, result.target_T_source)
    assert wider.fitness >= result.fitness


def test_two_sided_mode_and_custom_schedule_run(pair):
    """Two-sided mode really scores two-sided (exact KD-tree chamfer, which on this partial view adds
    the large mean distance of the unseen source side, more than the target-to-source mean) and the agent walks the given 3-level schedule, every move one of its steps."""
    schedule = MagnitudeSchedule(rotation_deg=(8.0, 2.0, 0.5), translation_frac=(0.02, 0.005, 0.001))
    init = perturbed(pair, 5)
    agent = GreedyAgent(schedule=schedule, chamfer_mode="two-sided", num_points=64)
    assert agent.chamfer_mode == "two-sided" and agent.distance == "exact"  # the field scores one side only
    result = agent.register(pair.source, pair.target, init)
    one_sided = GreedyAgent(schedule=schedule, distance="exact", num_points=64).register(pair.source, pair.target, init)
    two_c, one_c = result.extras["chamfer_per_move_m"], one_sided.extras["chamfer_per_move_m"]
    assert two_c[0] > 2.0 * one_c[0] and two_c[-1] > 2.0 * one_c[-1]
    assert result.extras["actions"] != one_sided.extras["actions"]
    assert rotation_error_deg(result.target_T_source, pair.true_target_T_source) < rotation_error_deg(
        init, pair.true_target_T_source)
    # the custom schedule: 3 levels, so a converged run stops exactly 3 times and ends on level 2 ...
    actions = result.extras["actions"]
    assert result.converged and result.extras["final_level"] == 2 and actions.count(STOP) == 3
    # ... and each move turns by that level's angle about the centroid or shifts by its step
    level, poses, levels_moved = 0, iter(zip(result.trajectory, result.trajectory[1:])), set()
    for action in actions:
        if action == STOP:
            level += 1
            continue
        before, after = next(poses)
        levels_moved.add(level)
        if action < 6:
            assert rotation_error_deg(after, before) == pytest.approx(schedule.rotation_deg[level], rel=1e-6)
        else:
            assert np.allclose(after[:3, :3], before[:3, :3])
            assert np.linalg.norm(after[:3, 3] - before[:3, 3]) == pytest.approx(
                schedule.translation_frac[level] * pair.diagonal, rel=1e-6)
    assert levels_moved == {0, 1, 2}


def test_bad_inputs_raise(pair):
    agent = GreedyAgent(num_points=32)
    init = pair.true_target_T_source
    nan_target = pair.target.copy()
    nan_target[0] = np.nan
    cases = [
        (np.zeros((0, 3)), pair.target, init, "source"),
        (pair.source, nan_target, init, "finite"),
        (pair.source, pair.target[:2], init, "at least"),
        (pair.source, pair.target, None, "init"),
        (pair.source, pair.target, np.diag([2.0, 1.0, 1.0, 1.0]), "rigid"),
        (pair.source[:, :2], pair.target, init, "shape"),
    ]
    for source, target, pose, match in cases:
        with pytest.raises(ArtposeError, match=match):
            agent.register(source, target, pose)
    with pytest.raises(ArtposeError, match="chamfer_mode"):
        GreedyAgent(chamfer_mode="nope")
    with pytest.raises(ArtposeError, match="scale"):
        GreedyAgent(scale=-1.0).register(pair.source, pair.target, init)


def test_distance_field_matches_exact_distances_within_its_bound(pair):
    from artpose.geometry import NearestNeighbours, directed_distances
    from baselines.distance_field import DistanceField

    tree = NearestNeighbours(pair.source)
    field = DistanceField(tree, voxel=pair.diagonal / 32, margin=0.1 * pair.diagonal)
    rng = np.random.default_rng(0)
    lo, hi = pair.source.min(0), pair.source.max(0)
    queries = rng.uniform(lo - 0.3 * pair.diagonal, hi + 0.3 * pair.diagonal, size=(3000, 3))
    exact = directed_distances(queries, pair.source)
    approx = field(queries)
    assert np.all(np.abs(approx - exact) <= np.sqrt(3) * field.voxel + 1e-12)
    assert np.abs(approx - exact).mean() < 0.2 * field.voxel  # interpolation, not a constant offset
    top = field.origin + (np.array(field.grid.shape) - 1) * field.voxel
    outside = np.any((queries < field.origin) | (queries >= top), axis=1)
    assert 100 < outside.sum() < len(queries) - 100
    np.testing.assert_allclose(approx[outside], exact[outside])  # outside the grid: exact fallback
    filled, lookups = int(field.filled.sum()), field.exact_queries
    field(queries)  # a second lookup fills nothing new
    assert int(field.filled.sum()) == filled and field.exact_queries == lookups + int(outside.sum())


def test_field_and_exact_scorers_agree_and_exact_mode_recovers(pair):
    from artpose.actions import ChamferScorer, candidate_poses
    from artpose.geometry import NearestNeighbours
    from baselines.distance_field import DistanceField
    from baselines.greedy import FieldChamfer

    init = perturbed(pair, 6)
    steps = MagnitudeSchedule().scaled(pair.diagonal)
    cands = candidate_poses(init, 1, steps, pair.source.mean(axis=0))
    tree = NearestNeighbours(pair.source)
    field = DistanceField(tree, voxel=pair.diagonal / 32, margin=0.15 * pair.diagonal)
    approx, exact = FieldChamfer(field, pair.target)(cands), ChamferScorer(pair.source, pair.target)(cands)
    assert np.all(np.abs(approx - exact) <= np.sqrt(3) * field.voxel)
    assert np.corrcoef(approx, exact)[0, 1] > 0.95  # same ranking of the moves, up to small swaps
    result = GreedyAgent(distance="exact").register(pair.source, pair.target, init)
    assert rotation_error_deg(result.target_T_source, pair.true_target_T_source) < 2.5
    with pytest.raises(ArtposeError, match="distance"):
        GreedyAgent(distance="approximate")
    with pytest.raises(ArtposeError, match="field_resolution"):
        GreedyAgent(field_resolution=(16.0, 32.0))


def test_accuracy_regression_on_a_small_procedural_split(tmp_path_factory):
    """Root parts of one instance per category, two views each, refine-protocol inits (<= 30 deg,
    <= 5 % of the diagonal). The bounds sit about a third (mean, median) and 1 deg (worst) above
    what the default schedule gives, tight enough that a schedule without its three finest levels
    fails them."""
    from artpose.data import make_split
    from evaluation.protocols import root_problems

    split_dir = tmp_path_factory.mktemp("regression_split")
    make_split(split_dir, instances=1, views=2, seed=0)
    errors = []
    for _, source, target, camera_T_root, diagonal, init in root_problems(split_dir, "test", source_points=2048):
        result = GreedyAgent(scale=diagonal).register(source, target, init)
        errors.append(rotation_error_deg(result.target_T_source, camera_T_root))
    assert len(errors) >= 10
    assert np.mean(errors) < 1.05 and np.median(errors) < 1.1 and np.max(errors) < 3.0, np.round(errors, 2)
