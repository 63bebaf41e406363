"""Joint states without GTSAM: the start of a solve (``q_init`` or the priors) and the parts no
observed point constrains; shared by both child solvers (the energy solver needs no gtsam)."""
from __future__ import annotations

import numpy as np

from artpose.geometry import wrap_angle
from artpose.kinematics.scan import prior_state
from artpose.kinematics.tree import KinematicTree
from artpose.model import ArticulatedObject

__all__ = ["initial_states", "unobserved_parts", "wrap_states"]


def unobserved_parts(model: ArticulatedObject, observed: list[np.ndarray], has_geometry: list[bool]) -> list[str]:
    """Frame links of the parts that no observed point constrains: a part with geometry but no
    points, or a geometry-less helper part whose whole subtree is unseen."""
    tree = KinematicTree(model)
    out = []
    for p, part in enumerate(model.parts):
        if len(observed[p]):
            continue
        if has_geometry[p] or not any(len(observed[s]) for s in tree.subtree(p)):
            out.append(part.frame_link)
    return out


def initial_states(model: ArticulatedObject, q_init: np.ndarray | None) -> np.ndarray:
    """q_init (clipped to the limits, continuous joints wrapped to [-pi, pi)) or every joint's prior state."""
    if q_init is not None:
        return wrap_states(model, np.asarray(model.configuration(q_init), dtype=float).copy())
    return np.array([prior_state(j) for j in model.movable_joints], dtype=float)


def wrap_states(model: ArticulatedObject, q: np.ndarray) -> np.ndarray:
    """``q`` with bounded joints clipped to their limits and continuous ones wrapped to [-pi, pi)."""
    out = q.copy()
    for j, joint in enumerate(model.movable_joints):
        if joint.bounded:
            out[j] = float(joint.clip(out[j]))
        elif joint.is_circular:
            out[j] = wrap_angle(out[j])
    return out
