"""How biased is the residual branch's point-to-plane objective by the density of the source?

An accuracy analysis the evaluator does not make (it scores methods, not an objective's fixed
point), so a plain script, not a benchmark:

Run:  OMP_NUM_THREADS=1 python benchmarks/accuracy/plane_bias.py [--split-dir data/builtin] [--split test]
          [--dense 1024,4096] [--iterations 30] [--normals pca,mesh]

For every root-part problem of the split (refine protocol cases, the root mesh sampled with the
largest ``--dense`` count, seeded by the case id) and each dense count: a seeded subsample of the
source with PCA normals (``policies.context.estimate_normals``, what the residual branch of a
policy trained with ``normals="pca"`` uses) or, with ``--normals mesh``, the normals of the mesh
triangles the points were sampled on (``normals="mesh"``, the shipped policy's), and all observed
root points as the target. Starting AT the true pose it runs Gauss-Newton
on the point-to-plane residuals of target points to their nearest source point (robust weight of
scale 1 % of the source diagonal, as at the policy's finest levels). Printed: the rotation of one
step from the truth (what the policy's Gauss-Newton row says at the truth) and where
``--iterations`` steps end (the objective's fixed point), mean per category, in degrees. With a
sparse source that fixed point lies well away from the truth: the residual branch then points the
policy away from it.
"""
from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
from scipy.spatial.transform import Rotation

from artpose.actions import subsample_rows
from artpose.geometry import NearestNeighbours, bounding_box_diagonal, rotation_error_deg
from evaluation.protocols import root_problems
from policies.context import estimate_normals


def gauss_newton(source: np.ndarray, target: np.ndarray, pose: np.ndarray, iterations: int,
                 weight_scale: float = 0.01, normals: np.ndarray | None = None) -> np.ndarray:
    """``iterations`` point-to-plane Gauss-Newton steps (rotation about the moved source centroid),
    with the given source ``normals`` or PCA ones."""
    tree, normals = estimate_normals(source) if normals is None else (NearestNeighbours(source), normals)
    pivot, scale = source.mean(axis=0), weight_scale * bounding_box_diagonal(source)
    pose = pose.copy()
    for _ in range(iterations):
        rotation, translation = pose[:3, :3], pose[:3, 3]
        dist, nearest = tree.query((target - translation) @ rotation)
        n = normals[nearest] @ rotation.T
        x = source[nearest] @ rotation.T + translation
        centre = rotation @ pivot + translation
        r = np.einsum("ij,ij->i", x - target, n)
        jac = np.concatenate([np.cross(x - centre, n), n], axis=1)
        w = 1.0 / (1.0 + (dist / scale) ** 2)
        step = -np.linalg.solve((jac * w[:, None]).T @ jac + 1e-12 * np.eye(6), (jac * w[:, None]).T @ r)
        turn = Rotation.from_rotvec(step[:3]).as_matrix()
        pose[:3, :3] = turn @ rotation
        pose[:3, 3] = turn @ (translation - centre) + centre + step[3:]
    return pose


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split-dir", default="data/builtin")
    parser.add_argument("--split", default="test")
    parser.add_argument("--dense", default="1024,4096", help="comma-separated source point counts")
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--normals", default="pca", help="comma-separated: pca (estimated) and/or mesh (the triangles')")
    args = parser.parse_args()
    counts = [int(c) for c in args.dense.split(",") if c]
    kinds = [k for k in args.normals.split(",") if k]
    if not kinds or set(kinds) - {"pca", "mesh"}:
        parser.error(f"--normals: expected pca, mesh or both, got {args.normals!r}")
    settings = [(c, k) for k in kinds for c in counts]
    rows: dict[tuple, dict[str, list[tuple[float, float]]]] = {s: defaultdict(list) for s in settings}
    for case, source, target, truth, _, _, mesh_normals in root_problems(args.split_dir, args.split, max(counts),
                                                                          with_normals=True):
        for count, kind in settings:
            rows_kept = subsample_rows(len(source), count, np.random.default_rng(0))  # subsample()'s draw
            dense = source[rows_kept]
            normals = mesh_normals[rows_kept] if kind == "mesh" else None
            one = gauss_newton(dense, target, truth, 1, normals=normals)
            fixed = gauss_newton(dense, target, truth, args.iterations, normals=normals)
            for key in ("all", case.category):
                rows[count, kind][key].append((float(rotation_error_deg(one, truth)), float(rotation_error_deg(fixed, truth))))
    categories = list(rows[settings[0]])
    print(f"{args.split} split, {len(rows[settings[0]]['all'])} root parts; rotation (deg) from the truth after one "
          f"point-to-plane Gauss-Newton step / after {args.iterations} steps\n")
    print("| dense source points | normals | " + " | ".join(categories) + " |")
    print("|---:|---|" + "---:|" * len(categories))
    for count, kind in settings:
        cells = [f"{np.mean([a for a, _ in rows[count, kind][c]]):.2f} / {np.mean([b for _, b in rows[count, kind][c]]):.2f}"
                 for c in categories]
        print(f"| {count} | {kind} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
