"""Per-state agreement with the expert: a low-noise yardstick for trained networks.

    python -m eval.states --checkpoint quick=runs/quick --checkpoint agents/dagger-aug-intra-s0

Closed-loop success on the test split is the result that counts, but with 24 cases it is
coarse: a single run's 21 % (5/24) has a 95 % interval of 9-40 %, and seeds of one recipe
spread by 13 points. This command scores each network's greedy action on a fixed set of
states of the test volumes (episodes that mix the expert with random actions, the same
poses for every network: the seed fixes them) with :func:`train.supervised.action_metrics`:
``near_optimal`` (the action scores within 0.25 of the expert's one-step ``delta d +
delta theta``), ``accuracy``, ``improving``, ``opposite``, and the opposite rate of the
far transverse states (the mirror-symmetry signature, ``docs/training.md``). Over 3,000
states the sampling error of a rate is about 1 point, so networks a few points apart are
ranked reliably here while their closed-loop figures are not; it measures the per-state
policy, not what the closed loop makes of it.

Networks that observe differently (image size, action code) get the states re-rendered
for their observation from the same episodes. Writes ``states.md`` and ``states.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import gymnasium as gym
import numpy as np

import sono_mj  # noqa: F401  (registers SonoMJ/ProbeNav-v0)
from eval.evaluate import add_data_arguments, data_from_arguments
from eval.policy import checkpoint_env_kwargs, parse_checkpoint_spec


def score_networks(specs: Sequence[str], setting: str = "intra", states: int = 3000, seed: int = 1000,
                   voxel_mm: float | None = None, expert_prob: float = 0.5, progress: bool = True,
                   volumes: Sequence[Any] | None = None) -> list[dict[str, Any]]:
    """One entry per ``[LABEL=]PATH`` spec: its label, path and
    :func:`train.supervised.action_metrics` on ``states`` test-split states (``seed``);
    ``volumes`` replaces the cohort's test split."""
    from train.checkpoint import load_trained_network
    from train.supervised import action_metrics, collect_states, predict

    cache: dict[str, dict[str, np.ndarray]] = {}
    results = []
    for spec in specs:
        label, path = parse_checkpoint_spec(spec)
        network, settings = load_trained_network(path)
        env_kwargs = checkpoint_env_kwargs(settings)
        voxel = float(voxel_mm if voxel_mm is not None else settings.get("voxel_mm", 0.5))
        key = json.dumps({"voxel_mm": voxel, **env_kwargs}, sort_keys=True)
        if key not in cache:
            data_kwargs: dict[str, Any] = {"volumes": volumes} if volumes is not None else {"setting": setting, "split": "test", "voxel_mm": voxel}
            env = gym.make("SonoMJ/ProbeNav-v0", mode="train", **data_kwargs, **env_kwargs)
            cache[key] = collect_states(env, states, None, expert_prob, seed, progress, f"test states ({key})")
            env.close()
        data = cache[key]
        metrics = action_metrics(predict(network, data["obs"]), data)
        results.append({"label": label or Path(path).name, "path": str(path), "voxel_mm": voxel, "env": env_kwargs,
                        "metrics": metrics})
    return results


def markdown(results: Sequence[dict[str, Any]], setting: str, states: int, seed: int) -> str:
    lines = [
        f"# Per-state agreement with the expert ({setting}-patient test volumes, {states} states, seed {seed})",
        "",
        "| network | near-optimal | accuracy | improving | opposite | opposite, > 50 mm transverse (states) |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in results:
        m = r["metrics"]
        far = m["far_by_heading"]["transverse 45-135"]
        far_cell = "--" if not far.get("states") else f"{100 * far['opposite']:.1f} % ({far['states']})"
        lines.append(f"| {r['label']} | {100 * m['near_optimal']:.1f} % | {100 * m['accuracy']:.1f} % | "
                     f"{100 * m['improving']:.1f} % | {100 * m['opposite']:.1f} % | {far_cell} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.states", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", action="append", required=True, metavar="[LABEL=]PATH",
                        help="a run directory, checkpoint or q_network.pt (repeatable)")
    parser.add_argument("--setting", default="intra", choices=("intra", "inter"))
    parser.add_argument("--states", type=int, default=3000, help="test-split states to score")
    parser.add_argument("--seed", type=int, default=1000, help="seed of the state episodes (the same states for every network)")
    parser.add_argument("--voxel-mm", type=float, default=None, help="cohort voxel size (default: each run's own)")
    parser.add_argument("--expert-prob", type=float, default=0.5, help="probability of the expert's action in the state episodes")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    add_data_arguments(parser)
    parser.add_argument("--out", default="results/states")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.states <= 0:
        parser.error(f"--states must be positive, got {args.states}")
    import torch

    torch.set_num_threads(max(1, args.threads))
    results = score_networks(args.checkpoint, args.setting, args.states, args.seed, args.voxel_mm, args.expert_prob,
                             not args.no_progress, data_from_arguments(args))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(results, args.setting, args.states, args.seed)
    (out / "states.md").write_text(text)
    (out / "states.json").write_text(json.dumps({"args": vars(args), "results": results}, indent=2, default=str))
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
