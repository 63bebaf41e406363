"""Eyeglasses: a front frame (two elliptical rims with lenses, a bridge, two end pieces) and two
temples on vertical hinges at the end pieces, each bent down behind the ear. 0 = temples open
(worn); positive states fold them inwards, a few degrees negative open them wider."""
from __future__ import annotations

import numpy as np

from artpose.shapes.primitives import bar, box, cylinder, merge, ring
from artpose.shapes.writer import JointSpec, ObjectSpec, PartSpec


def build(rng: np.random.Generator) -> ObjectSpec:
    lens_w, squash = rng.uniform(0.048, 0.056), rng.uniform(0.6, 0.85)
    rim, rim_d, bridge = rng.uniform(0.002, 0.0035), rng.uniform(0.003, 0.005), rng.uniform(0.016, 0.022)
    end_w, end_len = rng.uniform(0.005, 0.009), rng.uniform(0.008, 0.014)
    temple_len, temple_h, temple_w = rng.uniform(0.12, 0.15), rng.uniform(0.003, 0.006), rng.uniform(0.0015, 0.003)
    bend_len, bend = rng.uniform(0.025, 0.04), np.radians(rng.uniform(20.0, 40.0))
    lens_h = lens_w * squash
    centres = [np.array([0.0, s * (bridge / 2 + lens_w / 2), 0.0]) for s in (1, -1)]
    outer = bridge / 2 + lens_w + end_w  # |y| of the hinges
    hinge_z, hinge_x = 0.25 * lens_h, -end_len

    # frame: rims and lenses, the bridge between the inner rims, end pieces reaching back to the hinges
    rims = merge(*[ring(c, lens_w / 2 - rim, lens_w / 2, rim_d, "x", sections=32, squash=squash) for c in centres])
    lenses = merge(*[cylinder(c, lens_w / 2 - rim + 0.0005, 0.0015, "x", sections=32, squash=squash) for c in centres])
    bridge_z = 0.15 * lens_h
    bridge_mesh = box([-rim_d / 2, -bridge / 2 - rim, bridge_z], [rim_d / 2, bridge / 2 + rim, bridge_z + 0.003])
    ends = merge(*[box([hinge_x, min(s * (outer - end_w - rim), s * outer), hinge_z - temple_h / 2 - 0.001],
                       [rim_d / 2, max(s * (outer - end_w - rim), s * outer), hinge_z + temple_h / 2 + 0.001])
                   for s in (1, -1)])
    frame = PartSpec("frame", [("frame-rims", rims), ("lenses", lenses), ("bridge", merge(bridge_mesh, ends))])

    # temples: a straight arm back from the hinge, then the ear bend angled down
    fold_lo, fold_hi = -np.radians(rng.uniform(5.0, 12.0)), np.radians(rng.uniform(80.0, 95.0))
    temples = []
    for label, s in (("temple_left", 1.0), ("temple_right", -1.0)):
        y = s * (outer - temple_w / 2)
        start, knee = np.array([hinge_x, y, hinge_z]), np.array([hinge_x - temple_len, y, hinge_z])
        tip = knee + bend_len * np.array([-np.cos(bend), 0.0, -np.sin(bend)])
        arm = bar(start, knee + [-temple_h / 2, 0, 0], temple_h, temple_w, side=(0, 0, 1))
        ear = bar(knee + [temple_h / 2, 0, 0], tip, temple_h, temple_w, side=(np.sin(bend), 0, -np.cos(bend)))
        hinge = JointSpec("revolute", (hinge_x, s * outer, hinge_z), (0.0, 0.0, s), fold_lo, fold_hi)
        temples.append(PartSpec(label, [(f"{label}-arm", arm), (f"{label}-tip", ear)], hinge))
    dims = {"width": 2 * outer, "lens_width": lens_w, "lens_height": lens_h, "temple_length": temple_len}
    return ObjectSpec("eyeglasses", frame, temples, dims, {"zero_state": "temples open (worn)"})
