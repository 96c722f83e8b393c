"""Pose backends: how a commanded probe pose is realised.

``"none"`` (:class:`~sono_mj.backends.kinematic.ExactBackend`) realises every command
exactly, as the paper's simulator did; ``"iiwa"`` moves a simulated KUKA LBR iiwa.
"""

from sono_mj.backends.base import MoveResult, PoseBackend, make_backend

__all__ = ["MoveResult", "PoseBackend", "make_backend"]
