"""Child parts through kinematics: given the root pose, find every joint state.

Two solvers sit behind one :class:`ChildSolver` interface so they can be compared:

- :class:`~artpose.kinematics.gtsam_solver.GtsamJointSolver`: one GTSAM factor graph over the root
  pose and every joint state, each part's points a stacked residual through forward kinematics,
  correspondences re-associated between Levenberg-Marquardt solves; refines the root too.
- :class:`~artpose.kinematics.energy.EnergySolver`: the paper's Eq. 3, root fixed, each child's
  joint state minimising its two-sided chamfer energy after a coarse scan of its range.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from artpose.model import ArticulatedObject
from artpose.observation import Observation

__all__ = ["KinematicSolution", "ChildSolver", "GtsamJointSolver", "EnergySolver"]


@dataclass
class KinematicSolution:
    """Root pose and joint states of one observation.

    camera_T_root: 4x4 pose of the URDF root link in the camera frame (metres).
    q: (J,) joint states in ``model.joint_names`` order (radians or metres).
    unobserved_parts: frame links of parts with geometry but no observed points (and of geometry-less
        parts whose whole subtree is unseen). Such a part's state comes from what its subtree shows
        (a hidden door moves a seen knob), the free-space check (GTSAM), or else the prior.
    cost: the solver's final cost in metres, lower is better, comparable only within one solver:
        GTSAM's mean distance of the observed points to the model, the energy solver's mean over
        the children of their two-sided chamfer energy (Eq. 3).
    extras: solver details (iterations, candidate costs, ...).
    """

    camera_T_root: np.ndarray
    q: np.ndarray
    unobserved_parts: list[str] = field(default_factory=list)
    cost: float = float("nan")
    extras: dict[str, Any] = field(default_factory=dict)

    def __repr__(self) -> str:
        return (f"KinematicSolution(q={np.round(self.q, 4).tolist()}, cost={self.cost:.5f}, "
                f"unobserved={self.unobserved_parts})")


@runtime_checkable
class ChildSolver(Protocol):
    """Anything with ``solve(model, observation, camera_T_root_init, q_init=None) -> KinematicSolution``."""

    name: str

    def solve(self, model: ArticulatedObject, observation: Observation, camera_T_root_init: np.ndarray,
              q_init: np.ndarray | None = None) -> KinematicSolution: ...


def __getattr__(name: str):
    # solvers load lazily: gtsam is imported only when the joint solver is used
    if name == "GtsamJointSolver":
        from artpose.kinematics.gtsam_solver import GtsamJointSolver

        return GtsamJointSolver
    if name == "EnergySolver":
        from artpose.kinematics.energy import EnergySolver

        return EnergySolver
    raise AttributeError(f"module 'artpose.kinematics' has no attribute {name!r}")
