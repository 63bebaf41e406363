"""Scissors: two blades stacked about one pivot screw (vertical axis), each with an arm and a
finger loop. The lower blade is the body; 0 = closed (blades aligned), opening to 45-65 degrees."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from artpose.model import Mesh
from artpose.shapes.primitives import bar, cylinder, merge, prism, ring
from artpose.shapes.writer import JointSpec, ObjectSpec, PartSpec


def _blade(p: SimpleNamespace, side: float, z0: float, z1: float) -> tuple[Mesh, Mesh]:
    """One blade pointing along +x and its handle (arm + finger loop) at -x on the ``side`` of y."""
    outline = np.array([[-0.012, 0.6 * p.blade_w], [-0.012, -0.4 * p.blade_w],
                        [p.blade_len - 0.004, -0.05 * p.blade_w], [p.blade_len, 0.05 * p.blade_w]])
    if side < 0:  # mirror in y, reversed to stay counter-clockwise
        outline = (outline * [1.0, -1.0])[::-1]
    blade = prism(outline, z0, z1)
    loop_z = side * p.loop_h / 2
    loop_centre = np.array([-p.arm_len - p.loop_r, side * p.loop_y, loop_z])
    arm_end = loop_centre + [p.loop_r - p.loop_wall / 2, -side * 0.3 * p.loop_r, 0.5 * (z0 + z1) - loop_z]
    arm = bar([-0.008, 0.0, 0.5 * (z0 + z1)], arm_end, 0.5 * p.blade_w, z1 - z0)
    loop = ring(loop_centre, p.loop_r - p.loop_wall, p.loop_r, p.loop_h, "z", sections=24, squash=p.loop_stretch)
    return blade, merge(arm, loop)


def build(rng: np.random.Generator) -> ObjectSpec:
    p = SimpleNamespace(blade_len=rng.uniform(0.07, 0.10), blade_w=rng.uniform(0.012, 0.018),
                        thick=rng.uniform(0.0015, 0.0025), arm_len=rng.uniform(0.035, 0.055),
                        loop_r=rng.uniform(0.013, 0.019), loop_wall=rng.uniform(0.003, 0.005),
                        loop_h=rng.uniform(0.004, 0.007), loop_stretch=rng.uniform(1.0, 1.3))
    p.loop_y = p.loop_r * rng.uniform(1.05, 1.4)

    lower_blade, lower_handle = _blade(p, -1.0, -p.thick, 0.0)
    screw = cylinder([0.0, 0.0, 0.0], rng.uniform(0.003, 0.004), 2 * p.thick + 0.002, "z", sections=16)
    body = PartSpec("blade_lower", [("blade-lower", lower_blade), ("handle-lower", lower_handle), ("pivot", screw)])
    upper_blade, upper_handle = _blade(p, 1.0, 0.0, p.thick)
    opening = np.radians(rng.uniform(45.0, 65.0))
    pivot = JointSpec("revolute", (0.0, 0.0, 0.0), (0.0, 0.0, -1.0), 0.0, opening)
    upper = PartSpec("blade_upper", [("blade-upper", upper_blade), ("handle-upper", upper_handle)], pivot)
    dims = {"length": p.blade_len + p.arm_len + p.loop_r * (1.0 + p.loop_stretch), "blade_length": p.blade_len,
            "thickness": p.thick}
    return ObjectSpec("scissors", body, [upper], dims, {"zero_state": "closed"})
