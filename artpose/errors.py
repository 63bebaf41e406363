"""One exception hierarchy: every bad input raises a subclass of :class:`ArtposeError`.

Messages say what was expected and what was found, so the CLI can print them as one line.
"""
from __future__ import annotations


class ArtposeError(Exception):
    """Base class of every error artpose raises on purpose (bad input, bad files, bad state)."""


class ModelError(ArtposeError):
    """A URDF / PartNet-Mobility folder / mesh that cannot be turned into an ArticulatedObject."""


class ObservationError(ArtposeError):
    """An observation (.npz or arrays) that does not follow the estimate contract."""


class RegistrationError(ArtposeError):
    """Inputs a registration method cannot work with (too few points, non-rigid init, ...)."""


class CheckpointError(ArtposeError):
    """A checkpoint of another version or architecture, or an unreadable one."""


class MethodNotFoundError(ArtposeError):
    """A method name that is not in the registry."""


class OutputError(ArtposeError):
    """An output location that cannot be written, or one already in use by another run."""


class ConfigError(ArtposeError):
    """An option or configuration value outside what is accepted."""


class DataError(ArtposeError):
    """A benchmark split folder that is missing, incomplete or malformed."""


class EstimateError(ArtposeError):
    """A method's result that breaks the estimate contract (a link or joint missing or unknown, a pose that
    is not a finite rigid transform, a state that is not a finite number): a defect of the method."""
