"""Ray on this machine (a local cluster on 2 CPUs, started once for the module): a sweep
whose killed trial resumes from its checkpoint when the sweep starts again and whose
merged Table I is the seeds' mean and standard deviation; ``--actors 2`` fills the
learner's replay from both actors and leaves a checkpoint eval.evaluate loads."""

from __future__ import annotations

import json
import os
import signal
import statistics
import threading
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="Ray is the optional extra .[distributed]")

from train.checkpoint import latest_checkpoint  # noqa: E402
from train.sweep import (expand_trials, load_spec, process_alive, read_attempts, run_sweep, trial_dir,  # noqa: E402
                         wait_for_previous_child)


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray cluster for every test here (starting one costs ~15 s on 2 cores)."""
    from train.distributed import connect

    started = connect(num_cpus=2)
    yield
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def phantom_file(tmp_path_factory) -> str:
    from sono_mj.phantom import phantom_volumes
    from sono_mj.volume import save_volume

    return str(save_volume(phantom_volumes(1)[0], tmp_path_factory.mktemp("phantom") / "phantom.npz"))


#: A tiny smoke run on the analytic phantom: 100 demonstrations, 10 pre-training updates,
#: 20 training steps (200 interaction steps); the first checkpoint comes after the demonstrations.
TINY = dict(preset="smoke", eval_episodes=0, pretrain_demos=100, pretrain_updates=10, iterations=20, max_steps=15,
            checkpoint_interval=100)


def _kill_worker_at_first_checkpoint(run_dir: Path, seen: dict) -> None:
    """Wait for the trial's first checkpoint, then SIGKILL the Ray worker running it."""
    deadline = time.monotonic() + 1800  # generous: a busy machine; the loop ends at the checkpoint
    while time.monotonic() < deadline and not (run_dir / "summary.json").exists():
        attempts = read_attempts(run_dir)
        if attempts and attempts[-1]["child_pid"] and latest_checkpoint(run_dir) is not None:
            seen["checkpoint"] = latest_checkpoint(run_dir).name
            os.kill(attempts[-1]["worker_pid"], signal.SIGKILL)
            return
        time.sleep(0.05)


def test_sweep_resumes_a_killed_trial_and_merges_table1(tmp_path: Path, local_ray, phantom_file: str) -> None:
    lines = [f"{k} = {json.dumps(v)}" for k, v in {**TINY, "volumes": [phantom_file]}.items()]
    spec_path = tmp_path / "tiny.toml"
    spec_path.write_text("name = 'tiny'\n[trainer]\n" + "\n".join(lines) + "\n[grid]\nseed = [0, 1]\n[resources]\ncpu = 1\n"
                         f"[evaluation]\nvolumes = [{json.dumps(phantom_file)}]\n[failure]\nmax_failures = 0\n")
    spec = load_spec(spec_path, out=tmp_path / "sweep")
    first, second = expand_trials(spec)
    killed = trial_dir(spec, second)
    seen: dict = {}
    watcher = threading.Thread(target=_kill_worker_at_first_checkpoint, args=(killed, seen), daemon=True)
    watcher.start()
    outcome = run_sweep(spec, verbose=0, poll_s=0.5)
    watcher.join(timeout=5)
    assert "checkpoint" in seen, "the trial finished before its worker could be killed"
    assert outcome.finished == [first.name] and outcome.failed == [second.name] and outcome.table is None
    assert not (killed / "summary.json").exists()  # killed mid-run
    wait_for_previous_child(read_attempts(killed))  # the orphaned trainer writes its SIGTERM checkpoint
    assert not process_alive(read_attempts(killed)[-1]["child_pid"])
    at_restart = latest_checkpoint(killed).name  # the trainer checkpoints on the SIGTERM its death sends

    outcome = run_sweep(spec, verbose=0, poll_s=0.5)
    assert outcome.skipped == [first.name] and outcome.finished == [second.name] and outcome.failed == []
    assert len(read_attempts(trial_dir(spec, first))) == 1  # the finished trial was not started again
    attempts = read_attempts(killed)
    assert [a["resumed_from"] for a in attempts] == [None, at_restart]
    assert at_restart >= seen["checkpoint"]
    log = (killed / "trial.log").read_text()
    assert log.count("resumed ") == 1 and f"resumed {killed / 'checkpoints' / at_restart}" in log
    counters = json.loads((killed / "summary.json").read_text())["counters"]
    assert counters["demo_steps"] == TINY["pretrain_demos"] and counters["train_steps"] == TINY["iterations"]

    # the merged table: per seed the trial's eval.evaluate row, then mean and sample std over the seeds
    rows = json.loads((spec.out / "table1.json").read_text())["rows"]
    assert len(rows) == 1 and rows[0]["trials"] == [first.name, second.name]
    for key in ("success_rate", "position_error_mm", "orientation_error_deg"):
        per_seed = []
        for trial in (first, second):
            summary = json.loads((trial_dir(spec, trial) / "eval" / "table.json").read_text())["rows"][0]["summary"]
            assert summary["cases"] == 3  # 1 phantom volume x 3 seeded starts
            value = summary[key] if key == "success_rate" else summary[key]["mean"]
            per_seed.append(100 * value if key == "success_rate" else value)
        assert rows[0][key]["mean"] == pytest.approx(statistics.fmean(per_seed))
        assert rows[0][key]["std"] == pytest.approx(statistics.stdev(per_seed))
    assert "| 2 (3 cases each) |" in (spec.out / "table1.md").read_text()

    again = run_sweep(spec, verbose=0)  # everything done: no Ray work, the same table
    assert again.skipped == [first.name, second.name] and again.finished == [] and again.table == spec.out / "table1.md"


def test_actors_fill_the_replay_from_both_and_the_checkpoint_evaluates(tmp_path: Path, local_ray, phantom_file: str) -> None:
    """``--actors 2`` on the smoke preset: both actors' streams in the learner's replay, each
    starting with its own seeded episode; one update per 10 interaction steps; eval.evaluate
    loads the checkpoint."""
    import gymnasium as gym
    import numpy as np

    from eval.evaluate import main as evaluate_main
    from train.checkpoint import load_checkpoint
    from train.dqn import TRAIN_SEEDS, episode_seed, main as train_main

    run = tmp_path / "actors"
    argv = ["--preset", "smoke", "--volumes", phantom_file, "--run-dir", str(run), "--no-progress", "--eval-episodes", "0",
            "--actors", "2", "--actor-chunk", "5", "--pretrain-demos", "60", "--pretrain-updates", "5", "--iterations", "10",
            "--max-steps", "15", "--demo-init", "1000", "--seed", "3"]
    assert train_main(argv) == 0
    state, replay = load_checkpoint(latest_checkpoint(run))
    counters = state["counters"]
    # the paper's ratio on the global count: the 10th update is owed at interaction step 100 (chunks of 5)
    assert counters["train_steps"] == 10 and counters["global_step"] == 100
    assert replay.num_streams == 2
    for stream in range(2):
        assert replay.has_transition[stream].sum() > 30, f"stream {stream} (actor {stream}) stored too little"
        # slot 0 of stream s: the first frame of episode 0 of global environment s (seed + s)
        env = gym.make("SonoMJ/ProbeNav-v0", volumes=[phantom_file], image_shape=(32, 32), max_steps=15)
        obs, _ = env.reset(seed=episode_seed(TRAIN_SEEDS, 3, stream, 0))
        np.testing.assert_array_equal(replay.frames[stream, 0], obs[-1])
        env.close()
    assert evaluate_main(["--checkpoint", f"actors={latest_checkpoint(run)}", "--volumes", phantom_file, "--no-baselines",
                          "--max-volumes", "1", "--no-progress", "--out", str(tmp_path / "eval")]) == 0
    rows = json.loads((tmp_path / "eval" / "table.json").read_text())["rows"]
    assert [(r["label"], r["summary"]["cases"]) for r in rows] == [("actors", 3)]
