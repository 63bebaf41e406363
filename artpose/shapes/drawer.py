"""Drawer cabinet: a hollow cabinet open at the front, split by two shelves into three bays, each
holding an open-top drawer box with a front panel and a handle that slides out along +x
(prismatic); 0 = closed, opening to about 0.7-0.85 of the drawer's depth."""
from __future__ import annotations

import numpy as np

from artpose.shapes.primitives import box, cylinder, grip_bar, merge, open_box
from artpose.shapes.writer import JointSpec, ObjectSpec, PartSpec

LABELS = ("drawer_top", "drawer_middle", "drawer_bottom")


def build(rng: np.random.Generator) -> ObjectSpec:
    width, height, depth = rng.uniform(0.40, 0.80), rng.uniform(0.50, 1.00), rng.uniform(0.40, 0.60)
    wall, front_t, gap = rng.uniform(0.015, 0.025), rng.uniform(0.015, 0.025), 0.003
    x0, x1, y0, y1, z0, z1 = -depth / 2, depth / 2, -width / 2, width / 2, -height / 2, height / 2
    plinth = rng.uniform(0.0, 0.08)

    # cabinet: the carcass (open at +x) on an optional plinth, two shelves between three bays
    inner_lo, inner_hi = z0 + plinth + wall, z1 - wall
    weights = rng.uniform(0.8, 1.3, size=3)
    edges = inner_lo + np.concatenate([[0.0], np.cumsum(weights) / weights.sum()]) * (inner_hi - inner_lo)
    carcass = open_box([x0, y0, z0 + plinth], [x1, y1, z1], wall, "+x")
    shelves = merge(*[box([x0 + wall, y0 + wall, z - wall / 2], [x1, y1 - wall, z + wall / 2]) for z in edges[1:3]])
    visuals = [("cabinet-carcass", carcass), ("cabinet-shelves", shelves)]
    if plinth > 0.01:
        visuals.append(("plinth", box([x0, y0 + 0.01, z0], [x1 - 0.03, y1 - 0.01, z0 + plinth])))
    cabinet = PartSpec("cabinet", visuals)

    # drawers, top bay first: front panel flush with the cabinet, a box behind it, a handle
    box_depth = (x1 - x0) - wall - rng.uniform(0.02, 0.05) - front_t
    travel = rng.uniform(0.7, 0.85) * box_depth
    bar_handles = rng.random() < 0.6
    handle_half, reach = rng.uniform(0.15, 0.3) * width, rng.uniform(0.025, 0.04)
    drawers = []
    for label, (lo, hi) in zip(LABELS, [(edges[i], edges[i + 1]) for i in (2, 1, 0)]):
        lo, hi = lo + (wall / 2 if lo > edges[0] else 0.0), hi - (wall / 2 if hi < edges[3] else 0.0)
        panel = box([x1 - front_t, y0 + wall + gap, lo + gap], [x1, y1 - wall - gap, hi - gap])
        tray = open_box([x1 - front_t - box_depth, y0 + wall + 2 * gap, lo + gap],
                        [x1 - front_t, y1 - wall - 2 * gap, hi - rng.uniform(0.015, 0.03)], 0.01, "+z")
        zm = 0.5 * (lo + hi)
        if bar_handles:
            handle = grip_bar(x1, zm, handle_half, reach, 0.007, standoff=0.01, inset=0.85, sections=16)
        else:
            handle = cylinder([x1 + reach / 2, 0.0, zm], 0.015, reach, "x", sections=16)
        slide = JointSpec("prismatic", (x1, 0.0, zm), (1.0, 0.0, 0.0), 0.0, travel)
        drawers.append(PartSpec(label, [(f"{label}-front", panel), (f"{label}-box", tray),
                                        (f"{label}-handle", handle)], slide))
    dims = {"width": width, "height": height, "depth": depth, "wall": wall, "travel": travel}
    return ObjectSpec("drawer", cabinet, drawers, dims, {"zero_state": "drawers closed"})
