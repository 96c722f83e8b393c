"""Where failed test episodes end: ``python -m eval.failures``.

    python -m eval.failures --voxel-mm 1.0 --seed 1 --checkpoint imitator=runs/sym-code-turn150 --checkpoint agents/quick-intra-iiwa-noconf-s0

A success rate says how often a policy reaches the goal, not how it fails. This command runs
the evaluation protocol's cases (:func:`eval.evaluate.make_cases`: the setting's test
volumes x 3 seeded starts, test-time termination, the achieved pose) for each network and
sorts every failed episode by where it ended, from the final probe pose in the goal's
frame (``x_G`` across the spine, ``y_G`` the goal image's lateral axis, along the spine
for the PSL view) and the heading (:func:`sono_mj.task.heading_deg`: the turn about
world z from the goal's array axis to the probe's):

* ``beside along the spine``: heading within :data:`ALIGNED_DEG` of the goal's, within
  :data:`ON_LINE_MM` of the goal's plane across the spine, but at least
  :data:`SUCCESS_MM` from the goal along it: the right view of the wrong stretch of
  laminae, which repeat every ~35 mm;
* ``aligned elsewhere``: heading aligned, position off in another way (or orientation off
  by tilt alone);
* ``turned round``: heading at least :data:`TURNED_ROUND_DEG` from the goal's;
* ``transverse``: any other heading.

Separately it counts the episodes that **spun**: turned the probe at least 360 deg about
its axis in one sense without another move in between (an imitator that copies its own
last move turns past the goal's heading; ``train.supervised --code-dropout``). Writes
``failures.md`` and ``failures.json`` (every episode's class, final offset, heading,
event and longest spin) under ``--out``.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from eval.evaluate import add_data_arguments, data_from_arguments, make_cases, make_env, run_episode
from eval.policy import load_checkpoint_policy, make_baseline, parse_checkpoint_spec

#: Heading (deg) within which a view counts as aligned with the goal's.
ALIGNED_DEG = 15.0
#: Distance (mm) from the goal's plane across the spine within which the probe is on the goal's line.
ON_LINE_MM = 12.0
#: The task's success distance (mm): closer than this along the spine is not "beside".
SUCCESS_MM = 10.0
#: Heading (deg) from which a probe counts as turned round.
TURNED_ROUND_DEG = 120.0
#: The classes, in the order of the tables.
CLASSES = ("success", "beside along the spine", "aligned elsewhere", "turned round", "transverse")


def goal_frame_offset(probe: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """``(x_G, y_G, z_G)`` in mm: the probe's position in the goal's frame (4x4 poses in m)."""
    return goal[:3, :3].T @ (probe[:3, 3] - goal[:3, 3]) * 1e3


def failure_class(success: bool, offset_mm: Sequence[float], heading: float) -> str:
    """The class of an episode's end (see the module docstring)."""
    if success:
        return "success"
    if abs(heading) >= TURNED_ROUND_DEG:
        return "turned round"
    if abs(heading) >= ALIGNED_DEG:
        return "transverse"
    if abs(offset_mm[0]) < ON_LINE_MM and abs(offset_mm[1]) >= SUCCESS_MM:
        return "beside along the spine"
    return "aligned elsewhere"


def longest_spin_deg(headings: Sequence[float], turns: Sequence[int | None]) -> float:
    """The largest rotation (deg) about the probe axis made by consecutive identical turns.

    ``headings[i]`` is the heading before move ``turns[i]`` (``turns[i]`` the action index
    if it is ``+rz``/``-rz``, else None) and ``headings[-1]`` the final one; the
    differences are wrapped to (-180, 180] and summed over each run of the same turn.
    """
    best = total = 0.0
    previous = None
    for i, turn in enumerate(turns):
        step = (headings[i + 1] - headings[i] + 180.0) % 360.0 - 180.0
        total = total + step if (turn is not None and turn == previous) else (step if turn is not None else 0.0)
        previous = turn
        best = max(best, abs(total))
    return best


def classify_policy(policy: Any, setting: str = "intra", seed: int = 0, voxel_mm: float = 0.5, volumes: Sequence[Any] | None = None,
                    max_volumes: int | None = None, max_steps: int = 120, progress: bool = True) -> dict[str, Any]:
    """Run the protocol's cases for ``policy`` and classify each episode's end."""
    from tqdm.auto import tqdm

    from sono_mj.task import TURNS, heading_deg

    env = make_env(setting=setting, volumes=volumes, voxel_mm=voxel_mm, max_steps=max_steps, **policy.env_kwargs)
    num_volumes = env.unwrapped.num_volumes
    if max_volumes is not None:
        num_volumes = min(num_volumes, int(max_volumes))
    episodes = []
    for case in tqdm(make_cases(num_volumes, 3, seed), desc=policy.label, unit="case", disable=not progress, file=sys.stderr):
        trace: dict[str, list] = {"headings": [], "turns": []}

        def record(env_: Any, obs: Any, info: dict[str, Any], action: int | None) -> None:
            trace["headings"].append(heading_deg(np.asarray(info["probe_pose"]), np.asarray(info["goal_pose"])))
            if action is not None:
                trace["turns"].append(int(action) if int(action) in TURNS else None)
            trace["last"] = info

        metrics = run_episode(env, policy, case, on_step=record)
        info = trace["last"]
        offset = goal_frame_offset(np.asarray(info["probe_pose"]), np.asarray(info["goal_pose"]))
        heading = trace["headings"][-1]
        episodes.append({
            "volume_index": case.volume_index, "case": case.case, "seed": case.seed, "success": bool(metrics.success),
            "class": failure_class(bool(metrics.success), offset, heading), "offset_mm": [round(float(v), 2) for v in offset],
            "heading_deg": round(heading, 2), "final_event": metrics.final_event, "steps": metrics.steps,
            "longest_spin_deg": round(longest_spin_deg(trace["headings"], trace["turns"]), 1),
        })
    env.close()
    counts = collections.Counter(e["class"] for e in episodes)
    return {"label": policy.label, "cases": len(episodes), "counts": {c: counts.get(c, 0) for c in CLASSES},
            "spun": sum(e["longest_spin_deg"] >= 360.0 for e in episodes), "episodes": episodes}


def markdown(results: Sequence[dict[str, Any]]) -> str:
    head = "| policy | cases | " + " | ".join(CLASSES) + " | spun a full turn |"
    rows = [head, "| --- | ---: | " + " | ".join("---:" for _ in CLASSES) + " | ---: |"]
    for r in results:
        rows.append(f"| {r['label']} | {r['cases']} | " + " | ".join(str(r["counts"][c]) for c in CLASSES) + f" | {r['spun']} |")
    return "\n".join(rows) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.failures", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", action="append", default=[], metavar="[LABEL=]PATH", help="a trained network (repeatable)")
    parser.add_argument("--policy", action="append", default=[], choices=("random", "expert"), help="baseline rows (repeatable)")
    parser.add_argument("--setting", default="intra", choices=("intra", "inter"))
    parser.add_argument("--seed", type=int, default=0, help="seed of the start poses (eval.evaluate's)")
    parser.add_argument("--voxel-mm", type=float, default=0.5, help="cohort voxel size")
    parser.add_argument("--max-volumes", type=int, default=None)
    parser.add_argument("--max-steps", type=int, default=120)
    add_data_arguments(parser)
    parser.add_argument("--out", default="results/failures")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if not args.checkpoint and not args.policy:
        parser.error("name at least one --checkpoint or --policy")
    policies = [make_baseline(name) for name in args.policy]
    for spec in args.checkpoint:
        label, path = parse_checkpoint_spec(spec)
        policies.append(load_checkpoint_policy(path, label=label or Path(path).name))
    volumes = data_from_arguments(args)
    results = [classify_policy(p, args.setting, args.seed, args.voxel_mm, volumes, args.max_volumes, args.max_steps,
                               not args.no_progress) for p in policies]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "failures.json").write_text(json.dumps({"setting": args.setting, "seed": args.seed, "voxel_mm": args.voxel_mm,
                                                   "results": results}, indent=2))
    table = markdown(results)
    (out / "failures.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
