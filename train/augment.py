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
  (small differences in probe placement);
* **compression** (off unless ``compression_mm > 0``): the tissue under the probe pressed
  by an indentation ``delta ~ U(0, compression_mm)``, the rows resampled as
  :mod:`sono_mj.compression` images a pressing probe (the top ``layer_depth_mm`` squeezed
  to ``layer_depth_mm - delta``, everything below moved up by ``delta``, the bottom rows
  zero). An agent trained with ``robot="none"`` sees undeformed tissue; with the arm
  pressing 5 N the near-field anatomy sits 3.3 mm higher (:func:`compress_rows`).

Zero pixels (outside the patient, below the imaging depth) stay zero under gain, contrast
and speckle. The result is uint8 of the input's shape.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from sono_mj.compression import TissueModel, compressed_depth
from sono_mj.imaging import ConvexProbe, LinearProbe


@dataclass(frozen=True)
class Augmentation:
    """Strengths of the transforms (see the module docstring); 1.0 / 0 switch one off."""

    gain: float = 1.25
    contrast: float = 1.25
    speckle: float = 0.15
    shift: int = 2
    code_rows: int = 0  # top rows that are not image (the env's action code): kept as they are
    compression_mm: float = 0.0
    layer_depth_mm: float = TissueModel.layer_depth * 1e3  # the environment's tissue layer
    image_depth_mm: float = LinearProbe.depth * 1e3  # the depth the image rows span (image_depth_mm(probe))

    def __post_init__(self) -> None:
        for name in ("gain", "contrast"):
            if not getattr(self, name) >= 1.0:
                raise ValueError(f"augmentation {name} is a factor range [1/{name}, {name}]: it must be >= 1, got {getattr(self, name)}")
        for name in ("speckle", "shift", "code_rows", "compression_mm"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"augmentation {name} must be >= 0, got {getattr(self, name)}")
        for name in ("layer_depth_mm", "image_depth_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"augmentation {name} must be > 0, got {getattr(self, name)}")

    def __call__(self, states: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        """Augment uint8 states ``(B, k, H, W)``; returns a new uint8 tensor."""
        if states.dtype != torch.uint8 or states.ndim != 4:
            raise ValueError(f"augmentation expects uint8 states (B, k, H, W), got {states.dtype} {tuple(states.shape)}")
        if self.code_rows:
            images = replace(self, code_rows=0)(states[:, :, self.code_rows:], rng)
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
        if self.compression_mm > 0:  # drawn last: without it the random stream is the same as before
            x = compress_rows(x, rng.uniform(0.0, self.compression_mm, size=b), self.layer_depth_mm, self.image_depth_mm)
        return x.mul_(255.0).round_().clamp_(0, 255).to(torch.uint8)


def image_depth_mm(probe: str) -> float:
    """The depth (mm) the image rows of the environment's ``probe`` ("linear", "convex") span."""
    geometries = {"linear": LinearProbe, "convex": ConvexProbe}
    if probe not in geometries:
        raise ValueError(f"probe must be one of {sorted(geometries)}, got {probe!r}")
    return float(geometries[probe]().depth * 1e3)


def training_augmentation(augment: bool, compression_mm: float, code_rows: int = 0, probe: str = "linear") -> Augmentation | None:
    """The augmentation a trainer applies to its sampled states (None: none).

    ``augment``: gain, contrast, speckle re-draw and shifts, plus the press of up to
    ``compression_mm`` if it is > 0; ``compression_mm`` alone: only the press, so that a
    network trained without the arm also learns the images of its 5 N press (3.3 mm) and
    nothing else about its inputs changes. One rule for ``train.dqn`` and ``train.supervised``.
    """
    if not (augment or compression_mm > 0):
        return None
    press_only = {} if augment else dict(gain=1.0, contrast=1.0, speckle=0.0, shift=0)
    return Augmentation(code_rows=code_rows, compression_mm=compression_mm, image_depth_mm=image_depth_mm(probe), **press_only)


def compress_rows(images: torch.Tensor, indentation_mm: np.ndarray, layer_depth_mm: float, image_depth_mm: float) -> torch.Tensor:
    """Images ``(B, k, H, W)`` (rows = depth, row ``r`` at ``z = (r + 1/2) D_img / H``) as a
    probe pressing state ``i`` by ``indentation_mm[i]`` would show them: row ``r`` takes the
    undeformed tissue at :func:`sono_mj.compression.compressed_depth` ``z'(z)``, linearly
    interpolated between rows; ``z'`` beyond the last row (tissue the image never held) is 0."""
    b, _, h, w = images.shape
    z = (np.arange(h) + 0.5) / h * image_depth_mm
    source = np.stack([compressed_depth(z, float(d), layer_depth_mm) for d in indentation_mm]) / image_depth_mm * h - 0.5
    inside = torch.from_numpy(source <= h - 1).to(images.dtype)
    source = np.clip(source, 0.0, h - 1)
    lo = np.floor(source).astype(np.int64)
    hi = np.minimum(lo + 1, h - 1)
    frac = torch.from_numpy(source - lo).to(images.dtype)

    def rows(index: np.ndarray) -> torch.Tensor:
        return torch.gather(images, 2, torch.from_numpy(index).view(b, 1, h, 1).expand(b, images.shape[1], h, w))

    weight = lambda t: t.view(b, 1, h, 1)  # noqa: E731
    return (rows(lo) * (1 - weight(frac)) + rows(hi) * weight(frac)) * weight(inside)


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
