"""Global estimation by search: root-pose hypotheses from scratch, each verified with the whole
object, the best few handed as initial root poses to a refine method, the refined estimate the
whole object explains best kept.

1. hypotheses (:mod:`baselines.global_search`): start rotations covering SO(3), or only the turns
   about the observation's ``up`` (plus a small tilt) when it carries one, refined by a few ICP
   steps of the root part;
2. verification (:mod:`baselines.hypothesis_check`): each distinct hypothesis gets its joints from
   coarse scans and a score of fit plus free space;
3. refinement: the best one, and the others scoring within ``refine_ratio`` of it (at most
   ``refine_top`` in all), are refined by the refine method from that init and scored again;
4. the lowest refined score wins; the estimate carries every hypothesis (best first) and whether
   the runner-up explains the observation as well as the winner within the noise (``ambiguity``
   times its score, or ``ambiguity_floor`` more).

An observation that carries ``init_root_pose`` adds it as one more hypothesis, always refined,
and kept unless another explains the observation clearly better (beyond the noise).
"""
from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import numpy as np

from artpose.geometry import rotation_error_deg
from artpose.model import ArticulatedObject
from artpose.observation import Observation
from artpose.pipeline import Estimate
from baselines.global_search import observed_up, root_hypotheses, start_rotations, up_rotations
from baselines.hypothesis_check import HypothesisCheck

__all__ = ["SearchEstimator"]

log = logging.getLogger(__name__)


class SearchEstimator:
    """A global method made of the search (``config``: a :class:`baselines.configs.SearchConfig`)
    and a ``refine`` method (one that refines ``init_root_pose``); see the module docstring."""

    needs_init = False

    def __init__(self, refine: Any, config: Any, name: str = "search"):
        self.refine, self.config, self.name = refine, config, name

    def _rotations(self, observation: Observation) -> tuple[np.ndarray, str]:
        """Start rotations and the search's mode ("up" or the rotation group's name)."""
        s = self.config
        up, model_up = observed_up(observation)
        if up is None:
            return start_rotations(s.rotations, s.seed), s.rotations
        return up_rotations(up, model_up, s.yaw_steps, s.tilt_deg, s.tilts), "up"

    def _verified(self, model: ArticulatedObject, observation: Observation,
                  check: HypothesisCheck) -> tuple[list[dict[str, Any]], int, float]:
        """Every distinct hypothesis with its joint states and verdict, best score first; how many
        start poses there were; the seconds spent making the hypotheses (verification aside)."""
        s = self.config
        start = time.perf_counter()
        rotations, _ = self._rotations(observation)
        found = root_hypotheses(model, observation, rotations, depths=tuple(s.depths), points=s.points, iterations=s.iterations,
                                robust_scale=s.robust_scale, keep=s.verify, grid_cells=s.grid_cells,
                                exact_iterations=s.exact_iterations, seed=s.seed)
        search_s = time.perf_counter() - start
        out = []
        for pose in found.poses:
            q = check.joint_states(pose)
            out.append({"camera_T_root": pose, "q": q, "verdict": check.verdict(pose, q), "refined": False})
        out.sort(key=lambda h: h["verdict"].score)
        return out, found.starts, search_s

    def _refined(self, model: ArticulatedObject, observation: Observation, hypothesis: dict[str, Any],
                 check: HypothesisCheck) -> dict[str, Any]:
        """The refine method's estimate from ``hypothesis`` as the init, with its verdict."""
        seen = dataclasses.replace(observation, init_root_pose=hypothesis["camera_T_root"])
        result = self.refine.estimate(model, seen)
        camera_T_root = np.asarray(result.camera_T_link[model.root_link], dtype=float)
        q = model.configuration(result.joints)
        return {"camera_T_root": camera_T_root, "q": q, "verdict": check.verdict(camera_T_root, q), "refined": True,
                "estimate": result}

    def estimate(self, model: ArticulatedObject, observation: Observation) -> Estimate:
        start = time.perf_counter()
        s = self.config
        check = HypothesisCheck(model, observation, points_per_part=s.check_points, scan_states=s.scan_states,
                                free_margin=s.free_margin, free_weight=s.free_weight, seed=s.seed)
        hypotheses, starts, search_s = self._verified(model, observation, check)
        verified = time.perf_counter()
        best_coarse = hypotheses[0]["verdict"].score
        chosen = [h for h in hypotheses[: s.refine_top] if h["verdict"].score <= s.refine_ratio * best_coarse]
        refined = [self._refined(model, observation, h, check) for h in chosen]
        if observation.init_root_pose is not None:  # the given init: one more hypothesis, the prior
            init = {"camera_T_root": np.asarray(observation.init_root_pose, dtype=float), "init": True}
            refined.append(dict(self._refined(model, observation, init, check), init=True))
        refined.sort(key=lambda h: h["verdict"].score)
        refined = _init_first(refined, s.ambiguity, s.ambiguity_floor)
        rest = [h for h in hypotheses if not any(h is c for c in chosen)]
        ranked = _distinct(refined, model.diagonal) + rest
        result = refined[0]["estimate"]
        extras = {"search": {"mode": self._rotations(observation)[1], "starts": starts,
                             "verified": len(hypotheses), "refined": len(refined), "hypotheses_s": search_s,
                             "verify_s": verified - start - search_s, "refine_s": time.perf_counter() - verified},
                  "refine": result.extras}
        return Estimate(self.name, result.camera_T_link, result.joints, time.perf_counter() - start,
                        list(result.unobserved_parts), extras, result.point_links,
                        hypotheses=[_as_json(h) for h in ranked[: s.report]],
                        ambiguous=_ambiguous(ranked, s.ambiguity, s.ambiguity_floor))

    def __repr__(self) -> str:
        return f"SearchEstimator({self.name!r}, {self.refine!r})"


def _distinct(ranked: list[dict[str, Any]], diagonal: float, min_angle_deg: float = 15.0,
              min_shift: float = 0.05) -> list[dict[str, Any]]:
    """``ranked`` without the hypotheses within ``min_angle_deg`` and ``min_shift`` of the
    diagonal of a better one (refinements from two starts often end in one place)."""
    kept: list[dict[str, Any]] = []
    for h in ranked:
        pose = h["camera_T_root"]
        if all(rotation_error_deg(pose, k["camera_T_root"]) > min_angle_deg
               or np.linalg.norm(pose[:3, 3] - k["camera_T_root"][:3, 3]) > min_shift * diagonal for k in kept):
            kept.append(h)
    return kept


def _within_noise(best: float, other: float, ambiguity: float, floor: float) -> bool:
    """Whether score ``other`` is within ``ambiguity`` times score ``best``, or within ``floor``
    (diagonals) of it: the scores of one pose vary by that much with the sampling of the model and
    the sensor noise."""
    return other <= max(ambiguity * best, best + floor)


def _ambiguous(ranked: list[dict[str, Any]], ambiguity: float, floor: float) -> bool:
    """Whether the runner-up refined hypothesis scores within the noise of the best one."""
    refined = [h for h in ranked if h["refined"]]
    return len(refined) > 1 and _within_noise(refined[0]["verdict"].score, refined[1]["verdict"].score,
                                              ambiguity, floor)


def _init_first(refined: list[dict[str, Any]], ambiguity: float, floor: float) -> list[dict[str, Any]]:
    """The refined hypotheses, best score first, but the given init's refinement first whenever its
    score is within the noise of the best (an init is the caller's knowledge: a hypothesis turned
    away from it must explain the observation clearly better)."""
    init = next((h for h in refined if h.get("init")), None)
    if init is None or init is refined[0] or \
            not _within_noise(refined[0]["verdict"].score, init["verdict"].score, ambiguity, floor):
        return refined
    return [init] + [h for h in refined if h is not init]


def _as_json(hypothesis: dict[str, Any]) -> dict[str, Any]:
    return {"camera_T_root": np.asarray(hypothesis["camera_T_root"], dtype=float).tolist(),
            **hypothesis["verdict"].as_dict(), "refined": hypothesis["refined"],
            "from_init": bool(hypothesis.get("init", False))}
