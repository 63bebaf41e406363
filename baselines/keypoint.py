"""The keypoint (OMAD-style) row: sparse keypoints matched, then one torch optimisation of the root
pose and every joint state under the kinematic constraints.

OMAD regresses ordered keypoints and optimises the articulation against them. This row keeps that
shape without a trained network:

1. keypoints: farthest-point samples of every model part (q = 0, part frame) and of every observed
   part, described by the FPFH of their neighbourhood, matched by nearest descriptor in each part;
2. a differentiable forward kinematics in torch
   (:class:`~baselines.torch_kinematics.TorchKinematics`, vectorised over restarts and points) maps
   root pose (axis-angle + translation) and joint states (limits by a sigmoid reparametrisation) to
   every part's camera pose;
3. starts: in global mode 144 root rotations (the cube's 24, the icosahedron's 60 twice) plus
   rotations from a seeded RANSAC on the keypoint matches, each placed behind the observed root
   points; in refine mode the given init and six 25-degree turns of it, each with three joint
   states; every start gets a few batched point-to-plane ICP steps of the root (numpy);
4. the best distinct starts get joint states from a grid per joint (root outwards), then Adam
   minimises robust (Geman-McClure) keypoint distances plus a Cauchy-robust chamfer of the
   observed points to their parts' model points over root pose and joint states together, for
   all survivors at once, in two stages of fewer survivors and more points; the lowest cost wins
   and is polished by L-BFGS on more points.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from artpose.errors import ConfigError, ObservationError
from artpose.geometry import make_pose
from artpose.model import ArticulatedObject, JointType
from artpose.observation import Observation
from artpose.pipeline import Estimate
from baselines.dense_features import (_configure, describe, farthest_point_sampling, feature_matches, model_features,
                                      observed_parts)
from baselines.keypoint_objective import KeypointObjective, optimise
from baselines.keypoint_starts import distinct_best, rigid_screen, root_starts
from baselines.kinematic_fit import KinematicFit
from baselines.torch_kinematics import TorchKinematics

__all__ = ["KeypointConfig", "KeypointEstimator"]

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class KeypointConfig:
    """Options of the keypoint row.

    keypoints_per_part: FPS keypoints per part (model and observation); chamfer_points: observed
    points in the chamfer term (matched to the dense model samples; a third of them in the
    screening stages, four times as many in the polish); screen_iterations: rigid ICP steps of
    the root for every start (global mode); screen_keep: starts that get joint states from a
    ``joint_grid``-state search per joint and go on to ``screen2_steps`` Adam steps on a third of
    the points; keep: restarts that survive that; steps: Adam steps of
    the survivors;
    polish_rounds: L-BFGS rounds (15 iterations each, re-associated between) polishing the
    winner; lr: Adam step (radians, object
    diagonals, joint parameters); keypoint_weight: weight of the keypoint term beside the chamfer
    one; robust_scale: Geman-McClure and Cauchy scale in object diagonals;
    ransac_hypotheses: root rotations from keypoint RANSAC added to the cube's 24 in global mode;
    reassign_every: Adam steps between nearest-point re-associations of the chamfer term;
    seed: sampling seed.
    """

    keypoints_per_part: int = 48
    chamfer_points: int = 500
    screen_iterations: int = 12
    screen_keep: int = 12
    joint_grid: int = 16
    screen2_steps: int = 30
    keep: int = 3
    steps: int = 60
    polish_rounds: int = 4
    lr: float = 0.04
    keypoint_weight: float = 0.3
    robust_scale: float = 0.05
    ransac_hypotheses: int = 8
    reassign_every: int = 5
    divisions: float = 30.0
    points_per_part: int = 2000
    seed: int = 0

    def __post_init__(self) -> None:
        if self.keypoints_per_part < 3 or self.chamfer_points < 10:
            raise ConfigError("KeypointConfig: expected keypoints_per_part >= 3 and chamfer_points >= 10")
        if min(self.steps, self.screen_iterations, self.screen2_steps, self.keep, self.screen_keep) < 1 or self.polish_rounds < 0:
            raise ConfigError("KeypointConfig: expected steps, screen_iterations, screen2_steps, keep, screen_keep >= 1 "
                              "and polish_rounds >= 0")
        if self.lr <= 0 or self.robust_scale <= 0:
            raise ConfigError("KeypointConfig: expected lr > 0 and robust_scale > 0")
        if self.reassign_every < 1 or not self.divisions > 0:
            raise ConfigError(f"KeypointConfig: expected reassign_every >= 1 and divisions > 0, "
                              f"got {self.reassign_every}, {self.divisions}")


@lru_cache(maxsize=1)
def _import_optimisers() -> None:
    """Build a throw-away Adam once per process: a process's first torch optimiser imports
    torch._dynamo, which takes a while. Done when the method is built, so an estimate's time leaves the
    import out, as the estimate contract says."""
    torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))])


class KeypointEstimator:
    """Keypoint matches + torch joint optimisation of root pose and joint states (see module doc)."""

    name = "keypoint"
    needs_init = False

    def __init__(self, config: KeypointConfig | None = None, **options):
        self.config = _configure(KeypointConfig, config, options)
        _import_optimisers()

    # -------------------------------------------------------------- data
    def _problem(self, model: ArticulatedObject, observation: Observation) -> dict:
        cfg = self.config
        features = model_features(model, cfg.points_per_part, cfg.seed, cfg.divisions)
        observed = observed_parts(model, observation)
        match_part, match_model, match_obs, match_weight = [], [], [], []
        chamfer_obs, chamfer_part = [], []
        for part in model.parts:
            i = part.index
            cloud, sample, points = features.clouds[i], features.samples[i], observed[i]
            if not len(sample) or not len(points):
                continue
            chamfer_obs.append(points)
            chamfer_part.append(np.full(len(points), i))
            if len(cloud) < 3 or len(points) < 10:
                continue
            obs_cloud = describe(points, features.voxels[i], viewpoint=np.zeros(3))
            if len(obs_cloud) < 3:
                continue
            kp_model = farthest_point_sampling(cloud.points, cfg.keypoints_per_part, cfg.seed)
            kp_obs = farthest_point_sampling(obs_cloud.points, cfg.keypoints_per_part, cfg.seed)
            pairs = feature_matches(obs_cloud.features[kp_obs], cloud.features[kp_model])
            mutual = set(map(tuple, feature_matches(obs_cloud.features[kp_obs], cloud.features[kp_model], mutual_only=True)))
            weight = np.array([1.0 if tuple(p) in mutual else 0.5 for p in pairs])
            match_part.append(np.full(len(pairs), i))
            match_obs.append(obs_cloud.points[kp_obs[pairs[:, 0]]])
            match_model.append(cloud.points[kp_model[pairs[:, 1]]])
            match_weight.append(weight)
        if not chamfer_obs:
            raise ObservationError("points: expected observed points on at least one part with geometry")
        obs_all = np.concatenate(chamfer_obs)
        part_all = np.concatenate(chamfer_part)
        cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape)  # noqa: E731
        return {
            "observed": observed, "obs": obs_all, "obs_part": part_all,
            "kp_part": cat(match_part, (0,)).astype(np.int64), "kp_model": cat(match_model, (0, 3)),
            "kp_obs": cat(match_obs, (0, 3)), "kp_weight": cat(match_weight, (0,)),
            "samples": features.samples, "normals": features.normals,
        }

    # -------------------------------------------------------------- optimisation
    def _optimise(self, kin: TorchKinematics, problem: dict, model: ArticulatedObject, n_obs: int,
                  rotations: np.ndarray, translations: np.ndarray, q_start: np.ndarray, steps: int,
                  lbfgs: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`~baselines.keypoint_objective.optimise` of B restarts with at most ``n_obs``
        observed points in the chamfer term; (costs (B,), camera_T_root (B, 4, 4), states (B, J))."""
        objective = KeypointObjective(kin, problem, model, self.config, n_obs)
        return optimise(objective, rotations, translations, q_start, steps, lbfgs)

    # -------------------------------------------------------------- estimate
    def estimate(self, model: ArticulatedObject, observation: Observation) -> Estimate:
        start = time.perf_counter()
        cfg = self.config
        problem = self._problem(model, observation)
        kin = TorchKinematics(model)
        init = observation.init_root_pose
        rotations, translations = root_starts(model, problem, init, cfg)
        ranges = model.joint_ranges()
        fractions = [0.5] if init is None else [0.2, 0.5, 0.8]
        rot = np.repeat(rotations, len(fractions), axis=0)
        trans = np.repeat(translations, len(fractions), axis=0)
        q_start = np.tile(np.stack([ranges[:, 0] + f * (ranges[:, 1] - ranges[:, 0]) for f in fractions]),
                          (len(rotations), 1))
        # screen every start by a few rigid ICP steps of the root, then Adam on the best few
        # (jointly over root and joints), fewer and longer each stage, and polish the winner
        if len(rot) > cfg.screen_keep:
            rot, trans = rigid_screen(model, problem, rot, trans, cfg.screen_iterations, cfg)
        costs, roots, qs = self._optimise(kin, problem, model, max(cfg.chamfer_points // 3, 10), rot, trans,
                                          q_start, 0)
        # the survivors' joint states from a grid per joint (root outwards, chamfer of each child)
        survivors = distinct_best(costs, roots, cfg.screen_keep, model.diagonal)
        fit = KinematicFit(model, problem["observed"], problem["samples"], model.diagonal, cfg.chamfer_points, cfg.seed)
        roots = roots[survivors]
        qs = np.stack([fit.solve_joints(root, None, cfg.joint_grid) for root in roots])
        costs = np.zeros(len(roots))
        for keep, steps, points in ((len(roots), cfg.screen2_steps, max(cfg.chamfer_points // 3, 10)),
                                    (cfg.keep, cfg.steps, cfg.chamfer_points)):
            survivors = distinct_best(costs, roots, keep, model.diagonal)
            costs, roots, qs = self._optimise(kin, problem, model, points, roots[survivors, :3, :3],
                                              roots[survivors, :3, 3], qs[survivors], steps)
        best = int(np.argmin(costs))
        camera_T_root, q = roots[best], qs[best]
        if cfg.polish_rounds:
            _, roots2, qs2 = self._optimise(kin, problem, model, 4 * cfg.chamfer_points, camera_T_root[None, :3, :3],
                                            camera_T_root[None, :3, 3], q[None], cfg.polish_rounds, lbfgs=True)
            camera_T_root, q = roots2[0], qs2[0]
        q = np.array([float(jt.clip(v)) if jt.bounded else float(np.angle(np.exp(1j * v))) if jt.type is JointType.CONTINUOUS else float(v)
                      for jt, v in zip(model.movable_joints, q)])
        camera_T_root = make_pose(camera_T_root[:3, :3], camera_T_root[:3, 3])
        base_T_link = model.forward_kinematics(q)
        unobserved = [p.frame_link for p in model.parts if not len(problem["observed"][p.index])]
        return Estimate(
            self.name,
            {link: camera_T_root @ base_T_link[link] for link in model.link_names},
            model.joint_dict(q),
            time.perf_counter() - start,
            unobserved,
            {"cost": float(costs[best]), "restarts": len(rot), "matches": int(len(problem["kp_part"]))},
        )
