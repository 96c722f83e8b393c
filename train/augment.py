"""Image augmentation that keeps the anatomy: what changes between two scans of one patient.

Applied to each sampled state (all frames of a stack alike, so the motion between frames
is kept), with parameters drawn per state from a NumPy generator (reproducible, and part
of the training checkpoint):

* **gain**: intensity multiplied by ``g ~ U(1/gain, gain)`` (the machine's overall gain);
* **contrast**: intensity ``x -> x ** c`` on [0, 1] with ``c ~ U(1/contrast, contrast)``
  (a different log compression / dynamic range);
* **speckle re-draw**: intensity multiplied by a unit-mean log-normal field of standard
  deviation ``speckle`` (in log units), fixed over the frames of a stack (a new speckle
  realisation, as a new scan of the same tissue);
* **shift**: the image moved by up to ``shift`` pixels along each axis, zero-filled
  (small differences in probe placement).

Zero pixels (outside the patient, below the imaging depth) stay zero under gain, contrast
and speckle. The result is uint8 of the input's shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Augmentation:
    """Strengths of the four transforms (see the module docstring); 1.0 / 0 switch one off."""

    gain: float = 1.25
    contrast: float = 1.25
    speckle: float = 0.15
    shift: int = 2
    code_rows: int = 0  # top rows that are not image (the env's action code): kept as they are

    def __call__(self, states: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        """Augment uint8 states ``(B, k, H, W)``; returns a new uint8 tensor."""
        if states.dtype != torch.uint8 or states.ndim != 4:
            raise ValueError(f"augmentation expects uint8 states (B, k, H, W), got {states.dtype} {tuple(states.shape)}")
        if self.code_rows:
            images = Augmentation(self.gain, self.contrast, self.speckle, self.shift)(states[:, :, self.code_rows:], rng)
            return torch.cat([states[:, :, : self.code_rows], images], dim=2)
        b, _, h, w = states.shape
        x = states.float().div_(255.0)
        gain = np.exp(rng.uniform(-np.log(self.gain), np.log(self.gain), size=b))
        contrast = np.exp(rng.uniform(-np.log(self.contrast), np.log(self.contrast), size=b))
        x = x.pow_(torch.from_numpy(contrast).float().view(b, 1, 1, 1))
        x = x.mul_(torch.from_numpy(gain).float().view(b, 1, 1, 1))
        if self.speckle > 0:
            field = rng.normal(-0.5 * self.speckle**2, self.speckle, size=(b, 1, h, w))
            x = x.mul_(torch.from_numpy(np.exp(field)).float())
        if self.shift > 0:
            dy = rng.integers(-self.shift, self.shift + 1, size=b)
            dx = rng.integers(-self.shift, self.shift + 1, size=b)
            shifted = torch.zeros_like(x)
            for i in range(b):
                ys, yd = (slice(0, h - dy[i]), slice(dy[i], h)) if dy[i] >= 0 else (slice(-dy[i], h), slice(0, h + dy[i]))
                xs, xd = (slice(0, w - dx[i]), slice(dx[i], w)) if dx[i] >= 0 else (slice(-dx[i], w), slice(0, w + dx[i]))
                shifted[i, :, yd, xd] = x[i, :, ys, xs]
            x = shifted
        return x.mul_(255.0).round_().clamp_(0, 255).to(torch.uint8)


def drop_action_codes(states: torch.Tensor, rng: np.random.Generator, probability: float) -> torch.Tensor:
    """Past-action dropout against copycat policies: each state of ``(B, k, H, W)`` loses,
    with ``probability``, the code row of all its frames (row 0 set to zero, the env's
    "no move yet"), so the network must also act from the images alone.

    With the action code the previous move predicts the expert's next one (the expert
    turns for many steps in a row), and an imitator that leans on it keeps turning past
    the goal's heading in closed loop (docs/training.md); ChauffeurNet (Bansal et al.,
    RSS 2019) drops the past motion for the same reason. Returns a new tensor.
    """
    if not 0.0 <= probability <= 1.0:
        raise ValueError(f"code dropout probability must lie in [0, 1], got {probability}")
    out = states.clone()
    drop = torch.from_numpy(rng.random(len(states)) < probability)
    out[drop, :, 0, :] = 0
    return out
