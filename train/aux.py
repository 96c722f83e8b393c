"""Privileged auxiliary targets: what the simulator knows and the images should tell.

The expert's action is a function of where the goal lies from the probe, so a Q-network
that sees only images has to infer that relation; a class label per state (or a TD target)
says little about it. ``--aux-pose W`` adds a regression head
(``SonoNet16(aux_outputs=9)``) trained, with weight ``W``, on the goal's pose in the probe
frame of every training state: a dense, nine-number supervision of the latent that the
policy needs ("auxiliary tasks", Jaderberg et al. 2017; privileged information at
training time only, as in asymmetric actor-critic). The Q-values never read the head: at
test time the agent acts on images alone.

The target of a probe pose ``(R_p, p)`` and the goal ``(R_g, g)``:

    t = [ R_p^T (g - p) / 50 mm ,  (R_p^T R_g) e_x ,  (R_p^T R_g) e_y ]   (9 numbers)

the goal's position in probe coordinates (50 mm scale: the start poses lie 0-100 mm from
the goal) and the first two columns of the relative rotation (a continuous rotation code,
Zhou et al. 2019). Mirror-image poses see the same image but have targets whose x' parts
differ in sign; a squared error then pulls those parts towards their mean, which costs the
head nothing it could have known.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

#: Numbers in a target.
POSE_TARGET_SIZE = 9
#: Scale of the position part (m).
POSITION_SCALE_M = 0.05


def goal_in_probe(probe_pose: np.ndarray, goal_pose: np.ndarray) -> np.ndarray:
    """The 9-number target (module docstring) of two 4x4 poses (metres)."""
    probe_pose, goal_pose = np.asarray(probe_pose, dtype=np.float64), np.asarray(goal_pose, dtype=np.float64)
    rp = probe_pose[:3, :3]
    position = rp.T @ (goal_pose[:3, 3] - probe_pose[:3, 3]) / POSITION_SCALE_M
    relative = rp.T @ goal_pose[:3, :3]
    return np.concatenate([position, relative[:, 0], relative[:, 1]]).astype(np.float32)


def aux_pose_loss(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the batch, summed over the 9 numbers."""
    return F.mse_loss(prediction, target, reduction="none").sum(dim=1).mean()
