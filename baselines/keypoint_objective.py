"""The keypoint row's joint optimisation, batched over B restarts: the robust cost of root pose and
joint states (a Cauchy-robust chamfer of the observed points to their parts' model points plus
Geman-McClure keypoint distances, both scaled by ``robust_scale`` object diagonals), the restarts'
free variables and the Adam / L-BFGS loops that minimise it, re-associating nearest model points
between steps."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from artpose.geometry import NearestNeighbours
from artpose.model import ArticulatedObject
from baselines.torch_kinematics import DTYPE, TorchKinematics, rotvec_to_matrix_torch

if TYPE_CHECKING:
    from baselines.keypoint import KeypointConfig

__all__ = ["KeypointObjective", "Restarts", "optimise"]


def _slices(sorted_parts: np.ndarray) -> dict[int, tuple[int, int]]:
    """{part: (start, stop)} of the runs of a sorted part-index array."""
    parts, starts, counts = np.unique(sorted_parts, return_index=True, return_counts=True)
    return {int(p): (int(a), int(a + c)) for p, a, c in zip(parts, starts, counts)}


def _moved(poses: torch.Tensor, points: torch.Tensor, slices: dict, batched: bool) -> torch.Tensor:
    """Part-frame points moved into the camera by their part's pose, part slice by slice."""
    out = []
    for part, (lo, hi) in slices.items():
        rotation, translation = poses[:, part, :3, :3], poses[:, part, :3, 3]
        pts = points[:, lo:hi] if batched else points[lo:hi]
        spec = "bij,bmj->bmi" if batched else "bij,mj->bmi"
        out.append(torch.einsum(spec, rotation, pts) + translation[:, None])
    return torch.cat(out, dim=1)


class KeypointObjective:
    """The cost of B restarts' part poses given the keypoint problem (see KeypointEstimator): at
    most ``n_obs`` observed points (a seeded draw, sorted by part) with their parts' KD-trees over
    the dense model samples, the keypoint matches and their weights, and the joints' ranges for
    the sigmoid reparametrisation of bounded joint states."""

    def __init__(self, kin: TorchKinematics, problem: dict, model: ArticulatedObject, config: KeypointConfig,
                 n_obs: int):
        self.kin = kin
        self.config = config
        rng = np.random.default_rng(config.seed)
        self.scale = model.diagonal
        obs_np, obs_part = problem["obs"], problem["obs_part"]
        if len(obs_np) > n_obs:
            pick = np.sort(rng.choice(len(obs_np), n_obs, replace=False))
            obs_np, obs_part = obs_np[pick], obs_part[pick]
        order = np.argsort(obs_part, kind="stable")
        self.obs_np, obs_part = obs_np[order], obs_part[order]
        self.obs_slices = _slices(obs_part)
        self.kp_slices = _slices(problem["kp_part"])
        self.obs = torch.as_tensor(self.obs_np, dtype=DTYPE)
        self.trees = {p: NearestNeighbours(problem["samples"][p]) for p in self.obs_slices}
        self.kp_model = torch.as_tensor(problem["kp_model"], dtype=DTYPE)
        self.kp_obs = torch.as_tensor(problem["kp_obs"], dtype=DTYPE)
        self.kp_w = torch.as_tensor(problem["kp_weight"], dtype=DTYPE)
        joints = model.movable_joints
        self.ranges = torch.as_tensor(model.joint_ranges(), dtype=DTYPE).reshape(-1, 2)
        self.span = (self.ranges[:, 1] - self.ranges[:, 0]).clamp(min=1e-12)
        self.bounded = torch.as_tensor([j.bounded for j in joints], dtype=torch.bool)
        self.sigma = config.robust_scale * self.scale
        self.kp_norm = float(problem["kp_weight"].sum()) if len(problem["kp_weight"]) else 1.0

    def raw_states(self, q: torch.Tensor) -> torch.Tensor:
        """Unconstrained parameters (B, J) of joint states q (B, J): logits of the fraction of the
        range for bounded joints (kept off the limits), the states themselves otherwise."""
        frac = ((q - self.ranges[:, 0]) / self.span).clamp(1e-3, 1 - 1e-3)
        return torch.where(self.bounded, torch.logit(frac), q)

    def states(self, raw_q: torch.Tensor) -> torch.Tensor:
        """Joint states (B, J) of the unconstrained parameters (the inverse of :meth:`raw_states`)."""
        squashed = self.ranges[:, 0] + self.span * torch.sigmoid(raw_q)
        return torch.where(self.bounded, squashed, raw_q)

    def nearest_model_points(self, poses: np.ndarray) -> torch.Tensor:
        """Each observed point's nearest model point of its part, in the part frame (B, M, 3), for
        part poses (B, P, 4, 4); no gradient (KD-trees over the dense part samples)."""
        matched = np.empty((len(poses), len(self.obs_np), 3))
        for part, (lo, hi) in self.obs_slices.items():
            rotation, translation = poses[:, part, :3, :3], poses[:, part, :3, 3]
            local = np.einsum("bji,bmj->bmi", rotation, self.obs_np[None, lo:hi] - translation[:, None])
            tree = self.trees[part]
            matched[:, lo:hi] = tree.points[tree.query(local)[1]]
        return torch.as_tensor(matched, dtype=DTYPE)

    def cost(self, poses: torch.Tensor, matched: torch.Tensor) -> torch.Tensor:
        """Cost (B,) of part poses (B, P, 4, 4) with the held nearest model points ``matched``."""
        # chamfer: held nearest model points moved onto the observed ones, Cauchy-robust
        # (quadratic near zero, logarithmic far out: far points still pull, outliers barely)
        gap = _moved(poses, matched, self.obs_slices, True) - self.obs[None]
        per_restart = torch.log1p((gap * gap).sum(-1) / self.sigma ** 2).mean(-1)
        if self.kp_slices:
            r2 = ((_moved(poses, self.kp_model, self.kp_slices, False) - self.kp_obs[None]) ** 2).sum(-1)
            gm = r2 / (r2 + self.sigma ** 2)
            per_restart = per_restart + self.config.keypoint_weight * (gm * self.kp_w).sum(-1) / self.kp_norm
        return per_restart


class Restarts:
    """The free variables of B restarts from root rotations (B, 3, 3), translations (B, 3, metres)
    and joint states (B, J): a rotation vector applied before each start rotation, a translation
    step in object diagonals and the joints' unconstrained parameters."""

    def __init__(self, objective: KeypointObjective, rotations: np.ndarray, translations: np.ndarray,
                 q_start: np.ndarray):
        self.objective = objective
        b = len(rotations)
        q0 = torch.as_tensor(q_start, dtype=DTYPE).reshape(b, -1)
        raw0 = objective.raw_states(q0)
        self.omega = torch.zeros(b, 3, dtype=DTYPE, requires_grad=True)
        self.tau = torch.zeros(b, 3, dtype=DTYPE, requires_grad=True)
        self.raw = raw0.clone().requires_grad_(True)
        self.r0 = torch.as_tensor(rotations, dtype=DTYPE)
        self.t0 = torch.as_tensor(translations, dtype=DTYPE)

    @property
    def parameters(self) -> list[torch.Tensor]:
        return [self.omega, self.tau, self.raw]

    def root_pose(self) -> torch.Tensor:
        """camera_T_root (B, 4, 4)."""
        b = len(self.r0)
        rotation = rotvec_to_matrix_torch(self.omega) @ self.r0
        translation = self.t0 + self.tau * self.objective.scale
        top = torch.cat([rotation, translation[:, :, None]], dim=2)
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=DTYPE).expand(b, 1, 4)
        return torch.cat([top, bottom], dim=1)

    def loss(self, matched: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(cost (B,), camera_T_root (B, 4, 4), joint states (B, J), part poses (B, P, 4, 4))."""
        camera_T_root = self.root_pose()
        q = self.objective.states(self.raw)
        poses = self.objective.kin.part_poses(camera_T_root, q)  # (B, P, 4, 4)
        return self.objective.cost(poses, matched), camera_T_root, q, poses

    def matches(self) -> torch.Tensor:
        """The nearest model points at the current variables (no gradient)."""
        with torch.no_grad():
            poses = self.objective.kin.part_poses(self.root_pose(), self.objective.states(self.raw))
            return self.objective.nearest_model_points(poses.numpy())


def _lbfgs_rounds(restarts: Restarts, matched: torch.Tensor, rounds: int) -> torch.Tensor:
    """``rounds`` L-BFGS rounds (15 iterations each), re-associating after each; the last matches."""
    optimiser = torch.optim.LBFGS(restarts.parameters, lr=1.0, max_iter=15, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        optimiser.zero_grad()
        total = restarts.loss(matched)[0].sum()
        total.backward()
        return total

    for _ in range(rounds):
        optimiser.step(closure)
        matched = restarts.matches()
    return matched


def _adam_steps(restarts: Restarts, matched: torch.Tensor, steps: int, config: KeypointConfig) -> None:
    """``steps`` Adam steps on a cosine schedule, re-associating every ``config.reassign_every``."""
    optimiser = torch.optim.Adam(restarts.parameters, lr=config.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, max(steps, 1), eta_min=config.lr * 0.05)
    for step in range(steps):
        optimiser.zero_grad()
        per_restart, _, _, poses = restarts.loss(matched)
        per_restart.sum().backward()
        optimiser.step()
        schedule.step()
        if (step + 1) % config.reassign_every == 0:
            matched = restarts.objective.nearest_model_points(poses.detach().numpy())


def optimise(objective: KeypointObjective, rotations: np.ndarray, translations: np.ndarray, q_start: np.ndarray,
             steps: int, lbfgs: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Adam over B restarts at once from root rotations (B, 3, 3), translations (B, 3) and joint
    states (B, J) (``lbfgs``: ``steps`` rounds of L-BFGS, re-associating between rounds);
    returns the final costs (B,), camera_T_root (B, 4, 4) and states (B, J)."""
    restarts = Restarts(objective, rotations, translations, q_start)
    matched = restarts.matches()
    if lbfgs:
        matched = _lbfgs_rounds(restarts, matched, steps)
        steps = 0
    _adam_steps(restarts, matched, steps, objective.config)
    with torch.no_grad():
        matched = restarts.matches()
        per_restart, camera_T_root, q, _ = restarts.loss(matched)
    return per_restart.numpy(), camera_T_root.numpy(), q.numpy()
