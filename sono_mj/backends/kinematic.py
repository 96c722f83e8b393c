"""The paper's own simulator: every commanded pose is reached exactly.

Optionally with the arm's press on the images (``press_force``): the tissue under the probe
is compressed as the iiwa's press of that force compresses it (:class:`~sono_mj.compression.
TissueModel`, :func:`~sono_mj.compression.probe_image`), without the arm: what the arm changes
in the images, at the cost of the exact simulator (no physics, no contact loss). A range
``(low, high)`` draws the force of each episode uniformly at its reset, so that a network
trained here sees the images of every press between (domain randomisation).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from sono_mj.backends.base import MoveResult
from sono_mj.compression import TissueModel
from sono_mj.exceptions import ConfigurationError
from sono_mj.pose import ProbePose

if TYPE_CHECKING:
    from sono_mj.surface import SurfaceMap
    from sono_mj.volume import Volume


def press_range(press_force: float | Sequence[float]) -> tuple[float, float]:
    """``(low, high)`` in N of a ``press_force`` option: one force or a ``[low, high]`` range."""
    values = [press_force] if np.isscalar(press_force) else list(press_force)  # type: ignore[arg-type]
    try:
        low, high = (float(values[0]), float(values[0])) if len(values) == 1 else (float(values[0]), float(values[1]))
    except (TypeError, ValueError, IndexError):
        raise ConfigurationError(f"press_force must be a force in N or a [low, high] range, got {press_force!r}") from None
    if len(values) > 2 or not (np.isfinite(low) and np.isfinite(high) and 0.0 <= low <= high):
        raise ConfigurationError(f"press_force must be a force >= 0 N or a range [low, high] with 0 <= low <= high, got {press_force!r}")
    return low, high


class ExactBackend:
    """``robot="none"``: achieved pose = commanded pose.

    Args:
        press_force: 0 (the paper's simulator: undeformed images), a force (N), or a range
            ``[low, high]`` drawn per episode at reset; the images are compressed as the
            iiwa's press of that force compresses them (``info["indentation_mm"]``).
        tissue: the :class:`~sono_mj.compression.TissueModel` (or a mapping of its fields),
            the iiwa's default when None. Contact is never lost: a force under the tissue's
            ``min_force`` only compresses less.
    """

    name = "none"

    def __init__(self, press_force: float | Sequence[float] = 0.0, tissue: TissueModel | Mapping[str, float] | None = None) -> None:
        self.press_range = press_range(press_force)
        self.tissue = TissueModel.from_options(tissue)
        self.press_force = self.press_range[0]

    def load(self, volume: "Volume", surface: "SurfaceMap") -> None:
        pass

    def reset(self, start: ProbePose, rng: np.random.Generator) -> MoveResult:
        low, high = self.press_range
        if high > low:  # the stream is only drawn from when a range asks for it
            self.press_force = float(rng.uniform(low, high))
        return MoveResult(start, info=self.nominal_contact())

    def move(self, commanded: ProbePose) -> MoveResult:
        return MoveResult(commanded, info=self.nominal_contact())

    def nominal_contact(self) -> dict[str, Any]:
        """The tissue's state under this episode's press (empty without one): the images and
        the goal image are compressed by it."""
        if self.press_force <= 0.0:
            return {}
        return {"press_force": self.press_force, "indentation_mm": self.tissue.indentation(self.press_force) * 1e3,
                "compression_depth_mm": self.tissue.layer_depth * 1e3}

    def render(self, commanded, goal, width: int, height: int) -> None:
        return None

    def close(self) -> None:
        pass
