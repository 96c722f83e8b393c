"""Exceptions raised by sono-mj.

Every error a user can provoke with bad input derives from :class:`SonoMJError`, so
callers can catch one type; each message names the file, field or value at fault.
"""

from __future__ import annotations


class SonoMJError(Exception):
    """Base class of all sono-mj errors."""


class VolumeError(SonoMJError, ValueError):
    """A volume file or array is missing, unreadable, empty, non-finite or malformed."""


class GoalError(SonoMJError, ValueError):
    """A goal pose is malformed or lies outside its volume."""


class PoseError(SonoMJError, ValueError):
    """A probe pose is not a valid rigid transform."""


class ImagingError(SonoMJError, ValueError):
    """Bad probe geometry or image parameters."""


class ConfidenceError(SonoMJError, ValueError):
    """Bad input to the confidence-map computation (not 2-D, NaN/inf pixels)."""


class NotPositiveDefiniteError(SonoMJError, ArithmeticError):
    """A matrix handed to the sparse Cholesky factorisation is not positive definite."""


class ConfigurationError(SonoMJError, ValueError):
    """An environment or training option has an invalid value."""


class ReachabilityError(SonoMJError):
    """The robot cannot reach the poses a task requires on this volume."""


class SimulationError(SonoMJError):
    """The physics simulation went unstable (NaN state, exploding velocities)."""


class SequenceError(SonoMJError, ValueError):
    """A tracked frame sequence or its device-set configuration is malformed or inconsistent."""
