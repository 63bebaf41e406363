"""Registers the classical methods by name (entry point ``artpose.methods`` -> :func:`register`).

Every root registrar comes in three rows: ``<root>`` (= ``<root>+gtsam``), ``<root>+gtsam`` (the
joint GTSAM solve of root and joints) and ``<root>+energy`` (the paper's per-child energy, Eq. 3,
root fixed). Registrar classes are imported inside the factories, so a missing one does not break
the others and ``artpose methods`` stays fast.
"""
from __future__ import annotations

import dataclasses
import logging
from functools import partial
from typing import Any

__all__ = ["register", "make_estimator", "ROOTS", "SOLVERS"]

log = logging.getLogger(__name__)


def _icp(**options: Any):
    from baselines.icp import Open3DICP

    return Open3DICP(variant="point-to-plane", **options)


def _icp_p2p(**options: Any):
    from baselines.icp import Open3DICP

    return Open3DICP(variant="point-to-point", **options)


def _kiss(**options: Any):
    from baselines.kiss import KissICPRegistrar

    return KissICPRegistrar(**options)


def _greedy(**options: Any):
    from baselines.greedy import GreedyAgent

    return GreedyAgent(**options)


def _fpfh_icp(**options: Any):
    from artpose.registration import GlobalThenLocal
    from baselines.fpfh import FPFHRansac
    from baselines.icp import Open3DICP

    return GlobalThenLocal(FPFHRansac(**options), Open3DICP(variant="point-to-plane"))


# name -> (registrar factory, global mode, family, description)
ROOTS: dict[str, tuple[Any, bool, str, str]] = {
    "icp": (_icp, False, "icp", "Open3D point-to-plane ICP from the init"),
    "icp-p2p": (_icp_p2p, False, "icp", "Open3D point-to-point ICP from the init"),
    "kiss-icp": (_kiss, False, "icp", "KISS-ICP registration (adaptive threshold, robust kernel) from the init"),
    "greedy": (_greedy, False, "greedy", "greedy chamfer descent over the MDP's 12 moves from the init"),
    "fpfh-ransac+icp": (_fpfh_icp, True, "global", "FPFH features + RANSAC global pose, refined by ICP"),
}

_SEEDED_ROOTS = ("fpfh-ransac+icp",)
"""roots whose registrar takes a ``seed`` (RANSAC's); the option seeds it and the child solver."""

SOLVERS = {
    "gtsam": "GTSAM joint solve of root pose and joint states",
    "energy": "per-child two-sided chamfer energy, root fixed (paper Eq. 3)",
}


def _solver(kind: str, **options: Any):
    from artpose.kinematics import EnergySolver, GtsamJointSolver

    cls = GtsamJointSolver if kind == "gtsam" else EnergySolver
    return cls(**options)


def make_estimator(root: str, solver: str = "gtsam", name: str | None = None, **options: Any):
    """An Estimator of the ``root`` registrar and the ``solver`` child solver. Options named like a
    field of the child solver's dataclass go to it, ``root_points`` / ``min_root_points`` / ``max_root_target`` to the
    Estimator, the rest to the registrar."""
    from artpose.kinematics import EnergySolver, GtsamJointSolver
    from artpose.pipeline import Estimator

    cls = GtsamJointSolver if solver == "gtsam" else EnergySolver
    solver_fields = {f.name for f in dataclasses.fields(cls)} - {"name"}
    solver_options = {k: options.pop(k) for k in list(options) if k in solver_fields}
    if root in _SEEDED_ROOTS and "seed" in solver_options:  # seed seeds the registrar as well as the solver
        options["seed"] = solver_options["seed"]
    estimator_options = {k: options.pop(k) for k in ("root_points", "min_root_points", "max_root_target")
                         if k in options}
    registrar = ROOTS[root][0](**options)
    return Estimator(registrar, cls(**solver_options), name or f"{root}+{solver}", **estimator_options)


def register() -> None:
    """Add the icp / icp-p2p / kiss-icp / greedy / fpfh-ransac+icp rows, each with gtsam and energy."""
    from artpose.registry import register_method

    for root, (_, global_mode, family, description) in ROOTS.items():
        for solver, solver_text in SOLVERS.items():
            register_method(f"{root}+{solver}", partial(make_estimator, root, solver),
                            f"{description}; children: {solver_text}", global_mode=global_mode, family=family)
        register_method(root, partial(make_estimator, root, "gtsam", root),
                        f"{description}; children: {SOLVERS['gtsam']} (= {root}+gtsam)",
                        global_mode=global_mode, family=family)
    try:  # the dense / keypoint rows live beside these; optional
        from baselines.dense import register_dense_keypoint
    except ImportError as exc:
        log.warning("dense and keypoint rows not available: %s", exc)
        return
    register_dense_keypoint()
