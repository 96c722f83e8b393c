"""The action code (``ProbeNavEnv(action_code=True)``): each frame carries the move that
produced it, the network reads it, augmentation and checkpoints keep it; and the heading
figure of train.supervised that showed why it is needed (mirror-symmetric backs)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import sono_mj  # noqa: F401  (registers the environment)
from sono_mj.exceptions import ConfigurationError
from sono_mj.phantom import phantom_volumes
from train.augment import Augmentation
from train.sononet import SonoNet16
from sono_mj.task import heading_deg


@pytest.fixture(scope="module")
def volumes():
    return phantom_volumes(1, voxel_mm=2.0)


def _make(volumes, **kw):
    return gym.make("SonoMJ/ProbeNav-v0", volumes=volumes, image_shape=(32, 32), **kw)


def test_frames_carry_the_move_that_produced_them_above_the_unchanged_image(volumes) -> None:
    coded, plain = _make(volumes, action_code=True), _make(volumes)
    assert coded.observation_space.shape == (4, 33, 32)
    obs, _ = coded.reset(seed=5)
    ref, _ = plain.reset(seed=5)
    assert not obs[:, 0].any()  # after a reset no frame was produced by a move
    np.testing.assert_array_equal(obs[:, 1:], ref)
    for action in (3, 7, 0):
        obs, *_ = coded.step(action)
        ref, *_ = plain.step(action)
        np.testing.assert_array_equal(obs[:, 1:], ref)  # the images are the plain env's
    # frames t-2, t-1, t were produced by 3, 7, 0; frame t-3 is the reset frame
    assert [np.flatnonzero(row).tolist() for row in obs[:, 0]] == [[], [3], [7], [0]]
    assert obs[3, 0, 0] == 255


def test_action_code_needs_room_for_every_action(volumes) -> None:
    with pytest.raises(ConfigurationError, match="image_shape"):
        gym.make("SonoMJ/ProbeNav-v0", volumes=volumes, image_shape=(32, 8), action_code=True)


def test_network_reads_the_code_row_and_only_it_apart_from_the_image() -> None:
    torch.manual_seed(0)
    net = SonoNet16(4, 10, 0.25, action_code=True).eval()
    x = torch.randint(0, 256, (2, 4, 33, 32), dtype=torch.uint8)
    x[:, :, 0] = 0
    x[:, 3, 0, 4] = 255
    with torch.no_grad():
        q = net(x)
        other = x.clone()
        other[:, 3, 0, 4], other[:, 3, 0, 5] = 0, 255  # the last move was +ry, not +rx
        assert (net(other) - q).abs().max() > 1e-3
        beyond = x.clone()
        beyond[:, :, 0, 10:] = 200  # columns past the 10 actions are not part of the code
        torch.testing.assert_close(net(beyond), q)
        # a network without the code sees the same image rows as a plain 4-frame input
        assert net.config()["action_code"] is True
    assert "action_code" not in SonoNet16(4, 10, 0.25).config()


def test_code_dropout_clears_the_code_rows_of_whole_states_only() -> None:
    """Past-action dropout: a dropped state loses the code row of every frame (the env's
    "no move yet"), the images and the other states stay as they were."""
    from train.augment import drop_action_codes

    x = torch.randint(1, 256, (2000, 4, 9, 12), dtype=torch.uint8)
    before = x.clone()
    out = drop_action_codes(x, np.random.default_rng(3), 0.3)
    torch.testing.assert_close(x, before)  # a new tensor
    torch.testing.assert_close(out[:, :, 1:], x[:, :, 1:])
    dropped = (out[:, :, 0] == 0).flatten(1).all(dim=1)
    kept = (out[:, :, 0] == x[:, :, 0]).flatten(1).all(dim=1)
    assert bool((dropped ^ kept).all())  # each state whole: all 4 code rows cleared, or none
    assert 530 <= int(dropped.sum()) <= 670  # 2000 x 0.3 = 600 (binomial sd 20)
    torch.testing.assert_close(drop_action_codes(x, np.random.default_rng(3), 0.0), x)
    with pytest.raises(ValueError, match="1.5"):
        drop_action_codes(x, np.random.default_rng(3), 1.5)


def test_classifier_with_every_code_dropped_never_trains_the_code_embedding() -> None:
    """``train.supervised --code-dropout``: the dropout reaches the training batches (with
    all codes dropped the code embedding gets no gradient; without, it learns)."""
    from train.supervised import train_classifier

    rng = np.random.default_rng(0)
    obs = rng.integers(1, 256, (64, 4, 33, 32), dtype=np.uint8)
    obs[:, :, 0] = 0
    obs[np.arange(64), :, 0, rng.integers(0, 10, 64)] = 255
    data = {"obs": obs, "expert": rng.integers(0, 10, 64)}
    embedding = {}
    for p in (0.0, 1.0):
        torch.manual_seed(0)
        net = SonoNet16(4, 10, 0.25, action_code=True)
        start = net.code_embedding.weight.detach().clone()
        train_classifier(net, data, epochs=1, lr=1e-2, batch_size=16, seed=0, progress=False, code_rows=1, code_dropout=p)
        embedding[p] = (net.code_embedding.weight.detach() - start).abs().max().item()
    assert embedding[1.0] == 0.0 and embedding[0.0] > 1e-4


def test_augmentation_leaves_the_code_row_alone() -> None:
    rng = np.random.default_rng(0)
    x = torch.randint(1, 256, (3, 4, 33, 32), dtype=torch.uint8)
    x[:, :, 0] = 0
    x[:, :, 0, 2] = 255
    out = Augmentation(code_rows=1)(x, rng)
    torch.testing.assert_close(out[:, :, 0], x[:, :, 0])
    assert out.shape == x.shape and not torch.equal(out[:, :, 1:], x[:, :, 1:])


def test_checkpoint_of_an_action_code_network_asks_the_env_for_the_code(tmp_path: Path) -> None:
    from eval.policy import load_checkpoint_policy

    net = SonoNet16(4, 10, 0.25, action_code=True)
    torch.save({"net_config": net.config(), "state_dict": net.state_dict(), "image_shape": [32, 32], "frame_stack": 4},
               tmp_path / "q_network.pt")
    policy = load_checkpoint_policy(tmp_path)
    assert policy.env_kwargs["action_code"] is True and policy.network.action_code


def _yaw(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("turn", [0.0, 30.0, -90.0, 90.0, 150.0, 180.0])
def test_heading_is_the_signed_turn_about_z_from_the_goal_axis(turn: float) -> None:
    goal = _yaw(20.0)
    probe = _yaw(20.0 + turn) @ np.array([[1.0, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    got = heading_deg(probe, goal)
    assert got == pytest.approx(turn if turn != 180.0 else abs(got), abs=1e-6)
    assert abs(got) == pytest.approx(abs(turn), abs=1e-6)


def test_trainer_stores_coded_frames_and_its_network_reads_them(tmp_path: Path, volumes) -> None:
    from sono_mj.volume import save_volume
    from train.checkpoint import latest_checkpoint, load_checkpoint, load_trained_network
    from train.dqn import main

    volume = str(save_volume(volumes[0], tmp_path / "phantom.npz"))
    run = tmp_path / "run"
    assert main(["--preset", "smoke", "--volumes", volume, "--run-dir", str(run), "--no-progress", "--threads", "1",
                 "--pretrain-demos", "60", "--demo-init", "60", "--pretrain-updates", "2", "--iterations", "2",
                 "--eval-episodes", "0", "--no-test-eval", "--action-code", "--augment"]) == 0
    _, replay = load_checkpoint(latest_checkpoint(run))
    assert replay.frame_shape == (33, 32)  # the smoke preset's 32 x 32 images under the code row
    rows = replay.frames[replay.has_transition][:, 0]  # code rows of the stored frames
    codes = rows[rows.any(axis=1)]
    assert len(codes) > 20 and np.all((codes == 255).sum(axis=1) == 1)
    stored = codes.argmax(axis=1)
    assert set(stored.tolist()) <= set(range(10))
    network, settings = load_trained_network(run)
    assert network.action_code and settings["action_code"] is True
