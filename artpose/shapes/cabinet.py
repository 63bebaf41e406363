"""Cabinet: a box-shaped carcass open at the front, its front a grid of bays, each bay holding a
drawer (an open-top box with a front panel and a handle, sliding out along +x, prismatic) or a
door (a panel with a knob, hinged on a vertical edge, revolute, opening outwards); bays left over
are closed by fixed panels. A real-sized many-part object (0.6-1.6 m wide): ``build(rng, parts)``
makes one of ``parts`` rigid parts (the carcass and ``parts - 1`` fronts), 0 = every front
closed. Not one of the built-in benchmark's categories; the speed measurements use it."""
from __future__ import annotations

import math

import numpy as np

from artpose.errors import ConfigError
from artpose.model import Mesh
from artpose.shapes.primitives import box, cylinder, grip_bar, merge, open_box
from artpose.shapes.writer import JointSpec, ObjectSpec, PartSpec

DEFAULT_PARTS = 10
MAX_PARTS = 32


def _drawer(label: str, x1: float, y_lo: float, y_hi: float, z_lo: float, z_hi: float, depth: float,
            front_t: float, rng: np.random.Generator) -> PartSpec:
    panel = box([x1 - front_t, y_lo, z_lo], [x1, y_hi, z_hi])
    tray = open_box([x1 - front_t - depth, y_lo + 0.005, z_lo + 0.005], [x1 - front_t, y_hi - 0.005, z_hi - 0.01],
                    0.01, "+z")
    zm, ym = 0.5 * (z_lo + z_hi), 0.5 * (y_lo + y_hi)
    handle = grip_bar(x1, zm, 0.3 * (y_hi - y_lo), rng.uniform(0.025, 0.035), 0.006, standoff=0.01,
                      inset=0.85, sections=12)
    handle = Mesh(handle.vertices + [0.0, ym, 0.0], handle.faces)
    slide = JointSpec("prismatic", (x1, ym, zm), (1.0, 0.0, 0.0), 0.0, rng.uniform(0.6, 0.8) * depth)
    return PartSpec(label, [(f"{label}-front", panel), (f"{label}-box", tray), (f"{label}-handle", handle)], slide)


def _door(label: str, x1: float, y_lo: float, y_hi: float, z_lo: float, z_hi: float, front_t: float,
          rng: np.random.Generator) -> PartSpec:
    left = rng.random() < 0.5  # hinged on the bay's left (-y) or right (+y) edge
    panel = box([x1 - front_t, y_lo, z_lo], [x1, y_hi, z_hi])
    knob_y = y_hi - 0.15 * (y_hi - y_lo) if left else y_lo + 0.15 * (y_hi - y_lo)
    knob = cylinder([x1 + 0.015, knob_y, 0.5 * (z_lo + z_hi)], 0.012, 0.03, "x", sections=12)
    hinge_y = y_lo if left else y_hi
    # opening swings the free edge out along +x: about +z when hinged left, -z when hinged right
    axis = (0.0, 0.0, -1.0) if left else (0.0, 0.0, 1.0)
    hinge = JointSpec("revolute", (x1, hinge_y, 0.5 * (z_lo + z_hi)), axis, 0.0, rng.uniform(1.4, 1.9))
    return PartSpec(label, [(f"{label}-panel", panel), (f"{label}-knob", knob)], hinge)


def build(rng: np.random.Generator, parts: int = DEFAULT_PARTS) -> ObjectSpec:
    """One cabinet of ``parts`` rigid parts (2 to MAX_PARTS): the carcass and ``parts - 1`` fronts."""
    if isinstance(parts, bool) or not isinstance(parts, (int, np.integer)) or not 2 <= parts <= MAX_PARTS:
        raise ConfigError(f"parts: expected an integer in [2, {MAX_PARTS}], got {parts!r}")
    fronts = int(parts) - 1
    cols = max(1, math.ceil(math.sqrt(fronts / 1.5)))
    rows = math.ceil(fronts / cols)
    width = rng.uniform(0.35, 0.45) * cols + 0.2
    height = rng.uniform(0.25, 0.35) * rows + 0.2
    depth, wall, front_t, gap = rng.uniform(0.4, 0.6), rng.uniform(0.015, 0.025), rng.uniform(0.015, 0.025), 0.003
    x0, x1, y0, y1, z0, z1 = -depth / 2, depth / 2, -width / 2, width / 2, -height / 2, height / 2
    carcass = open_box([x0, y0, z0], [x1, y1, z1], wall, "+x")
    y_edges = np.linspace(y0 + wall, y1 - wall, cols + 1)
    z_edges = np.linspace(z1 - wall, z0 + wall, rows + 1)  # top row first
    visuals = [("cabinet-carcass", carcass)]
    children = []
    tray_depth = depth - wall - front_t - 0.03
    for bay in range(rows * cols):
        r, c = divmod(bay, cols)
        y_lo, y_hi = y_edges[c] + gap, y_edges[c + 1] - gap
        z_lo, z_hi = z_edges[r + 1] + gap, z_edges[r] - gap
        if bay >= fronts:  # a fixed blind panel closes the bay
            visuals.append((f"blind-{bay}", box([x1 - front_t, y_lo, z_lo], [x1, y_hi, z_hi])))
        elif rng.random() < 0.6:
            children.append(_drawer(f"drawer_{bay}", x1, y_lo, y_hi, z_lo, z_hi, tray_depth, front_t, rng))
        else:
            children.append(_door(f"door_{bay}", x1, y_lo, y_hi, z_lo, z_hi, front_t, rng))
    dims = {"width": width, "height": height, "depth": depth, "wall": wall, "rows": rows, "columns": cols}
    return ObjectSpec("cabinet", PartSpec("cabinet", visuals), children, dims, {"zero_state": "every front closed"})
