"""Where an estimate spends its time: thread CPU seconds per stage of the refine chain.

:class:`StageTimer` wraps a fixed table of functions (:data:`STAGES`: the root registration, the
nearest-neighbour passes of the association, the factor evaluations, the LM solves, the half-turn
root candidates, the joint scans, the policy's network steps, ...) while it is active and charges
each call's thread CPU time (``time.thread_time``) to its stage, *exclusive* of the stages called
inside it, so the stages add up to the time spent inside them; what no stage covers is "other"
(Python glue, pose bookkeeping, the estimate's own set-up). Stages are looked up by import path, so
a table entry whose module is not loaded (a method that does not use it) is skipped.
"""
from __future__ import annotations

import functools
import importlib
import time
from collections import defaultdict
from typing import Any

__all__ = ["STAGES", "StageTimer"]

STAGES: tuple[tuple[str, str, str], ...] = (
    # (module, attribute path inside it, stage)
    ("artpose.pipeline", "Estimator._root_pose", "root registration"),
    ("baselines.icp", "_Fixed.nearest", "root: ICP nearest neighbours"),
    ("policies.inference", "GreedyStep.encode", "root: policy encoder"),
    ("policies.inference", "GreedyStep.heads", "root: policy heads"),
    ("policies.rollout", "residual_inputs", "root: policy residual inputs"),
    ("policies.registrar", "make_context", "root: policy context"),
    ("policies.registrar", "polish_pose", "root: polish"),
    ("artpose.kinematics.gtsam_solver", "root_candidates", "joint solve: half-turn candidates"),
    ("artpose.kinematics.gtsam_solver", "GtsamJointSolver._scan_all", "joint solve: joint scans"),
    ("artpose.kinematics.gtsam_solver", "whole_object_cost", "joint solve: whole-object costs"),
    ("artpose.kinematics.gtsam_solver", "associate_all", "joint solve: association"),
    ("artpose.kinematics.gtsam_solver", "GtsamJointSolver._graph", "joint solve: graph building"),
    ("artpose.kinematics.gtsam_solver", "parts_error", "joint solve: factor evaluation"),
    ("artpose.kinematics.gtsam_solver", "GtsamJointSolver._lm", "joint solve: LM (GTSAM)"),
    ("artpose.kinematics.gtsam_solver", "GtsamJointSolver.solve", "joint solve: other"),
)
"""The timed functions. ``parts_error`` is looked up where the factor graph binds it, so its time
counts the residuals and jacobians GTSAM asks for; "LM (GTSAM)" is what the solves spend outside
them (linear algebra, the C++ <-> Python crossings)."""


class StageTimer:
    """Thread CPU seconds per stage while active (``with StageTimer() as timer:``); ``seconds``
    maps each stage to its exclusive time, ``calls`` to its call count. Not reentrant across
    threads: it times the thread that runs the estimate."""

    def __init__(self, stages: tuple[tuple[str, str, str], ...] = STAGES):
        self.stages = stages
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._stack: list[float] = []  # time spent in nested stages, per open call
        self._patched: list[tuple[Any, str, Any]] = []

    def _wrap(self, function, stage: str):
        @functools.wraps(function)
        def timed(*args, **kwargs):
            self._stack.append(0.0)
            start = time.thread_time()
            try:
                return function(*args, **kwargs)
            finally:
                spent = time.thread_time() - start
                inner = self._stack.pop()
                self.seconds[stage] += spent - inner
                self.calls[stage] += 1
                if self._stack:
                    self._stack[-1] += spent
        return timed

    def __enter__(self) -> "StageTimer":
        for module_name, path, stage in self.stages:
            try:
                owner = importlib.import_module(module_name)
            except ImportError:
                continue
            *parents, name = path.split(".")
            for parent in parents:
                owner = getattr(owner, parent, None)
            if owner is None or not hasattr(owner, name):
                continue
            original = owner.__dict__[name] if name in getattr(owner, "__dict__", {}) else getattr(owner, name)
            self._patched.append((owner, name, original))
            setattr(owner, name, self._wrap(original, stage))
        return self

    def __exit__(self, *exc) -> None:
        for owner, name, original in reversed(self._patched):
            setattr(owner, name, original)
        self._patched.clear()

    def reset(self) -> None:
        self.seconds.clear()
        self.calls.clear()
