"""Hyper-parameters of ReAPER: one dataclass, every field documented, and named presets.

Point coordinates fed to the network are normalised: centred on the target centroid and divided by
the object's scale (model part bounding-box diagonal), so one network serves 0.15 m eyeglasses and
1 m cabinets alike. Radii below are in those normalised units.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from artpose.errors import ConfigError
from artpose.options import check_kinds, check_ranges

SOURCE_EMBEDDINGS = ("current", "initial")
"""what episodes embed the source at: its current pose every step, or its initial pose once
(policies.rollout.run_episodes)."""

__all__ = ["ReaperConfig", "SOURCE_EMBEDDINGS", "PRESETS", "get_config", "config_from_dict", "parse_overrides"]


@dataclass(frozen=True)
class ReaperConfig:
    # ---- network
    encoder: str = "pointnet2"
    """'pointnet2' (set abstraction: FPS, ball query, grouping, shared MLP, max-pool) or 'pointnet'."""
    num_points: int = 256
    """points per cloud (source and target) given to the encoder; clouds are resampled to this."""
    sa_npoints: tuple[int, ...] = (32, 8)
    """centroids chosen by farthest point sampling in each set-abstraction level."""
    sa_radius: tuple[float, ...] = (0.15, 0.35)
    """ball-query radius of each level (normalised units: fraction of the object diagonal)."""
    sa_nsample: tuple[int, ...] = (16, 8)
    """neighbours grouped per centroid in each level."""
    sa_mlps: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128))
    """shared-MLP widths of each level."""
    global_mlp: tuple[int, ...] = (128, 256)
    """MLP of the final global set abstraction (or of the plain PointNet); its last width is the
    embedding size (the paper: 2048)."""
    residual: bool = True
    """add the residual branch: every target point grouped with its nearest moved-source point; the
    offsets, in coarse units and in units of the current level's step ('zoomed'), go through a
    shared MLP, max- and mean-pooled. It shows the network the misalignment at every scale."""
    residual_mlp: tuple[int, ...] = (64, 128)
    """shared-MLP widths of the residual branch (its embedding is 2 x the last width)."""
    level_scale: tuple[float, ...] = (0.032, 0.016, 0.008, 0.004, 0.002, 0.001, 0.0005, 0.00025)
    """zoom of the residual offsets per level (normalised units): the MDP's translation step
    fractions (artpose.actions.MagnitudeSchedule.translation_frac)."""
    residual_points: int = 0
    """target points of the residual branch (point-to-plane residuals, Gauss-Newton row) when more
    than num_points, drawn with repetition if the target has fewer; 0 = the encoder's num_points.
    Not part of the architecture: ReaperRegistrar uses this value unless given its own
    (``residual_points``)."""
    dense_points: int = 1024
    """source points of the residual branch's dense copy in training (its points and normals give
    the point-to-plane residuals); training problems sample the root mesh with
    max(1024, dense_points) points. Not part of the architecture: ReaperRegistrar takes its own
    (``dense_points``). The sparser the copy, the more the sampling biases the point-to-plane
    objective (its fixed point moves off the truth on box-like parts)."""
    source_embedding: str = "current"
    """what the encoder embeds the source at in training episodes and batches, and the registrar's
    default: "current" (its pose at each state, the paper's state) or "initial" (its episode's
    initial pose, embedded once per episode; policies.rollout.run_episodes). Not part of the
    architecture."""
    normals: str = "pca"
    """normals of the residual branch's dense copy: "pca" (of each point's 12 nearest source
    points: what a bare point cloud allows) or "mesh" (the sampled triangles' own normals: exact,
    no neighbour search). Training problems carry mesh normals; at inference the Estimator passes
    the root samples' normals to the registrar (``source_normals``); without them it hands the
    clouds to the point-cloud checkpoint (``point_cloud_checkpoint``), or estimates PCA normals.
    Not part of the architecture."""
    head_hidden: int = 256
    """hidden width of the state MLP shared by the rotation, translation and value heads."""
    num_levels: int = 8
    """number of coarse-to-fine step-magnitude levels of the MDP (artpose.actions.MagnitudeSchedule;
    the level is part of the state)."""
    # ---- episodes
    max_steps: int = 40
    """step budget of one episode (a step applies one rotation and one translation primitive)."""
    level_budget: int = 3
    """moves per magnitude level after which the agent takes stop (refine) itself at inference and
    evaluation (0 = only when both heads say none); bounds an episode to 8 x this many steps."""
    init_max_angle_deg: float = 30.0
    """initial rotation error of training episodes: uniform in [0, this] degrees."""
    init_max_translation: float = 0.05
    """initial translation error of training episodes: uniform in [0, this] x object diagonal."""
    # ---- imitation (paper 3.1, Eq. 1)
    imitation_steps: int = 1500
    """gradient steps of imitation learning."""
    batch_size: int = 32
    """minibatch size (the paper: 32)."""
    lr: float = 2e-3
    """Adam learning rate of imitation learning."""
    lr_final_frac: float = 1.0
    """cosine decay of the imitation learning rate from lr to lr x this over imitation_steps
    (1 = constant)."""
    lambda_r: float = 0.3
    """weight of the rotation cross-entropy in Eq. 1."""
    lambda_t: float = 0.7
    """weight of the translation cross-entropy in Eq. 1."""
    soft_label_temperature: float = 0.0
    """0: Eq. 1 on the expert's hard labels. > 0: soft labels, per head softmax of the candidates'
    gains (pose distance to the truth now minus after the move; none = 0) divided by this x the
    head's largest |gain| at that state, so near-ties between moves no longer give arbitrary labels."""
    expert: str = "truth"
    """who labels the imitation data: 'truth' (the paper's: the move nearest the true pose, by mean
    point displacement), 'plane' (the truth too, but measuring only the displacement of the source
    points near the observation along their normals, i.e. what a partial view can show) or
    'chamfer' (the move that lowers the target-to-source chamfer most, what the greedy agent does)
    from level ``chamfer_expert_from_level`` on, truth before."""
    chamfer_expert_from_level: int = 0
    """first magnitude level labelled by the chamfer expert when ``expert`` is 'chamfer'."""
    dagger_beta_decay: float = 0.5
    """DAgger mixing: beta (probability the expert acts during data collection) is multiplied by
    this after each round; beta starts at 1 (pure expert)."""
    dagger_rounds: int = 5
    """data-collection rounds spread evenly over the imitation steps."""
    episodes_per_round: int = 64
    """episodes rolled out (and expert-labelled at every visited state) per DAgger round."""
    dagger_level_budget: bool = False
    """DAgger rollouts also refine after ``level_budget`` moves per level, as the registrar does, so
    the student is taught the states that follow its forced stops (every visited state keeps the
    expert's label, forced stops included)."""
    buffer_size: int = 40000
    """most recent labelled states kept for imitation minibatches."""
    # ---- reinforcement learning (paper 3.2, Eq. 2), PPO
    rl_steps: int = 20
    """PPO iterations (each: rollout of rl_episodes episodes, then rl_epochs passes)."""
    rl_episodes: int = 16
    """episodes per PPO rollout."""
    rl_epochs: int = 3
    """optimisation passes over each rollout."""
    rl_lr: float = 1e-4
    """Adam learning rate of PPO."""
    eta: float = 0.5
    """reward magnitude of Eq. 2."""
    gamma: float = 0.95
    """discount factor."""
    gae_lambda: float = 0.9
    """GAE parameter."""
    clip: float = 0.2
    """PPO ratio clipping."""
    value_coef: float = 0.5
    """weight of the value loss."""
    entropy_coef: float = 0.005
    """weight of the entropy bonus."""
    rl_level_budget: bool = False
    """PPO rollouts also refine after ``level_budget`` moves per level, as the registrar does; those
    forced stops are transitions of the environment and are left out of the policy loss."""
    bc_coef: float = 0.5
    """weight of an Eq.-1 imitation term kept in the PPO loss so fine-tuning does not forget the
    expert (0 disables it)."""
    # ---- bookkeeping
    seed: int = 0
    """seed of every random generator in training."""
    checkpoint_every: int = 500
    """imitation steps (or 10 x PPO iterations) between resumable checkpoints."""
    num_train_cases: int = 0
    """train cases used (0 = all of the split)."""
    exclude_categories: tuple[str, ...] = ()
    """categories left out of training (for the held-out-category experiment)."""

    @property
    def chamfer_expert_from(self) -> int | None:
        """First level the chamfer expert labels (None: the truth expert labels every level)."""
        return self.chamfer_expert_from_level if self.expert == "chamfer" else None

    def __post_init__(self) -> None:
        check_kinds(self)
        from artpose.actions import MagnitudeSchedule

        levels = MagnitudeSchedule().num_levels
        if self.num_levels != levels:
            raise ConfigError(f"num_levels: expected {levels}, the MDP's magnitude levels (fewer at inference: "
                              f"the registrar's levels option), got {self.num_levels}")
        check_ranges(self, _RANGES)
        if self.encoder not in ("pointnet2", "pointnet"):
            raise ConfigError(f"encoder: expected 'pointnet2' or 'pointnet', got {self.encoder!r}")
        if self.source_embedding not in SOURCE_EMBEDDINGS:
            raise ConfigError(f"source_embedding: expected one of {SOURCE_EMBEDDINGS}, got {self.source_embedding!r}")
        if self.normals not in ("pca", "mesh"):
            raise ConfigError(f"normals: expected 'pca' or 'mesh', got {self.normals!r}")
        if self.expert not in ("truth", "plane", "chamfer") or not 0 <= self.chamfer_expert_from_level < self.num_levels:
            raise ConfigError(f"expert: expected 'truth', 'plane' or 'chamfer' and 0 <= chamfer_expert_from_level < {self.num_levels}, "
                              f"got {self.expert!r}, {self.chamfer_expert_from_level}")
        n = len(self.sa_npoints)
        if not (len(self.sa_radius) == len(self.sa_nsample) == len(self.sa_mlps) == n):
            raise ConfigError("sa_npoints, sa_radius, sa_nsample, sa_mlps: expected one entry per level, "
                              f"got lengths {n}, {len(self.sa_radius)}, {len(self.sa_nsample)}, {len(self.sa_mlps)}")
        if any(a >= self.num_points for a in self.sa_npoints[:1]) or list(self.sa_npoints) != sorted(self.sa_npoints, reverse=True):
            raise ConfigError(f"sa_npoints: expected decreasing counts below num_points={self.num_points}, got {self.sa_npoints}")
        if len(self.level_scale) != self.num_levels:
            raise ConfigError(f"level_scale: expected {self.num_levels} values (one per level), got {len(self.level_scale)}")
        if self.num_points < 8 or self.max_steps < 1 or self.batch_size < 1 or self.dense_points < 16:
            raise ConfigError("num_points >= 8, max_steps >= 1, batch_size >= 1 and dense_points >= 16 expected, "
                              f"got {self.num_points}, {self.max_steps}, {self.batch_size}, {self.dense_points}")

    @property
    def feature_dim(self) -> int:
        return self.global_mlp[-1]

    def architecture(self) -> dict[str, Any]:
        """The fields that decide the shapes of the network's weights."""
        keys = ("encoder", "sa_npoints", "sa_radius", "sa_nsample", "sa_mlps",
                "global_mlp", "residual", "residual_mlp", "head_hidden", "num_levels")
        return {k: _plain(getattr(self, k)) for k in keys}

    def to_dict(self) -> dict[str, Any]:
        return {k: _plain(v) for k, v in asdict(self).items()}


_RANGES = (  # (fields, bound, ">" or ">="): every value of the field (every entry of a tuple) within it
    (("num_points", "sa_npoints", "sa_nsample", "sa_mlps", "global_mlp", "residual_mlp", "head_hidden", "batch_size",
      "dagger_rounds", "episodes_per_round", "buffer_size", "rl_episodes", "rl_epochs", "checkpoint_every",
      "max_steps"), 1, ">="),
    (("seed", "imitation_steps", "rl_steps", "residual_points", "level_budget", "num_train_cases",
      "soft_label_temperature", "dagger_beta_decay", "eta", "value_coef", "entropy_coef", "bc_coef", "clip",
      "gamma", "gae_lambda", "init_max_angle_deg", "init_max_translation", "lambda_r", "lambda_t"), 0, ">="),
    (("sa_radius", "level_scale", "lr", "rl_lr", "lr_final_frac"), 0, ">"),
)


def _plain(value: Any) -> Any:
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def _tuplify(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_tuplify(v) for v in value)
    return value


def config_from_dict(data: dict[str, Any]) -> ReaperConfig:
    """A config from ``to_dict`` output; unknown keys raise ConfigError."""
    names = {f.name for f in fields(ReaperConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"config: unknown fields {unknown}; expected a subset of {sorted(names)}")
    return ReaperConfig(**{k: _tuplify(v) for k, v in data.items()})


_SHIPPED_RECIPE = dict(imitation_steps=4000, rl_steps=0, dagger_rounds=8, episodes_per_round=128, lr_final_frac=0.05,
                       soft_label_temperature=0.25, dense_points=4096, residual_points=512)
"""the training recipe of both shipped checkpoints over the default network: imitation only (4000
steps, 8 DAgger rounds of 128 episodes, cosine decay to 5 % of the learning rate, soft labels),
a 4096-point dense source and 512 residual target points."""

PRESETS: dict[str, ReaperConfig] = {
    # small network that runs fast on a CPU
    "default": ReaperConfig(),
    # the shipped policies/checkpoints/reaper-default.pt: the default network, the shipped recipe, mesh normals
    "reaper-default": ReaperConfig(**_SHIPPED_RECIPE, normals="mesh"),
    # the shipped policies/checkpoints/reaper-pca.pt (bare point clouds): the same recipe with PCA normals
    "reaper-pca": ReaperConfig(**_SHIPPED_RECIPE),
    # plain PointNet encoder (ablation)
    "pointnet": ReaperConfig(encoder="pointnet"),
    # the paper's width: 2048-d final layer (exists as config; not trained here)
    "paper": ReaperConfig(num_points=1024, sa_npoints=(512, 128), sa_radius=(0.1, 0.25), sa_nsample=(32, 64),
                          sa_mlps=((64, 64, 128), (128, 128, 256)), global_mlp=(256, 512, 2048), head_hidden=512),
    # seconds-long runs for tests and smoke checks
    "tiny": ReaperConfig(num_points=64, sa_npoints=(16, 4), sa_nsample=(8, 4), sa_mlps=((8, 16), (16, 32)),
                         global_mlp=(32,), residual_mlp=(16,), head_hidden=32, max_steps=8, imitation_steps=20, dagger_rounds=2,
                         episodes_per_round=4, rl_steps=2, rl_episodes=2, rl_epochs=1, checkpoint_every=10),
}


def get_config(preset: str = "default", **overrides: Any) -> ReaperConfig:
    """A preset with some fields replaced; unknown presets or fields raise ConfigError."""
    if preset not in PRESETS:
        raise ConfigError(f"preset {preset!r}: expected one of {sorted(PRESETS)}")
    names = {f.name for f in fields(ReaperConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ConfigError(f"config overrides: unknown fields {unknown}")
    return replace(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})


def parse_overrides(items) -> dict[str, Any]:
    """``["field=json", ...]`` (the CLI's ``--set``) -> {field: value}; lists become tuples. A malformed
    item raises ConfigError; unknown fields are left for :func:`get_config` to reject."""
    import json

    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = str(item).partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"--set {item!r}: expected FIELD=VALUE")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text  # a bare string, e.g. --set encoder=pointnet
        out[name.strip()] = _tuplify(value)
    return out
