"""Nearest-neighbour and sampling paths of ReAPER's inference, at the sizes of an episode.

``test_kdtree_build`` / ``test_kdtree_query``: one round builds a KD-tree over each bench case's
root part (8192 surface samples) / queries 512 of the observed root points, moved into the source
frame by the refine init, as the residual branch queries them; split at medians (scipy's default)
or at sliding midpoints (``balanced_tree=False``, what artpose.geometry.NearestNeighbours uses).
Both splits give the same neighbours (checked outside the timing).

``test_farthest_point_sample``: ``policies.encoder.farthest_point_sample`` of a seeded Gaussian
cloud, the encoder's first level (32 of 256 points, the precomputed distance-matrix path) and a
large cloud (512 of 4096 points, the per-pick loop).
"""
from __future__ import annotations

import numpy as np
import pytest

SOURCE_POINTS = 8192
QUERIES = 512
SPLITS = {"median": True, "sliding-midpoint": False}


@pytest.fixture(scope="module")
def clouds(bench_problems):
    """(source (N, 3) in the root frame, queries (512, 3) in the source frame at the init) per problem."""
    out = []
    for _, source, target, _, _, init in bench_problems(SOURCE_POINTS):
        target_in_source = (target - init[:3, 3]) @ init[:3, :3]
        out.append((source, target_in_source[np.random.default_rng(0).choice(len(target_in_source), QUERIES)]))
    return out


def _sizes(clouds) -> dict:
    return {"problems": len(clouds), "source_points": int(sum(len(s) for s, _ in clouds)),
            "queries": int(sum(len(q) for _, q in clouds))}


@pytest.mark.benchmark(group="kd-tree build")
@pytest.mark.parametrize("split", list(SPLITS))
def test_kdtree_build(benchmark, clouds, split):
    from scipy.spatial import cKDTree

    balanced = SPLITS[split]
    benchmark.extra_info.update(split=split, **_sizes(clouds))
    trees = benchmark(lambda: [cKDTree(source, balanced_tree=balanced) for source, _ in clouds])
    assert [t.n for t in trees] == [len(s) for s, _ in clouds]


@pytest.mark.benchmark(group="kd-tree query")
@pytest.mark.parametrize("split", list(SPLITS))
def test_kdtree_query(benchmark, clouds, split):
    from scipy.spatial import cKDTree

    trees = [cKDTree(source, balanced_tree=SPLITS[split]) for source, _ in clouds]
    others = [cKDTree(source, balanced_tree=not SPLITS[split]) for source, _ in clouds]
    benchmark.extra_info.update(split=split, **_sizes(clouds))
    found = benchmark(lambda: [tree.query(queries)[1] for tree, (_, queries) in zip(trees, clouds)])
    assert all(np.array_equal(a, other.query(q)[1]) for a, other, (_, q) in zip(found, others, clouds))


@pytest.mark.benchmark(group="farthest point sampling")
@pytest.mark.parametrize(("points", "picks"), [(256, 32), (4096, 512)])
def test_farthest_point_sample(benchmark, points, picks):
    import torch

    from policies.encoder import farthest_point_sample

    xyz = torch.from_numpy(np.random.default_rng(2).normal(size=(1, points, 3)).astype(np.float32))
    benchmark.extra_info.update(points=points, picks=picks)
    idx = benchmark(farthest_point_sample, xyz, picks)
    assert idx.shape == (1, picks) and len(set(idx[0].tolist())) == picks
