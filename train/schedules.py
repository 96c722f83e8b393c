"""Exploration and learning-rate schedules of SonoRL (Li et al., ICRA 2021, Sec. III.D.2).

* epsilon decays linearly from 0.5 to 0.1 over the first 100k *interaction* steps, then
  stays at 0.1;
* the learning rate is 0.01 for the first 40k *training* steps, 1e-3 for the next 40k,
  5e-4 for the next 30k and 1e-4 after (boundaries at 40k, 80k, 110k training steps).

Both are pure functions of a step counter, so a resumed run needs only the counters.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence


def linear_schedule(step: int, start: float, end: float, duration: int) -> float:
    """Linear interpolation from ``start`` (step 0) to ``end`` (step ``duration``), constant after.

    Args:
        step: the counter (>= 0).
        start: value at step 0.
        end: value from step ``duration`` on.
        duration: number of steps of the ramp; ``<= 0`` means ``end`` from the start.
    """
    if duration <= 0:
        return float(end)
    frac = min(max(step, 0) / duration, 1.0)
    return float(start + frac * (end - start))


def epsilon_at(step: int, start: float = 0.5, end: float = 0.1, decay_steps: int = 100_000) -> float:
    """The paper's exploration rate at interaction step ``step``."""
    return linear_schedule(step, start, end, decay_steps)


@dataclass(frozen=True)
class PiecewiseConstant:
    """``values[i]`` for ``boundaries[i-1] <= step < boundaries[i]``.

    ``values`` has one more entry than ``boundaries``; the boundaries are increasing.
    """

    boundaries: tuple[int, ...]
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.values) != len(self.boundaries) + 1:
            raise ValueError(
                f"need len(values) == len(boundaries) + 1, got {len(self.values)} and {len(self.boundaries)}"
            )
        if any(b1 >= b2 for b1, b2 in zip(self.boundaries, self.boundaries[1:])):
            raise ValueError(f"boundaries must increase, got {self.boundaries}")

    def __call__(self, step: int) -> float:
        for boundary, value in zip(self.boundaries, self.values):
            if step < boundary:
                return float(value)
        return float(self.values[-1])


def paper_lr_schedule(
    boundaries: Sequence[int] = (40_000, 80_000, 110_000),
    values: Sequence[float] = (1e-2, 1e-3, 5e-4, 1e-4),
) -> PiecewiseConstant:
    """The paper's learning-rate schedule over training steps."""
    return PiecewiseConstant(tuple(int(b) for b in boundaries), tuple(float(v) for v in values))
