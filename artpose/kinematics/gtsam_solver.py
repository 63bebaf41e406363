"""The joint solve: root pose and every joint state in one GTSAM factor graph.

Variables: ``camera_T_root`` (Pose3, key 0) and one scalar per movable joint (key 1 + j). The
observed points of every part give one vectorised CustomFactor (their stacked point-to-plane
residuals through forward kinematics, analytic jacobians; point-to-point: one factor per part), the
joint limits another. Around the Levenberg-Marquardt solves runs an ICP-style loop:
associate each observed point with its nearest camera-facing model point at the current estimate
(a point whose own part is clearly farther than another part's joins that part: segmentations blur
boundaries), weight points with a Geman-McClure kernel whose scale follows each part's residuals (a
robust kernel on a stacked factor would act on the whole part), solve (a joint that leaves its range
is pinned at the limit and the solve repeated), repeat until the estimate settles.

Before that, the start is chosen: the root is often the part seen least, and a box-shaped body
looks the same turned half round, so the given root pose, the observation's init and their
180-degree flips about the root's principal axes are each completed by a scan of every joint; the
candidates that explain the whole object about as well as the best get a few rounds each and the
best of them is solved through (under an init, one turned away from it only when it beats those
near it by a margin). Scans refine around their best minima, and a part that (almost) nothing sees
is kept where it would not have hidden observed points nor been seen against the background.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np

from artpose.geometry import rotation_angle, wrap_angle
from artpose.kinematics import KinematicSolution
from artpose.kinematics.association import associate_all
from artpose.kinematics.gtsam_factors import (ROOT_KEY, StackedParts, joint_key, limits_error, part_error,
                                              parts_error)
from artpose.kinematics.root_candidates import root_candidates
from artpose.kinematics.samples import observed_by_part, part_samples, subsample
from artpose.kinematics.scan import (FreeSpace, feasible_state, free_space_scan, joint_candidates,
                                     refine_scan, scan_joint, whole_object_cost)
from artpose.kinematics.states import initial_states, unobserved_parts, wrap_states
from artpose.kinematics.tree import KinematicTree
from artpose.model import ArticulatedObject
from artpose.observation import Observation

__all__ = ["GtsamJointSolver"]

log = logging.getLogger(__name__)


def _state_steps(model: ArticulatedObject, new_q: np.ndarray, q: np.ndarray) -> np.ndarray:
    """new_q - q per joint, a circular joint's the short way round (a crossing of +-pi is no 2 pi step)."""
    steps = np.asarray(new_q, dtype=float) - np.asarray(q, dtype=float)
    for j, joint in enumerate(model.movable_joints):
        if joint.is_circular:
            steps[j] = wrap_angle(steps[j])
    return steps


def _turned_away(candidates: list[np.ndarray], init: np.ndarray | None) -> list[bool]:
    """Whether each candidate camera_T_root is turned more than 90 degrees from the observation's
    init (a refinement's prior); all False without an init."""
    if init is None:
        return [False] * len(candidates)
    return [float(rotation_angle(init[:3, :3].T @ c[:3, :3])) > np.pi / 2 for c in candidates]


_RANGES = (  # (fields, bound, ">" or ">="): GtsamJointSolver's numbers within their sense
    (("model_points",), 16, ">="), (("max_points_per_part", "scan_points"), 3, ">="), (("scan_states",), 2, ">="),
    (("max_outer", "lm_iterations", "association_k", "max_contenders", "few_points"), 1, ">="),
    (("flip_fit", "ambiguity"), 1, ">="),
    (("barely_seen", "relabel_margin", "flip_slack", "flip_margin", "flip_floor", "contender_rounds", "seed"), 0, ">="),
    (("scan_truncate", "kernel_scale", "settle_rad"), 0, ">"),
)


@dataclass
class GtsamJointSolver:
    """Joint solve of the root pose and all joint states (see the module docstring).

    residual: "point-to-plane" (model normals) or "point-to-point".
    model_points: surface samples per part (the association targets).
    max_points_per_part: observed points per part used in the solve (evenly strided subsample).
    max_outer: association / weighting / LM rounds; lm_iterations: LM iterations per round;
    settle_rad: rounds stop when a step moves less than this (radians; metres per diagonal).
    scan_states: grid size of the coarse scan of each joint's range (then refined around its
        best local minima); scan_points: observed points per part in the scans; scan_truncate:
        distances cut there (fraction of the diagonal) in the scan costs.
    few_points: a part (with its subtree) seen by fewer points gets a prior at its scanned state.
    barely_seen: a part (with its subtree) seen by fewer points is scanned with free space too.
    kernel_scale: the robust kernel's scale, in medians of the point distances.
    association_k: candidates per point for the camera-facing association (1: plain nearest).
    relabel_margin: a point joins another part whose model is closer by this fraction of the
        diagonal (0: labels kept as given).
    flip_candidates: also try the root turned half round about its principal axes; a candidate
        is kept when its root points fit within ``flip_fit`` times the given pose's fit plus
        ``flip_slack`` of the diagonal (mean truncated distance).
    flip_margin, flip_floor: when the observation carries an init (a refinement; without one all
        candidates compete freely), a candidate turned more than 90 degrees from it (a half-turn) is
        solved through only when its whole-object cost after the contender rounds (mean truncated
        distance, metres) is below the best candidate's near the init by ``flip_margin`` of that
        cost and by at least ``flip_floor`` of the diagonal (both judged where the rounds left the
        root; when only half-turns scan best, the best near the init gets rounds too). A near-symmetric body (a box with a lens on one face)
        differs from its half-turn in a few points only, so a half-turn within the noise is no
        evidence and the init's basin, the prior of a refinement, is kept: a right fit's cost
        varies by under 10 % from view to view (sampling and depth noise), a half-turn at the true
        joint states costs half again as much or more, and the floor (half the benchmark's depth
        noise of 0.002 of the diagonal) holds where the costs are tiny.
    ambiguity, max_contenders: candidates whose scanned cost is within ``ambiguity`` times the
        best (at most ``max_contenders``) each get ``contender_rounds`` rounds, and the one that
        then explains the points best is solved through.
    refine_root: False keeps the root pose fixed (only the joints move).
    rescan: after the rounds, scan the joints again at the refined root; when that scan fits better
        than the solved states, run the rounds again from it and keep the better whole-object fit
        (the first scan ran at the initial root, which can put a child in the wrong basin).
    """

    residual: str = "point-to-plane"
    model_points: int = 1500
    max_points_per_part: int = 400
    max_outer: int = 8
    lm_iterations: int = 5
    scan_states: int = 24
    scan_points: int = 128
    scan_truncate: float = 0.03
    few_points: int = 15
    barely_seen: int = 30
    kernel_scale: float = 3.0
    association_k: int = 6
    relabel_margin: float = 0.01
    flip_candidates: bool = True
    flip_fit: float = 1.2
    flip_slack: float = 0.003
    flip_margin: float = 0.1
    flip_floor: float = 0.001
    ambiguity: float = 1.25
    max_contenders: int = 2
    contender_rounds: int = 4
    settle_rad: float = 1e-3
    refine_root: bool = True
    rescan: bool = False
    seed: int = 0
    name: str = "gtsam"

    def __post_init__(self) -> None:
        from artpose.errors import ConfigError
        from artpose.options import check_kinds, check_ranges

        check_kinds(self)
        if self.residual not in ("point-to-plane", "point-to-point"):
            raise ConfigError(f"residual: expected 'point-to-plane' or 'point-to-point', got {self.residual!r}")
        check_ranges(self, _RANGES)

    # ---------------------------------------------------------------- start selection
    def _scan_all(self, model, tree, samples, observed_scan, camera_T_root, q, truncate, fine=True,
                  free_space: FreeSpace | None = None, memo: dict | None = None):
        """Every joint set by a scan, parents before children, each scored on its subtree's points;
        ``fine``: refined around the best minima; with ``free_space``, a part (with its subtree)
        seen by fewer than ``barely_seen`` points is also kept out of where it would have hidden
        observed points -- the only evidence there is for a part nothing sees. ``memo`` (a dict
        shared by the passes of one solve) keeps the coarse scans for the passes after."""
        q = q.copy()
        if free_space is not None:
            models = [subsample(points, 300) for points in samples.points]
            normals = [subsample(n, 300) for n in samples.normals]
        for p in range(1, len(model.parts)):
            joint = model.joints[model.parts[p].joint]
            j = tree.part_joint[p].joint_index
            subtree = [s for s in tree.subtree(p) if samples.has_geometry(s)]
            scored = [s for s in subtree if len(observed_scan[s])]
            seen = sum(len(observed_scan[s]) for s in scored)
            if free_space is not None and seen < self.barely_seen and subtree:
                states = joint_candidates(joint, 2 * self.scan_states)
                violations = free_space_scan(model, p, camera_T_root, q, states, models, normals, subtree, free_space)
                if not scored:
                    q[j] = feasible_state(states, violations, circular=joint.is_circular)
                    continue
                costs = scan_joint(model, p, camera_T_root, q, samples.points, samples.trees, observed_scan,
                                   scored, 0, truncate, candidates=states)[1]
                q[j] = states[int(np.argmin(costs / truncate + violations))]
                continue
            if not scored:
                continue
            # the coarse scan depends on the states of the joints moving the scored parts only: a
            # later pass at the same root and those states (the fine pass after the coarse one) reuses it
            moving = sorted({i for s in scored for i in tree.chain_joints(s)} - {j})
            key = (p, np.asarray(camera_T_root, dtype=float).tobytes(), q[moving].tobytes(), truncate)
            if memo is None or key not in memo:
                found = scan_joint(model, p, camera_T_root, q, samples.points, samples.trees,
                                   observed_scan, scored, self.scan_states, truncate)
                if memo is None:
                    memo = {}
                memo[key] = found
            states, costs = memo[key]
            if fine:
                def cost_of(candidates, p=p, scored=scored):
                    return scan_joint(model, p, camera_T_root, q, samples.points, samples.trees, observed_scan,
                                      scored, 0, truncate, candidates=candidates)[1]

                q[j] = refine_scan(joint, states, costs, cost_of)[0]
            else:
                q[j] = states[int(np.argmin(costs))]
        return q

    def _contenders(self, costs: list[float], held: list[bool]) -> list[int]:
        """Indices of the candidates that get rounds, from their scanned ``costs`` (metres): a root
        that is ambiguous alone (a box turned half round, a laptop seen from its screen side, a
        registrar that slid along a face) sends on those about as good as the best; when all of them
        are ``held`` (turned away from the init), the best one near the init joins them, for a held
        one must beat its fit."""
        order = sorted(range(len(costs)), key=lambda i: costs[i])
        contenders = [i for i in order[: self.max_contenders] if costs[i] <= self.ambiguity * costs[order[0]]]
        near = [i for i in order if not held[i]]
        if near and all(held[i] for i in contenders):
            contenders.append(near[0])
        return contenders

    def _pick(self, results: list[tuple], init: np.ndarray | None, diagonal: float) -> tuple:
        """The contender result (whole-object cost in metres, candidate index, camera_T_root, ...)
        solved through: the lowest cost, but one whose root ended turned more than 90 degrees from
        the ``init`` only when it is below the best other one's cost by ``flip_margin`` of that cost
        and by at least ``flip_floor`` of the ``diagonal`` (metres)."""
        best = min(results, key=lambda r: r[0])
        held = _turned_away([r[2] for r in results], init)
        given = [r for r, h in zip(results, held) if not h]
        if not held[results.index(best)] or not given:
            return best
        anchor = min(given, key=lambda r: r[0])
        margin = max(self.flip_margin * anchor[0], self.flip_floor * diagonal)
        log.debug("joint solve: turned-away cost %.6g m against %.6g m near the init (margin %.3g m)",
                  best[0], anchor[0], margin)
        return best if best[0] < anchor[0] - margin else anchor

    # ---------------------------------------------------------------- solve
    def solve(self, model: ArticulatedObject, observation: Observation, camera_T_root_init: np.ndarray,
              q_init: np.ndarray | None = None) -> KinematicSolution:
        start = time.perf_counter()
        tree = KinematicTree(model)
        samples = part_samples(model, self.model_points, self.seed)
        observed = observed_by_part(model, observation)
        has_geometry = [samples.has_geometry(p) for p in range(len(model.parts))]
        unobserved = unobserved_parts(model, observed, has_geometry)
        diagonal = model.diagonal
        truncate = 0.1 * diagonal
        q0 = initial_states(model, q_init)
        observed_scan = [subsample(o, self.scan_points) for o in observed]

        # 1. the start: root candidates completed by joint scans, the best whole-object fit wins
        candidates = root_candidates(model, samples, observed, camera_T_root_init, observation, truncate, self) \
            if self.refine_root else [np.asarray(camera_T_root_init, dtype=float)]
        scan_truncate = self.scan_truncate * diagonal
        scored, memo = [], {}
        for c in candidates:
            qc = q0 if q_init is not None else \
                self._scan_all(model, tree, samples, observed_scan, c, q0, scan_truncate, fine=False, memo=memo)
            scored.append((whole_object_cost(model, c, qc, samples.trees, observed_scan, scan_truncate), c, qc))
        # with an init (refinement) its basin is the prior: a candidate turned away from it must
        # beat those near it by a margin; without one (global search) all compete freely
        held = _turned_away(candidates, observation.init_root_pose)
        contenders = self._contenders([s[0] for s in scored], held)
        free_space = FreeSpace(observation.points, 0.02 * diagonal) if q_init is None else None
        used = [subsample(o, self.max_points_per_part) if has_geometry[p] else o[:0] for p, o in enumerate(observed)]
        starts = []
        for i in contenders:
            _, camera_T_root, q = scored[i]
            if q_init is None:  # the joints scanned coarse to fine, unseen parts kept out of sight
                q = self._scan_all(model, tree, samples, observed_scan, camera_T_root, q0, scan_truncate, fine=True,
                                   free_space=free_space, memo=memo)
            starts.append((i, camera_T_root, q))
        # 2. ICP-style rounds of association, robust weights and LM: a few for every contender,
        # then the rest for the one that explains the points best
        results = []
        for i, camera_T_root, q in starts:
            budget = self.max_outer if len(starts) == 1 else self.contender_rounds
            state = self._rounds(model, tree, samples, used, camera_T_root, q, q, truncate, budget)
            results.append((whole_object_cost(model, state[0], state[1], samples.trees, used, truncate), i, *state))
        if len(starts) > 1:
            _, i, camera_T_root, q, rounds, settled = self._pick(results, observation.init_root_pose, diagonal)
            q_prior = next(start_q for j, _, start_q in starts if j == i)
            if not settled:
                camera_T_root, q, more, settled = self._rounds(model, tree, samples, used, camera_T_root, q, q_prior,
                                                               truncate, self.max_outer - rounds)
                rounds += more
            results = [(whole_object_cost(model, camera_T_root, q, samples.trees, used, truncate), i,
                        camera_T_root, q, rounds, settled)]
        final, best, camera_T_root, q, rounds, _ = min(results, key=lambda r: r[0])
        rescanned = False
        if self.rescan and q_init is None and len(q):
            q_scan = self._scan_all(model, tree, samples, observed_scan, camera_T_root, q0, scan_truncate, fine=True,
                                    free_space=free_space)
            if whole_object_cost(model, camera_T_root, q_scan, samples.trees, observed_scan, scan_truncate) < \
                    whole_object_cost(model, camera_T_root, q, samples.trees, observed_scan, scan_truncate):
                root_again, q_again, more, _ = self._rounds(model, tree, samples, used, camera_T_root, q_scan, q_scan,
                                                            truncate, self.max_outer)
                rounds += more
                cost_again = whole_object_cost(model, root_again, q_again, samples.trees, used, truncate)
                if cost_again < final:
                    final, camera_T_root, q, rescanned = cost_again, root_again, q_again, True
        return KinematicSolution(
            camera_T_root=camera_T_root, q=q, unobserved_parts=unobserved, cost=final,
            extras={"rounds": rounds, "root_candidates": len(candidates), "chosen_candidate": best,
                    "solved_candidates": len(contenders), "candidate_costs_m": [s[0] for s in scored],
                    "rescanned": rescanned,
                    "time_s": time.perf_counter() - start},
        )

    def _rounds(self, model, tree, samples, used, camera_T_root, q, q_prior, truncate, max_rounds):
        """Association, robust weights and LM, repeated until the estimate settles or
        ``max_rounds`` are spent: (camera_T_root, q, rounds, settled)."""
        diagonal = model.diagonal
        subtree_points = [sum(len(used[s]) for s in tree.subtree(p)) for p in range(len(model.parts))]
        sigma_floor = 0.002 * diagonal
        point_sigma = 0.005 * diagonal
        rounds, settled = 0, False
        for rounds in range(1, max_rounds + 1):
            camera_T_part, _ = tree.poses(camera_T_root, q)
            groups, matches = associate_all(samples, used, camera_T_part, diagonal, self.relabel_margin,
                                            self.association_k)
            if not matches:
                settled = True
                break
            # each part its own kernel scale: a part still far off must not be taken for outliers
            # of the parts that already fit
            sigma = {p: max(self.kernel_scale * float(np.median(dist)), sigma_floor) for p, _, dist in matches}
            graph, values = self._graph(model, tree, samples, groups, matches, sigma, point_sigma,
                                        camera_T_root, q, q_prior, subtree_points, diagonal)
            try:
                new_root, new_q = self._optimize(model, graph, values, camera_T_root, q)
            except RuntimeError as exc:  # an indeterminant system: keep the last good estimate
                log.warning("joint solve: LM failed (%s); keeping the previous estimate", exc)
                settled = True
                break
            new_q = wrap_states(model, new_q)
            step_rot = float(rotation_angle(camera_T_root[:3, :3].T @ new_root[:3, :3]))
            step_trans = float(np.linalg.norm(new_root[:3, 3] - camera_T_root[:3, 3]))
            step_q = float(np.max(np.abs(_state_steps(model, new_q, q)))) if len(q) else 0.0
            camera_T_root, q = new_root, new_q
            if step_rot < self.settle_rad and step_trans < self.settle_rad * diagonal and step_q < self.settle_rad:
                settled = True
                break
        return camera_T_root, q, rounds, settled

    def _lm(self, graph, values):
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.lm_iterations)
        params.setRelativeErrorTol(1e-6)
        return gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()

    def _optimize(self, model, graph, values, camera_T_root, q):
        """One LM solve; joints that leave their range are pinned at the limit they crossed and the
        solve is repeated (an active set), so the root does not absorb a clamped joint's motion."""
        result = self._lm(graph, values)
        new_q = np.array([result.atDouble(joint_key(j)) for j in range(model.num_joints)])
        crossed = {}
        for j, joint in enumerate(model.movable_joints):
            if joint.bounded:
                lo, hi = joint.range
                if new_q[j] < lo or new_q[j] > hi:
                    crossed[j] = lo if new_q[j] < lo else hi
        if crossed:
            for j, bound in crossed.items():
                width = max(np.ptp(model.movable_joints[j].range), 1e-6)
                graph.add(gtsam.PriorFactorDouble(joint_key(j), float(bound),
                                                  gtsam.noiseModel.Isotropic.Sigma(1, 1e-4 * width)))
            start = gtsam.Values(values)
            for j, bound in crossed.items():
                start.update(joint_key(j), float(bound))
            result = self._lm(graph, start)
            new_q = np.array([result.atDouble(joint_key(j)) for j in range(model.num_joints)])
        new_root = result.atPose3(ROOT_KEY).matrix() if self.refine_root else camera_T_root
        return new_root, new_q

    def _graph(self, model, tree, samples, used, matches, sigma, point_sigma, camera_T_root, q, q_prior,
               subtree_points, diagonal):
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        values.insert(ROOT_KEY, gtsam.Pose3(camera_T_root))
        plane = self.residual == "point-to-plane"
        blocks = []
        for p, idx, dist in matches:
            weight = (sigma[p]**2 / (sigma[p]**2 + dist**2)) ** 2  # Geman-McClure IRLS weight
            blocks.append((p, samples.points[p][idx], samples.normals[p][idx], used[p], np.sqrt(weight) / point_sigma))
        if plane and blocks:  # every part's rows in one stacked factor
            stacked = StackedParts.of(tree, blocks)
            graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(stacked.part)),
                                         [ROOT_KEY] + [joint_key(j) for j in stacked.joints],
                                         partial(parts_error, tree, stacked)))
        for p, x, n, y, scale in blocks if not plane else ():
            keys = [ROOT_KEY] + [joint_key(j) for j in tree.chain_joints(p)]
            graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3 * len(x)), keys,
                                         partial(part_error, tree, p, x, n, y, scale, plane)))
        # a weak root prior keeps the system well posed when the points are few or flat
        root_sigmas = np.array([1.0, 1.0, 1.0, diagonal, diagonal, diagonal])
        if not self.refine_root:
            root_sigmas *= 1e-6
        graph.add(gtsam.PriorFactorPose3(ROOT_KEY, gtsam.Pose3(camera_T_root),
                                         gtsam.noiseModel.Diagonal.Sigmas(root_sigmas)))
        limits = []  # (key, lower, upper, sigma) of every bounded joint
        for j, joint in enumerate(model.movable_joints):
            key = joint_key(j)
            values.insert(key, float(q[j]))
            lo, hi = joint.range
            width = max(hi - lo, 1e-6)
            part = model.part_of_joint[joint.name]
            few = subtree_points[part] < self.few_points
            # weak prior everywhere (well-posed), a firm one at the scanned state for barely seen parts
            prior_sigma = 0.1 * width if few else 10.0 * width
            mean = float(q_prior[j] if few else q[j])
            if joint.is_circular:  # the prior's representative nearest the state (both wrapped to [-pi, pi))
                mean = float(q[j] + wrap_angle(mean - q[j]))
            graph.add(gtsam.PriorFactorDouble(key, mean, gtsam.noiseModel.Isotropic.Sigma(1, prior_sigma)))
            if joint.bounded:
                limits.append((key, lo, hi, 0.05 if joint.is_angular else 0.01 * diagonal))
        if limits:
            # soft: a stiff barrier is invisible to LM's linear model inside the range and makes
            # it reject every step that crosses a limit; the states are clamped after each solve
            keys, lower, upper, sigma = (list(c) for c in zip(*limits))
            graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(keys)), keys,
                                         partial(limits_error, np.array(lower), np.array(upper), np.array(sigma))))
        return graph, values
