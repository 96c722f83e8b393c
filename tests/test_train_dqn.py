"""DQN end to end: learns a task with a known optimal policy, pre-training imitates the
expert, smoke runs produce loadable checkpoints, resume is exact, parallel envs match."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from train.checkpoint import latest_checkpoint, load_checkpoint
from train.dqn import Config, GreedyQPolicy, Rollout, episode_seed, load_q_network, main, make_vector_env, train
from tests.toy import ENV_ID, ToyNavEnv


@pytest.fixture(scope="module")
def phantom_file(tmp_path_factory) -> str:
    """The analytic phantom as a volume file (fast, independent of the cohort build)."""
    from sono_mj.phantom import phantom_volumes
    from sono_mj.volume import save_volume

    return str(save_volume(phantom_volumes(1)[0], tmp_path_factory.mktemp("phantom") / "phantom.npz"))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def toy_config(run_dir: Path, **overrides) -> Config:
    base = Config(
        env_id=ENV_ID, image_shape=(16, 16), width=0.25, max_steps=20, run_dir=str(run_dir),
        pretrain_demos=0, pretrain_updates=0, demo_init=0, buffer_size=4000, batch_size=32,
        iterations=1500, train_frequency=1, target_update_interval=50, eps_start=0.5, eps_end=0.05,
        eps_decay_steps=1000, lr_boundaries=(1000,), lr_values=(1e-2, 1e-3), learning_starts=100,
        checkpoint_interval=10_000, log_interval=100, eval_episodes=0, progress=False, seed=0,
    )
    return replace(base, **overrides)


def greedy_reaches_goal_optimally(net: torch.nn.Module) -> list[int]:
    """Starts from which the greedy policy does NOT take the shortest path to the goal."""
    env = ToyNavEnv(image_shape=(16, 16), max_steps=20)
    policy = GreedyQPolicy(net, torch.device("cpu"))
    failures = []
    for start in range(env.length):
        if start == env.goal:
            continue
        obs, _ = env.reset(seed=0, options={"start": start})
        for _ in range(abs(start - env.goal)):
            assert policy(obs[None])[0] in env.optimal_actions() or failures.append(start) or True
            obs, _, terminated, _, _ = env.step(int(policy(obs[None])[0]))
        if not terminated:
            failures.append(start)
    return sorted(set(failures))


def test_dqn_learns_toy_task_from_scratch(tmp_path: Path) -> None:
    """No demonstrations, no pre-training: pure epsilon-greedy DQN finds the optimal policy."""
    summary = train(toy_config(tmp_path / "run"))
    assert summary["counters"]["train_steps"] == 1500
    net = load_q_network(tmp_path / "run")
    assert greedy_reaches_goal_optimally(net) == []
    # Q* at the start next to the goal: moving onto the goal is worth the +10 bonus
    env = ToyNavEnv(image_shape=(16, 16))
    obs, _ = env.reset(options={"start": env.goal - 1})
    q = GreedyQPolicy(net, torch.device("cpu")).q_values(obs[None])[0]
    assert q[1] == pytest.approx(10.0, abs=1.0)  # Q*(s, a*) = 10 everywhere with gamma 0.9
    assert q[1] > q[[0, 2, 3, 4, 5, 6, 7, 8, 9]].max() + 0.3


def test_pretraining_imitates_the_expert(tmp_path: Path) -> None:
    # 800 updates: at 300 the policy from the farthest start was optimal on some CPUs and
    # not on others (a knife's edge); by 800 the expert's action leads by the margin everywhere
    cfg = toy_config(tmp_path / "run", pretrain_demos=600, pretrain_updates=800, demo_init=200, iterations=0)
    summary = train(cfg)
    assert summary["counters"]["phase"] == "rl" and summary["counters"]["pretrain_steps"] == 800
    assert greedy_reaches_goal_optimally(load_q_network(tmp_path / "run")) == []


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_q_network(path).state_dict()


def test_resume_continues_exactly(tmp_path: Path) -> None:
    """Run to N training steps, stop, resume to 2N == one uninterrupted 2N run (2 envs)."""
    kw = dict(num_envs=2, vector="sync", pretrain_demos=100, pretrain_updates=20, demo_init=60, iterations=60,
              train_frequency=3, learning_starts=0, checkpoint_interval=40, target_update_interval=7, eps_decay_steps=150)
    full = train(toy_config(tmp_path / "full", **kw))
    half = train(toy_config(tmp_path / "half", **{**kw, "iterations": 30}))
    assert half["counters"]["train_steps"] == 30
    assert main(["--resume", "--run-dir", str(tmp_path / "half"), "--iterations", "60", "--no-progress"]) == 0
    a, replay_a = load_checkpoint(latest_checkpoint(tmp_path / "full"))
    b, replay_b = load_checkpoint(latest_checkpoint(tmp_path / "half"))
    assert a["counters"] == b["counters"] == full["counters"]
    # the replay memory is checkpointed in chunks (only what each checkpoint added); the
    # resumed run's memory, rebuilt from its chunks, is the uninterrupted run's
    for run in ("full", "half"):
        ckpts = tmp_path / run / "checkpoints"
        assert sorted(p.name for p in (latest_checkpoint(tmp_path / run) / "replay").iterdir()) == ["meta.json"]
        assert any((ckpts / "replay_chunks").glob("chunk_*"))
    for name in replay_a._ARRAYS:
        np.testing.assert_array_equal(getattr(replay_a, name), getattr(replay_b, name), err_msg=name)
    np.testing.assert_array_equal(replay_a.head, replay_b.head)
    np.testing.assert_array_equal(replay_a.size, replay_b.size)
    assert replay_a.rng.bit_generator.state == replay_b.rng.bit_generator.state
    assert a["counters"]["train_steps"] == 60
    for key, value in _weights(tmp_path / "full").items():
        torch.testing.assert_close(value, _weights(tmp_path / "half")[key], rtol=0, atol=0)
    np.testing.assert_array_equal(a["rollout"]["obs"], b["rollout"]["obs"])
    assert a["rollout"]["actions"] == b["rollout"]["actions"]
    config = json.loads((tmp_path / "half" / "config.json").read_text())
    assert config["iterations"] == 60 and config["num_envs"] == 2

    # a real kill: SIGTERM a CLI run mid-way; it checkpoints at a safe point; resuming it
    # ends bit-identical to the uninterrupted run
    killed = tmp_path / "killed"
    flags = ["--env-id", ENV_ID, "--image-shape", "16", "16", "--width", "0.25", "--max-steps", "20",
             "--buffer-size", "4000", "--target-update-interval", "7", "--eps-start", "0.5", "--eps-end", "0.05",
             "--eps-decay-steps", "150", "--lr-boundaries", "1000", "--lr-values", "0.01", "0.001",
             "--num-envs", "2", "--vector", "sync", "--pretrain-demos", "100", "--pretrain-updates", "20",
             "--demo-init", "60", "--iterations", "60", "--train-frequency", "3", "--learning-starts", "0",
             "--checkpoint-interval", "40", "--eval-episodes", "0", "--no-progress", "--threads", "1",
             "--run-dir", str(killed)]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-m", "train.dqn", *flags], env=env, stderr=subprocess.PIPE)
    deadline = time.time() + 600  # a loaded machine takes long to import; SIGTERM only once the handler is in
    while latest_checkpoint(killed) is None and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode in (0, 130), err.decode()[-2000:]
    assert main(["--resume", "--run-dir", str(killed), "--no-progress"]) == 0
    c, _ = load_checkpoint(latest_checkpoint(killed))
    assert c["counters"] == a["counters"]
    for key, value in _weights(tmp_path / "full").items():
        torch.testing.assert_close(value, _weights(killed)[key], rtol=0, atol=0)


def test_async_workers_match_in_process_envs(tmp_path: Path) -> None:
    kw = dict(num_envs=2, pretrain_demos=40, pretrain_updates=5, demo_init=20, iterations=15, train_frequency=2, learning_starts=0)
    a = train(toy_config(tmp_path / "async", vector="async", **kw))
    s = train(toy_config(tmp_path / "sync", vector="sync", **kw))
    assert a["counters"] == s["counters"]
    for key, value in _weights(tmp_path / "async").items():
        torch.testing.assert_close(value, _weights(tmp_path / "sync")[key], rtol=0, atol=0)


def test_vector_env_i_matches_a_single_env_with_its_seed(phantom_file: str) -> None:
    import sono_mj  # noqa: F401

    cfg = Config(volumes=(phantom_file,), image_shape=(32, 32), max_steps=15, num_envs=2, vector="async")
    envs = make_vector_env(cfg)
    try:
        rollout = Rollout(envs, seed=5)
        rollout.reset()
        rng = np.random.default_rng(0)
        actions = rng.integers(0, 10, size=(20, 2))
        seen = [rollout.obs.copy()]
        for a in actions:
            seen.append(rollout.step(a)[0].copy())
    finally:
        envs.close()
    single = gym.make("SonoMJ/ProbeNav-v0", volumes=[phantom_file], image_shape=(32, 32), max_steps=15)
    episode = 0
    obs, _ = single.reset(seed=episode_seed(0, 6, 0, episode))  # env 1 of seed 5 == env 0 of seed 6
    np.testing.assert_array_equal(obs, seen[0][1])
    for t, a in enumerate(actions[:, 1]):
        obs, _, terminated, truncated, _ = single.step(int(a))
        if terminated or truncated:
            episode += 1
            obs, _ = single.reset(seed=episode_seed(0, 6, 0, episode))
        np.testing.assert_array_equal(obs, seen[t + 1][1])
    assert episode >= 1  # crossed at least one reset (max_steps 15 < 20 steps)


def _smoke(tmp_path: Path, robot: str, volume: str, *extra: str) -> None:
    """The smoke preset through the CLI on the phantom (CI runs it on the built-in cohort)."""
    run = tmp_path / f"smoke-{robot}"
    args = ["--preset", "smoke", "--robot", robot, "--volumes", volume, "--run-dir", str(run), "--no-progress", "--eval-episodes", "1", *extra]
    assert main(args) == 0
    ckpt = latest_checkpoint(run)
    assert ckpt is not None
    state, replay = load_checkpoint(ckpt)
    assert state["counters"]["phase"] == "rl"
    assert state["counters"]["train_steps"] == json.loads((run / "config.json").read_text())["iterations"]
    assert replay is not None and len(replay) > 0
    net = load_q_network(run)
    assert net(torch.zeros(1, 4, 32, 32, dtype=torch.uint8)).shape == (1, 10)
    summary = json.loads((run / "summary.json").read_text())
    assert set(summary["eval"]) == {"greedy", "random", "expert"}
    # eval.evaluate's protocol (the one evaluation loop): --eval-episodes 1 -> 1 volume x 3 seeded starts
    assert [row["cases"] for row in summary["eval"].values()] == [3, 3, 3]
    config = json.loads((run / "config.json").read_text())
    assert config["preset"] == "smoke" and config["image_shape"] == [32, 32] and config["robot"] == robot
    assert any((run / "tb" / "rl").iterdir())


def test_smoke_run_robot_none(tmp_path: Path, phantom_file: str) -> None:
    _smoke(tmp_path, "none", phantom_file)


@pytest.mark.slow
def test_smoke_run_robot_iiwa(tmp_path: Path, phantom_file: str) -> None:
    if importlib.util.find_spec("sono_mj.backends.iiwa") is None:
        pytest.skip("sono_mj.backends.iiwa (the KUKA iiwa backend) does not exist yet")
    _smoke(tmp_path, "iiwa", phantom_file, "--max-steps", "10", "--pretrain-demos", "40", "--iterations", "5", "--checkpoint-interval", "20")


def test_the_trainer_does_not_import_test_code():
    """The toy task is test code: training imports it only when a run names it by
    ``tests.toy:...`` (gymnasium's module:id form)."""
    code = ("import sys, gymnasium as gym, train.dqn; "
            "assert not any(m.startswith('tests') for m in sys.modules), sorted(m for m in sys.modules if m.startswith('tests')); "
            "assert 'SonoMJTrain/ToyNav-v0' not in gym.registry")
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root, env={**os.environ, "PYTHONPATH": str(root)})
    env = gym.make(ENV_ID)  # the explicit opt-in
    assert isinstance(env.unwrapped, ToyNavEnv)
    env.close()


def test_worker_processes_get_single_threaded_confidence_maps():
    from train.dqn import env_kwargs

    cfg = Config(conf=True, num_envs=2)
    assert env_kwargs(cfg, "train", 2)["confidence_options"] == {"parallel": False}
    assert "confidence_options" not in env_kwargs(cfg, "train", 1)  # one process: two threads per map
    assert "confidence_options" not in env_kwargs(replace(cfg, vector="sync"), "train", 2)
    assert "confidence_options" not in env_kwargs(replace(cfg, conf=False), "train", 2)
