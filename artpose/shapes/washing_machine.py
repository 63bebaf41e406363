"""Washing machine (front loader): a closed cabinet whose front plate has a round porthole in
front of a drum, a control panel along the top, and a round door (rim, glass, grip) on a vertical
hinge at its left edge (seen from the front); 0 = closed, opening outwards to about 90-110 degrees."""
from __future__ import annotations

import numpy as np

from artpose.shapes.primitives import box, cylinder, merge, plate_with_hole, ring
from artpose.shapes.writer import JointSpec, ObjectSpec, PartSpec


def build(rng: np.random.Generator) -> ObjectSpec:
    width, height, depth = rng.uniform(0.56, 0.65), rng.uniform(0.80, 0.90), rng.uniform(0.50, 0.65)
    wall, panel = rng.uniform(0.012, 0.02), rng.uniform(0.10, 0.15)
    x0, x1, y0, y1, z0, z1 = -depth / 2, depth / 2 - 0.06, -width / 2, width / 2, -height / 2, height / 2
    radius = rng.uniform(0.13, 0.18)
    rim_w, door_t = rng.uniform(0.025, 0.045), rng.uniform(0.04, 0.06)
    door_r = radius + rim_w
    zc = min(z0 + rng.uniform(0.42, 0.5) * height, z1 - panel - door_r - 0.01)
    yc = rng.uniform(-0.02, 0.02)

    # body: five closed walls, the holed front plate, a drum behind the hole, the control panel
    walls = merge(box([x0, y0, z0], [x1 - wall, y0 + wall, z1]), box([x0, y1 - wall, z0], [x1 - wall, y1, z1]),
                  box([x0, y0, z1 - wall], [x1 - wall, y1, z1]), box([x0, y0, z0], [x1 - wall, y1, z0 + wall]),
                  box([x0, y0, z0], [x0 + wall, y1, z1]))
    front = plate_with_hole([x1 - wall / 2, 0.0, 0.0], width, height, wall, radius, (yc, zc), sections=48)
    drum_len = rng.uniform(0.5, 0.7) * (x1 - x0)
    drum = merge(ring([x1 - wall - drum_len / 2, yc, zc], radius, radius + 0.01, drum_len, "x", sections=32),
                 cylinder([x1 - wall - drum_len, yc, zc], radius + 0.01, 0.01, "x", sections=32))
    controls = merge(box([x1, y0 + 0.01, z1 - panel], [x1 + 0.015, y1 - 0.01, z1 - 0.01]),
                     cylinder([x1 + 0.03, y1 - rng.uniform(0.1, 0.16), z1 - panel / 2], rng.uniform(0.025, 0.035),
                              0.03, "x"),
                     box([x1 + 0.015, y0 + 0.05, z1 - panel * 0.7], [x1 + 0.02, y0 + 0.2, z1 - panel * 0.3]))
    body = PartSpec("washer_body", [("body-walls", walls), ("body-front", front), ("drum", drum),
                                    ("control-panel", controls)])

    # door: a thick rim around a glass bowl, a grip on the side away from the hinge
    xd = x1 + door_t / 2
    rim = ring([xd, yc, zc], radius * 0.8, door_r, door_t, "x", sections=48)
    glass = cylinder([xd - 0.005, yc, zc], radius * 0.82, door_t * 0.8, "x", sections=48)
    grip = box([x1 + door_t * 0.3, yc + door_r - 0.01, zc - 0.05], [x1 + door_t * 1.2, yc + door_r + 0.015, zc + 0.05])
    upper = np.radians(rng.uniform(90.0, 110.0))
    hinge = JointSpec("revolute", (x1 + door_t, yc - door_r, zc), (0.0, 0.0, -1.0), 0.0, upper)
    door = PartSpec("door", [("door-rim", rim), ("door-glass", glass), ("door-handle", grip)], hinge)
    dims = {"width": width, "height": height, "depth": x1 + door_t * 1.2 - x0, "door_radius": door_r, "wall": wall}
    return ObjectSpec("washing_machine", body, [door], dims, {"zero_state": "door closed"})
