"""Coordinate-frame transforms as the PLUS toolkit names them, and their composition.

A transform named ``AToB`` maps points given in frame ``A`` to frame ``B``:
``p_B = T_AToB @ p_A`` (4 x 4 homogeneous, millimetres as PLUS writes them). The
image-to-reference chain of a freehand recording is, for example,

    T_ImageToReference = inv(T_ReferenceToTracker) @ T_ProbeToTracker @ T_ImageToProbe

where the calibration ``ImageToProbe`` comes from the device-set XML and the two tracker
transforms from each frame. :func:`transform_path` finds such a chain by breadth-first
search over the known transforms (each usable forwards or, inverted, backwards) and
:func:`compose_chain` multiplies it out for every frame at once.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from sono_mj.exceptions import SequenceError

#: Smallest |det| of the 3 x 3 part, and largest condition number, of an invertible map.
MIN_ABS_DET = 1e-12
MAX_CONDITION = 1e8


def split_transform_name(name: str, where: str) -> tuple[str, str]:
    """``"ProbeToTracker"`` -> ``("Probe", "Tracker")``.

    As in PLUS, frame names start with a capital letter, so the separator is the one
    ``"To"`` followed by a capital (``"ToolToTracker"`` -> ``("Tool", "Tracker")``).
    """
    cuts = [i for i in range(1, len(name) - 2) if name[i : i + 2] == "To" and name[i + 2].isupper()]
    if len(cuts) != 1 or not name[0].isupper():
        reason = "ambiguous" if len(cuts) > 1 else "not of the form <From>To<To> with capitalised frame names"
        raise SequenceError(f"{where}: transform name {name!r} is {reason}")
    return name[: cuts[0]], name[cuts[0] + 2 :]


def parse_matrix(text: str, where: str) -> np.ndarray:
    """Sixteen numbers, row by row, as a 4 x 4 array (no checks beyond the count)."""
    try:
        values = np.array([float(v) for v in str(text).split()], dtype=float)
    except ValueError:
        raise SequenceError(f"{where}: expected 16 numbers, got {str(text)[:80]!r}") from None
    if values.size != 16:
        raise SequenceError(f"{where}: expected 16 numbers (a 4 x 4 matrix), got {values.size}")
    return values.reshape(4, 4)


def check_affine(matrix: np.ndarray, where: str) -> np.ndarray:
    """Return ``matrix`` if it is a finite, invertible affine map, else raise.

    Scale and shear are allowed (an image-to-probe calibration has both); the bottom
    row must be ``0 0 0 1`` and the 3 x 3 part well conditioned
    (|det| > :data:`MIN_ABS_DET`, condition number < :data:`MAX_CONDITION`).
    """
    m = np.asarray(matrix, dtype=float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise SequenceError(f"{where}: matrix is not 4 x 4 and finite: {np.round(m, 6).tolist()}")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise SequenceError(f"{where}: bottom row must be 0 0 0 1 (an affine map), got {m[3].tolist()}")
    linear = m[:3, :3]
    det = float(np.linalg.det(linear))
    if abs(det) <= MIN_ABS_DET or np.linalg.cond(linear) >= MAX_CONDITION:
        raise SequenceError(f"{where}: matrix is not invertible (det {det:.3g} of its 3 x 3 part)")
    return m


@dataclass(frozen=True)
class Step:
    """One link of a chain: the transform ``name`` used forwards, or inverted."""

    name: str
    inverted: bool


def transform_path(names: list[str], source: str, target: str, where: str) -> list[Step]:
    """Shortest chain of the transforms ``names`` (``"AToB"``) from frame ``source`` to ``target``.

    Raises SequenceError naming the unknown frame, or the two frames when both are known
    but not connected.
    """
    edges: dict[str, list[tuple[str, Step]]] = {}
    for name in names:
        a, b = split_transform_name(name, where)
        edges.setdefault(a, []).append((b, Step(name, False)))
        edges.setdefault(b, []).append((a, Step(name, True)))
    for frame in (source, target):
        if frame not in edges:
            raise SequenceError(f"{where}: unknown coordinate frame {frame!r}; the transforms name {sorted(edges)}")
    previous: dict[str, tuple[str, Step] | None] = {source: None}
    queue = deque([source])
    while queue:
        frame = queue.popleft()
        for nxt, step in edges[frame]:
            if nxt not in previous:
                previous[nxt] = (frame, step)
                queue.append(nxt)
    if target not in previous:
        raise SequenceError(f"{where}: no chain of transforms leads from {source!r} to {target!r} (known: {sorted(names)})")
    path: list[Step] = []
    frame = target
    while previous[frame] is not None:
        frame, step = previous[frame]  # type: ignore[misc]
        path.append(step)
    return path[::-1]


def compose_chain(
    path: list[Step],
    fixed: dict[str, np.ndarray],
    per_frame: dict[str, np.ndarray],
    per_frame_valid: dict[str, np.ndarray],
    n_frames: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Multiply ``path`` out for every frame.

    Args:
        path: steps from the source frame to the target, first applied first.
        fixed: transforms that hold for all frames (4 x 4), e.g. the calibration.
        per_frame: transforms recorded with each frame, ``(n_frames, 4, 4)``.
        per_frame_valid: their statuses, ``(n_frames,)`` booleans.

    Returns:
        ``(matrices, valid)``: ``(n_frames, 4, 4)`` source-to-target maps
        ``T_n @ ... @ T_1`` and whether every per-frame transform used was valid.
    """
    result = np.broadcast_to(np.eye(4), (n_frames, 4, 4)).copy()
    valid = np.ones(n_frames, dtype=bool)
    for step in path:
        if step.name in per_frame:
            m = per_frame[step.name]
            ok = per_frame_valid[step.name]
            valid &= ok
            # invalid frames may hold anything: invert only the valid ones
            if step.inverted:
                inv = np.broadcast_to(np.eye(4), m.shape).copy()
                if ok.any():
                    inv[ok] = np.linalg.inv(m[ok])
                m = inv
        else:
            m = fixed[step.name]
            m = np.linalg.inv(m) if step.inverted else m
        result = np.matmul(m, result)
    return result, valid
