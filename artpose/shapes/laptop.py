"""Laptop: a keyboard base and a screen lid on a hinge along the base's back edge (axis along y).
The joint state is the opening angle: 0 = closed (lid lying on the base, as modelled); the range
starts a little open (a closed laptop hides its display and keyboard) and ends leaning back."""
from __future__ import annotations

import numpy as np

from artpose.shapes.primitives import box, cylinder, merge
from artpose.shapes.writer import JointSpec, ObjectSpec, PartSpec


def build(rng: np.random.Generator) -> ObjectSpec:
    width = rng.uniform(0.30, 0.38)
    depth = width * rng.uniform(0.64, 0.72)
    base_t, lid_t, gap = rng.uniform(0.012, 0.022), rng.uniform(0.005, 0.009), 0.003
    total = base_t + gap + lid_t
    x0, x1, y0, y1, z0 = -depth / 2, depth / 2, -width / 2, width / 2, -total / 2
    top = z0 + base_t

    # base: the shell, a keyboard deck and a touchpad set into its top, four feet, two hinge barrels
    shell = box([x0, y0, z0 + 0.002], [x1, y1, top])
    margin = rng.uniform(0.015, 0.03)
    deck_x = x0 + margin + rng.uniform(0.35, 0.45) * depth
    keyboard = box([x0 + margin, y0 + margin, top], [deck_x, y1 - margin, top + 0.001])
    pad_w, pad_d = width * rng.uniform(0.3, 0.4), (x1 - deck_x) * rng.uniform(0.5, 0.7)
    pad_x = 0.5 * (deck_x + x1)
    touchpad = box([pad_x - pad_d / 2, -pad_w / 2, top], [pad_x + pad_d / 2, pad_w / 2, top + 0.0008])
    feet = merge(*[box([x - 0.01, y - 0.01, z0], [x + 0.01, y + 0.01, z0 + 0.002])
                   for x in (x0 + 0.02, x1 - 0.02) for y in (y0 + 0.03, y1 - 0.03)])
    barrel_r, barrel_len = 0.4 * base_t, rng.uniform(0.05, 0.09)
    barrels = merge(*[cylinder([x0 + barrel_r, s * (y1 - 0.03 - barrel_len / 2), top - barrel_r + gap / 2], barrel_r,
                               barrel_len, "y", sections=16) for s in (-1, 1)])
    base = PartSpec("keyboard_base", [("base-shell", shell), ("keyboard", merge(keyboard, touchpad)), ("feet", feet),
                                      ("hinges", barrels)])

    # screen: the lid, and a display panel inset by the bezel on its inner (lower, when closed) face
    lid = box([x0, y0, top + gap], [x1, y1, top + gap + lid_t])
    bezel = rng.uniform(0.006, 0.015)
    display = box([x0 + bezel * 1.6, y0 + bezel, top + gap - 0.0008], [x1 - bezel, y1 - bezel, top + gap])
    lower, upper = np.radians(rng.uniform(12.0, 20.0)), np.radians(rng.uniform(120.0, 135.0))
    hinge = JointSpec("revolute", (x0, 0.0, top + gap / 2), (0.0, -1.0, 0.0), lower, upper)
    screen = PartSpec("screen", [("screen-lid", lid), ("display", display)], hinge)
    dims = {"width": width, "depth": depth, "base_thickness": base_t, "lid_thickness": lid_t}
    return ObjectSpec("laptop", base, [screen], dims, {"zero_state": "closed; the range starts slightly open"})
