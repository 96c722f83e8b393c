"""Volumes drawn by failure rate (train/volume_priority.py): the scores and probabilities
are the module's formulas, the environment draws from the probabilities it is given, the
rollout's resets follow the priority, and a resumed run with it is the uninterrupted run."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from sono_mj.exceptions import ConfigurationError
from sono_mj.phantom import phantom_volumes
from tests.test_train_dqn import toy_config
from tests.toy import THREE_TRACKS_ID
from train.checkpoint import latest_checkpoint, load_checkpoint
from train.dqn import Rollout, load_q_network, main, make_vector_env, train
from train.volume_priority import VolumePriority

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_probabilities_are_the_mixture_of_uniform_and_failure_scores() -> None:
    prio = VolumePriority(4, lam=0.5, decay=0.25)
    np.testing.assert_allclose(prio.probabilities(), [0.25] * 4)  # every score 1 before any episode
    prio.update(0, True)  # s0 = 0.75 * 1 + 0.25 * 0
    prio.update(1, False)  # s1 = 0.75 * 1 + 0.25 * 1
    np.testing.assert_allclose(prio.scores, [0.75, 1.0, 1.0, 1.0])
    # P = 0.5 / 4 + 0.5 * s / 3.75
    np.testing.assert_allclose(prio.probabilities(), [0.125 + 0.1, *[0.125 + 0.5 / 3.75] * 3])
    np.testing.assert_array_equal(prio.episodes, [1, 1, 0, 0])

    solved = VolumePriority(3, lam=1.0, decay=1.0)
    for v in (0, 1, 2):
        solved.update(v, True)
    np.testing.assert_allclose(solved.probabilities(), [1 / 3] * 3)  # nothing failing: uniform
    solved.update(1, False)
    np.testing.assert_allclose(solved.probabilities(), [0.0, 1.0, 0.0])

    for kwargs, name in ((dict(lam=1.5, decay=0.5), "--volume-priority "), (dict(lam=0.5, decay=0.0), "--volume-priority-decay")):
        with pytest.raises(ConfigurationError, match=name):
            VolumePriority(3, **kwargs)
    with pytest.raises(ConfigurationError, match="volume_index must be in 0..2"):
        prio3 = VolumePriority(3, lam=0.5, decay=0.5)
        prio3.update(3, True)


def test_the_environment_draws_its_volume_from_the_given_probabilities() -> None:
    env = gym.make("SonoMJ/ProbeNav-v0", volumes=phantom_volumes(2), image_shape=(32, 32))
    drawn = {env.reset(seed=s, options={"volume_probabilities": [0.0, 1.0]})[1]["volume_index"] for s in range(6)}
    assert drawn == {1}
    uniform = {env.reset(seed=s)[1]["volume_index"] for s in range(6)}
    assert uniform == {0, 1}  # the control: without the option both volumes come up
    for bad in ([0.5, 0.6], [1.0], [1.5, -0.5], [np.nan, 1.0]):
        with pytest.raises(ConfigurationError, match=r"volume_probabilities.*2 non-negative numbers summing to 1"):
            env.reset(seed=0, options={"volume_probabilities": bad})


def _volumes_of_episodes(priority: VolumePriority | None, steps: int = 300) -> list[int]:
    envs = make_vector_env(toy_config(Path("unused"), env_id=THREE_TRACKS_ID, num_envs=2, vector="sync"))
    rollout = Rollout(envs, seed=0)
    rollout.priority = priority
    rollout.reset()
    rng = np.random.default_rng(0)
    volumes = []
    for _ in range(steps):
        _, finished = rollout.step(rng.integers(0, 2, size=2))
        volumes += [ep["volume_index"] for ep in finished]
    envs.close()
    return volumes


def test_rollout_resets_draw_from_the_priority_and_update_it() -> None:
    uniform = _volumes_of_episodes(None)
    assert set(uniform) == {0, 1, 2}
    prio = VolumePriority(3, lam=1.0, decay=0.01)
    prio.scores[:] = [0.0, 0.0, 1.0]  # only track 2 fails: with lam = 1 every episode goes there
    focused = _volumes_of_episodes(prio)
    assert len(focused) > 10 and set(focused) == {2}
    assert prio.episodes.tolist() == [0, 0, len(focused)]


def test_resume_with_volume_priority_continues_exactly(tmp_path: Path) -> None:
    kw = dict(env_id=THREE_TRACKS_ID, num_envs=2, vector="sync", pretrain_demos=60, pretrain_updates=10, demo_init=40,
              iterations=80, train_frequency=3, learning_starts=0, checkpoint_interval=40, target_update_interval=7,
              eps_decay_steps=150, volume_priority=0.7, volume_priority_decay=0.5)
    full = train(toy_config(tmp_path / "full", **kw))
    half = train(toy_config(tmp_path / "half", **{**kw, "iterations": 40}))
    saved, _ = load_checkpoint(latest_checkpoint(tmp_path / "half"))
    # the case restore exists for: the two environments' episodes began under different probabilities
    p0, p1 = saved["rollout"]["reset_p"]
    assert p0 is not None and p1 is not None and not np.array_equal(p0, p1)
    assert half["counters"]["train_steps"] == 40
    assert main(["--resume", "--run-dir", str(tmp_path / "half"), "--iterations", "80", "--no-progress"]) == 0
    a, _ = load_checkpoint(latest_checkpoint(tmp_path / "full"))
    b, _ = load_checkpoint(latest_checkpoint(tmp_path / "half"))
    assert a["counters"] == b["counters"] == full["counters"]
    np.testing.assert_array_equal(a["rollout"]["priority"]["scores"], b["rollout"]["priority"]["scores"])
    np.testing.assert_array_equal(a["rollout"]["obs"], b["rollout"]["obs"])
    for key, value in load_q_network(tmp_path / "full").state_dict().items():
        torch.testing.assert_close(value, load_q_network(tmp_path / "half").state_dict()[key], rtol=0, atol=0)
    # RL episodes only, every one counted once
    episodes = full["volume_priority"]["episodes"]
    assert sum(episodes) == int(np.sum(a["rollout"]["priority"]["episodes"])) > 0
