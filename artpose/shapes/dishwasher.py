"""Dishwasher: a tall hollow body open at the front with two rack baskets inside and a recessed
toe kick, and a full-height door hinged at its bottom edge (axis along y) carrying a control strip
and a handle; 0 = closed, opening outwards and down to about 90 degrees."""
from __future__ import annotations

import numpy as np

from artpose.shapes.primitives import box, cylinder, grip_bar, merge, open_box
from artpose.shapes.writer import JointSpec, ObjectSpec, PartSpec


def build(rng: np.random.Generator) -> ObjectSpec:
    width, height, depth = rng.uniform(0.55, 0.62), rng.uniform(0.80, 0.88), rng.uniform(0.55, 0.65)
    wall, toe, door_t = rng.uniform(0.012, 0.025), rng.uniform(0.06, 0.11), rng.uniform(0.04, 0.07)
    x0, x1, y0, y1, z0, z1 = -depth / 2, depth / 2 - door_t, -width / 2, width / 2, -height / 2, height / 2
    tub_lo = z0 + toe

    # body: the tub (open at +x), two wire-basket racks, the toe kick set back under the door
    tub = open_box([x0, y0, tub_lo], [x1, y1, z1], wall, "+x")
    racks = []
    for level in (rng.uniform(0.08, 0.15), rng.uniform(0.5, 0.58)):
        rack_z = tub_lo + level * (z1 - tub_lo)
        rack_h = rng.uniform(0.08, 0.14)
        racks.append(open_box([x0 + wall + 0.02, y0 + wall + 0.01, rack_z],
                              [x1 - 0.02, y1 - wall - 0.01, rack_z + rack_h], 0.004, "+z"))
    kick = box([x0, y0 + 0.01, z0], [x1 - rng.uniform(0.03, 0.06), y1 - 0.01, tub_lo])
    body = PartSpec("dishwasher_body", [("body-tub", tub), ("body-racks", merge(*racks)), ("toe-kick", kick)])

    # door: panel over the whole front, a control strip along its top, a bar or pocket handle
    strip_h = rng.uniform(0.06, 0.1)
    panel = box([x1, y0, tub_lo], [x1 + door_t, y1, z1 - strip_h])
    strip = box([x1, y0, z1 - strip_h], [x1 + door_t + rng.uniform(0.0, 0.01), y1, z1])
    buttons = merge(*[cylinder([x1 + door_t + 0.012, y, z1 - strip_h / 2], 0.008, 0.008, "x", sections=12)
                      for y in np.linspace(y1 - 0.2, y1 - 0.05, int(rng.integers(2, 5)))])
    grip_z, grip_half = z1 - strip_h - rng.uniform(0.03, 0.06), rng.uniform(0.2, 0.35) * width
    if rng.random() < 0.5:
        reach = rng.uniform(0.025, 0.04)
        grip = grip_bar(x1 + door_t, grip_z, grip_half, reach, rng.uniform(0.008, 0.012))
    else:
        grip = box([x1 + door_t, -grip_half, grip_z - 0.025], [x1 + door_t + 0.012, grip_half, grip_z])
    upper = np.radians(rng.uniform(80.0, 90.0))
    hinge = JointSpec("revolute", (x1 + door_t, 0.0, tub_lo), (0.0, 1.0, 0.0), 0.0, upper)
    door = PartSpec("door", [("door-panel", panel), ("door-controls", merge(strip, buttons)), ("door-handle", grip)],
                    hinge)
    dims = {"width": width, "height": height, "depth": depth, "wall": wall, "door_thickness": door_t}
    return ObjectSpec("dishwasher", body, [door], dims, {"zero_state": "door closed"})
