"""Does the confidence term agree with the expert? ``python -m eval.confidence_terms``.

    python -m eval.confidence_terms --setting intra --voxel-mm 1.0 --image-shape 64 64 --epsilon 0.5

SonoRL w/ conf adds ``delta_c = c_{t+1} - c_t`` (the ROI mean of the confidence map, eq. 9 of
the paper) to the expert's one-step ``delta_d + delta_theta``; the expert (and the expert
labels of ``train.dqn --expert-labels``) knows only the latter. This command measures how
far the two rewards disagree on the states of the evaluation protocol's episodes (the
setting's test volumes x 3 seeded starts, test-time termination, robot ``none``), driven by
the expert with probability ``1 - epsilon`` and by a uniformly random move otherwise. At
every state it images each action's commanded pose and reports, over all states and apart
for those near the goal (within :data:`NEAR_MM` and :data:`NEAR_DEG`) and the rest:

* ``flip_fraction``: the share of states where ``argmax(delta_d + delta_theta + delta_c)``
  is not the expert's ``argmax(delta_d + delta_theta)`` (one-step rewards only: a bound on
  how often the w/ conf reward wants another move than the labels, not a Q-value);
* ``mean_abs_delta_c`` beside ``mean_best_score``: the size of the confidence term against
  that of the expert's best one-step score;
* ``c_start`` / ``c_goal``: the mean confidence of the start images and of the goal image
  (a goal darker than the starts would make the term pull away from it).

Prints JSON and writes it to ``--out`` when given.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from eval.evaluate import make_cases, make_env
from sono_mj.compression import probe_image
from sono_mj.confidence import ConfidenceMapSolver
from sono_mj.task import NUM_ACTIONS

#: Position error (mm) within which a state counts as near the goal.
NEAR_MM = 5.0
#: Orientation error (deg) within which a state counts as near the goal.
NEAR_DEG = 5.0


def action_confidence_changes(base: Any, solver: ConfidenceMapSolver) -> np.ndarray:
    """``delta_c`` of every action from the current state of the environment ``base``
    (robot ``none``: the image at the commanded pose); 0 for an action the tilt limit
    refuses (the probe does not move)."""
    task = base.task
    current = solver.roi_mean(base.image)
    changes = np.zeros(NUM_ACTIONS)
    for action in range(NUM_ACTIONS):
        proposal = task.propose(action)
        if not proposal.tilt_violated:
            image, _ = probe_image(base.volume, proposal.commanded, base.probe, {})
            changes[action] = solver.roi_mean(image) - current
    return changes


def state_records(setting: str = "intra", voxel_mm: float = 1.0, image_shape: tuple[int, int] = (64, 64), epsilon: float = 0.0,
                  seed: int = 0, max_volumes: int | None = None, volumes: Sequence[Any] | None = None,
                  progress: bool = True) -> tuple[list[dict[str, float]], list[dict[str, float]]]:
    """(per-state records, per-episode records) of the protocol's episodes (see the module)."""
    env = make_env(setting, "none", volumes=volumes, voxel_mm=voxel_mm, image_shape=tuple(image_shape), frame_stack=1)
    base = env.unwrapped
    solver = ConfidenceMapSolver()  # the environment's, as train.dqn --conf makes it
    cases = make_cases(min(base.num_volumes, max_volumes or base.num_volumes), seed=seed)
    rng = np.random.default_rng(seed)
    states: list[dict[str, float]] = []
    episodes: list[dict[str, float]] = []
    for case in tqdm(cases, desc="episodes", disable=not progress, file=sys.stderr):
        env.reset(seed=case.seed, options={"volume_index": case.volume_index})
        c_start = solver.roi_mean(base.image)
        done = False
        while not done:
            scores = base.expert_scores()
            changes = action_confidence_changes(base, solver)
            d, theta = base.task.errors(base.task.commanded)
            expert = int(np.argmax(scores))
            states.append(dict(d_mm=d * 1e3, theta_deg=float(np.rad2deg(theta)), best_score=float(scores[expert]),
                               mean_abs_delta_c=float(np.abs(changes).mean()), delta_c_expert=float(changes[expert]),
                               flip=float(np.argmax(scores + changes) != expert)))
            action = int(rng.integers(NUM_ACTIONS)) if rng.random() < epsilon else expert
            _, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        episodes.append(dict(c_start=float(c_start), c_goal=float(solver.roi_mean(base.goal_image()))))
    env.close()
    return states, episodes


def summarise(states: list[dict[str, float]]) -> dict[str, float]:
    """Means of the per-state records (``states``: their count)."""
    if not states:
        return {"states": 0}
    keys = ("flip", "mean_abs_delta_c", "best_score", "delta_c_expert")
    means = {k: float(np.mean([s[k] for s in states])) for k in keys}
    return {"states": len(states), "flip_fraction": means["flip"], "mean_abs_delta_c": means["mean_abs_delta_c"],
            "mean_best_score": means["best_score"], "mean_delta_c_of_expert_move": means["delta_c_expert"]}


def report(states: list[dict[str, float]], episodes: list[dict[str, float]]) -> dict[str, Any]:
    is_near = [s["d_mm"] < NEAR_MM and s["theta_deg"] < NEAR_DEG for s in states]
    near = [s for s, n in zip(states, is_near) if n]
    far = [s for s, n in zip(states, is_near) if not n]
    c_start = np.array([e["c_start"] for e in episodes])
    c_goal = np.array([e["c_goal"] for e in episodes])
    return {"all": summarise(states), "near_goal": summarise(near), "far": summarise(far), "episodes": len(episodes),
            "c_start": float(c_start.mean()), "c_goal": float(c_goal.mean()), "goal_darker_than_start": float(np.mean(c_goal < c_start))}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.confidence_terms", description=__doc__.split("\n\n")[0])
    parser.add_argument("--setting", default="intra", choices=("intra", "inter"))
    parser.add_argument("--voxel-mm", type=float, default=0.5, help="cohort voxel size")
    parser.add_argument("--image-shape", type=int, nargs=2, default=(150, 150), metavar=("ROWS", "COLS"))
    parser.add_argument("--epsilon", type=float, default=0.0, help="probability of a random move instead of the expert's")
    parser.add_argument("--seed", type=int, default=0, help="seed of the start poses (eval.evaluate's) and of the random moves")
    parser.add_argument("--max-volumes", type=int, default=None)
    parser.add_argument("--out", default=None, help="also write the JSON here")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if not 0.0 <= args.epsilon <= 1.0:
        parser.error(f"--epsilon must be in [0, 1], got {args.epsilon}")
    states, episodes = state_records(args.setting, args.voxel_mm, tuple(args.image_shape), args.epsilon, args.seed,
                                     args.max_volumes, progress=not args.no_progress)
    result = {"setting": args.setting, "voxel_mm": args.voxel_mm, "image_shape": list(args.image_shape), "epsilon": args.epsilon,
              "seed": args.seed, **report(states, episodes)}
    text = json.dumps(result, indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
