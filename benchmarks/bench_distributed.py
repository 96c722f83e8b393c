"""Throughput of ``train.dqn --actors N``: interaction steps/s and learner updates/s.

``python -m benchmarks.bench_distributed [--actors 1 2 4] [--iterations 40] [--repeat R] [--volumes FILE ...]``
prints JSON. Each configuration runs the real trainer (:func:`train.dqn.train`) with the
robot ``iiwa`` and the confidence reward (the actors' confidence maps on one thread each),
the quick preset's network and images, a token demonstration phase and pre-training, then
``--iterations`` training steps (10x as many interaction steps) of the RL phase. The RL
phase is timed between its first checkpoint (``step_000000000``, written as it starts) and
its last (written as it ends), from the files' modification times, so start-up of the
environments, of Ray and of the actors is excluded.

Figures per configuration ``inprocess`` (no Ray, one environment: the baseline) and
``actors_N``: ``steps_per_s`` (interaction steps of the RL phase / its seconds),
``updates_per_s`` (training steps / the same seconds; the paper's 1:10 ratio holds, so
this is steps_per_s / 10), ``ratio_to_inprocess``; and ``learner_only_updates_per_s``:
the learner's update rate on a filled memory with no environment stepping at all (its
ceiling). ``--repeat R`` runs every configuration R times, interleaved, and reports each
figure's median over the rounds (``steps_per_s_runs``: each round's rate). On a 2-core
machine the actors and the learner share the cores, so more actors can not add
throughput once both cores are busy; the JSON records the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np


def _rl_phase_seconds(run_dir: Path) -> float:
    root = run_dir / "checkpoints"
    first = root / "step_000000000" / "state.pt"
    last = root / (root / "latest").read_text().strip() / "state.pt"
    return last.stat().st_mtime - first.stat().st_mtime


def base_config(run_dir: Path, iterations: int, volumes: Sequence[str] | None) -> Any:
    from train.dqn import resolve_config

    return resolve_config(dict(
        # no phase 0: the quick preset imitates first (16-21 min), which is not what is timed here
        preset="quick", imitation=False, robot="iiwa", conf=True, run_dir=str(run_dir), pretrain_demos=64, pretrain_updates=1, demo_init=64,
        iterations=iterations, checkpoint_interval=10**9, checkpoint_keep=4, eval_episodes=0, test_eval=False,
        progress=False, threads=1, volumes=tuple(volumes) if volumes else None,
    ))


def time_training(cfg: Any) -> dict[str, float]:
    from train.dqn import train

    t0 = time.perf_counter()
    summary = train(cfg)
    seconds = _rl_phase_seconds(Path(cfg.run_dir))
    c = summary["counters"]
    return {"steps_per_s": c["global_step"] / seconds, "updates_per_s": c["train_steps"] / seconds,
            "rl_seconds": seconds, "interaction_steps": c["global_step"], "train_steps": c["train_steps"],
            "wall_seconds_with_startup": time.perf_counter() - t0}


def learner_only(cfg: Any, updates: int = 40) -> float:
    """Updates/s of :func:`train.dqn.dqn_update` on a random filled memory (no environments)."""
    import torch

    from train.dqn import dqn_update
    from train.replay import ReplayMemory
    from train.sononet import SonoNet16

    torch.set_num_threads(max(1, cfg.threads))
    rng = np.random.default_rng(0)
    shape = tuple(cfg.image_shape)
    replay = ReplayMemory(2000, shape, cfg.frame_stack, 1)
    replay.start_episode(0, rng.integers(0, 255, (cfg.frame_stack, *shape), dtype=np.uint8))
    for _ in range(1000):
        replay.add(0, int(rng.integers(10)), float(rng.normal()), False, rng.integers(0, 255, (cfg.frame_stack, *shape), dtype=np.uint8))
    q = SonoNet16(cfg.frame_stack, 10, cfg.width)
    q.channels_last()
    target = SonoNet16(cfg.frame_stack, 10, cfg.width).eval()
    opt = torch.optim.Adam(q.parameters(), lr=1e-3)
    device = torch.device("cpu")
    for _ in range(3):
        dqn_update(q, target, opt, replay, cfg, device, 1e-3)
    t0 = time.perf_counter()
    for _ in range(updates):
        dqn_update(q, target, opt, replay, cfg, device, 1e-3)
    return updates / (time.perf_counter() - t0)


def median_over_repeats(runs: Sequence[dict[str, float]]) -> dict[str, Any]:
    """One configuration's figures over repeated runs: each figure's median (numpy's: the
    mean of the middle two for an even count), and ``steps_per_s_runs``, every run's rate."""
    out: dict[str, Any] = {key: float(np.median([r[key] for r in runs])) for key in runs[0]}
    out["steps_per_s_runs"] = [r["steps_per_s"] for r in runs]
    return out


def run(actor_counts: Sequence[int], iterations: int, volumes: Sequence[str] | None, repeat: int = 1) -> dict[str, Any]:
    """The in-process baseline and each ``--actors N``, ``repeat`` times interleaved (each round
    runs every configuration once, so all see the same load over time); each figure is the
    median over the rounds, a configuration's ratio the median of its per-round ratios to
    that round's baseline."""
    from sono_mj.backends import use_headless_gl

    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    use_headless_gl()
    out: dict[str, Any] = {"load_average_start": os.getloadavg(), "cpus": os.cpu_count(), "iterations": iterations,
                           "robot": "iiwa", "confidence": True, "preset": "quick", "repeat": repeat}
    from train.distributed import connect

    # one local cluster for every pool, a logical CPU per actor (4 actors on 2 cores share them)
    started = connect(num_cpus=max([os.cpu_count() or 1, *actor_counts]))
    learner, rounds = [], {name: [] for name in ["inprocess", *(f"actors_{n}" for n in actor_counts)]}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeat):
            cfg = base_config(Path(tmp) / f"inprocess{r}", iterations, volumes)
            learner.append(learner_only(cfg))
            base = time_training(cfg)
            rounds["inprocess"].append(base)
            for n in actor_counts:
                res = time_training(replace(cfg, actors=n, run_dir=str(Path(tmp) / f"actors{n}-{r}")))
                res["ratio_to_inprocess"] = res["steps_per_s"] / base["steps_per_s"]
                rounds[f"actors_{n}"].append(res)
    out["learner_only_updates_per_s"] = float(np.median(learner))
    out.update({name: median_over_repeats(runs) for name, runs in rounds.items()})
    out["load_average_end"] = os.getloadavg()
    if started:
        import ray

        ray.shutdown()
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_distributed", description=__doc__.split("\n\n")[0])
    parser.add_argument("--actors", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--iterations", type=int, default=40, help="training steps of each timed RL phase")
    parser.add_argument("--volumes", nargs="+", default=None, help="volume files (default: the built-in cohort at 1 mm)")
    parser.add_argument("--repeat", type=int, default=1, help="rounds of every configuration; figures are medians over them")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error(f"--repeat must be >= 1, got {args.repeat}")
    print(json.dumps(run(args.actors, args.iterations, args.volumes, args.repeat), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
