"""Registers the classical methods' configuration kinds (entry point ``artpose.methods`` -> :func:`register`).

Registrars: ``icp``, ``kiss-icp``, ``greedy``, ``fpfh-ransac+icp``; whole methods: ``dense``,
``keypoint``, ``search`` (:mod:`baselines.configs`, imported on first use so ``artpose methods`` stays fast).
The named methods made of them are presets in ``artpose/methods.toml``.
"""
from __future__ import annotations

__all__ = ["register"]

_KINDS = {
    ("registrar", "icp"): "baselines.configs:IcpConfig",
    ("registrar", "kiss-icp"): "baselines.configs:KissConfig",
    ("registrar", "greedy"): "baselines.configs:GreedyConfig",
    ("registrar", "fpfh-ransac+icp"): "baselines.configs:FpfhIcpConfig",
    ("method", "dense"): "baselines.configs:DenseMethodConfig",
    ("method", "keypoint"): "baselines.configs:KeypointMethodConfig",
    ("method", "search"): "baselines.configs:SearchMethodConfig",
}


def register() -> None:
    """Register the classical configuration kinds."""
    from artpose.registry import register_kind

    for (role, kind), target in _KINDS.items():
        register_kind(role, kind, target)
