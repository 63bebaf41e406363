"""artpose: per-part 6D pose estimation of articulated objects from one partial point cloud.

Importing the package registers its gymnasium environment: ``gymnasium.make("artpose/Registration-v0")``
works after ``import artpose`` (gymnasium itself is imported only when used).
"""
from __future__ import annotations

# the one version source: pyproject.toml reads this line (a literal, read without importing artpose)
__version__ = "0.1.0"

from artpose import _gym_register  # noqa: E402
from artpose.errors import ArtposeError  # noqa: E402

_gym_register.install()


def estimate(*args, **kwargs):
    """See :func:`artpose.pipeline.estimate`."""
    from artpose.pipeline import estimate as _estimate

    return _estimate(*args, **kwargs)


def method_config(name: str, overrides: dict | None = None):
    """See :func:`artpose.methods.method_config`: the configuration value of a named method."""
    from artpose.methods import method_config as _method_config

    return _method_config(name, overrides)


__all__ = ["ArtposeError", "estimate", "method_config", "__version__"]
