"""Configurations of the classical methods: one frozen dataclass per registrar and per whole method.

Each validates itself when made (a bad value raises ConfigError naming the field) by building what
it configures, and builds it with ``build``: registrars take the method's seed, whole methods its
name. Registered as kinds by :func:`baselines.methods.register`; the named methods that use them
are presets in ``artpose/methods.toml``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

__all__ = ["IcpConfig", "KissConfig", "GreedyConfig", "FpfhConfig", "FpfhIcpConfig", "DenseMethodConfig",
           "KeypointMethodConfig", "SearchConfig", "SearchMethodConfig"]


def _registrar_options(config: Any) -> dict[str, Any]:
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}


def _seeded(settings: Any, default: type, seed: int) -> Any:
    """``settings`` (``default()`` when none) with the method's seed."""
    return dataclasses.replace(settings if settings is not None else default(), seed=seed)


class _CheckedByBuilding:
    """A registrar configuration whose checks are its registrar's: made once when it is made."""

    def __post_init__(self) -> None:
        self.build(0)


@dataclass(frozen=True)
class IcpConfig(_CheckedByBuilding):
    """Open3D ICP from the init (:class:`baselines.icp.Open3DICP`; its ``direction`` and
    ``restart_deg`` options, experiments that never became defaults, are left to code that builds
    the registrar itself)."""

    variant: str = "point-to-plane"
    """"point-to-plane" (model normals from ``normal_neighbours`` nearest points) or "point-to-point"."""
    robust_kernel: str | None = "tukey"
    """loss of the point-to-plane stages: "tukey", "huber" or none (plain least squares)."""
    scale: float | None = None
    """object size in metres that distances are relative to; none: the source cloud's diagonal."""
    max_iterations: int | None = None
    """ICP iterations at most over all stages; none: the stages' sum."""
    tolerance_deg: float = 0.05
    """convergence: the last iteration turned the pose less than this (degrees) ..."""
    tolerance: float = 1e-3
    """... and moved it less than this fraction of the scale."""
    normal_neighbours: int = 20
    """nearest points of each model normal estimate (point-to-plane)."""
    max_points: int | None = 1024
    """observed points used at most (even stride); none keeps all."""
    divergence_ratio: float | None = 1.1
    """a final pose whose chamfer exceeds this times the best visited one is replaced by it; none: off."""

    needs_init: ClassVar[bool] = True

    def build(self, seed: int) -> Any:
        from baselines.icp import Open3DICP

        return Open3DICP(**_registrar_options(self))


@dataclass(frozen=True)
class KissConfig(_CheckedByBuilding):
    """KISS-ICP's registration from the init (:class:`baselines.kiss.KissICPRegistrar`; its
    ``direction`` option is left to code that builds the registrar itself)."""

    scale: float | None = None
    """object size in metres that voxels are relative to; none: the source cloud's diagonal."""
    max_iterations: int | None = None
    """KISS-ICP iterations at most over all stages; none: the stages' sum."""
    chunk: int = 2
    """KISS-ICP iterations per call; a chunk moving the pose less than the tolerances ends a stage."""
    max_points_per_voxel: int = 10
    """points kept per voxel of the model's map."""
    tolerance_deg: float = 0.1
    """a chunk turning the pose less than this (degrees) ..."""
    tolerance: float = 1e-3
    """... and moving it less than this fraction of the scale ends its stage."""
    max_threads: int = 1
    """KISS-ICP's threads."""
    frame_voxel: float = 1.0
    """voxel of the observed frame's downsampling, relative to the stage's voxel."""

    needs_init: ClassVar[bool] = True

    def build(self, seed: int) -> Any:
        from baselines.kiss import KissICPRegistrar

        return KissICPRegistrar(**_registrar_options(self))


@dataclass(frozen=True)
class GreedyConfig(_CheckedByBuilding):
    """Greedy chamfer descent over the MDP's 12 moves (:class:`baselines.greedy.GreedyAgent`; its
    two-sided and exact-distance scorers, experiments that never became defaults, are left to code
    that builds the agent itself, as benchmarks/bench_greedy.py does)."""

    max_steps: int = 400
    """moves at most; running out gives converged false."""
    num_points: int | tuple[int, ...] | None = None
    """observed points scored per candidate move, one count or one per magnitude level; none: 256 on
    the coarse half of the levels, 1024 on the fine half."""
    max_source_points: int = 4096
    """model points in the nearest-neighbour structure."""
    field_resolution: tuple[float, ...] | None = None
    """voxels per scale of the distance field, one per level (0: exact at that level); none: 16 on
    the first two levels, 32 after."""
    scale: float | None = None
    """object size in metres the moves are scaled by; none: the source cloud's diagonal."""
    inlier_frac: float = 0.02
    """inlier distance of the reported fitness, a fraction of the scale."""

    needs_init: ClassVar[bool] = True

    def build(self, seed: int) -> Any:
        from baselines.greedy import GreedyAgent

        return GreedyAgent(**_registrar_options(self), seed=seed)


@dataclass(frozen=True)
class FpfhConfig(_CheckedByBuilding):
    """FPFH features + RANSAC global registration (:class:`baselines.fpfh.FPFHRansac`)."""

    scale: float | None = None
    """object size in metres; none: the source cloud's diagonal."""
    voxel: float = 0.05
    """downsampling voxel, a fraction of the scale; feature radii and thresholds follow it."""
    max_iterations: int = 100_000
    """RANSAC hypotheses at most."""
    confidence: float = 0.999
    """RANSAC's stopping confidence."""
    min_fitness: float = 0.3
    """a best pose with a smaller inlier fraction is reported as not converged."""
    mutual_filter: bool = False
    """keep only mutual feature matches."""
    threads: int = 1
    """Open3D threads of RANSAC (1: the same seed gives the same pose; 0: Open3D's default)."""

    needs_init: ClassVar[bool] = False

    def build(self, seed: int) -> Any:
        from baselines.fpfh import FPFHRansac

        return FPFHRansac(seed, **_registrar_options(self))


@dataclass(frozen=True)
class FpfhIcpConfig:
    """A global FPFH+RANSAC pose refined by point-to-plane ICP (:class:`artpose.registration.GlobalThenLocal`)."""

    fpfh: FpfhConfig = field(default_factory=FpfhConfig)
    """the global registration"""
    icp: IcpConfig = field(default_factory=IcpConfig)
    """the local refinement from its pose"""

    needs_init: ClassVar[bool] = False

    def build(self, seed: int) -> Any:
        from artpose.registration import GlobalThenLocal

        return GlobalThenLocal(self.fpfh.build(seed), self.icp.build(seed))


@dataclass(frozen=True)
class DenseMethodConfig:
    """Dense FPFH correspondences, per-part RANSAC, joint-constrained refinement
    (:class:`baselines.dense.DenseEstimator`): by a child solver, or by its own least squares when
    ``children`` is none."""

    dense: Any = None
    """the correspondence and RANSAC settings (:class:`baselines.dense.DenseConfig`); none: its defaults"""
    children: Any = field(default=None, metadata={"role": "children"})
    """the refinement's child solver, started from the chosen candidate; none: scipy least squares"""
    seed: int = 0
    """seeds RANSAC, the samples and the child solver"""

    needs_init: ClassVar[bool] = False

    def __post_init__(self) -> None:
        from baselines.dense import DenseConfig

        object.__setattr__(self, "dense", _seeded(self.dense, DenseConfig, self.seed))

    def build(self, name: str) -> Any:
        from baselines.dense import DenseEstimator

        children = None if self.children is None else dataclasses.replace(self.children, seed=self.seed)
        estimator = DenseEstimator(self.dense, child_solver=children)
        estimator.name = name
        return estimator


@dataclass(frozen=True)
class KeypointMethodConfig:
    """FPS keypoints with FPFH descriptors and a torch joint optimisation of root pose and joint
    states (:class:`baselines.keypoint.KeypointEstimator`)."""

    keypoint: Any = None
    """the method's settings (:class:`baselines.keypoint.KeypointConfig`); none: its defaults"""
    seed: int = 0
    """seeds the samples and RANSAC"""

    needs_init: ClassVar[bool] = False

    def __post_init__(self) -> None:
        from baselines.keypoint import KeypointConfig

        object.__setattr__(self, "keypoint", _seeded(self.keypoint, KeypointConfig, self.seed))

    def build(self, name: str) -> Any:
        from baselines.keypoint import KeypointEstimator

        estimator = KeypointEstimator(self.keypoint)
        estimator.name = name
        return estimator


ROTATION_GROUPS = ("cube", "icosahedral", "icosahedral-2")


@dataclass(frozen=True)
class SearchConfig:
    """The settings of the global search (:class:`baselines.search_method.SearchEstimator`):
    hypotheses, their verification, how many are refined."""

    rotations: str = "icosahedral-2"
    """start rotations without an up vector: "cube" (24), "icosahedral" (60) or "icosahedral-2"
    (120: the 60 and the 60 turned by a seeded rotation)"""
    yaw_steps: int = 12
    """with an up vector: start rotations about it, evenly spaced"""
    tilts: int = 0
    """with an up vector: each yaw also tilted towards this many directions (0: upright only)"""
    tilt_deg: float = 5.0
    """the tilt of those extra starts, degrees"""
    depths: tuple[float, ...] = (0.2, 0.5)
    """each start rotation placed with the model's centre these fractions of its depth (along the
    viewing ray) behind the observed root points' centroid"""
    points: int = 150
    """observed root points the coarse ICP steps use at most"""
    iterations: int = 8
    """coarse point-to-plane ICP steps of every start"""
    robust_scale: float = 0.05
    """scale of the coarse steps' Cauchy weights, a fraction of the object diagonal"""
    grid_cells: int = 32
    """voxels along the model's longest side of the coarse steps' nearest-point lookup (0: exact KD-tree)"""
    exact_iterations: int = 3
    """exact (KD-tree) ICP steps of the distinct hypotheses after the looked-up ones"""
    verify: int = 24
    """distinct hypotheses (lowest root fit first) given joint scans and a whole-object score"""
    check_points: int = 128
    """observed points per part in the whole-object score"""
    scan_states: int = 12
    """states of each joint's coarse scan in the verification"""
    free_margin: float = 0.02
    """depth tolerance of the free-space term, a fraction of the object diagonal"""
    free_weight: float = 0.05
    """weight of the free-space term (share of seen-through model points) beside the fit (diagonals)"""
    refine_top: int = 2
    """hypotheses refined by the refine method at most, best score first"""
    refine_ratio: float = 1.5
    """besides the best, only those scoring within this factor of its score are refined"""
    ambiguity: float = 1.1
    """the estimate is ambiguous when the runner-up's refined score is within this factor of the best's ..."""
    ambiguity_floor: float = 0.003
    """... or within this much of it (object diagonals: the scores of one pose vary by that much)"""
    report: int = 5
    """hypotheses written to the estimate at most (best first)"""
    seed: int = 0
    """seeds the model samples"""

    def __post_init__(self) -> None:
        from artpose.errors import ConfigError
        from artpose.options import check_number

        if self.rotations not in ROTATION_GROUPS:
            raise ConfigError(f"rotations: expected one of {', '.join(ROTATION_GROUPS)}, got {self.rotations!r}")
        for name in ("yaw_steps", "points", "iterations", "verify", "check_points", "scan_states", "refine_top",
                     "report"):
            check_number(name, getattr(self, name), integer=True, low=1)
        for name in ("tilts", "grid_cells", "exact_iterations", "seed"):
            check_number(name, getattr(self, name), integer=True, low=0)
        for name in ("tilt_deg", "free_margin", "free_weight", "ambiguity_floor"):
            check_number(name, getattr(self, name), low=0)
        check_number("robust_scale", self.robust_scale, low=0, op=">")
        if not self.depths or not all(isinstance(d, (int, float)) and 0.0 <= d <= 1.0 for d in self.depths):
            raise ConfigError(f"depths: expected one or more fractions in [0, 1], got {self.depths!r}")
        for name in ("refine_ratio", "ambiguity"):
            check_number(name, getattr(self, name), low=1)


@dataclass(frozen=True)
class SearchMethodConfig:
    """A global method: the search's root-pose hypotheses refined by a refine method from each
    (:class:`baselines.search_method.SearchEstimator`)."""

    refine: Any = field(default=None, metadata={"role": "method"})
    """the method that refines each chosen hypothesis as an initial root pose (a preset name or table)"""
    search: SearchConfig = field(default_factory=SearchConfig)
    """the hypotheses, their verification and how many are refined (a table of the fields that differ)"""
    seed: int = 0
    """seeds the search and the refine method"""

    needs_init: ClassVar[bool] = False

    def __post_init__(self) -> None:
        from artpose.errors import ConfigError

        if self.refine is None:
            raise ConfigError("SearchMethodConfig: expected a refine method configuration")
        if getattr(self.refine, "needs_init", True) is not True:
            raise ConfigError("SearchMethodConfig: expected a refine method (one that refines an init) as refine")
        search = SearchConfig(**self.search) if isinstance(self.search, dict) else self.search
        object.__setattr__(self, "search", _seeded(search, SearchConfig, self.seed))

    def build(self, name: str) -> Any:
        from baselines.search_method import SearchEstimator

        refine = dataclasses.replace(self.refine, seed=self.seed).build(name)
        return SearchEstimator(refine, self.search, name)
