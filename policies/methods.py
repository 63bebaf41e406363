"""The learned methods' configuration: :class:`ReaperRegistrarConfig`, the ``reaper`` registrar kind.

Entry point ``artpose.methods`` -> :func:`register`. The named methods that use it (``reaper``,
``reaper+gtsam``, ``reaper+energy``, ``reaper-fast``) are presets in ``artpose/methods.toml``.
Nothing here imports torch: the registrar is made by ``build``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, fields
from typing import Any, ClassVar

from artpose.errors import ConfigError
from artpose.options import check_number

__all__ = ["register", "ReaperRegistrarConfig"]

SOURCE_EMBEDDINGS = ("current", "initial")


@dataclass(frozen=True)
class ReaperRegistrarConfig:
    """The trained ReAPER policy registering the root part from the init
    (:class:`policies.registrar.ReaperRegistrar`); none means the checkpoint's own value."""

    checkpoint: str | None = None
    """checkpoint path; none: the shipped policies/checkpoints/reaper-default.pt"""
    max_steps: int | None = None
    """policy steps at most (each up to one rotation and one translation move); none: the checkpoint's"""
    levels: int | None = None
    """magnitude levels an episode runs, the first ones of the MDP's schedule; none: all of the
    checkpoint's; fewer end at a coarser step (faster, less accurate without a polish)"""
    level_budget: int | None = None
    """moves per level before the agent refines itself (0: only when the network says none twice);
    none: the checkpoint's"""
    source_embedding: str | None = None
    """"current" (the paper's state: the source embedded at its pose every step) or "initial"
    (embedded once per episode); none: the checkpoint's"""
    polish: int = 0
    """point-to-plane Gauss-Newton iterations at most after the episode (0: the policy's own pose)"""
    polish_sigma: float = 0.005
    """scale of the polish's Cauchy weights, a fraction of the source diagonal"""
    num_points: int | None = None
    """points per cloud given to the network; none: the checkpoint's"""
    residual_points: int | None = None
    """target points of the residual branch (0: num_points); none: the checkpoint's"""
    dense_points: int = 8192
    """source points of the residual branch's dense copy (its point-to-plane residuals)"""
    ensemble: int = 1
    """episodes run side by side on their own subsamples; the lowest-chamfer answer or their mean wins"""
    point_cloud_checkpoint: str | None = "auto"
    """the policy of calls without source normals when the main one was trained with mesh normals:
    "auto" (the shipped PCA-normal policy with the shipped checkpoint), a path, or none"""
    scale: float | None = None
    """object size in metres for normalisation and step sizes; none: the source's diagonal"""
    threads: int = 1
    """torch threads while registering"""
    inlier_frac: float = 0.02
    """inlier distance of the reported fitness, a fraction of the scale"""

    needs_init: ClassVar[bool] = True

    def __post_init__(self) -> None:
        for name in ("max_steps", "levels", "num_points"):
            check_number(name, getattr(self, name), integer=True, low=1, allow_none=True)
        for name in ("level_budget", "residual_points"):
            check_number(name, getattr(self, name), integer=True, low=0, allow_none=True)
        check_number("polish", self.polish, integer=True, low=0)
        check_number("polish_sigma", self.polish_sigma, low=0, op=">")
        check_number("dense_points", self.dense_points, integer=True, low=16)
        check_number("ensemble", self.ensemble, integer=True, low=1)
        check_number("threads", self.threads, integer=True, low=1)
        check_number("scale", self.scale, low=0, op=">", allow_none=True)
        check_number("inlier_frac", self.inlier_frac, low=0, op=">")
        if self.source_embedding not in (None, *SOURCE_EMBEDDINGS):
            raise ConfigError(f"source_embedding: expected one of {', '.join(SOURCE_EMBEDDINGS)} or none, "
                              f"got {self.source_embedding!r}")
        for name in ("checkpoint", "point_cloud_checkpoint"):
            value = getattr(self, name)
            if isinstance(value, os.PathLike):
                object.__setattr__(self, name, os.fspath(value))
            elif value is not None and not isinstance(value, str):
                raise ConfigError(f"{name}: expected a path or none, got {value!r}")

    def build(self, seed: int) -> Any:
        from policies.registrar import ReaperRegistrar

        options = {f.name: getattr(self, f.name) for f in fields(self)}
        return ReaperRegistrar(**options, seed=seed)


def register() -> None:
    """Register the ``reaper`` registrar kind."""
    from artpose.registry import register_kind

    register_kind("registrar", "reaper", ReaperRegistrarConfig)
