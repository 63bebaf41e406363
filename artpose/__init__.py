"""artpose: per-part 6D pose estimation of articulated objects from one partial point cloud."""
from __future__ import annotations

__version__ = "0.1.0"

from artpose.errors import ArtposeError  # noqa: E402


def estimate(*args, **kwargs):
    """See :func:`artpose.pipeline.estimate`."""
    from artpose.pipeline import estimate as _estimate

    return _estimate(*args, **kwargs)


__all__ = ["ArtposeError", "estimate", "__version__"]
