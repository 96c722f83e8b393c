"""The paper's own simulator: every commanded pose is reached exactly."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from sono_mj.backends.base import MoveResult
from sono_mj.pose import ProbePose

if TYPE_CHECKING:
    from sono_mj.surface import SurfaceMap
    from sono_mj.volume import Volume


class ExactBackend:
    """``robot="none"``: achieved pose = commanded pose."""

    name = "none"

    def load(self, volume: "Volume", surface: "SurfaceMap") -> None:
        pass

    def reset(self, start: ProbePose, rng: np.random.Generator) -> MoveResult:
        return MoveResult(start)

    def move(self, commanded: ProbePose) -> MoveResult:
        return MoveResult(commanded)

    def render(self, commanded, goal, width: int, height: int) -> None:
        return None

    def close(self) -> None:
        pass
