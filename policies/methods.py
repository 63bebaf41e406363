"""Registers the learned methods: ``reaper`` (= ``reaper+gtsam``), ``reaper+gtsam``, ``reaper+energy``,
``reaper-fast`` (:data:`FAST`: the policy over its four coarsest levels, a Gauss-Newton polish, the joint
solve without half-turned root candidates; docs/reaper.md, "reaper-fast").

Entry point ``artpose.methods`` -> :func:`register`. Factories import lazily, so listing methods
does not load torch. Options the :class:`~policies.registrar.ReaperRegistrar` takes (``checkpoint``, ``max_steps``, ``seed``,
``ensemble``, ``levels``, ``source_embedding``, ...; all but ``name``) go to it, ``root_points`` to the
Estimator; the rest to the child solver.
"""
from __future__ import annotations

import inspect
from functools import partial
from typing import Any

__all__ = ["register", "make_reaper", "FAST"]

ROOT_POINTS = 8192
"""root-part model samples the Estimator gives the policy (the other methods get 1024): the
residual branch's point-to-plane residuals need a dense source (docs/reaper.md, "Dense source")."""


FAST = {"levels": 4, "level_budget": 2, "source_embedding": "initial", "polish": 3, "flip_candidates": False}
"""``reaper-fast``'s options (any of them can be overridden, ``reaper-fast[polish=5]``): the registrar's
first four magnitude levels at two steps each, the source embedded once, at most three point-to-plane
Gauss-Newton iterations after the episode; the GTSAM joint solve started from the policy's root and
the observation's init only (a policy that refines an init within 30 degrees does not end half turned
round: on the built-in test and val splits the flips never won, and every estimate came out the same)."""


def make_reaper(solver: str = "gtsam", name: str | None = None, **options: Any):
    """An Estimator of the ReAPER root registrar and a child solver ('gtsam' or 'energy')."""
    from artpose.kinematics import EnergySolver, GtsamJointSolver
    from artpose.pipeline import Estimator
    from policies.registrar import ReaperRegistrar

    takes = set(inspect.signature(ReaperRegistrar).parameters) - {"name"}  # the Estimator's name is the method's
    registrar = ReaperRegistrar(**{k: options.pop(k) for k in sorted(takes & set(options))})
    root_points = options.pop("root_points", ROOT_POINTS)
    child = GtsamJointSolver(**options) if solver == "gtsam" else EnergySolver(**options)
    return Estimator(registrar, child, name or f"reaper+{solver}", root_points=root_points)


def register() -> None:
    from artpose.registry import register_method

    register_method("reaper", partial(make_reaper, "gtsam", "reaper"),
                    "ReAPER: learned PointNet++ policy in the 12-action MDP (root), GTSAM joint solve (children) "
                    "(= reaper+gtsam)",
                    family="learned")
    register_method("reaper+gtsam", partial(make_reaper, "gtsam"),
                    "ReAPER policy (root) + GTSAM factor graph over root pose and joint states", family="learned")
    register_method("reaper+energy", partial(make_reaper, "energy"),
                    "ReAPER policy (root) + the paper's per-child chamfer energy (Eq. 3)", family="learned")
    register_method("reaper-fast", partial(make_reaper, "gtsam", "reaper-fast", **FAST),
                    "ReAPER policy over its 4 coarsest levels + a Gauss-Newton polish (root), GTSAM joint solve "
                    "without half-turned root candidates (children)", family="learned")
