"""The keypoint (OMAD-style) row: sparse keypoints matched, then one torch optimisation of the root
pose and every joint state under the kinematic constraints.

OMAD regresses ordered keypoints and optimises the articulation against them. This row keeps that
shape without a trained network:

1. keypoints: farthest-point samples of every model part (q = 0, part frame) and of every observed
   part, described by the FPFH of their neighbourhood, matched by nearest descriptor in each part;
2. a differentiable forward kinematics in torch (:class:`TorchKinematics`, vectorised over
   restarts and points) maps root pose (axis-angle + translation) and joint states (limits by a
   sigmoid reparametrisation) to every part's camera pose;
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
from scipy.spatial.transform import Rotation

from artpose.errors import ConfigError, ObservationError
from artpose.geometry import NearestNeighbours, make_pose, rotation_error_deg, rotvec_to_matrix
from artpose.model import ArticulatedObject, JointType
from artpose.observation import Observation
from artpose.pipeline import Estimate
from baselines.dense_features import (_configure, describe, farthest_point_sampling, feature_matches, kabsch,
                                      model_features, observed_parts)
from baselines.kinematic_fit import KinematicFit, joint_offset

__all__ = ["KeypointConfig", "KeypointEstimator", "TorchKinematics", "rotvec_to_matrix_torch"]

log = logging.getLogger(__name__)

DTYPE = torch.float64


def rotvec_to_matrix_torch(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula for rotation vectors (..., 3) -> (..., 3, 3), smooth at zero."""
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    theta = torch.sqrt(theta2 + 1e-24)
    small = theta2 < 1e-8
    # sin(t)/t and (1 - cos t)/t^2 with their Taylor series near zero
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / torch.where(small, 1.0, theta2))
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*rotvec.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a * k + b * (k @ k)


class TorchKinematics:
    """Forward kinematics of one ArticulatedObject in torch: camera_T_root (B, 4, 4) and joint
    states q (B, J) -> camera_T_part (B, P, 4, 4), differentiable in both."""

    def __init__(self, model: ArticulatedObject):
        self.model = model
        self.parents: list[int | None] = []
        self.offsets: list[torch.Tensor | None] = []
        self.joints: list[tuple[int, str, torch.Tensor] | None] = []
        for part in model.parts:
            if part.joint is None:
                self.parents.append(None)
                self.offsets.append(None)
                self.joints.append(None)
                continue
            joint = model.joints[part.joint]
            self.parents.append(model.parent_part(part))
            self.offsets.append(torch.as_tensor(joint_offset(model, joint), dtype=DTYPE))
            kind = "angular" if joint.is_angular else "prismatic" if joint.type is JointType.PRISMATIC else "fixed"
            self.joints.append((model.joint_index[joint.name], kind, torch.as_tensor(joint.axis, dtype=DTYPE)))
        self.frame_T_link = torch.as_tensor(np.stack([model.frame_T_link[n] for n in model.link_names]), dtype=DTYPE)
        self.part_of_link = [model.part_of_link[n] for n in model.link_names]

    def _motion(self, kind: str, axis: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """joint_T_child (B, 4, 4) for states q (B,)."""
        motion = torch.eye(4, dtype=q.dtype).repeat(len(q), 1, 1)
        if kind == "angular":
            motion[:, :3, :3] = rotvec_to_matrix_torch(q[:, None] * axis)
        elif kind == "prismatic":
            motion[:, :3, 3] = q[:, None] * axis
        return motion

    def part_poses(self, camera_T_root: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        poses: list[torch.Tensor] = []
        for parent, offset, joint in zip(self.parents, self.offsets, self.joints):
            if parent is None:
                poses.append(camera_T_root)
                continue
            index, kind, axis = joint
            poses.append(poses[parent] @ offset @ self._motion(kind, axis, q[:, index]))
        return torch.stack(poses, dim=1)

    def link_poses(self, camera_T_root: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """camera_T_link (B, L, 4, 4) in model.link_names order."""
        return self.part_poses(camera_T_root, q)[:, self.part_of_link] @ self.frame_T_link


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


def _slices(sorted_parts: np.ndarray) -> dict[int, tuple[int, int]]:
    """{part: (start, stop)} of the runs of a sorted part-index array."""
    parts, starts, counts = np.unique(sorted_parts, return_index=True, return_counts=True)
    return {int(p): (int(a), int(a + c)) for p, a, c in zip(parts, starts, counts)}


def _distinct_best(costs: np.ndarray, poses: np.ndarray, keep: int, scale: float,
                   min_angle_deg: float = 15.0, min_shift: float = 0.05) -> np.ndarray:
    """Indices of the ``keep`` lowest costs among poses (B, 4, 4) that differ from every better
    one kept by ``min_angle_deg`` or ``min_shift`` x scale (many starts end in the same place;
    keeping copies would crowd out the other basins)."""
    chosen: list[int] = []
    for i in np.argsort(costs, kind="stable"):
        if all(rotation_error_deg(poses[i], poses[j]) > min_angle_deg
               or np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3]) > min_shift * scale for j in chosen):
            chosen.append(int(i))
        if len(chosen) == keep:
            break
    return np.array(chosen, dtype=np.int64)


def start_rotations(seed: int = 0) -> np.ndarray:
    """Root rotations for global mode (144): the cube's 24 and the icosahedron's 60 twice (as is
    and turned by one seeded random rotation), so that every rotation lies within 41 degrees (median
    26) of some start."""
    icosahedral = Rotation.create_group("I").as_matrix()
    turn = Rotation.random(random_state=seed).as_matrix()
    return np.concatenate([cube_rotations(), icosahedral, turn @ icosahedral])


def cube_rotations() -> np.ndarray:
    """The 24 proper rotations mapping the cube onto itself (3, 3) each."""
    mats = []
    for perm in ((0, 1, 2), (1, 2, 0), (2, 0, 1), (1, 0, 2), (0, 2, 1), (2, 1, 0)):
        for signs in np.ndindex(2, 2, 2):
            m = np.zeros((3, 3))
            for row, (col, s) in enumerate(zip(perm, signs)):
                m[row, col] = 1.0 if s == 0 else -1.0
            if np.linalg.det(m) > 0:
                mats.append(m)
    return np.stack(mats)


@lru_cache(maxsize=1)
def _import_optimisers() -> None:
    """Build a throw-away Adam once per process: a process's first torch optimiser imports
    torch._dynamo (~1 s here). Done when the method is built, so an estimate's time leaves the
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

    # -------------------------------------------------------------- starts
    def _starts(self, model: ArticulatedObject, problem: dict, init: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Root rotations (B, 3, 3) and translations (B, 3) to start from."""
        cfg = self.config
        root_observed = problem["obs"][problem["obs_part"] == 0]
        obs_centroid = (root_observed if len(root_observed) else problem["obs"]).mean(axis=0)
        root_vertices = model.parts[0].mesh.vertices
        base_points = root_vertices if len(root_vertices) else np.concatenate(
            [m.vertices for m in model.part_mesh_in_base() if not m.is_empty])
        model_centroid = 0.5 * (base_points.min(0) + base_points.max(0))
        if init is not None:
            turns = [np.eye(3)] + [Rotation.from_rotvec(np.radians(25.0) * s * np.eye(3)[a]).as_matrix()
                                   for a in range(3) for s in (1.0, -1.0)]
            rotations = np.stack([t @ init[:3, :3] for t in turns])
            translations = np.stack([init[:3, 3] + init[:3, :3] @ model_centroid - r @ model_centroid for r in rotations])
            return rotations, translations
        rotations = list(start_rotations(cfg.seed))
        rotations += self._ransac_rotations(problem, model)
        rotations = np.stack(rotations)
        # the observed root points lie on its near side: put the root's box centre a fifth of its
        # depth (along the viewing ray, for each rotation) behind their centroid (the fraction
        # that lands closest on the built-in split: median error 6 % of the diagonal)
        ray = obs_centroid / max(np.linalg.norm(obs_centroid), 1e-12)
        depth = np.einsum("bij,nj,i->bn", rotations, base_points - model_centroid, ray)
        behind = 0.2 * (depth.max(axis=1) - depth.min(axis=1))
        translations = obs_centroid[None] + behind[:, None] * ray - rotations @ model_centroid
        return rotations, translations

    def _ransac_rotations(self, problem: dict, model: ArticulatedObject) -> list[np.ndarray]:
        """Root rotations of the best keypoint-match triples (seeded, batched Kabsch) of the part
        with the most matches, carried to the root at the zero configuration."""
        cfg = self.config
        if cfg.ransac_hypotheses <= 0 or not len(problem["kp_part"]):
            return []
        counts = np.bincount(problem["kp_part"], minlength=len(model.parts))
        part = int(np.argmax(counts))
        sel = problem["kp_part"] == part
        src, dst = problem["kp_model"][sel], problem["kp_obs"][sel]
        if len(src) < 3:
            return []
        rng = np.random.default_rng(cfg.seed)
        triples = np.stack([rng.choice(len(src), 3, replace=False) for _ in range(500)])
        poses = kabsch(src[triples], dst[triples])  # (H, 4, 4) camera_T_part
        moved = np.einsum("hij,nj->hni", poses[:, :3, :3], src) + poses[:, None, :3, 3]
        inliers = (np.linalg.norm(moved - dst[None], axis=-1) < 2 * cfg.robust_scale * model.diagonal).sum(-1)
        order = np.argsort(-inliers, kind="stable")[: cfg.ransac_hypotheses]
        part_T_base = np.linalg.inv(model.part_poses(np.array([float(j.clip(0.0)) for j in model.movable_joints]))[part])
        return [(poses[h] @ part_T_base)[:3, :3] for h in order]

    # -------------------------------------------------------------- optimisation
    def _rigid_screen(self, model: ArticulatedObject, problem: dict, rotations: np.ndarray,
                      translations: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray]:
        """A few Cauchy-weighted point-to-plane ICP steps (Gauss-Newton) of the root part's observed
        points for every start at once (batched nearest neighbours and 6x6 solves); returns the
        moved starts."""
        cfg = self.config
        root_points = problem["obs"][problem["obs_part"] == 0]
        if len(root_points) < 3 or not len(problem["samples"][0]):
            return rotations, translations
        rng = np.random.default_rng(cfg.seed)
        n_screen = max(cfg.chamfer_points // 2, 10)
        if len(root_points) > n_screen:
            root_points = root_points[rng.choice(len(root_points), n_screen, replace=False)]
        tree = NearestNeighbours(problem["samples"][0])
        model_normals = problem["normals"][0]
        sigma = cfg.robust_scale * model.diagonal
        poses = make_pose(rotations, translations)
        for _ in range(iterations):
            # Cauchy-weighted point-to-plane Gauss-Newton step per start, in the camera frame
            local = np.einsum("bji,bmj->bmi", poses[:, :3, :3], root_points[None] - poses[:, None, :3, 3])
            dist, index = tree.query(local)
            weights = 1.0 / (1.0 + (dist / sigma) ** 2)
            source = np.einsum("bij,bmj->bmi", poses[:, :3, :3], tree.points[index]) + poses[:, None, :3, 3]
            normal = np.einsum("bij,bmj->bmi", poses[:, :3, :3], model_normals[index])
            residual = np.einsum("bmi,bmi->bm", normal, source - root_points[None])
            jacobian = np.concatenate([np.cross(source, normal), normal], axis=-1)  # (B, M, 6)
            hessian = np.einsum("bmi,bm,bmj->bij", jacobian, weights, jacobian)
            hessian += 1e-6 * np.trace(hessian, axis1=1, axis2=2)[:, None, None] * np.eye(6)
            step = -np.linalg.solve(hessian, np.einsum("bmi,bm,bm->bi", jacobian, weights, residual)[..., None])[..., 0]
            delta = make_pose(rotvec_to_matrix(step[:, :3]), step[:, 3:])
            poses = delta @ poses
        return poses[:, :3, :3], poses[:, :3, 3]

    def _optimise(self, kin: TorchKinematics, problem: dict, rotations: np.ndarray, translations: np.ndarray,
                  q_start: np.ndarray, steps: int, n_obs: int, model: ArticulatedObject,
                  lbfgs: bool = False) -> tuple:
        """Adam over B restarts at once from root rotations (B, 3, 3), translations (B, 3) and joint
        states (B, J) (``lbfgs``: ``steps`` rounds of L-BFGS, re-associating between rounds);
        returns the final costs (B,), camera_T_root (B, 4, 4) and states (B, J)."""
        cfg = self.config
        rng = np.random.default_rng(cfg.seed)
        scale = model.diagonal
        obs_np, obs_part = problem["obs"], problem["obs_part"]
        if len(obs_np) > n_obs:
            pick = np.sort(rng.choice(len(obs_np), n_obs, replace=False))
            obs_np, obs_part = obs_np[pick], obs_part[pick]
        order = np.argsort(obs_part, kind="stable")
        obs_np, obs_part = obs_np[order], obs_part[order]
        obs_slices = _slices(obs_part)
        kp_slices = _slices(problem["kp_part"])
        obs = torch.as_tensor(obs_np, dtype=DTYPE)
        trees = {p: NearestNeighbours(problem["samples"][p]) for p in obs_slices}
        kp_model = torch.as_tensor(problem["kp_model"], dtype=DTYPE)
        kp_obs = torch.as_tensor(problem["kp_obs"], dtype=DTYPE)
        kp_w = torch.as_tensor(problem["kp_weight"], dtype=DTYPE)
        joints = model.movable_joints
        ranges = torch.as_tensor(model.joint_ranges(), dtype=DTYPE).reshape(-1, 2)
        span = (ranges[:, 1] - ranges[:, 0]).clamp(min=1e-12)
        bounded = torch.as_tensor([j.bounded for j in joints], dtype=torch.bool)
        b = len(rotations)
        q0 = torch.as_tensor(q_start, dtype=DTYPE).reshape(b, -1)
        frac = ((q0 - ranges[:, 0]) / span).clamp(1e-3, 1 - 1e-3)
        raw0 = torch.where(bounded, torch.logit(frac), q0)
        omega = torch.zeros(b, 3, dtype=DTYPE, requires_grad=True)
        tau = torch.zeros(b, 3, dtype=DTYPE, requires_grad=True)
        raw = raw0.clone().requires_grad_(True)
        r0 = torch.as_tensor(rotations, dtype=DTYPE)
        t0 = torch.as_tensor(translations, dtype=DTYPE)
        sigma = cfg.robust_scale * scale
        kp_norm = float(problem["kp_weight"].sum()) if len(problem["kp_weight"]) else 1.0

        def states(raw_q: torch.Tensor) -> torch.Tensor:
            squashed = ranges[:, 0] + span * torch.sigmoid(raw_q)
            return torch.where(bounded, squashed, raw_q)

        def root_pose() -> torch.Tensor:
            rotation = rotvec_to_matrix_torch(omega) @ r0
            translation = t0 + tau * scale
            top = torch.cat([rotation, translation[:, :, None]], dim=2)
            bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=DTYPE).expand(b, 1, 4)
            return torch.cat([top, bottom], dim=1)

        def nearest_model_points(poses: np.ndarray) -> torch.Tensor:
            """Each observed point's nearest model point of its part, in the part frame (B, M, 3),
            no gradient (KD-trees over the dense part samples)."""
            matched = np.empty((b, len(obs_np), 3))
            for part, (lo, hi) in obs_slices.items():
                rotation, translation = poses[:, part, :3, :3], poses[:, part, :3, 3]
                local = np.einsum("bji,bmj->bmi", rotation, obs_np[None, lo:hi] - translation[:, None])
                tree = trees[part]
                matched[:, lo:hi] = tree.points[tree.query(local)[1]]
            return torch.as_tensor(matched, dtype=DTYPE)

        def moved(poses: torch.Tensor, points: torch.Tensor, slices: dict, batched: bool) -> torch.Tensor:
            """Part-frame points moved into the camera by their part's pose, part slice by slice."""
            out = []
            for part, (lo, hi) in slices.items():
                rotation, translation = poses[:, part, :3, :3], poses[:, part, :3, 3]
                pts = points[:, lo:hi] if batched else points[lo:hi]
                spec = "bij,bmj->bmi" if batched else "bij,mj->bmi"
                out.append(torch.einsum(spec, rotation, pts) + translation[:, None])
            return torch.cat(out, dim=1)

        def loss_fn(matched: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
            camera_T_root = root_pose()
            q = states(raw)
            poses = kin.part_poses(camera_T_root, q)  # (B, P, 4, 4)
            # chamfer: held nearest model points moved onto the observed ones, Cauchy-robust
            # (quadratic near zero, logarithmic far out: far points still pull, outliers barely)
            gap = moved(poses, matched, obs_slices, True) - obs[None]
            per_restart = torch.log1p((gap * gap).sum(-1) / sigma ** 2).mean(-1)
            if kp_slices:
                r2 = ((moved(poses, kp_model, kp_slices, False) - kp_obs[None]) ** 2).sum(-1)
                gm = r2 / (r2 + sigma ** 2)
                per_restart = per_restart + cfg.keypoint_weight * (gm * kp_w).sum(-1) / kp_norm
            return per_restart, camera_T_root, q, poses

        with torch.no_grad():
            matched = nearest_model_points(kin.part_poses(root_pose(), states(raw)).numpy())
        if lbfgs:
            optimiser = torch.optim.LBFGS([omega, tau, raw], lr=1.0, max_iter=15, line_search_fn="strong_wolfe")

            def closure() -> torch.Tensor:
                optimiser.zero_grad()
                total = loss_fn(matched)[0].sum()
                total.backward()
                return total

            for _ in range(steps):
                optimiser.step(closure)
                with torch.no_grad():
                    matched = nearest_model_points(kin.part_poses(root_pose(), states(raw)).numpy())
            steps = 0
        optimiser = torch.optim.Adam([omega, tau, raw], lr=cfg.lr)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, max(steps, 1), eta_min=cfg.lr * 0.05)
        for step in range(steps):
            optimiser.zero_grad()
            per_restart, _, _, poses = loss_fn(matched)
            per_restart.sum().backward()
            optimiser.step()
            schedule.step()
            if (step + 1) % cfg.reassign_every == 0:
                matched = nearest_model_points(poses.detach().numpy())
        with torch.no_grad():
            matched = nearest_model_points(kin.part_poses(root_pose(), states(raw)).numpy())
            per_restart, camera_T_root, q, _ = loss_fn(matched)
        return per_restart.numpy(), camera_T_root.numpy(), q.numpy()

    # -------------------------------------------------------------- estimate
    def estimate(self, model: ArticulatedObject, observation: Observation) -> Estimate:
        start = time.perf_counter()
        cfg = self.config
        problem = self._problem(model, observation)
        kin = TorchKinematics(model)
        init = observation.init_root_pose
        rotations, translations = self._starts(model, problem, init)
        ranges = model.joint_ranges()
        fractions = [0.5] if init is None else [0.2, 0.5, 0.8]
        rot = np.repeat(rotations, len(fractions), axis=0)
        trans = np.repeat(translations, len(fractions), axis=0)
        q_start = np.tile(np.stack([ranges[:, 0] + f * (ranges[:, 1] - ranges[:, 0]) for f in fractions]),
                          (len(rotations), 1))
        # screen every start by a few rigid ICP steps of the root, then Adam on the best few
        # (jointly over root and joints), fewer and longer each stage, and polish the winner
        if len(rot) > cfg.screen_keep:
            rot, trans = self._rigid_screen(model, problem, rot, trans, cfg.screen_iterations)
        costs, roots, qs = self._optimise(kin, problem, rot, trans, q_start, 0,
                                          max(cfg.chamfer_points // 3, 10), model)
        # the survivors' joint states from a grid per joint (root outwards, chamfer of each child)
        survivors = _distinct_best(costs, roots, cfg.screen_keep, model.diagonal)
        fit = KinematicFit(model, problem["observed"], problem["samples"], model.diagonal, cfg.chamfer_points, cfg.seed)
        roots = roots[survivors]
        qs = np.stack([fit.solve_joints(root, None, cfg.joint_grid) for root in roots])
        costs = np.zeros(len(roots))
        for keep, steps, points in ((len(roots), cfg.screen2_steps, max(cfg.chamfer_points // 3, 10)),
                                    (cfg.keep, cfg.steps, cfg.chamfer_points)):
            survivors = _distinct_best(costs, roots, keep, model.diagonal)
            costs, roots, qs = self._optimise(kin, problem, roots[survivors, :3, :3], roots[survivors, :3, 3],
                                              qs[survivors], steps, points, model)
        best = int(np.argmin(costs))
        camera_T_root, q = roots[best], qs[best]
        if cfg.polish_rounds:
            _, roots2, qs2 = self._optimise(kin, problem, camera_T_root[None, :3, :3], camera_T_root[None, :3, 3],
                                            q[None], cfg.polish_rounds, 4 * cfg.chamfer_points, model, lbfgs=True)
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
