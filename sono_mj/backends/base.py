"""The one interface between the navigation task and whatever moves the probe.

"Move the probe towards this commanded pose, tell me the pose reached."
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from sono_mj.exceptions import ConfigurationError
from sono_mj.pose import ProbePose

if TYPE_CHECKING:
    from sono_mj.surface import SurfaceMap
    from sono_mj.volume import Volume

#: Status values of a move. Anything but "ok" means the probe stayed at its last valid pose
#: (the iiwa backend's module docstring says when each is given).
MOVE_STATUSES = (
    "ok", "unreachable", "ik_not_converged", "joint_limit", "self_collision", "collision",
    "joint_speed", "torque_limit", "unstable",
)


@dataclass
class MoveResult:
    """Outcome of realising one commanded pose.

    Attributes:
        achieved: the pose the probe reached (forward kinematics of the settled robot).
        status: one of :data:`MOVE_STATUSES`; anything but ``"ok"`` means the command
            was not executed and ``achieved`` is the last valid pose.
        info: backend-specific figures merged into the environment's ``info``
            (the iiwa adds ``joint_positions``, ``contact_force``, ``ik_converged`` ...).
    """

    achieved: ProbePose
    status: str = "ok"
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@runtime_checkable
class PoseBackend(Protocol):
    """Realises commanded probe poses on one volume at a time."""

    name: str

    def load(self, volume: "Volume", surface: "SurfaceMap") -> None:
        """Prepare for a new volume (build the scene, check reachability)."""

    def reset(self, start: ProbePose, rng: np.random.Generator) -> MoveResult:
        """Place the probe at ``start`` (on the skin) at the beginning of an episode."""

    def move(self, commanded: ProbePose) -> MoveResult:
        """Move from the current pose towards ``commanded`` and report what was reached."""

    def render(self, commanded: ProbePose | None, goal: ProbePose | None, width: int, height: int) -> np.ndarray | None:
        """An RGB view of the scene, or None when the backend has nothing to show."""

    def close(self) -> None:
        """Release simulator resources."""


def _check_options(cls: type, robot: str, options: dict[str, Any]) -> None:
    """An option the backend does not take is an error naming it and the ones it takes
    (rather than a ``TypeError`` from deep inside the constructor)."""
    import inspect

    accepted = [name for name in inspect.signature(cls.__init__).parameters if name != "self"]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ConfigurationError(f"robot={robot!r} has no option {', '.join(map(repr, unknown))}; "
                                 f"its options: {', '.join(accepted) or 'none'}")


def make_backend(robot: str, **options: Any) -> PoseBackend:
    """Backend by name: ``"none"`` (exact, the paper's simulator) or ``"iiwa"``."""
    if robot == "none":
        from sono_mj.backends.kinematic import ExactBackend

        _check_options(ExactBackend, robot, options)
        return ExactBackend(**options)
    if robot in ("iiwa", "iiwa-kinematic"):
        try:
            from sono_mj.backends.iiwa import IiwaBackend
        except ImportError as err:
            raise ConfigurationError(f"robot='iiwa' is not available: {err}") from None
        _check_options(IiwaBackend, robot, options)
        if robot == "iiwa-kinematic":
            options.setdefault("dynamics", False)
        return IiwaBackend(**options)
    raise ConfigurationError(f"robot must be 'none', 'iiwa' or 'iiwa-kinematic', got {robot!r}")
