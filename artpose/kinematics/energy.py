"""The paper's child-part energy (Eq. 3): the root fixed, each child's joint state on its own.

For child k, E_k(theta) = mean over the moved model points of their distance to the observed part
plus mean over the observed points of their distance to the moved model (two-sided chamfer). Children
are solved parents first, each from a coarse scan of its whole range (vectorised over the candidate
states) followed by a bounded scalar search between the best grid point's neighbours. A part without
observed points is scored on its subtree's observed points (a hidden door by its seen knob); when the
whole subtree is unseen it is kept out of where it would hide observed points (``free_space``, as the
GTSAM solver does), or at its prior state; a geometry-less helper part is scored on its subtree.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize_scalar

from artpose.geometry import NearestNeighbours, wrap_angle
from artpose.kinematics import KinematicSolution
from artpose.kinematics.states import initial_states, unobserved_parts
from artpose.kinematics.samples import observed_by_part, part_samples, subsample
from artpose.kinematics.scan import (FreeSpace, feasible_state, free_space_scan, joint_candidates, refine_scan,
                                     scan_joint)
from artpose.kinematics.tree import KinematicTree
from artpose.model import ArticulatedObject, Joint
from artpose.observation import Observation
from artpose.options import check_kinds, check_ranges

__all__ = ["EnergySolver"]


_SUBSTEPS = 4  # fine states per coarse grid step in the second look


@dataclass
class EnergySolver:
    """Per-child two-sided chamfer energy (paper Eq. 3), root pose kept as given.

    model_points: model samples per part in the energy (the paper's P_k).
    max_points_per_part: observed points per part used (evenly strided subsample).
    scan_states: grid size of the coarse scan; xatol: tolerance of the bounded search around the
        scan's best state, as a fraction of the scan's grid step (radians or metres).
    refine_minima: the scan's lowest local minima, and as many of its lowest states, scanned again with
        4 states per grid step, one step either side; a state found there below the first search's
        answer is polished by a bounded search of its own. 0: the first search alone.
    visible_only: the model-to-observed term counts only the model points the camera could see at
        each state (normal towards the camera, no observed point in front of them on their ray):
        not the paper's Eq. 3, whose term also counts a drawer's hidden box and pulls it outwards.
        Off by default.
    free_space: a part that no point sees (nor any of its subtree) takes, among the states where its
        model would hide the fewest observed points or show against the background, the middle one, as
        the GTSAM solver does (the prior, the middle of the range, can leave an unseen door far from
        where the observation allows it to be); False keeps its prior state, the paper's energy
        saying nothing of it.
        Only when the solve gets no joint states to start from.
    """

    model_points: int = 600
    max_points_per_part: int = 400
    scan_states: int = 36
    xatol: float = 1e-2
    refine_minima: int = 2
    visible_only: bool = field(default=False, metadata={"config": False})  # not the paper's energy; off in every method
    free_space: bool = True
    seed: int = 0
    name: str = "energy"

    def __post_init__(self) -> None:
        check_kinds(self)
        check_ranges(self, ((("model_points",), 16, ">="), (("max_points_per_part",), 3, ">="),
                            (("scan_states",), 2, ">="), (("xatol",), 0, ">"), (("seed", "refine_minima"), 0, ">=")))

    def solve(self, model: ArticulatedObject, observation: Observation, camera_T_root_init: np.ndarray,
              q_init: np.ndarray | None = None) -> KinematicSolution:
        start = time.perf_counter()
        tree = KinematicTree(model)
        samples = part_samples(model, 1500, self.seed)
        observed = [subsample(o, self.max_points_per_part) for o in observed_by_part(model, observation)]
        has_geometry = [samples.has_geometry(p) for p in range(len(model.parts))]
        visibility = None
        if self.visible_only:
            normals = [subsample(n, self.model_points) for n in samples.normals]
            visibility = (normals, FreeSpace(observation.points, 0.01 * model.diagonal))
        scene = _Scene(model, np.asarray(camera_T_root_init, dtype=float),
                       [subsample(p, self.model_points) for p in samples.points], samples.trees, observed,
                       {p: NearestNeighbours(o) for p, o in enumerate(observed) if len(o)}, visibility)
        q = initial_states(model, q_init)
        energies, free_space = {}, None  # free_space: (FreeSpace, model points, normals), made once
        for p in range(1, len(model.parts)):
            own = has_geometry[p] and len(observed[p])
            scored = [p] if own else [s for s in tree.subtree(p) if has_geometry[s] and len(observed[s])]
            joint = model.joints[model.parts[p].joint]
            j = model.joint_index[joint.name]
            if not scored:  # nothing sees it: kept out of where it would hide observed points, or at its prior
                subtree = [s for s in tree.subtree(p) if has_geometry[s]]
                if self.free_space and q_init is None and subtree:
                    if free_space is None:
                        free_space = (FreeSpace(observation.points, 0.02 * model.diagonal),
                                      [subsample(x, 300) for x in samples.points], [subsample(n, 300) for n in samples.normals])
                    q[j] = self._unseen_state(scene, p, joint, q, subtree, free_space)
                continue
            value, cost = self._child_state(scene, p, joint, q, scored)
            if joint.is_circular:
                value = float(wrap_angle(value))
            q[j] = value
            energies[model.parts[p].frame_link] = float(cost)
        total = float(np.mean(list(energies.values()))) if energies else float("nan")
        return KinematicSolution(
            camera_T_root=scene.camera_T_root, q=q,
            unobserved_parts=unobserved_parts(model, observed, has_geometry),
            cost=total,
            extras={"energies_m": energies, "evaluations": scene.evaluations, "time_s": time.perf_counter() - start},
        )

    def _unseen_state(self, scene: _Scene, p: int, joint: Joint, q: np.ndarray, subtree: list[int],
                      free_space: tuple) -> float:
        """The state of part ``p``'s joint when nothing sees its subtree: among the states where its
        model would hide the fewest observed points or show against the background, the middle one."""
        space, points_300, normals_300 = free_space
        states = joint_candidates(joint, 2 * self.scan_states)
        violations = free_space_scan(scene.model, p, scene.camera_T_root, q, states, points_300, normals_300, subtree,
                                     space)
        scene.evaluations += len(states)
        return feasible_state(states, violations, circular=joint.is_circular)

    def _child_state(self, scene: _Scene, p: int, joint: Joint, q: np.ndarray,
                     scored: list[int]) -> tuple[float, float]:
        """(state, energy) of part ``p``'s joint: a coarse scan of its range, a bounded search
        between the best grid state's neighbours and (``refine_minima``) a finer look around the
        scan's lowest minima; energies of the ``scored`` parts' points (metres)."""
        states, costs = scene.energies(p, q, scored, self.scan_states)
        scene.evaluations += len(states)
        best = int(np.argmin(costs))
        step = states[1] - states[0] if len(states) > 1 else 0.0

        def energy(theta: float) -> float:
            return float(scene.energies(p, q, scored, 1, np.array([theta]))[1][0])

        def polish(centre: float, half_width: float, value: float, cost: float) -> tuple[float, float]:
            """(state, energy): the bounded search within ``half_width`` of ``centre`` (inside the
            limits) where it ends lower than ``cost``, else (value, cost)."""
            lo, hi = centre - half_width, centre + half_width
            if joint.bounded:
                lo, hi = max(lo, joint.range[0]), min(hi, joint.range[1])
            if hi <= lo:
                return value, cost
            result = minimize_scalar(energy, bounds=(lo, hi), method="bounded",
                                     options={"xatol": self.xatol * max(step, 1e-9)})
            scene.evaluations += int(result.nfev)
            return (float(result.x), float(result.fun)) if result.fun <= cost else (value, cost)

        value, cost = polish(states[best], step, states[best], costs[best])
        if self.refine_minima > 0 and len(states) > 1:
            # a lower basin a few degrees off the best grid state, or between two grid states (a
            # door's two faces), which the bounded search above cannot reach: a finer scan around
            # the scan's lowest local minima (one vectorised call), polished where it finds one
            def energies_at(thetas: np.ndarray) -> np.ndarray:
                scene.evaluations += len(thetas)
                return scene.energies(p, q, scored, 1, thetas)[1]

            fine_value, fine_cost = refine_scan(joint, states, costs, energies_at, self.refine_minima, _SUBSTEPS,
                                                lowest=self.refine_minima)
            if fine_cost < cost:
                value, cost = polish(fine_value, step / _SUBSTEPS, fine_value, fine_cost)
        return value, cost


@dataclass
class _Scene:
    """One solve's fixed inputs: the model at the fixed root pose camera_T_root, the parts' model
    samples and their trees, the observed points by part and their trees, the visibility check
    (or None); ``evaluations`` counts the energy evaluations spent."""

    model: ArticulatedObject
    camera_T_root: np.ndarray
    model_points: list[np.ndarray]
    trees: list
    observed: list[np.ndarray]
    observed_trees: dict[int, NearestNeighbours]
    visibility: tuple | None
    evaluations: int = 0

    def energies(self, p: int, q: np.ndarray, scored: list[int], count: int,
                 candidates: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(states, two-sided chamfer energies) of part ``p``'s joint: ``count`` states over its
        range, or the given ``candidates``; the other states from ``q``."""
        return scan_joint(self.model, p, self.camera_T_root, q, self.model_points, self.trees, self.observed,
                          scored, count, np.inf, two_sided=True, observed_trees=self.observed_trees,
                          candidates=candidates, visibility=self.visibility)
