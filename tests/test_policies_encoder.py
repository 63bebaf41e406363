"""PointNet++ pieces on tiny inputs: FPS, ball query, shapes, invariances."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.config import get_config
from policies.encoder import PointNet2Encoder, PointNetEncoder, ball_query, farthest_point_sample, gather_points
from policies.model import ReaperPolicy


def test_fps_picks_the_extremes_of_a_line_first():
    xyz = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [10, 0, 0]]])
    idx = farthest_point_sample(xyz, 3)[0].tolist()
    # farthest from the centroid (x=3.2) is x=10, then x=0, then the one nearest the middle of 0..10
    assert idx[:2] == [4, 0]
    assert idx[2] == 3


def test_fps_returns_distinct_points_batched():
    xyz = torch.randn(3, 50, 3, generator=torch.Generator().manual_seed(0))
    idx = farthest_point_sample(xyz, 20)
    assert idx.shape == (3, 20)
    for row in idx:
        assert len(set(row.tolist())) == 20


def _fps_torch_loop(xyz, npoint):
    """The torch loop of farthest_point_sample (what autograd / other devices run)."""
    batch, n, _ = xyz.shape
    idx = torch.empty(batch, npoint, dtype=torch.long)
    rows = torch.arange(batch)
    farthest = ((xyz - xyz.mean(dim=1, keepdim=True)) ** 2).sum(-1).argmax(-1)
    min_dist = torch.full((batch, n), float("inf"))
    for i in range(npoint):
        idx[:, i] = farthest
        min_dist = torch.minimum(min_dist, ((xyz - xyz[rows, farthest][:, None, :]) ** 2).sum(-1))
        farthest = min_dist.argmax(-1)
    return idx


@pytest.mark.parametrize("matrix", [True, False])
def test_fps_numpy_path_gives_the_torch_loops_indices(matrix, monkeypatch):
    import policies.encoder

    if not matrix:  # large clouds: the numpy loop without the precomputed distance matrix
        monkeypatch.setattr(policies.encoder, "_FPS_MATRIX_ELEMENTS", 0)
    rng = np.random.default_rng(0)
    for trial in range(300):
        batch, n = int(rng.choice([1, 2, 7])), int(rng.choice([16, 64, 256]))
        xyz = rng.normal(size=(batch, n, 3)).astype(np.float32) * rng.uniform(0.01, 2.0)
        if trial % 3 == 0:
            xyz = np.round(xyz * 4) / 4  # many exact ties
        xyz = torch.from_numpy(xyz)
        npoint = int(rng.choice([8, 16]))
        assert torch.equal(farthest_point_sample(xyz, npoint), _fps_torch_loop(xyz, npoint))
    # with autograd the torch loop itself runs
    xyz = torch.randn(2, 32, 3, requires_grad=True)
    assert torch.equal(farthest_point_sample(xyz, 8), _fps_torch_loop(xyz.detach(), 8))


def test_ball_query_finds_neighbours_within_radius_and_pads_with_the_first():
    xyz = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.5, 0, 0], [0.15, 0, 0]]])
    centres = xyz[:, :1]
    idx = ball_query(xyz, centres, radius=0.2, nsample=4)[0, 0].tolist()
    assert idx == [0, 1, 3, 0]  # in index order, 0.5 is outside, padded by the first member
    idx = ball_query(xyz, centres, radius=1.0, nsample=2)[0, 0].tolist()
    assert idx == [0, 1]


def test_gather_points_matches_indexing():
    pts = torch.arange(24.0).reshape(2, 4, 3)
    idx = torch.tensor([[3, 0], [1, 1]])
    out = gather_points(pts, idx)
    assert torch.equal(out[0, 0], pts[0, 3]) and torch.equal(out[1, 1], pts[1, 1])


@pytest.mark.parametrize("preset", ["tiny", "default", "pointnet"])
def test_policy_output_shapes(preset):
    cfg = get_config(preset)
    policy = ReaperPolicy(cfg)
    n = cfg.num_points
    residual = torch.randn(2, n + 1, 13) if cfg.residual else None
    out = policy(torch.randn(2, n, 3), torch.randn(2, n, 3), torch.tensor([0, 3]), residual)
    assert out.rotation_logits.shape == (2, 7) and out.translation_logits.shape == (2, 7)
    assert out.value.shape == (2,)
    assert policy.encoder.out_dim == cfg.feature_dim


def test_residual_branch_requires_its_inputs():
    policy = ReaperPolicy(get_config("tiny"))
    with pytest.raises(TypeError, match="expected the .B, M \\+ 1, 13. residual inputs"):
        policy(torch.randn(1, 64, 3), torch.randn(1, 64, 3), torch.tensor([0]))
    # control: the same call with its (B, M + 1, 13) residual inputs runs, so the missing input was the fault
    assert policy(torch.randn(1, 64, 3), torch.randn(1, 64, 3), torch.tensor([0]), torch.randn(1, 65, 13)).value.shape == (1,)
    plain = ReaperPolicy(get_config("tiny", residual=False))
    assert plain(torch.randn(1, 64, 3), torch.randn(1, 64, 3), torch.tensor([0])).value.shape == (1,)


def test_paper_preset_has_a_2048_d_final_layer():
    assert get_config("paper").feature_dim == 2048


def test_plain_pointnet_is_permutation_invariant():
    torch.manual_seed(0)
    enc = PointNetEncoder([8, 16], [32])
    xyz = torch.randn(1, 40, 3)
    perm = xyz[:, torch.randperm(40)]
    assert torch.allclose(enc(xyz)[0], enc(perm)[0], atol=1e-6)
    assert not torch.allclose(enc(xyz)[0], enc(xyz * 2)[0])  # and not constant


def test_pointnet2_cached_indices_reproduce_a_rigidly_moved_cloud():
    torch.manual_seed(0)
    enc = PointNet2Encoder([16, 4], [0.3, 0.6], [8, 4], [[8, 16], [16, 32]], [32])
    xyz = torch.randn(1, 64, 3) * 0.3
    rot = torch.tensor(np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0], dtype=torch.float32)
    moved = xyz @ rot.T + 0.1
    _, idx_moved = enc(moved)
    _, idx = enc(xyz)
    for (a, b), (c, d) in zip(idx, idx_moved):
        assert torch.equal(a, c) and torch.equal(b, d)
    fresh, _ = enc(moved)
    cached, _ = enc(moved, idx)
    assert torch.allclose(fresh, cached)


def test_max_pool_is_amax_without_autograd_and_max_with_it():
    from policies.encoder import max_pool

    x = torch.tensor([[[1.0, 5.0], [3.0, 5.0], [3.0, -1.0]]], requires_grad=True)  # ties in both columns
    pooled = max_pool(x, 1)
    assert torch.equal(pooled, torch.tensor([[3.0, 5.0]]))
    pooled.sum().backward()
    assert x.grad.sum() == 2 and (x.grad > 0).sum() == 2  # max: each column's gradient to one element
    with torch.no_grad():
        assert torch.equal(max_pool(x, 1), pooled)
    with torch.inference_mode():
        assert torch.equal(max_pool(x.detach(), 1), pooled.detach())


def test_encoder_indices_are_forwards_without_the_mlps():
    torch.manual_seed(0)
    xyz = torch.rand(2, 64, 3)
    for preset in ("tiny", "pointnet"):
        encoder = ReaperPolicy(get_config(preset, num_points=64)).encoder
        _, idx = encoder(xyz)
        got = encoder.indices(xyz)
        assert len(got) == len(idx) and all(torch.equal(a, c) and torch.equal(b, d) for (a, b), (c, d) in zip(got, idx))


@pytest.mark.parametrize("last_relu", [True, False])
def test_shared_mlp_computes_what_its_layers_compute_one_after_another(last_relu):
    from policies.encoder import shared_mlp

    torch.manual_seed(0)
    mlp = shared_mlp([5, 8, 4], last_relu=last_relu)
    assert [type(m).__name__ for m in mlp] == ["Linear", "ReLU", "Linear"] + (["ReLU"] if last_relu else [])
    x = torch.randn(2, 7, 5, requires_grad=True)
    layered = x
    for layer in mlp:  # the modules' own forward passes
        layered = layer(layered)
    out = mlp(x)
    assert torch.equal(out, layered)
    grads = torch.autograd.grad(out.sum(), [x, *mlp.parameters()])
    expected = torch.autograd.grad(layered.sum(), [x, *mlp.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(grads, expected))
    with torch.inference_mode():  # in-place ReLUs, the same values
        assert torch.equal(mlp(x.detach()), layered.detach())
