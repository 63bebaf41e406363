"""The exact inference savings of ReAPER's episodes, path by path, against the paths they replaced.

Run:  OMP_NUM_THREADS=1 python benchmarks/bench_inference_paths.py [--split-dir data/builtin]

On the root parts of every sixth test case (8192 surface samples; 512 of the observed root points
at the refine init, in the source frame, as the residual branch queries them): the KD-tree split
at medians (scipy's default) and at sliding midpoints (``balanced_tree=False``, what
artpose.geometry.NearestNeighbours and policies.context use), and farthest point sampling of 32 of
256 points (the encoder's first level) by the per-pick loop and from the precomputed distance
matrix (policies.encoder._fps_numpy). Times are medians over the cases of the best of 5 repeats,
in ms; the results of both paths are checked to be the same.
"""
from __future__ import annotations

import argparse
import timeit

import numpy as np
from scipy.spatial import cKDTree

import policies.encoder as encoder
from evaluation.protocols import root_problems


def best_ms(fn, number: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split-dir", default="data/builtin")
    args = parser.parse_args()
    build: dict[bool, list[float]] = {True: [], False: []}
    query: dict[bool, list[float]] = {True: [], False: []}
    same = True
    for _, source, target, _, _, init in list(root_problems(args.split_dir, "test", 8192, seed=0))[::6]:
        target_in_source = (target - init[:3, 3]) @ init[:3, :3]
        queries = target_in_source[np.random.default_rng(0).choice(len(target_in_source), 512)]
        trees = {balanced: cKDTree(source, balanced_tree=balanced) for balanced in (True, False)}
        same &= np.array_equal(trees[True].query(queries)[1], trees[False].query(queries)[1])
        for balanced, tree in trees.items():  # interleaved, so that a drift of machine speed hits both
            build[balanced].append(best_ms(lambda b=balanced: cKDTree(source, balanced_tree=b), 50))
            query[balanced].append(best_ms(lambda t=tree: t.query(queries), 200))
    rows = [("KD-tree build, 8192 points", float(np.median(build[True])), float(np.median(build[False])), True),
            ("512-point nearest-neighbour query", float(np.median(query[True])), float(np.median(query[False])), same)]

    xyz = np.random.default_rng(2).normal(size=(1, 256, 3)).astype(np.float32)
    first = np.zeros(1, dtype=np.int64)
    matrix_idx = encoder._fps_numpy(xyz, 32, first)
    matrix = best_ms(lambda: encoder._fps_numpy(xyz, 32, first), 500)
    threshold, encoder._FPS_MATRIX_ELEMENTS = encoder._FPS_MATRIX_ELEMENTS, 0  # the per-pick loop
    try:
        loop_idx = encoder._fps_numpy(xyz, 32, first)
        loop = best_ms(lambda: encoder._fps_numpy(xyz, 32, first), 500)
    finally:
        encoder._FPS_MATRIX_ELEMENTS = threshold
    rows.append(("FPS, 32 of 256 points", loop, matrix, np.array_equal(matrix_idx, loop_idx)))

    print("| path | before (ms) | after (ms) | ratio | same result |")
    print("|---|---:|---:|---:|---|")
    for name, before, after, equal in rows:
        print(f"| {name} | {before:.3f} | {after:.3f} | {after / before:.2f} | {'yes' if equal else 'NO'} |")


if __name__ == "__main__":
    main()
