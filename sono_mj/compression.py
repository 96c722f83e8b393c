"""Tissue under a pressing probe: indentation, compression of the image, loss of contact.

The physics (``robot="iiwa"``) reports the normal force ``F`` of the probe on the skin. The
tissue model turns it into what the image shows:

* **indentation**: the soft tissue is a layer of thickness ``D`` (``layer_depth``) on a rigid
  base (the bone), with a linear stiffness ``k`` (``stiffness``, N/m) against the probe face:
  the probe sinks ``delta = F / k`` into it (capped at ``max_strain * D``). No force, no
  indentation.
* **compression**: the layer under the probe is squeezed uniformly from ``D`` to ``D - delta``;
  below it nothing moves, but the probe is ``delta`` closer. A pixel at depth ``z`` below the
  probe face (along ``z_P``) therefore shows the undeformed tissue at depth::

      z' = z D / (D - delta)      for z < D - delta   (the compressed layer)
      z' = z + delta              for z >= D - delta  (below the layer: shifted by delta)

  which is continuous at ``z = D - delta`` and the identity at ``delta = 0``. Pressing harder
  moves the near-field anatomy up (towards the face) by up to ``delta``.
* **contact loss**: below ``min_force`` (1 N) the face is not acoustically coupled and the
  probe shows nothing: the image is blank. The episode goes on; the task still judges
  "out of patient" on the tissue under the probe (:func:`probe_image`).

Defaults: ``k = 1500 N/m`` (5 N press 3.3 mm, 10 N 6.7 mm, the few millimetres a lumbar scan
at 5-10 N indents the skin and fat), ``D = 30 mm`` (skin, fat and muscle above the laminae at
40-60 mm), contact below 1 N lost.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from sono_mj.exceptions import ConfigurationError
from sono_mj.imaging import ProbeGeometry, sample_image

if TYPE_CHECKING:
    from sono_mj.pose import ProbePose
    from sono_mj.volume import Volume


@dataclass(frozen=True)
class TissueModel:
    """Linear tissue layer under the probe (SI units; module docstring).

    Attributes:
        stiffness: ``k`` (N/m), force per metre of indentation.
        layer_depth: ``D`` (m), thickness of the compressible layer below the skin.
        min_force: contact below this force (N) is lost (blank image, ``contact_lost``).
        max_strain: the indentation is at most this fraction of ``D``.
    """

    stiffness: float = 1500.0
    layer_depth: float = 0.030
    min_force: float = 1.0
    max_strain: float = 0.5

    def __post_init__(self) -> None:
        if not (self.stiffness > 0 and self.layer_depth > 0 and self.min_force >= 0 and 0 < self.max_strain < 1):
            raise ConfigurationError(
                f"TissueModel needs stiffness > 0 (N/m), layer_depth > 0 (m), min_force >= 0 (N) and "
                f"0 < max_strain < 1, got {self.stiffness}, {self.layer_depth}, {self.min_force}, {self.max_strain}"
            )

    @classmethod
    def from_options(cls, options: TissueModel | Mapping[str, float] | None) -> TissueModel:
        """The model itself, the defaults (None), or one built from a mapping of its fields
        (a backend option given as JSON on a command line)."""
        if options is None:
            return cls()
        if isinstance(options, TissueModel):
            return options
        if not isinstance(options, Mapping):
            raise ConfigurationError(f"tissue must be a TissueModel or a mapping of its fields, got {options!r}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigurationError(f"tissue: unknown field(s) {unknown}; TissueModel has {sorted(known)}")
        try:
            return cls(**{k: float(v) for k, v in options.items()})
        except (TypeError, ValueError) as err:
            raise ConfigurationError(f"tissue: every field must be a number, got {dict(options)!r}") from err

    def indentation(self, force: float) -> float:
        """``delta = min(max(F, 0) / k, max_strain D)`` (m)."""
        return float(min(max(force, 0.0) / self.stiffness, self.max_strain * self.layer_depth))


def compressed_depth(z: np.ndarray, indentation: float, layer_depth: float) -> np.ndarray:
    """Depth ``z'`` in the undeformed tissue shown at image depth ``z`` (module docstring)."""
    if indentation <= 0.0:
        return z
    squeezed = layer_depth - indentation
    return np.where(z < squeezed, z * (layer_depth / squeezed), z + indentation)


def depth_map(indentation: float, layer_depth: float) -> Callable[[np.ndarray], np.ndarray] | None:
    """The compression as the ``depth_map`` of :func:`sono_mj.imaging.sample_plane` (None: none)."""
    if indentation <= 0.0:
        return None
    return lambda z: compressed_depth(z, indentation, layer_depth)


def probe_image(volume: "Volume", pose: "ProbePose", probe: ProbeGeometry, info: dict[str, Any]) -> tuple[np.ndarray, float]:
    """The image the probe forms at ``pose`` and the nonzero fraction of the tissue under it.

    ``info`` is the backend's move report: ``indentation_mm`` and ``compression_depth_mm``
    (absent: no compression, as with ``robot="none"``) compress the tissue, ``contact_lost``
    blanks the image. The nonzero fraction is that of the compressed tissue image, blank or
    not, so a lost contact is not "out of patient".
    """
    indentation = float(info.get("indentation_mm", 0.0)) * 1e-3
    layer = float(info.get("compression_depth_mm", 0.0)) * 1e-3
    tissue = sample_image(volume, pose, probe, depth_map=depth_map(indentation, layer) if layer > 0 else None)
    nonzero = float(np.count_nonzero(tissue)) / tissue.size
    if info.get("contact_lost"):
        return np.zeros_like(tissue), nonzero
    return tissue, nonzero


__all__ = ["TissueModel", "compressed_depth", "depth_map", "probe_image"]
