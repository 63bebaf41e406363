"""Checkpoint files of ReAPER: one torch.save dict that carries its format, version and config.

    {"format": "artpose-reaper", "version": CHECKPOINT_VERSION, "artpose_version": str,
     "config": ReaperConfig.to_dict(), "state_dict": ..., "step": int, "phase": str,
     "optimizer": ... and "extra": {"curves", "imitation": the DAgger buffer} (resumable checkpoints
     only), "meta": {...}}

Loading checks the format, the version and the architecture and raises CheckpointError saying
what was expected. Files are written atomically.
"""
from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

import artpose
from artpose.errors import CheckpointError, ConfigError
from artpose.observation import atomic_write_bytes
from policies.config import ReaperConfig, config_from_dict
from policies.model import ReaperPolicy

__all__ = ["FORMAT", "CHECKPOINT_VERSION", "DEFAULT_CHECKPOINT", "POINT_CLOUD_CHECKPOINT", "Checkpoint", "save_checkpoint",
           "load_checkpoint", "load_policy"]

FORMAT = "artpose-reaper"
CHECKPOINT_VERSION = 1
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "reaper-default.pt"
"""the shipped policy, trained with mesh normals (config ``normals="mesh"``)."""
POINT_CLOUD_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "reaper-pca.pt"
"""the shipped policy for bare point clouds (no source normals), trained with PCA normals."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: the policy (eval mode), its config and training state."""

    policy: ReaperPolicy
    config: ReaperConfig
    step: int = 0
    phase: str = "imitation"
    optimizer: dict | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(path: str | Path, policy: ReaperPolicy, *, step: int = 0, phase: str = "imitation",
                    optimizer: torch.optim.Optimizer | None = None, meta: dict | None = None,
                    extra: dict | None = None) -> Path:
    """Write a checkpoint atomically; ``optimizer`` (and ``extra`` state) make it resumable."""
    payload = {
        "format": FORMAT,
        "version": CHECKPOINT_VERSION,
        "artpose_version": artpose.__version__,
        "config": policy.config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
        "step": int(step),
        "phase": str(phase),
        "meta": dict(meta or {}),
    }
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    if extra is not None:
        payload["extra"] = extra
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(path, buffer.getvalue())
    return Path(path)


def load_checkpoint(path: str | Path, expect: ReaperConfig | None = None) -> Checkpoint:
    """Read a checkpoint; with ``expect`` its architecture must equal that config's."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: expected a ReAPER checkpoint file, found nothing")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt files, pickles that are not plain tensors/dicts
        raise CheckpointError(f"{path}: expected a torch checkpoint written by artpose train, could not read it ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{path}: expected format {FORMAT!r}, got {found!r}")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: expected checkpoint version {CHECKPOINT_VERSION}, got {payload.get('version')!r} "
                              "(retrain with this artpose, or use the artpose that wrote it)")
    try:
        config = config_from_dict(payload["config"])
    except (ConfigError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: expected a valid ReAPER config in the checkpoint ({exc})") from exc
    if expect is not None and expect.architecture() != config.architecture():
        diff = {k: (v, config.architecture()[k]) for k, v in expect.architecture().items() if config.architecture()[k] != v}
        raise CheckpointError(f"{path}: expected architecture {expect.architecture()}, differs in (expected, found) {diff}")
    policy = ReaperPolicy(config)
    try:
        policy.load_state_dict(payload["state_dict"])
    except (RuntimeError, KeyError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{path}: expected weights matching its config's architecture ({str(exc).splitlines()[0]})") from exc
    policy.eval()
    step, meta, extra = payload.get("step", 0), payload.get("meta", {}), payload.get("extra", {})
    if isinstance(step, bool) or not isinstance(step, int) or not isinstance(meta, dict) or not isinstance(extra, dict):
        raise CheckpointError(f"{path}: expected an integer step and mappings meta and extra, got "
                              f"{type(step).__name__}, {type(meta).__name__}, {type(extra).__name__}")
    return Checkpoint(policy, config, step, str(payload.get("phase", "imitation")), payload.get("optimizer"),
                      dict(meta), dict(extra))


_CACHE: dict[tuple[str, float], Checkpoint] = {}


def load_policy(path: str | Path | None = None) -> Checkpoint:
    """A checkpoint (the shipped default when ``path`` is None), cached by path and mtime."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        raise CheckpointError(f"{path}: expected a ReAPER checkpoint; train one with `artpose train` "
                              "or pass checkpoint=PATH")
    key = (str(path.resolve()), path.stat().st_mtime)
    if key not in _CACHE:
        _CACHE[key] = load_checkpoint(path)
    return _CACHE[key]
