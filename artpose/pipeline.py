"""From a model and an observation to per-part poses: ``estimate(...)`` and the Estimate result.

A method (see :mod:`artpose.registry`) is any object with
``estimate(model, observation) -> Estimate``; the usual one is an Estimator made of a root
:class:`~artpose.registration.Registrar` and a child solver (:mod:`artpose.kinematics`).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from artpose.model import ArticulatedObject
from artpose.observation import Observation, atomic_write_text, load_observation

__all__ = ["Estimate", "Method", "estimate"]


@dataclass
class Estimate:
    """Per-link poses and joint states of one observation.

    camera_T_link: 4x4 pose of every URDF link frame in the camera frame (metres).
    joints: state of every movable joint (radians for revolute/continuous, metres for prismatic).
    time_s: seconds spent estimating (model loading and imports excluded).
    unobserved_parts: frame links of parts that had no observed points (their state comes from priors).
    """

    method: str
    camera_T_link: dict[str, np.ndarray]
    joints: dict[str, float]
    time_s: float = 0.0
    unobserved_parts: list[str] = field(default_factory=list)
    extras: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The estimate contract's OUT.json (plus ``unobserved_parts``)."""
        return {
            "method": self.method,
            "camera_T_link": {k: np.asarray(v, dtype=float).tolist() for k, v in self.camera_T_link.items()},
            "joints": {k: float(v) for k, v in self.joints.items()},
            "time_s": float(self.time_s),
            "unobserved_parts": list(self.unobserved_parts),
        }

    @staticmethod
    def from_json(data: dict[str, Any]) -> "Estimate":
        return Estimate(
            data["method"],
            {k: np.asarray(v, dtype=float) for k, v in data["camera_T_link"].items()},
            {k: float(v) for k, v in data["joints"].items()},
            float(data.get("time_s", 0.0)),
            list(data.get("unobserved_parts", [])),
        )

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, json.dumps(self.to_json(), indent=1))

    def __repr__(self) -> str:
        return f"Estimate({self.method!r}, links={len(self.camera_T_link)}, joints={self.joints}, time_s={self.time_s:.4f})"


class Method(Protocol):
    name: str

    def estimate(self, model: ArticulatedObject, observation: Observation) -> Estimate: ...


def _as_model(model: ArticulatedObject | str | Path) -> ArticulatedObject:
    if isinstance(model, ArticulatedObject):
        return model
    from artpose.urdf import load_model

    return load_model(model)


def _as_observation(observation: Observation | str | Path) -> Observation:
    if isinstance(observation, Observation):
        return observation
    return load_observation(observation)


def estimate(model: ArticulatedObject | str | Path, observation: Observation | str | Path,
             method: str | Method = "icp+gtsam", **options: Any) -> Estimate:
    """Estimate every link's camera_T_link and every joint state of ``model`` seen in ``observation``.

    ``method`` is a registered name (``artpose methods`` lists them) or a method object. Without
    ``observation.init_root_pose`` the method must work in global mode or raise ArtposeError.
    """
    from artpose.registry import get_method

    model = _as_model(model)
    observation = _as_observation(observation)
    observation.check_against(model.link_names)
    runner = get_method(method, **options) if isinstance(method, str) else method
    start = time.perf_counter()
    result = runner.estimate(model, observation)
    result.time_s = time.perf_counter() - start
    if isinstance(method, str):
        result.method = method
    return result
