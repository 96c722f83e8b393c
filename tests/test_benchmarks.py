"""The benchmark harness's own arithmetic (the figures themselves are measured, not tested)."""

from __future__ import annotations

from dataclasses import dataclass

import pytest


@dataclass
class _Config:
    run_dir: str
    actors: int = 0


def test_distributed_figures_are_medians_over_interleaved_rounds(monkeypatch, tmp_path) -> None:
    """``bench_distributed --repeat 3``: every configuration runs once per round, in the same
    order each round; each figure is the median over the rounds and each ratio the median of
    the per-round ratios to that round's in-process baseline (not the ratio of medians)."""
    import benchmarks.bench_distributed as bench
    import train.distributed

    calls = []
    rates = {"inprocess": [10.0, 30.0, 20.0], "actors_1": [15.0, 30.0, 40.0], "actors_2": [25.0, 90.0, 30.0]}

    def fake_training(cfg):
        name = "inprocess" if cfg.actors == 0 else f"actors_{cfg.actors}"
        round_ = sum(c == name for c in calls)
        calls.append(name)
        rate = rates[name][round_]
        return {"steps_per_s": rate, "updates_per_s": rate / 10, "rl_seconds": 1000 / rate}

    learner = iter([3.0, 1.0, 2.0])
    monkeypatch.setattr(bench, "time_training", fake_training)
    monkeypatch.setattr(bench, "learner_only", lambda cfg: next(learner))
    monkeypatch.setattr(bench, "base_config", lambda run_dir, iterations, volumes: _Config(str(run_dir)))
    monkeypatch.setattr(train.distributed, "connect", lambda **kw: False)
    out = bench.run([1, 2], iterations=5, volumes=None, repeat=3)
    assert calls == ["inprocess", "actors_1", "actors_2"] * 3
    assert out["inprocess"]["steps_per_s"] == 20.0 and out["inprocess"]["steps_per_s_runs"] == [10.0, 30.0, 20.0]
    assert out["actors_2"]["updates_per_s"] == 3.0 and out["actors_2"]["rl_seconds"] == pytest.approx(1000 / 30)
    # actors_2's per-round ratios 2.5, 3.0, 1.5 -> 2.5, where the ratio of the medians would be 30 / 20 = 1.5
    assert out["actors_1"]["ratio_to_inprocess"] == 1.5 and out["actors_2"]["ratio_to_inprocess"] == 2.5
    assert out["learner_only_updates_per_s"] == 2.0 and out["repeat"] == 3
    with pytest.raises(ValueError, match="repeat must be >= 1, got 0"):
        bench.run([1], iterations=5, volumes=None, repeat=0)


def test_the_distributed_benchmark_times_the_rl_phase_without_phase_0(tmp_path) -> None:
    """The quick preset starts with phase 0 (DAgger imitation, 16-21 min); the benchmark's
    configurations skip it, so what is timed is the RL phase's stepping and updates only."""
    import benchmarks.bench_distributed as bench
    from train.dqn import resolve_config

    assert resolve_config({"preset": "quick"}).imitation
    cfg = bench.base_config(tmp_path / "run", 5, None)
    assert not cfg.imitation and cfg.preset == "quick" and cfg.robot == "iiwa" and cfg.conf and cfg.iterations == 5
