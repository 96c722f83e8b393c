"""Where each frame's pixels lie: the image-to-output chain of a recording."""

from __future__ import annotations

import numpy as np

from sono_mj.exceptions import SequenceError
from sono_mj.plus.config import DeviceSet
from sono_mj.plus.sequence import TrackedSequence
from sono_mj.plus.transforms import Step, compose_chain, transform_path


def image_to_frame(
    sequence: TrackedSequence,
    device_set: DeviceSet,
    target: str = "Reference",
    source: str = "Image",
) -> tuple[np.ndarray, np.ndarray, list[Step]]:
    """Per-frame maps from ``source`` (pixels) to the frame named ``target`` (mm).

    The chain is found among the device set's fixed transforms and the sequence's
    per-frame ones (see :mod:`sono_mj.plus.transforms`); a frame is valid when every
    per-frame transform on the chain has status OK and its image status is OK.

    Returns:
        ``(matrices (n, 4, 4), valid (n,), path)``.

    Raises:
        SequenceError: a transform defined both in the XML and in the sequence, an
        unknown frame name, or no chain between the two frames.
    """
    both = sorted(set(device_set.transforms) & set(sequence.transforms))
    if both:
        raise SequenceError(
            f"{device_set.path} and {sequence.path}: transform {both[0]} is defined both in the "
            "configuration and per frame; keep one"
        )
    names = sorted(device_set.transforms) + sorted(sequence.transforms)
    where = f"{sequence.path} with {device_set.path}"
    path = transform_path(names, source, target, where)
    matrices, valid = compose_chain(path, device_set.transforms, sequence.transforms, sequence.transform_valid, sequence.n_frames)
    return matrices, valid & sequence.image_valid, path
