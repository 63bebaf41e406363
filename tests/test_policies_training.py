"""Eq. 1, a few-second imitation run, checkpoints, and the registrar."""
from __future__ import annotations

import copy
import re
from dataclasses import replace

import numpy as np
import pytest
import torch

from artpose.errors import CheckpointError, ConfigError
from artpose.geometry import is_rigid, rotation_error_deg
from artpose.mdp import demo_pair
from policies.checkpoint import CHECKPOINT_VERSION, load_checkpoint, save_checkpoint
from policies.config import get_config
from policies.context import ContextOptions, make_context
from policies.experts import expert_labels
from policies.problems import Problem, perturbed_inits
from policies.rollout import RolloutSettings, run_episodes
from policies.heads import NONE, imitation_loss, to_mdp_actions
from policies.imitation import LabelledStates, collect_round, imitation_step
from policies.model import ReaperPolicy


@pytest.fixture(scope="module")
def problems():
    out = []
    for seed in range(3):
        d = demo_pair(seed, num_source=512, num_target=256)
        out.append(Problem(d.source, d.target, d.true_target_T_source, object_diagonal=d.diagonal, name=d.id))
    return out


def test_eq1_loss_weights_rotation_03_translation_07():
    logits_r = torch.tensor([[2.0, 0, 0, 0, 0, 0, 0]])
    logits_t = torch.tensor([[0.0, 1, 0, 0, 0, 0, 0]])
    lr = torch.nn.functional.cross_entropy(logits_r, torch.tensor([3]))
    lt = torch.nn.functional.cross_entropy(logits_t, torch.tensor([5]))
    got = imitation_loss(logits_r, logits_t, torch.tensor([3]), torch.tensor([5]))
    assert torch.isclose(got, 0.3 * lr + 0.7 * lt)
    assert not torch.isclose(got, 0.5 * lr + 0.5 * lt)


def test_head_actions_map_to_mdp_actions():
    assert to_mdp_actions(2, 4) == [2, 10]
    assert to_mdp_actions(NONE, 0) == [6]
    assert to_mdp_actions(NONE, NONE) == [12]


def test_expert_labels_point_towards_the_truth(problems):
    p = problems[0]
    ctx = make_context(p, 64, np.random.default_rng(0))
    from artpose.actions import RegistrationState

    shifted = p.target_T_source.copy()
    shifted[0, 3] -= 0.1 * p.diagonal  # too far along -x: the fix is +x (translation index 0)
    assert expert_labels(ctx, RegistrationState(shifted))[1] == 0
    assert expert_labels(ctx, RegistrationState(p.target_T_source.copy())) == (NONE, NONE)


def test_expert_episodes_reach_the_truth(problems):
    cfg = get_config("tiny", max_steps=60)
    rng = np.random.default_rng(0)
    ctxs = [make_context(p, 64, rng) for p in problems]
    inits = perturbed_inits(problems, rng, 30.0, 0.05)
    result = run_episodes(ReaperPolicy(cfg), ctxs, inits, RolloutSettings(60, beta=1.0), rng=rng)
    errors = [rotation_error_deg(p.target_T_source, s.target_T_source) for p, s in zip(problems, result.final)]
    assert max(errors) < 1.0


def test_a_few_seconds_of_imitation_lower_the_loss(problems):
    torch.manual_seed(0)
    cfg = get_config("tiny", lr=3e-3)
    policy = ReaperPolicy(cfg)
    rng = np.random.default_rng(0)
    buffer = LabelledStates(10000, cfg)
    buffer.add_episodes(*collect_round(policy, problems, cfg, 1.0, rng, 8))
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    eval_rng = np.random.default_rng(5)
    batch = buffer.sample(128, eval_rng)

    def loss_now():
        with torch.no_grad():
            out = policy(*batch[0])
            return imitation_loss(out.rotation_logits, out.translation_logits, batch[1], batch[2]).item()

    before = loss_now()
    for _ in range(60):
        imitation_step(policy, optimizer, buffer, cfg, rng)
    assert loss_now() < 0.8 * before


def test_training_with_the_source_embedded_once_batches_it_at_the_episodes_initial_pose(tmp_path, problems):
    from policies.imitation import batch_inputs
    from policies.registrar import ReaperRegistrar

    torch.manual_seed(0)
    cfg = get_config("tiny", lr=3e-3, source_embedding="initial")
    policy = ReaperPolicy(cfg)
    rng = np.random.default_rng(0)
    contexts, records, _ = collect_round(policy, problems, cfg, 0.5, rng, 4)
    moved = [r for r in records if not np.array_equal(r.pose, contexts[r.episode].initial_pose)]
    assert moved  # states away from their episode's start
    record = moved[0]
    ctx = contexts[record.episode]
    once = batch_inputs([ctx], [record.pose], [record.level], cfg)
    at_start = batch_inputs([ctx], [ctx.initial_pose], [record.level], get_config("tiny"))
    now = batch_inputs([ctx], [record.pose], [record.level], get_config("tiny"))
    assert torch.equal(once[0], at_start[0]) and not torch.equal(once[0], now[0])  # the source, embedded at the start
    assert torch.equal(once[3], now[3])  # the residual branch sees the current pose
    buffer = LabelledStates(10000, cfg)
    buffer.add_episodes(contexts, records, None)
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    for _ in range(3):
        imitation_step(policy, optimizer, buffer, cfg, rng)
    path = save_checkpoint(tmp_path / "once.pt", policy)
    assert ReaperRegistrar(checkpoint=path).source_embedding == "initial"  # the registrar follows its training
    assert ReaperRegistrar(checkpoint=path, source_embedding="current").source_embedding == "current"


@pytest.mark.parametrize("dagger_level_budget", [False, True])
def test_dagger_rollouts_refine_after_the_level_budget_only_when_asked(problems, dagger_level_budget):
    torch.manual_seed(0)
    cfg = get_config("tiny", level_budget=1, max_steps=12, dagger_level_budget=dagger_level_budget)
    contexts, records, _ = collect_round(ReaperPolicy(cfg), problems, cfg, 1.0, np.random.default_rng(0), 4)
    forced = [r for r in records if r.forced]
    if not dagger_level_budget:
        assert not forced
        return
    assert forced and all(r.action == (6, 6) for r in forced)  # the stop replaced the expert's move
    assert all(r.label is not None for r in forced)  # and the state keeps the expert's label for training
    # no episode moves twice at one level
    for episode in {r.episode for r in records}:
        levels = [r.level for r in records if r.episode == episode and r.action != (6, 6)]
        assert all(levels.count(lv) <= 1 for lv in set(levels))


def test_checkpoint_round_trip_and_wrong_version_or_architecture(tmp_path):
    cfg = get_config("tiny")
    policy = ReaperPolicy(cfg)
    path = save_checkpoint(tmp_path / "a.pt", policy, step=7)
    ckpt = load_checkpoint(path, expect=cfg)
    assert ckpt.step == 7 and ckpt.config == cfg
    for k, v in policy.state_dict().items():
        assert torch.equal(v, ckpt.policy.state_dict()[k])
    with pytest.raises(CheckpointError, match="architecture"):
        load_checkpoint(path, expect=replace(cfg, head_hidden=64))
    payload = torch.load(path, weights_only=True)
    payload["version"] = CHECKPOINT_VERSION + 1
    torch.save(payload, tmp_path / "b.pt")
    with pytest.raises(CheckpointError, match="version"):
        load_checkpoint(tmp_path / "b.pt")
    payload["version"] = CHECKPOINT_VERSION
    payload["state_dict"] = ReaperPolicy(replace(cfg, global_mlp=(16,))).state_dict()
    torch.save(payload, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match="weights"):
        load_checkpoint(tmp_path / "c.pt")
    (tmp_path / "d.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "d.pt")


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError):
        get_config("tiny", encoder="transformer")
    with pytest.raises(ConfigError):
        get_config("nope")
    for field, value, message in [("num_points", "abc", "expected an integer"), ("sa_npoints", 5, "list of integers"),
                                  ("sa_mlps", ((8, "a"), (16,)), "list of lists"), ("residual", 1, "true or false"),
                                  ("lr", float("nan"), "finite number"), ("checkpoint_every", 0, ">= 1"),
                                  ("episodes_per_round", 0, ">= 1"), ("seed", -1, ">= 0"), ("rl_lr", 0.0, "> 0"),
                                  ("num_levels", 4, "magnitude levels"), ("exclude_categories", ("a", 3), "strings"),
                                  ("source_embedding", "final", "source_embedding")]:
        with pytest.raises(ConfigError, match=message):
            get_config("tiny", **{field: value})
    assert get_config("tiny", lr=1, exclude_categories=("oven",)).lr == 1  # an integer is a number


def test_checkpoint_with_malformed_fields_is_a_checkpoint_error(tmp_path):
    path = save_checkpoint(tmp_path / "a.pt", ReaperPolicy(get_config("tiny")), step=3)
    weights = "expected weights matching its config's architecture"
    types = "expected an integer step and mappings meta and extra, got"
    for key, value, expected in [("state_dict", [1, 2], weights), ("state_dict", None, weights),
                                 ("step", "x", f"{types} str, dict, dict"), ("meta", [1, 2], f"{types} int, list, dict")]:
        payload = torch.load(path, weights_only=True)
        payload[key] = value
        torch.save(payload, tmp_path / "bad.pt")
        with pytest.raises(CheckpointError, match=re.escape(expected)):
            load_checkpoint(tmp_path / "bad.pt")


def test_registrar_returns_a_rigid_pose(tmp_path, problems):
    from artpose.errors import RegistrationError
    from policies.registrar import ReaperRegistrar

    path = save_checkpoint(tmp_path / "tiny.pt", ReaperPolicy(get_config("tiny")))
    registrar = ReaperRegistrar(checkpoint=path, max_steps=5)
    p = problems[0]
    init = perturbed_inits([p], np.random.default_rng(0), 10.0, 0.02)[0]
    result = registrar.register(p.source, p.target, init)
    assert is_rigid(result.target_T_source, 1e-6)
    assert result.iterations <= 5 and result.time_s > 0
    assert result.converged or "budget" in result.message
    again = registrar.register(p.source, p.target, init)
    assert np.array_equal(again.target_T_source, result.target_T_source)
    with pytest.raises(RegistrationError):
        registrar.register(p.source, p.target, None)


def test_registrar_levels_runs_the_first_magnitude_levels_only(tmp_path, problems):
    from policies.registrar import ReaperRegistrar

    path = save_checkpoint(tmp_path / "tiny.pt", ReaperPolicy(get_config("tiny")))
    p = problems[0]
    init = perturbed_inits([p], np.random.default_rng(1), 10.0, 0.02)[0]
    full = ReaperRegistrar(checkpoint=path, max_steps=64, level_budget=2).register(p.source, p.target, init)
    same = ReaperRegistrar(checkpoint=path, max_steps=64, level_budget=2, levels=8).register(p.source, p.target, init)
    assert np.array_equal(same.target_T_source, full.target_T_source)
    assert full.converged and full.extras["final_level"] == 7
    for levels in (1, 3, 6):
        short = ReaperRegistrar(checkpoint=path, max_steps=64, level_budget=2, levels=levels).register(p.source, p.target, init)
        assert short.converged and short.extras["final_level"] == levels - 1
        assert short.iterations <= min(3 * levels, full.iterations)  # level budget 2: at most 2 moves + 1 stop per level
        # the same moves as the full episode up to where it ends (the trajectory holds the moved poses only)
        assert all(np.array_equal(a, b) for a, b in zip(short.trajectory, full.trajectory))
    for bad in (0, 9, 2.5, "7", True):
        with pytest.raises(ConfigError, match="levels"):
            ReaperRegistrar(checkpoint=path, levels=bad)


def test_gauss_newton_row_points_back_to_the_truth(problems):
    from policies.residual import residual_inputs

    p = problems[1]
    ctx = make_context(p, 256, np.random.default_rng(0))
    cfg = get_config("default")
    shifted = p.target_T_source.copy()
    shifted[1, 3] += 0.01 * p.diagonal  # source too far along +y: the step must be along -y
    gn = residual_inputs(ctx, shifted, 2, cfg.level_scale, cfg.sa_radius[0])[-1]
    assert gn.shape == (13,)
    assert gn[4] < -0.3 and abs(gn[4]) > max(abs(gn[3]), abs(gn[5]))
    at_truth = residual_inputs(ctx, p.target_T_source, 2, cfg.level_scale, cfg.sa_radius[0])[-1]
    assert abs(at_truth[4]) < abs(gn[4])


def test_shipped_checkpoint_loads_and_is_small():
    from policies.checkpoint import DEFAULT_CHECKPOINT

    assert DEFAULT_CHECKPOINT.is_file(), "the default checkpoint ships in the repository"
    assert DEFAULT_CHECKPOINT.stat().st_size <= 20 * 2**20
    ckpt = load_checkpoint(DEFAULT_CHECKPOINT, expect=get_config("default"))
    assert ckpt.optimizer is None and "artpose train" in ckpt.meta.get("command", "")


def test_soft_labels_peak_on_the_expert_label_and_train(problems):
    from artpose.actions import RegistrationState
    from policies.experts import expert_soft_labels

    p = problems[0]
    ctx = make_context(p, 64, np.random.default_rng(0))
    shifted = p.target_T_source.copy()
    shifted[0, 3] -= 0.1 * p.diagonal
    state = RegistrationState(shifted)
    soft_r, soft_t = expert_soft_labels(ctx, state, 0.25)
    assert soft_t.shape == (7,) and np.isclose(soft_t.sum(), 1.0) and np.isclose(soft_r.sum(), 1.0)
    assert int(np.argmax(soft_t)) == expert_labels(ctx, state)[1] == 0
    sharper = expert_soft_labels(ctx, state, 0.05)[1]
    assert sharper.max() > soft_t.max()  # lower temperature -> closer to the hard label
    cfg = get_config("tiny", soft_label_temperature=0.25)
    policy = ReaperPolicy(cfg)
    rng = np.random.default_rng(0)
    buffer = LabelledStates(1000, cfg)
    buffer.add_episodes(*collect_round(policy, problems, cfg, 1.0, rng, 2))
    _, labels_r, labels_t = buffer.sample(8, rng)
    assert labels_t.shape == (8, 7) and torch.allclose(labels_t.sum(-1), torch.ones(8))
    # the step's loss is Eq. 1 with the soft labels as targets: recompute it on the same minibatch
    # (same generator state) with the pre-step weights
    assert (cfg.lambda_r, cfg.lambda_t) == (0.3, 0.7)
    inputs, soft_rb, soft_tb = buffer.sample(cfg.batch_size, copy.deepcopy(rng))
    assert soft_rb.ndim == 2 and not torch.equal(soft_tb, torch.nn.functional.one_hot(soft_tb.argmax(-1), 7).to(soft_tb))
    policy.train()
    with torch.no_grad():
        out = policy(*inputs)
    log_r = torch.log_softmax(out.rotation_logits, -1)
    log_t = torch.log_softmax(out.translation_logits, -1)
    expected = 0.3 * -(soft_rb * log_r).sum(-1).mean() + 0.7 * -(soft_tb * log_t).sum(-1).mean()
    hard = (0.3 * -log_r.gather(1, soft_rb.argmax(-1, keepdim=True)).mean()
            + 0.7 * -log_t.gather(1, soft_tb.argmax(-1, keepdim=True)).mean())
    assert abs(expected.item() - hard.item()) > 1e-3  # the soft loss is not the hard-label one
    stats = imitation_step(policy, torch.optim.Adam(policy.parameters(), lr=1e-3), buffer, cfg, rng)
    assert np.isfinite(stats["imitation/loss"])
    assert stats["imitation/loss"] == pytest.approx(expected.item(), rel=1e-5, abs=1e-6)


def test_lr_schedule_and_overrides():
    from policies.config import parse_overrides
    from policies.training import imitation_lr

    cfg = get_config("default", lr_final_frac=0.1, imitation_steps=100)
    assert imitation_lr(cfg, 0) == pytest.approx(cfg.lr)
    assert imitation_lr(cfg, 100) == pytest.approx(0.1 * cfg.lr)
    assert cfg.lr > imitation_lr(cfg, 50) > 0.1 * cfg.lr
    got = get_config("default", **parse_overrides(["dagger_rounds=12", "sa_npoints=[16,4]", "encoder=pointnet"]))
    assert (got.dagger_rounds, got.sa_npoints, got.encoder) == (12, (16, 4), "pointnet")
    with pytest.raises(ConfigError):
        parse_overrides(["dagger_rounds"])
    with pytest.raises(ConfigError):
        get_config("default", **parse_overrides(["no_such_field=1"]))


def test_residual_points_widen_only_the_residual_branch(problems):
    p = problems[0]
    base = make_context(p, 64, np.random.default_rng(0))
    wide = make_context(p, 64, np.random.default_rng(0), ContextOptions(residual_points=200))
    assert np.array_equal(base.net_target, wide.net_target) and np.array_equal(base.net_source, wide.net_source)
    assert base.residual_target is None and wide.residual_target.shape == (200, 3)
    from policies.residual import residual_inputs

    cfg = get_config("tiny")
    assert residual_inputs(base, p.target_T_source, 0, cfg.level_scale, 0.15).shape == (65, 13)
    rows = residual_inputs(wide, p.target_T_source, 0, cfg.level_scale, 0.15)
    assert rows.shape == (201, 13)
    # at the true pose the zoomed point-to-plane residuals are small for most points
    assert np.median(np.abs(rows[:-1, 12])) < 0.5


@pytest.mark.parametrize("level_budget", [False, True])
def test_ppo_iteration_updates_the_policy_and_skips_forced_stops(problems, level_budget):
    from policies.rl import gae, ppo_iteration

    cfg = get_config("tiny", rl_episodes=4, max_steps=10, level_budget=1, rl_level_budget=level_budget,
                     soft_label_temperature=0.25)
    torch.manual_seed(0)
    policy = ReaperPolicy(cfg)
    before = [p.detach().clone() for p in policy.parameters()]
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.rl_lr)
    stats = ppo_iteration(policy, optimizer, problems, cfg, np.random.default_rng(0))
    assert all(np.isfinite(v) for v in stats.values()) and stats["rl/entropy"] > 0
    assert any(not torch.equal(a, b) for a, b in zip(before, policy.parameters()))
    contexts = [make_context(p, cfg.num_points, np.random.default_rng(i), ContextOptions(with_scorer=True)) for i, p in enumerate(problems)]
    inits = perturbed_inits(problems, np.random.default_rng(1), 20.0, 0.03)
    result = run_episodes(policy.eval(), contexts, inits,
                          RolloutSettings(10, mode="sample", record=True, level_budget=1 if level_budget else 0),
                          rng=np.random.default_rng(2))
    forced = [r for r in result.records if r.forced]
    assert bool(forced) == level_budget and all(r.action == (NONE, NONE) for r in forced)
    assert all(r.reward in (-cfg.eta, cfg.eta) for r in result.records)
    adv, ret = gae(np.array([1.0, -1.0, 1.0]), np.zeros(3), np.array([False, False, True]), 0.5, 1.0)
    assert np.allclose(adv, [1.0 - 0.5 + 0.25, -1.0 + 0.5, 1.0]) and np.allclose(ret, adv)


def test_chamfer_expert_labels_the_move_that_lowers_the_chamfer_most(problems):
    from artpose.actions import RegistrationState, candidate_poses
    from policies.experts import expert_soft_labels

    p = problems[0]
    ctx = make_context(p, 64, np.random.default_rng(0), ContextOptions(chamfer_expert_from=2))
    assert ctx.scorer is not None
    shifted = p.target_T_source.copy()
    shifted[0, 3] -= 0.1 * p.diagonal
    coarse, fine = RegistrationState(shifted, level=0), RegistrationState(shifted, level=2)
    assert expert_labels(ctx, coarse) == expert_labels(make_context(p, 64, np.random.default_rng(0)), coarse)
    rot, trans = expert_labels(ctx, fine)
    gain = ctx.scorer(shifted) - ctx.scorer(candidate_poses(shifted, 2, ctx.steps, ctx.pivot_source))
    assert trans == int(np.argmax(gain[6:])) == 0 and gain[6] > 0
    assert rot == (int(np.argmax(gain[:6])) if gain[:6].max() > 0 else NONE)
    soft_r, soft_t = expert_soft_labels(ctx, fine, 0.25)
    assert int(np.argmax(soft_t)) == 0 and np.isclose(soft_r.sum(), 1.0)
    with pytest.raises(ConfigError, match="expert"):
        get_config("tiny", expert="oracle")
    assert get_config("tiny").chamfer_expert_from is None
    assert get_config("tiny", expert="chamfer", chamfer_expert_from_level=3).chamfer_expert_from == 3


def test_plane_expert_ignores_sliding_along_the_surface(problems):
    from artpose.actions import RegistrationState
    from policies.experts import _plane_distance

    p = problems[0]
    ctx = make_context(p, 64, np.random.default_rng(0), ContextOptions(plane_expert=True))
    assert ctx.plane_points is not None and ctx.plane_points.shape[1:] == (2, 3)
    assert np.allclose(np.linalg.norm(ctx.plane_points[:, 1], axis=1), 1.0)
    assert _plane_distance(ctx, p.target_T_source) == 0.0
    shifted = p.target_T_source.copy()
    shifted[0, 3] -= 0.1 * p.diagonal
    assert _plane_distance(ctx, shifted) > 0
    # one visible point with normal +z (source frame): sliding along its plane costs nothing,
    # moving along the normal costs the distance moved
    ctx.plane_points = np.array([[[0.1, 0.2, 0.3], [0.0, 0.0, 1.0]]])
    normal = p.target_T_source[:3, :3] @ np.array([0.0, 0.0, 1.0])
    tangent = p.target_T_source[:3, :3] @ np.array([0.6, 0.8, 0.0])
    for direction, expected in ((tangent, 0.0), (normal, 0.05)):
        moved = p.target_T_source.copy()
        moved[:3, 3] += 0.05 * direction
        assert np.isclose(_plane_distance(ctx, moved), expected, atol=1e-12)
    ctx = make_context(p, 64, np.random.default_rng(0), ContextOptions(plane_expert=True))
    assert expert_labels(ctx, RegistrationState(p.target_T_source.copy())) == (NONE, NONE)
    assert get_config("tiny", expert="plane").expert == "plane"


def test_lazy_normals_equal_the_normals_computed_all_at_once():
    from scipy.spatial import cKDTree

    from policies.context import estimate_normals

    points = demo_pair(4, num_source=700, num_target=64).source
    tree = cKDTree(points)
    _, idx = tree.query(points, k=12)
    nbrs = points[idx] - points[idx].mean(axis=1, keepdims=True)
    eager = np.linalg.eigh(np.einsum("nki,nkj->nij", nbrs, nbrs))[1][:, :, 0]
    _, normals = estimate_normals(points)
    rng = np.random.default_rng(0)
    for _ in range(4):  # read in pieces, with repeats, as an episode does
        rows = rng.integers(len(points), size=200)
        assert np.array_equal(normals[rows], eager[rows])
    assert 0 < normals._known.sum() < len(points)  # only what was read was computed
    assert np.array_equal(normals.all(), eager)
    assert np.allclose(np.linalg.norm(eager, axis=1), 1.0)


def test_dense_points_subsample_the_registrars_source_and_are_checked(tmp_path, problems):
    from policies.registrar import ReaperRegistrar

    path = save_checkpoint(tmp_path / "tiny.pt", ReaperPolicy(get_config("tiny")))
    with pytest.raises(ConfigError, match="dense_points"):
        ReaperRegistrar(checkpoint=path, dense_points=4)
    with pytest.raises(ConfigError, match="dense_points"):
        get_config("tiny", dense_points=8)
    p = problems[0]
    sparse = ReaperRegistrar(checkpoint=path, max_steps=4, dense_points=128)
    sparse.register(p.source, p.target, p.target_T_source)
    assert len(sparse._dense_source(p.source)[0].data) == 128
    full = ReaperRegistrar(checkpoint=path, max_steps=4)  # default 8192: all 512 points of this source
    full.register(p.source, p.target, p.target_T_source)
    tree, normals = full._dense_source(p.source)
    assert len(tree.data) == len(p.source) and normals._known.any()
    again = ReaperRegistrar(checkpoint=path, max_steps=4)  # another registrar reuses the same source's tree and normals
    assert again._dense_source(p.source.copy())[1] is normals


def test_reaper_methods_give_the_policy_a_dense_root_source():
    from artpose.registry import get_method

    assert get_method("reaper+energy").root_points == 8192
    assert get_method("reaper+gtsam", root_points=2048).root_points == 2048
    with pytest.raises(ConfigError, match="root_points"):
        get_method("reaper+gtsam", root_points=0)


def test_reaper_method_options_reach_the_registrar_and_the_child_solver():
    from artpose.registry import get_method

    estimator = get_method("reaper+energy", levels=7, source_embedding="initial", ensemble=2, scan_states=12)
    registrar = estimator.root_registrar
    assert (registrar.levels, registrar.source_embedding, registrar.ensemble, registrar.name) == (7, "initial", 2, "reaper")
    assert estimator.child_solver.scan_states == 12 and estimator.name == "reaper+energy"
    with pytest.raises(ConfigError, match="source_embedding"):
        get_method("reaper", source_embedding="final")


def test_residual_inputs_at_a_repeated_pose_reuse_the_query_and_match_a_fresh_context(problems):
    from policies.residual import residual_inputs

    p = problems[0]
    cfg = get_config("default")
    shifted = p.target_T_source.copy()
    shifted[0, 3] += 0.02 * p.diagonal
    cached = make_context(p, 128, np.random.default_rng(0), ContextOptions(residual_points=256))
    first = residual_inputs(cached, shifted, 1, cfg.level_scale, 0.15)
    geometry = cached.residual_geometry[1]
    for level in (1, 2, 5):  # a stop: the same pose at the next levels
        again = residual_inputs(cached, shifted, level, cfg.level_scale, 0.15)
        assert cached.residual_geometry[1] is geometry  # no new KD-tree query
        fresh = make_context(p, 128, np.random.default_rng(0), ContextOptions(residual_points=256))
        assert np.array_equal(again, residual_inputs(fresh, shifted, level, cfg.level_scale, 0.15))
    assert not np.array_equal(first, again)  # the zoom follows the level
    moved = shifted.copy()
    moved[1, 3] += 0.01 * p.diagonal
    residual_inputs(cached, moved, 5, cfg.level_scale, 0.15)
    assert cached.residual_geometry[1] is not geometry and np.array_equal(cached.residual_geometry[0], moved)



def test_residual_inputs_zoomed_columns_are_numpy_tanh_in_float32(problems):
    """The zoomed columns go through torch's float64 tanh; cast to float32 they are numpy's."""
    from policies.residual import residual_inputs

    cfg = get_config("default")
    for p in problems:
        ctx = make_context(p, 128, np.random.default_rng(1), ContextOptions(residual_points=256))
        pose = p.target_T_source.copy()
        pose[:3, 3] += 0.03 * p.diagonal
        for level in range(8):
            out = residual_inputs(ctx, pose, level, cfg.level_scale, 0.15)
            _, r, plane, _, torque, _ = ctx.residual_geometry[1]
            zoom = 2.0 * cfg.level_scale[level]
            expected = np.tanh(np.concatenate([plane / zoom, torque / (0.3 * zoom), (r / zoom)[:, None]], axis=1))
            assert np.array_equal(out[:-1, 6:13], expected.astype(np.float32))
            assert np.abs(out[:-1, 6:13]).max() > 0.5  # not all near zero: the tanh is exercised

def test_dense_copy_takes_given_normals_at_the_rows_subsample_draws(problems):
    from artpose.actions import subsample
    from policies.context import dense_copy, estimate_normals

    p = problems[0]
    normals = np.random.default_rng(1).normal(size=p.source.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    tree, given = dense_copy(p.source, 100, np.random.default_rng(7), normals)
    points = subsample(p.source, 100, np.random.default_rng(7))
    assert np.array_equal(tree.data, points)
    rows = [int(np.flatnonzero((p.source == x).all(axis=1))[0]) for x in points]
    assert np.array_equal(given, normals[rows])
    pca_tree, pca = dense_copy(p.source, 100, np.random.default_rng(7))
    assert np.array_equal(pca_tree.data, points) and np.array_equal(pca.all(), estimate_normals(points)[1].all())
    all_tree, all_given = dense_copy(p.source, 10**6, np.random.default_rng(7), normals)  # fewer points than asked: all
    assert np.array_equal(all_tree.data, p.source) and np.array_equal(all_given, normals)


def test_registrar_uses_source_normals_only_when_its_policy_was_trained_with_them(tmp_path):
    from artpose.errors import RegistrationError
    from policies.registrar import _DENSE_SOURCES, ReaperRegistrar

    d = demo_pair(2, num_source=512, num_target=256)
    normals = np.random.default_rng(0).normal(size=d.source.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)  # deliberately wrong normals: they must change the result
    init = perturbed_inits([Problem(d.source, d.target, d.true_target_T_source)], np.random.default_rng(3), 10.0, 0.02)[0]
    results = {}
    for kind in ("pca", "mesh"):
        torch.manual_seed(0)  # the same weights
        path = save_checkpoint(tmp_path / f"{kind}.pt", ReaperPolicy(get_config("tiny", normals=kind)))
        registrar = ReaperRegistrar(checkpoint=path, max_steps=8, dense_points=256)
        results[kind] = [registrar.register(d.source, d.target, init, source_normals=n).target_T_source
                         for n in (None, normals)]
    with pytest.raises(RegistrationError, match="source_normals"):
        registrar.register(d.source, d.target, init, source_normals=normals[:10])
    assert np.array_equal(results["pca"][0], results["pca"][1])  # ignored
    assert np.array_equal(results["mesh"][0], results["pca"][0])  # none given: PCA normals, same weights
    assert not np.array_equal(results["mesh"][1], results["mesh"][0])  # given to a mesh-normal policy: used
    cached = [entry for entry in _DENSE_SOURCES.values() if entry[1] is not None]
    assert any(np.array_equal(entry[1], normals) for entry in cached)
    with pytest.raises(RegistrationError, match="unit"):
        ReaperRegistrar(checkpoint=tmp_path / "mesh.pt", max_steps=8).register(d.source, d.target, init,
                                                                              source_normals=2 * normals)
    with pytest.raises(ConfigError, match="normals"):
        get_config("tiny", normals="faces")


def test_default_registrar_hands_bare_point_clouds_to_the_point_cloud_checkpoint():
    from policies.checkpoint import POINT_CLOUD_CHECKPOINT, load_policy
    from policies.registrar import ReaperRegistrar

    assert POINT_CLOUD_CHECKPOINT.is_file() and POINT_CLOUD_CHECKPOINT.stat().st_size <= 20 * 2**20
    assert load_policy(None).config.normals == "mesh" and load_policy(POINT_CLOUD_CHECKPOINT).config.normals == "pca"
    d = demo_pair(1, num_source=2048, num_target=400)
    init = perturbed_inits([Problem(d.source, d.target, d.true_target_T_source)], np.random.default_rng(2), 10.0, 0.02)[0]
    default, pca = ReaperRegistrar(max_steps=10), ReaperRegistrar(checkpoint=POINT_CLOUD_CHECKPOINT, max_steps=10)
    bare = default.register(d.source, d.target, init)
    assert np.array_equal(bare.target_T_source, pca.register(d.source, d.target, init).target_T_source)
    alone = ReaperRegistrar(max_steps=10, point_cloud_checkpoint=None).register(d.source, d.target, init)
    assert not np.array_equal(alone.target_T_source, bare.target_T_source)  # the mesh policy's own answer
    with pytest.raises(CheckpointError, match="point_cloud_checkpoint"):
        ReaperRegistrar(point_cloud_checkpoint="no/such/file.pt")
    # the shipped file named by its path is the shipped default too
    from policies.checkpoint import DEFAULT_CHECKPOINT

    named = ReaperRegistrar(checkpoint=DEFAULT_CHECKPOINT, max_steps=10).register(d.source, d.target, init)
    assert np.array_equal(named.target_T_source, bare.target_T_source)


@pytest.mark.parametrize("option, value", [("max_steps", 0), ("num_points", 0), ("level_budget", -1), ("seed", -1),
                                           ("threads", 0)])
def test_registrar_refuses_bad_options(option, value):
    from policies.registrar import ReaperRegistrar

    with pytest.raises(ConfigError, match=option):
        ReaperRegistrar(**{option: value})


@pytest.mark.parametrize("preset,checkpoint", [("reaper-default", "reaper-default.pt"), ("reaper-pca", "reaper-pca.pt")])
def test_shipped_presets_are_the_configs_the_shipped_checkpoints_were_trained_with(preset, checkpoint):
    """`artpose train --config reaper-default --out DIR` trains the shipped checkpoint's recipe: every
    field of the preset equals the config stored in the checkpoint."""
    from policies.checkpoint import DEFAULT_CHECKPOINT

    stored = load_checkpoint(DEFAULT_CHECKPOINT.parent / checkpoint).config
    config = get_config(preset)
    for field, value in stored.to_dict().items():
        assert config.to_dict()[field] == value, field
    assert config == stored


def test_rollouts_label_and_reward_as_the_environment_does(problems):
    """The training episodes' expert is the environment's (artpose.mdp.Expert on the same points,
    steps and pivot) and their Eq. 2 rewards are artpose.actions.ChamferReward's, replayed step by step."""
    from artpose.actions import ChamferReward, RegistrationState
    from artpose.mdp import Expert

    cfg = get_config("tiny")
    torch.manual_seed(0)
    policy = ReaperPolicy(cfg).eval()
    contexts = [make_context(p, cfg.num_points, np.random.default_rng(i), ContextOptions(with_scorer=True))
                for i, p in enumerate(problems)]
    inits = perturbed_inits(problems, np.random.default_rng(1), 20.0, 0.03)
    result = run_episodes(policy, contexts, inits, RolloutSettings(10, mode="sample", record=True, label=True),
                          rng=np.random.default_rng(2))
    rewards = [ChamferReward(c.scorer, init, cfg.eta) for c, init in zip(contexts, inits)]
    by_episode: dict[int, list] = {}
    for r in result.records:
        by_episode.setdefault(r.episode, []).append(r)
    checked = 0
    for e, records in by_episode.items():
        ctx = contexts[e]
        expert = Expert(ctx.problem.target_T_source, ctx.net_source, ctx.steps, ctx.pivot_source)
        poses = [r.pose for r in records[1:]] + [result.final[e].target_T_source]
        for r, after in zip(records, poses):
            assert r.label == expert.labels(RegistrationState(r.pose, r.level)) == expert_labels(ctx, RegistrationState(r.pose, r.level))
            assert r.reward == rewards[e].step(r.action == (NONE, NONE), after)
            checked += 1
    assert checked == len(result.records) > 10
    assert {r.reward for r in result.records} == {-cfg.eta, cfg.eta}


def test_dagger_and_ppo_collect_their_experience_from_the_vector_environment(problems, monkeypatch):
    """Every training record is a step of artpose.mdp.RegistrationVectorEnv, in the order it was
    taken: its episode, expert label (of the state before the step), reward and termination are the
    environment's."""
    import policies.rl
    from artpose.mdp import RegistrationVectorEnv
    from policies.rl import ppo_iteration

    seen, last = [], {}
    original_reset, original_step = RegistrationVectorEnv.reset, RegistrationVectorEnv.step

    def reset(env, **kwargs):
        out = original_reset(env, **kwargs)
        last["info"] = out[1]
        return out

    def step(env, actions):
        running, info = np.flatnonzero(~(env.terminated | env.truncated)), last["info"]
        out = original_step(env, actions)
        last["info"] = out[4]
        seen.extend((int(i), tuple(int(v) for v in info["expert_label"][i]) if "expert_label" in info else None,
                     float(out[1][i]), bool(out[2][i])) for i in running)
        return out

    monkeypatch.setattr(RegistrationVectorEnv, "reset", reset)
    monkeypatch.setattr(RegistrationVectorEnv, "step", step)
    torch.manual_seed(0)
    cfg = get_config("tiny", rl_episodes=3, max_steps=6)
    policy = ReaperPolicy(cfg)
    _, records, _ = collect_round(policy, problems, cfg, 0.5, np.random.default_rng(0), 3)
    assert len(records) > 3 and [(r.episode, r.label, r.reward, r.done) for r in records] == seen
    seen.clear()
    results = []

    def keep(*args, **kwargs):
        results.append(run_episodes(*args, **kwargs))
        return results[-1]

    monkeypatch.setattr(policies.rl, "run_episodes", keep)
    ppo_iteration(policy, torch.optim.Adam(policy.parameters(), lr=cfg.rl_lr), problems, cfg, np.random.default_rng(1))
    records = results[0].records
    assert [(r.episode, r.label, r.reward, r.done) for r in records] == seen
    assert {r.reward for r in records} <= {-cfg.eta, cfg.eta} and len(records) > cfg.rl_episodes
