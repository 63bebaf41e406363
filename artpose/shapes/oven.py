"""Oven: a hollow body open at the front with a control strip and knobs above a door hinged at
its bottom edge (axis along y); 0 = closed, opening outwards and down to about 90 degrees."""
from __future__ import annotations

import numpy as np

from artpose.shapes.primitives import box, cylinder, grip_bar, merge, open_box
from artpose.shapes.writer import JointSpec, ObjectSpec, PartSpec


def build(rng: np.random.Generator) -> ObjectSpec:
    width, height, depth = rng.uniform(0.50, 0.76), rng.uniform(0.55, 0.90), rng.uniform(0.50, 0.65)
    wall, panel = rng.uniform(0.015, 0.03), rng.uniform(0.08, 0.14)
    plinth, door_t = rng.uniform(0.0, 0.06), rng.uniform(0.03, 0.05)
    x0, x1, y0, y1, z0, z1 = -depth / 2, depth / 2 - door_t, -width / 2, width / 2, -height / 2, height / 2
    cavity_lo, cavity_hi = z0 + plinth, z1 - panel

    # body: the cavity (open at +x, so the door is all that hides it), a shelf, the control strip
    shell = open_box([x0, y0, cavity_lo], [x1, y1, cavity_hi], wall, "+x")
    shelf_z = rng.uniform(0.35, 0.6) * (cavity_hi - cavity_lo) + cavity_lo
    shelf = box([x0 + wall, y0 + wall, shelf_z], [x1 - 0.03, y1 - wall, shelf_z + 0.008])
    strip = box([x0, y0, cavity_hi], [x1 + door_t * rng.uniform(0.3, 1.0), y1, z1])
    knob_count = int(rng.integers(2, 6))
    knob_r = rng.uniform(0.014, 0.024)
    knob_y = np.linspace(y0, y1, knob_count + 2)[1:-1]
    knobs = merge(*[cylinder([strip.vertices[:, 0].max() + 0.01, y, cavity_hi + panel / 2], knob_r, 0.02, "x")
                    for y in knob_y])
    visuals = [("body-shell", shell), ("body-shelf", shelf), ("control-panel", strip), ("knobs", knobs)]
    if plinth > 0.01:
        visuals.append(("plinth", box([x0, y0, z0], [x1 - 0.02, y1, cavity_lo])))
    body = PartSpec("oven_body", visuals)

    # door: panel over the opening, handle bar on standoffs (or a flat grip) near its top
    door = box([x1, y0, cavity_lo], [x1 + door_t, y1, cavity_hi])
    grip_z = cavity_hi - rng.uniform(0.03, 0.06)
    grip_half = rng.uniform(0.3, 0.42) * width
    if rng.random() < 0.6:
        radius, reach = rng.uniform(0.008, 0.014), rng.uniform(0.03, 0.05)
        grip = grip_bar(x1 + door_t, grip_z, grip_half, reach, radius)
    else:
        grip = box([x1 + door_t, -grip_half, grip_z - 0.02], [x1 + door_t + 0.015, grip_half, grip_z + 0.005])
    upper = np.radians(rng.uniform(80.0, 90.0))
    hinge = JointSpec("revolute", (x1 + door_t, 0.0, cavity_lo), (0.0, 1.0, 0.0), 0.0, upper)
    door_part = PartSpec("door", [("door-panel", door), ("door-handle", grip)], hinge)
    dims = {"width": width, "height": height, "depth": depth, "wall": wall, "door_thickness": door_t}
    return ObjectSpec("oven", body, [door_part], dims, {"zero_state": "door closed"})
