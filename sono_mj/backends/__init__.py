"""Pose backends: how a commanded probe pose is realised.

``"none"`` (:class:`~sono_mj.backends.kinematic.ExactBackend`) realises every command
exactly, as the paper's simulator did; ``"iiwa"`` moves a simulated KUKA LBR iiwa.
"""

import os

from sono_mj.backends.base import MoveResult, PoseBackend, make_backend


def use_headless_gl() -> None:
    """Choose EGL for MuJoCo's offscreen rendering unless the user chose (``MUJOCO_GL`` is
    set) or a display exists. Call it at an entry point before mujoco is first imported
    (the platform is fixed at that import); it never overrides a value the user set."""
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")


__all__ = ["MoveResult", "PoseBackend", "make_backend", "use_headless_gl"]
