"""Tracked ultrasound recordings as the PLUS toolkit writes them.

:func:`read_sequence` / :func:`write_sequence`: frame sequences (``.igs.mha``,
``.seq.mha``, ``.igs.nrrd``); :func:`read_device_set`: the calibration and the
reconstruction parameters of a device-set XML; :func:`image_to_frame`: each frame's
pixel-to-output map. :mod:`sono_mj.reconstruct` turns them into a volume.
"""

from sono_mj.plus.config import DeviceSet, ReconstructionConfig, StickFilling, read_device_set
from sono_mj.plus.sequence import TrackedSequence, frame_transform_field, read_sequence, write_sequence
from sono_mj.plus.tracking import image_to_frame

__all__ = [
    "DeviceSet",
    "ReconstructionConfig",
    "StickFilling",
    "TrackedSequence",
    "frame_transform_field",
    "image_to_frame",
    "read_device_set",
    "read_sequence",
    "write_sequence",
]
