"""Training volumes drawn by how often the agent fails on them.

Uniform draws give each of the RL phase's ~90 volumes (33 training scans and the generated
patients) about a dozen episodes in the fast preset's 100k interaction steps, whatever the
agent already does there; a volume it keeps failing on (the intra split's subject 6, whose
own training scan it fails, docs/training.md) gets no more practice than one it has solved.
This draws the next episode's volume from a mixture of the uniform distribution and one
proportional to each volume's recent failure rate, in the spirit of prioritized level
replay (Jiang, Grefenstette and Rocktaeschel, ICML 2021), with the task's own success as
the score instead of a TD-error estimate:

.. math::

    s_v \\leftarrow (1 - \\alpha)\\, s_v + \\alpha\\, (1 - \\mathrm{success}), \\qquad s_v = 1
    \\text{ before the volume's first episode},

    P(v) = \\frac{1 - \\lambda}{N} + \\lambda \\frac{s_v}{\\sum_u s_u}
    \\qquad (\\text{uniform while } \\textstyle\\sum_u s_u = 0),

``lam`` = :math:`\\lambda` (``--volume-priority``; 0 is the paper's uniform draw) and
``decay`` = :math:`\\alpha` (``--volume-priority-decay``). The uniform share keeps every
volume in play, so a solved one is still revisited and forgetting shows up in its score.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sono_mj.exceptions import ConfigurationError


def check_priority(lam: float, decay: float) -> None:
    """Refuse a share ``lam`` outside [0, 1] or a score weight ``decay`` outside (0, 1]."""
    if not 0.0 <= lam <= 1.0:
        raise ConfigurationError(f"--volume-priority must be in [0, 1], got {lam}")
    if not 0.0 < decay <= 1.0:
        raise ConfigurationError(f"--volume-priority-decay must be in (0, 1], got {decay}")


class VolumePriority:
    """Failure-rate scores of ``num_volumes`` volumes and the draw probabilities they give."""

    def __init__(self, num_volumes: int, lam: float, decay: float) -> None:
        if num_volumes < 1:
            raise ConfigurationError(f"volume priority needs at least one volume, got {num_volumes}")
        check_priority(lam, decay)
        self.lam, self.decay = float(lam), float(decay)
        self.scores = np.ones(num_volumes, dtype=np.float64)
        self.episodes = np.zeros(num_volumes, dtype=np.int64)

    @property
    def num_volumes(self) -> int:
        return int(self.scores.size)

    def update(self, volume_index: int, success: bool) -> None:
        """Fold one finished episode on ``volume_index`` into its score."""
        if not 0 <= volume_index < self.num_volumes:
            raise ConfigurationError(f"volume_index must be in 0..{self.num_volumes - 1}, got {volume_index}")
        s = self.scores[volume_index]
        self.scores[volume_index] = (1.0 - self.decay) * s + self.decay * (0.0 if success else 1.0)
        self.episodes[volume_index] += 1

    def probabilities(self) -> np.ndarray:
        """:math:`P(v)` of the module docstring (sums to 1)."""
        n = self.num_volumes
        total = float(self.scores.sum())
        if total <= 0.0:
            return np.full(n, 1.0 / n)
        p = (1.0 - self.lam) / n + self.lam * self.scores / total
        return p / p.sum()  # exact normalisation against rounding: numpy's choice checks the sum

    def state_dict(self) -> dict[str, Any]:
        return {"lam": self.lam, "decay": self.decay, "scores": self.scores.copy(), "episodes": self.episodes.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        scores = np.asarray(state["scores"], dtype=np.float64)
        if scores.shape != self.scores.shape:
            raise ConfigurationError(f"the checkpoint's volume priority has {scores.size} volumes, the environment {self.num_volumes}")
        self.scores = scores.copy()
        self.episodes = np.asarray(state["episodes"], dtype=np.int64).copy()
