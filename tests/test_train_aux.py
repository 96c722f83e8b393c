"""train.aux: the goal-in-probe target against hand-computed poses, the auxiliary head of
SonoNet-16 (separate from the Q-values), and that the supervised trainer fits it."""

from __future__ import annotations

import numpy as np
import torch

from sono_mj.pose import rotation_about
from train.aux import POSE_TARGET_SIZE, goal_in_probe
from train.sononet import SonoNet16
from train.supervised import predict, train_classifier


def _pose(rotation: np.ndarray, position: tuple[float, float, float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rotation, position
    return m


def test_goal_in_probe_matches_hand_computed_poses() -> None:
    np.testing.assert_allclose(goal_in_probe(np.eye(4), np.eye(4)), [0, 0, 0, 1, 0, 0, 0, 1, 0], atol=1e-7)
    # probe at the origin turned +90 deg about z: its x' axis is world +y, its y' axis world -x
    probe = _pose(rotation_about("z", np.pi / 2), (0.0, 0.0, 0.0))
    goal = _pose(np.eye(3), (0.05, 0.1, 0.0))  # 50 mm along world x, 100 mm along world y
    t = goal_in_probe(probe, goal)
    assert t.shape == (POSE_TARGET_SIZE,) and t.dtype == np.float32
    np.testing.assert_allclose(t[:3], [2.0, -1.0, 0.0], atol=1e-6)  # (100 mm along x', -50 mm along y') / 50 mm
    np.testing.assert_allclose(t[3:6], [0.0, -1.0, 0.0], atol=1e-6)  # goal's x axis (world x) is -y' of the probe
    np.testing.assert_allclose(t[6:], [1.0, 0.0, 0.0], atol=1e-6)  # goal's y axis (world y) is +x' of the probe


def test_aux_head_is_separate_from_the_q_values() -> None:
    torch.manual_seed(0)
    net = SonoNet16(4, 10, 0.25, aux_outputs=POSE_TARGET_SIZE).eval()
    x = torch.randint(0, 255, (3, 4, 32, 32), dtype=torch.uint8)
    q, aux = net.forward_aux(x)
    assert q.shape == (3, 10) and aux.shape == (3, POSE_TARGET_SIZE)
    torch.testing.assert_close(q, net(x))
    with torch.no_grad():
        net.aux_head.weight.add_(1.0)
    torch.testing.assert_close(net(x), q)  # the Q-values never read the head
    assert not torch.allclose(net.forward_aux(x)[1], aux)
    assert SonoNet16(**net.config()).aux_outputs == POSE_TARGET_SIZE
    assert "aux_outputs" not in SonoNet16(4, 10, 0.25).config()


def test_supervised_trainer_fits_the_aux_targets_only_when_asked() -> None:
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 255, (64, 4, 32, 32), dtype=np.uint8)
    brightness = obs.reshape(64, -1).mean(axis=1) / 255.0
    targets = np.repeat(((brightness - brightness.mean()) / brightness.std())[:, None], POSE_TARGET_SIZE, axis=1).astype(np.float32)
    data = {"obs": obs, "expert": rng.integers(0, 10, 64), "goal_in_probe": targets}

    def aux_error(weight: float) -> float:
        torch.manual_seed(0)
        net = SonoNet16(4, 10, 0.25, aux_outputs=POSE_TARGET_SIZE)
        train_classifier(net, data, epochs=30, lr=3e-3, batch_size=16, seed=0, progress=False, aux_weight=weight)
        net.eval()
        with torch.no_grad():
            aux = net.forward_aux(torch.from_numpy(obs))[1].numpy()
        assert predict(net, obs).shape == (64,)
        return float(np.mean((aux - targets) ** 2))

    trained, untrained = aux_error(1.0), aux_error(0.0)
    assert trained < 0.3 < untrained
