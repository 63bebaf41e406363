"""Correspondences of the joint solve: each observed point matched to a camera-facing model point
of its part at the current estimate, and points regrouped to another part whose model is clearly
closer (segmentations blur part boundaries). Distances in metres."""
from __future__ import annotations

import numpy as np

from artpose.geometry import invert_pose

__all__ = ["associate", "associate_all"]


def associate(tree, normals: np.ndarray, points_part: np.ndarray, camera_in_part: np.ndarray,
              k: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest model point of each observed point (both in the part frame), preferring among the
    k nearest the first whose surface faces the camera: a back face cannot be seen, and matching
    to it holds a thin plate (a door, a screen) one thickness off. Where none of the k faces the
    camera the k-th nearest is taken: its larger distance marks the match as doubtful, so the
    robust loss weighs it less and relabelling may hand the point to another part."""
    dist, idx = tree.query(points_part)
    k = min(k, len(tree.points))
    if k <= 1:
        return dist, idx
    # most nearest points face the camera: only the others need their k nearest
    away = np.flatnonzero(np.einsum("mi,mi->m", normals[idx], camera_in_part - tree.points[idx]) <= 0)
    if len(away):
        dist_k, idx_k = tree.tree.query(points_part[away], k=k)
        facing = np.einsum("mki,mki->mk", normals[idx_k], camera_in_part - tree.points[idx_k]) > 0
        first = np.where(facing.any(axis=1), np.argmax(facing, axis=1), k - 1)
        rows = np.arange(len(away))
        dist, idx = dist.copy(), idx.copy()
        dist[away], idx[away] = dist_k[rows, first], idx_k[rows, first]
    return dist, idx


def _match(samples, part_T_camera, entries: list[tuple[int, np.ndarray]], k: int) -> list[tuple]:
    """:func:`associate` of each of ``entries`` [(part, camera-frame points)] with its part's own tree."""
    out = []
    for p, points in entries:
        in_part = points @ part_T_camera[p][:3, :3].T + part_T_camera[p][:3, 3]
        out.append(associate(samples.trees[p], samples.normals[p], in_part, part_T_camera[p][:3, 3], k))
    return out


def _nearest_other(samples, part_T_camera, others: list[int], origin: np.ndarray, points: np.ndarray,
                   bound: np.ndarray) -> np.ndarray:
    """For each camera-frame point (of part ``origin[i]``), the part among ``others`` other than its
    own whose model is nearest, when nearer than its ``bound`` (metres), else its own part; ties
    go to the first such part. Per part of ``others`` one box test of all the points: only those
    nearer to its model's box than their bound are looked up in its tree."""
    distances = np.full((len(others), len(points)), np.inf)
    for k, r in enumerate(others):
        in_r = points @ part_T_camera[r][:3, :3].T + part_T_camera[r][:3, 3]
        near = np.flatnonzero((samples.trees[r].box_distances(in_r) < bound) & (origin != r))
        if len(near):
            distances[k, near] = samples.trees[r].tree.query(in_r[near], distance_upper_bound=float(bound[near].max()))[0]
    nearest = np.argmin(distances, axis=0)
    best = distances[nearest, np.arange(len(points))]
    return np.where(best < bound, np.asarray(others)[nearest], origin)


def associate_all(samples, used, camera_T_part, diagonal, relabel_margin: float, association_k: int):
    """Observed points grouped by part and matched to model points (``association_k``: see
    :func:`associate`): (groups, [(part, model index, distance)]). With ``relabel_margin`` (a
    fraction of ``diagonal``), a point lying farther than the margin from its
    own part's model joins another part whose model is closer by the margin -- a segmentation
    blurs part boundaries, and a wrong label pulls a part away. Only those points are tested
    against the other parts, so regrouping costs little."""
    part_T_camera = [invert_pose(T) for T in camera_T_part]
    parts = range(len(used))
    seen = [p for p in parts if len(used[p])]
    found = dict(zip(seen, _match(samples, part_T_camera, [(p, used[p]) for p in seen], association_k)))
    groups = {p: used[p] for p in found}
    margin = relabel_margin * diagonal
    others = [r for r in parts if samples.trees[r] is not None]
    if margin > 0 and len(others) > 1:
        moved: dict[int, list[np.ndarray]] = {r: [] for r in others}
        far = {p: np.flatnonzero(found[p][0] > margin) for p in found}
        far = {p: rows for p, rows in far.items() if len(rows)}
        if far:  # every part's far points tested against the other parts at once
            points = np.concatenate([groups[p][rows] for p, rows in far.items()])
            origin = np.concatenate([np.full(len(rows), p) for p, rows in far.items()])
            bound = np.concatenate([found[p][0][rows] - margin for p, rows in far.items()])
            best = np.split(_nearest_other(samples, part_T_camera, others, origin, points, bound),
                            np.cumsum([len(rows) for rows in far.values()])[:-1])
        for (p, rows), best_r in zip(far.items(), best if far else ()):
            points = groups[p][rows]
            leave = rows[best_r != p]
            if len(leave) == 0:
                continue
            for r in np.unique(best_r[best_r != p]):
                moved[int(r)].append(points[best_r == r])
            dist, idx = found[p]
            keep = np.ones(len(dist), bool)
            keep[leave] = False
            groups[p], found[p] = groups[p][keep], (dist[keep], idx[keep])
        arrived = [(r, np.concatenate(chunks)) for r, chunks in moved.items() if chunks]
        for (r, points), (d_new, i_new) in zip(arrived, _match(samples, part_T_camera, arrived,
                                                                        association_k)):
            if r in found:
                groups[r] = np.concatenate([groups[r], points])
                found[r] = (np.concatenate([found[r][0], d_new]), np.concatenate([found[r][1], i_new]))
            else:
                groups[r], found[r] = points, (d_new, i_new)
    out_groups = [groups.get(p, used[p][:0]) for p in parts]
    matches = [(p, found[p][1], found[p][0]) for p in parts if p in found and len(found[p][0])]
    return out_groups, matches
