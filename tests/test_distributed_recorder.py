"""The actor side of --actors without Ray: an ExperienceActor (a plain object here) records
what train.dqn.collect_step stores, and apply_ops rebuilds on the learner exactly the
replay memory a local Rollout over the same global environment writes."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from sono_mj.policies import ExpertPolicy
from train.distributed import ExperienceActor, apply_ops
from train.dqn import TRAIN_SEEDS, Config, Rollout, collect_step, make_vector_env
from train.replay import ReplayMemory


@pytest.fixture(scope="module")
def phantom_file(tmp_path_factory) -> str:
    from sono_mj.phantom import phantom_volumes
    from sono_mj.volume import save_volume

    return str(save_volume(phantom_volumes(1)[0], tmp_path_factory.mktemp("phantom") / "phantom.npz"))


def test_actor_transitions_rebuild_the_local_replay(phantom_file: str) -> None:
    cfg = Config(volumes=(phantom_file,), image_shape=(32, 32), max_steps=12, seed=5, demo_epsilon=0.0)
    steps = 30  # crosses episode ends (expert episodes end at the goal or after 12 steps)
    # actor 1 of a pool with one environment per actor is global environment 1: a run seeded 5 + 1
    local = ReplayMemory(500, (32, 32), 4, 1)
    envs = make_vector_env(cfg, num_envs=1)
    rollout = Rollout(envs, seed=cfg.seed + 1, purpose=TRAIN_SEEDS, replay=local)
    rollout.reset()
    expert = ExpertPolicy()
    episodes = sum(len(collect_step(rollout, np.random.default_rng(0), cfg, expert=expert)[1]) for _ in range(steps))
    envs.close()
    assert episodes >= 1

    actor = ExperienceActor(asdict(cfg), 1)
    shipped = ReplayMemory(1000, (32, 32), 4, 2)  # the learner's memory: stream 1 is actor 1's environment
    apply_ops(shipped, actor.start(None, advance=False)["ops"], offset=1)
    result = actor.run(steps, "expert", 0.0, None)
    assert apply_ops(shipped, result["ops"], offset=1) == steps and result["steps"] == steps
    assert len(result["finished"]) == episodes
    for name in ReplayMemory._ARRAYS:
        np.testing.assert_array_equal(getattr(shipped, name)[1], getattr(local, name)[0], err_msg=name)
    assert shipped.size[0] == 0 and shipped.size[1] == local.size[0]
    actor.close()
