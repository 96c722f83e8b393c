"""The paper's quantitative evaluation (Table I of SonoRL, Sec. IV-C).

Protocol: the setting's test volumes, ``cases_per_volume`` (3) seeded random starts on
each (24 cases for 8 volumes), the test-time termination rules (step size reduced to 0,
out of the patient, 120 steps), every metric computed from the pose the probe actually
reached (with the robot: the arm's achieved pose). The start pose of case ``k`` on
volume ``i`` depends only on ``(seed, i, k)``, so every policy of one table starts from
the same 24 poses. Rows for the random and expert baselines sit beside any checkpoints.

Usage::

    python -m eval.evaluate --setting intra --robot none \\
        --checkpoint "SonoRL w/o conf=runs/intra_noconf" --checkpoint "SonoRL w/ conf=runs/intra_conf" \\
        --out results/intra
    python -m eval.evaluate --policy expert --policy random --out results/baselines

writes ``table.md`` and ``table.json`` (rows and every case) under ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np

import sono_mj  # noqa: F401  (registers SonoMJ/ProbeNav-v0)
from eval.metrics import EpisodeMetrics, episode_metrics, summarise
from eval.policy import EvalPolicy, load_checkpoint_policy, make_baseline, parse_checkpoint_spec
from sono_mj.backends import use_headless_gl
from sono_mj.exceptions import SonoMJError
from sono_mj.imaging import IMAGE_SHAPE, sample_image
from sono_mj.pose import ProbePose
from sono_mj.seeding import derived_seed
from sono_mj.task import TaskConfig
from sono_mj.volume import Volume

ENV_ID = "SonoMJ/ProbeNav-v0"
#: The success criterion (the one definition: :meth:`sono_mj.task.TaskConfig.succeeded`).
SUCCESS = TaskConfig()

#: The paper's Table I (Li et al., ICRA 2021), for reference beside our rows:
#: (delta d + delta theta, position mm, orientation deg, SSIM, success, steps), mean and std.
PAPER_TABLE: dict[str, list[tuple[str, tuple[tuple[float, float] | None, ...], float | None, float | None]]] = {
    "intra": [
        ("SonoRL w/o conf (paper)", ((0.34, 0.15), (5.85, 6.77), (13.00, 32.20), (0.66, 0.18)), 0.79, 61),
        ("SonoRL w/ conf (paper)", ((0.35, 0.13), (4.91, 4.44), (4.65, 2.61), (0.67, 0.21)), 0.92, 66),
    ],
    "inter": [
        ("SonoRL w/o conf (paper)", ((0.16, 0.17), (21.87, 15.30), (39.93, 61.04), (0.43, 0.16)), 0.21, 63),
        ("SonoRL w/ conf (paper)", ((0.18, 0.17), (13.93, 11.58), (29.12, 51.46), (0.50, 0.23)), 0.46, 76),
    ],
}
INTRA_OBSERVER = ("Intra-observer errors (paper)", (None, (4.30, 1.53), (3.34, 1.60), (0.68, 0.14)), None, None)


@dataclass(frozen=True)
class TestCase:
    """One navigation test: a volume and a seeded start."""

    volume_index: int
    case: int
    seed: int


def case_seed(seed: int, volume_index: int, case: int) -> int:
    """Reset seed of case ``case`` on volume ``volume_index``: ``derived_seed(seed,
    volume_index, case)`` (:mod:`sono_mj.seeding`, the project's one seed rule)."""
    return derived_seed(seed, volume_index, case)


def make_cases(num_volumes: int, cases_per_volume: int = 3, seed: int = 0) -> list[TestCase]:
    """The protocol's cases: ``cases_per_volume`` seeded starts on every volume."""
    return [TestCase(i, k, case_seed(seed, i, k)) for i in range(num_volumes) for k in range(cases_per_volume)]


def make_env(
    setting: str = "intra",
    robot: str = "none",
    volumes: Sequence[Volume | str | Path] | None = None,
    voxel_mm: float = 0.5,
    max_steps: int = 120,
    split: str = "test",
    **env_kwargs: Any,
) -> gym.Env:
    """The test environment: the setting's test split (or ``volumes``; ``split="train"``
    for the training volumes, to see overfitting), test-time rules."""
    return gym.make(
        ENV_ID,
        volumes=volumes,
        setting=setting,
        split=split,
        voxel_mm=voxel_mm,
        robot=robot,
        mode="test",
        max_steps=max_steps,
        **env_kwargs,
    )


def ssim_images(base: Any, achieved: ProbePose, goal: ProbePose) -> tuple[np.ndarray, np.ndarray]:
    """The final and the goal image on which SSIM is measured: the environment's probe
    geometry at the paper's 150 x 150 pixels, whatever image size the policy observes,
    so that rows of one table are comparable."""
    probe = base.probe
    if tuple(probe.shape) == IMAGE_SHAPE:
        return base.image, base.goal_image()
    probe = dataclasses.replace(probe, shape=IMAGE_SHAPE)
    return sample_image(base.volume, achieved, probe), sample_image(base.volume, goal, probe)


StepCallback = Callable[[gym.Env, np.ndarray, dict[str, Any], int | None], None]


def run_episode(
    env: gym.Env,
    policy: EvalPolicy,
    case: TestCase,
    on_step: StepCallback | None = None,
) -> EpisodeMetrics:
    """Run one test case to its test-time termination and measure it.

    ``on_step(env, obs, info, action)`` is called after the reset (``action=None``) and
    after every step (used by the renderer).
    """
    base = env.unwrapped
    obs, info = env.reset(seed=case.seed, options={"volume_index": case.volume_index})
    policy.reset(case.seed)
    start = ProbePose.from_matrix(info["probe_pose"])
    goal = ProbePose.from_matrix(info["goal_pose"])
    if on_step is not None:
        on_step(env, obs, info, None)
    improvements: list[float] = []
    confidence_changes: list[float] = []
    contact = {"contact_lost_steps": 0, "contact_lost_ms": 0.0, "cost": 0.0}  # the arm's (robot="iiwa")
    while True:
        action = policy.act(obs, env)
        obs, _, terminated, truncated, info = env.step(action)
        improvements.append(float(info["delta_d"]) + float(info["delta_theta"]))
        if "contact_lost_ms" in info:
            contact["contact_lost_steps"] += int(bool(info["contact_lost"]))
            contact["contact_lost_ms"] += float(info["contact_lost_ms"])
            contact["cost"] += float(info["cost"])
            for term, value in info.get("cost_terms", {}).items():
                contact[f"cost_{term}"] = contact.get(f"cost_{term}", 0.0) + float(value)
        if info.get("confidence") is not None:
            confidence_changes.append(float(info.get("delta_c", 0.0)))
        if on_step is not None:
            on_step(env, obs, info, action)
        if terminated or truncated:
            break
    final_event = "max_steps" if truncated and not terminated else str(info["event"])
    achieved = ProbePose.from_matrix(info["probe_pose"])
    final_image, goal_image = ssim_images(base, achieved, goal)
    metrics = episode_metrics(
        step_improvements=improvements,
        achieved=achieved,
        goal=goal,
        final_image=final_image,
        goal_image=goal_image,
        volume_index=case.volume_index,
        volume_name=info.get("volume_name", ""),
        case=case.case,
        seed=case.seed,
        final_event=final_event,
        start=start,
        confidence_changes=confidence_changes or None,
    )
    metrics.extra["reconfigurations"] = int(info.get("reconfigurations", 0))  # the arm's (robot="iiwa")
    if "contact_lost_ms" in info:
        metrics.extra.update(contact)
    return metrics


def contact_summary(results: list[EpisodeMetrics]) -> dict[str, Any]:
    """The arm's contact over a row's cases: steps that ended with contact lost (the settled
    force under the tissue's threshold, a blank image), the force drop-outs during the moves
    (``info["contact_lost_ms"]`` summed; cases with any, the most in one case) and the summed
    safe-RL cost (``info["cost"]``)."""
    lost_ms = [float(c.extra["contact_lost_ms"]) for c in results]
    return {
        "cases": len(results),
        "steps": int(sum(c.steps for c in results)),
        "contact_lost_steps": int(sum(int(c.extra["contact_lost_steps"]) for c in results)),
        "contact_lost_ms": float(sum(lost_ms)),
        "contact_lost_ms_max_case": float(max(lost_ms)),
        "cases_with_dropouts": int(sum(ms > 0 for ms in lost_ms)),
        "cost": float(sum(float(c.extra["cost"]) for c in results)),
        "cost_terms": {key[len("cost_"):]: float(sum(float(c.extra.get(key, 0.0)) for c in results))
                       for key in sorted({k for c in results for k in c.extra if k.startswith("cost_")})},
    }


@dataclass
class RowResult:
    """One row of the table: a policy's cases and their summary."""

    label: str
    kind: str
    cases: list[EpisodeMetrics]
    summary: dict[str, Any]
    source: str = ""
    skipped: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "kind": self.kind,
            "source": self.source,
            "summary": self.summary,
            "cases": [c.to_dict() for c in self.cases],
            "skipped": self.skipped,
        }


@dataclass
class Evaluation:
    """A whole table: the protocol and one row per policy."""

    protocol: dict[str, Any]
    rows: list[RowResult]

    def to_dict(self) -> dict[str, Any]:
        return {"protocol": self.protocol, "rows": [r.to_dict() for r in self.rows]}


def data_source(env: gym.Env, volumes: Sequence[Any] | None = None) -> str:
    """What the environment's data is: the synthetic cohort, or volumes given by the
    caller (the analytic phantom or files)."""
    base = env.unwrapped
    source = str(base.get_volume(0).metadata.get("source", "")) if base.num_volumes else ""
    if volumes is not None:
        return "analytic phantom" if source == "sono_mj.phantom" else "given volumes"
    return "synthetic cohort"


def evaluate(
    policies: Sequence[tuple[EvalPolicy, str, str]],
    setting: str = "intra",
    robot: str = "none",
    seed: int = 0,
    volumes: Sequence[Volume | str | Path] | None = None,
    voxel_mm: float = 0.5,
    cases_per_volume: int = 3,
    max_steps: int = 120,
    max_volumes: int | None = None,
    progress: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    split: str = "test",
) -> Evaluation:
    """Evaluate ``policies`` = ``[(policy, kind, source), ...]`` on the same test cases.

    Each policy runs in an environment with ``env_kwargs`` updated by the policy's own
    ``env_kwargs`` (e.g. the image size of a checkpoint); environments with equal
    settings are shared.
    """
    from tqdm.auto import tqdm

    envs: dict[str, gym.Env] = {}

    def env_for(policy: EvalPolicy) -> gym.Env:
        kwargs = dict(env_kwargs or {})
        kwargs.update(policy.env_kwargs)
        key = json.dumps(kwargs, sort_keys=True, default=str)
        if key not in envs:
            envs[key] = make_env(setting, robot, volumes, voxel_mm, max_steps, split=split, **kwargs)
        return envs[key]

    first = env_for(policies[0][0])
    num_volumes = first.unwrapped.num_volumes
    if max_volumes is not None:
        num_volumes = min(num_volumes, int(max_volumes))
    cases = make_cases(num_volumes, cases_per_volume, seed)
    rows: list[RowResult] = []
    bar = tqdm(total=len(cases) * len(policies), desc="evaluating", unit="case", disable=not progress, file=sys.stderr)
    try:
        for policy, kind, source in policies:
            env = env_for(policy)
            results: list[EpisodeMetrics] = []
            skipped: list[dict[str, Any]] = []
            for case in cases:
                bar.set_postfix_str(f"{policy.label} vol {case.volume_index} case {case.case}")
                try:
                    results.append(run_episode(env, policy, case))
                except SonoMJError as err:  # e.g. a volume the robot cannot reach
                    warnings.warn(f"{policy.label}: case {case} skipped: {err}", stacklevel=2)
                    skipped.append({"volume_index": case.volume_index, "case": case.case, "error": str(err)})
                bar.update(1)
            summary = summarise(results) if results else {"cases": 0}
            summary["reconfigurations"] = sum(int(c.extra.get("reconfigurations", 0)) for c in results)
            if results and all("contact_lost_ms" in c.extra for c in results):
                summary["contact"] = contact_summary(results)
            rows.append(RowResult(policy.label, kind, results, summary, source, skipped))
    finally:
        bar.close()
        for env in envs.values():
            env.close()
    volume_names = [first.unwrapped.get_volume(i).name for i in range(num_volumes)]
    protocol = {
        "setting": setting,
        "split": split,
        "robot": robot,
        "seed": seed,
        "data": data_source(first, volumes),
        "voxel_mm": voxel_mm,
        "volumes": volume_names,
        "cases_per_volume": cases_per_volume,
        "cases": len(cases),
        "max_steps": max_steps,
        "termination": "test-time: step size reduced to 0, out of patient, max_steps",
        "success": f"final position and orientation errors {SUCCESS.success_rule()} (achieved pose)",
        "ssim_image_shape": list(IMAGE_SHAPE),
        "env_kwargs": {k: (list(v) if isinstance(v, tuple) else v) for k, v in (env_kwargs or {}).items()},
        "start_seeds": [c.seed for c in cases],
    }
    return Evaluation(protocol, rows)


# -- tables -------------------------------------------------------------------------------
def _pm(mean: float, std: float, digits: int) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "--"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _paper_row(label: str, stats: tuple[tuple[float, float] | None, ...], success: float | None, steps: float | None) -> str:
    cells = [label]
    for value, digits in zip(stats, (2, 2, 2, 2)):
        cells.append("--" if value is None else _pm(value[0], value[1], digits))
    cells.append("--" if success is None else f"{100 * success:.0f} %")
    cells.append("--" if steps is None else f"{steps:.0f}")
    return "| " + " | ".join(cells) + " |"


def _interval(s: dict[str, Any]) -> str:
    ci = s.get("success_ci95")
    return "" if ci is None else f" [{100 * ci[0]:.0f}-{100 * ci[1]:.0f} %]"


def _row_cells(label: str, s: dict[str, Any], prefix: Sequence[str] = ()) -> str:
    """One Markdown row of a summary (see :func:`eval.metrics.summarise`)."""
    if not s.get("cases"):
        return "| " + " | ".join([*prefix, label, "(no case completed)", "", "", "", "", ""]) + " |"
    cells = [
        *prefix,
        label,
        _pm(s["pose_improvement"]["mean"], s["pose_improvement"]["std"], 2),
        _pm(s["position_error_mm"]["mean"], s["position_error_mm"]["std"], 2),
        _pm(s["orientation_error_deg"]["mean"], s["orientation_error_deg"]["std"], 2),
        _pm(s["ssim"]["mean"], s["ssim"]["std"], 2),
        f"{100 * s['success_rate']:.0f} % ({s['successes']}/{s['cases']}){_interval(s)}",
        f"{s['steps']['mean']:.1f}",
    ]
    return "| " + " | ".join(cells) + " |"


HEADER = "| Method | Δd + Δθ per step | Position error (mm) | Orientation error (°) | SSIM | Success rate | Steps |"
RULE = "| --- | --- | --- | --- | --- | --- | --- |"


def markdown_table(evaluation: Evaluation, paper_reference: bool = True) -> str:
    """The table in the paper's layout, plus the protocol and the paper's rows."""
    p = evaluation.protocol
    lines = [
        f"# Probe navigation towards the standard plane: {p['setting']}-patient setting",
        "",
        f"Test split of the {p['data']}, {len(p['volumes'])} volumes x {p['cases_per_volume']} seeded starts = "
        f"{p['cases']} cases (seed {p['seed']}); robot: `{p['robot']}`; test-time termination, at most "
        f"{p['max_steps']} steps. Errors from the achieved probe pose; success: {SUCCESS.success_rule()}; "
        "mean ± sample standard deviation over the cases; success rate with its 95 % Wilson interval in brackets.",
        "",
        HEADER,
        RULE,
    ]
    for row in evaluation.rows:
        lines.append(_row_cells(row.label, row.summary))
    with_c = [(r.label, r.summary["confidence_change"]) for r in evaluation.rows if "confidence_change" in r.summary]
    if with_c:
        lines += ["", "Mean confidence change Δc per step (ROI mean of the confidence map): "
                  + "; ".join(f"{label} {_pm(c['mean'], c['std'], 4)}" for label, c in with_c) + "."]
    if p["robot"] != "none":
        lines += ["", "Arm reconfigurations (lift, wrist turn, back down) over the cases: "
                  + "; ".join(f"{r.label} {r.summary.get('reconfigurations', 0)}" for r in evaluation.rows) + "."]
    with_contact = [(r.label, r.summary["contact"]) for r in evaluation.rows if "contact" in r.summary]
    if with_contact:
        lines += ["", "Contact over the episodes' steps (settled contact lost: blank image; force drop-outs during the moves; "
                  "safe-RL cost, `info[\"cost\"]`): "
                  + "; ".join(f"{label} {c['contact_lost_steps']} of {c['steps']} steps lost, {c['cases_with_dropouts']} of "
                              f"{c['cases']} cases with drop-outs ({c['contact_lost_ms']:.0f} ms in all, at most "
                              f"{c['contact_lost_ms_max_case']:.0f} ms in one), cost {c['cost']:.1f}"
                              + (" (" + ", ".join(f"{k} {v:.1f}" for k, v in c["cost_terms"].items()) + ")" if c["cost_terms"] else "")
                              for label, c in with_contact) + "."]
    if paper_reference and p["setting"] in PAPER_TABLE:
        lines += ["", "For reference, the paper's Table I (real volumes, no robot):", "", HEADER, RULE]
        lines.append(_paper_row(*INTRA_OBSERVER))
        for entry in PAPER_TABLE[p["setting"]]:
            lines.append(_paper_row(*entry))
    skipped = [(r.label, s) for r in evaluation.rows for s in r.skipped]
    if skipped:
        lines += ["", "Skipped cases:", ""] + [f"- {label}: volume {s['volume_index']} case {s['case']}: {s['error']}" for label, s in skipped]
    return "\n".join(lines) + "\n"


def merged_table(tables: Sequence[dict[str, Any]], paper_reference: bool = True) -> str:
    """The paper's Table I layout from several ``table.json`` contents (e.g. the intra-
    and inter-patient evaluations, each with its own checkpoints, with robot none and with the
    iiwa): one block per setting, its tables in the order given, then the paper's rows once."""
    lines = [
        "# Probe navigation towards the standard plane (Table I)",
        "",
        "Per setting: its test split, seeded starts, test-time termination; errors from the achieved "
        f"probe pose; success: {SUCCESS.success_rule()}; mean ± sample standard deviation over the cases.",
        "",
        "| Setting | " + HEADER[2:],
        "| --- " + RULE,
    ]
    if paper_reference:
        lines.append(_paper_row(*INTRA_OBSERVER).replace("| ", "| -- | ", 1))
    settings = list(dict.fromkeys(t["protocol"]["setting"] for t in tables))  # in the order given
    for setting in settings:  # e.g. its robot-none and iiwa evaluations, then the paper's rows once
        for table in (t for t in tables if t["protocol"]["setting"] == setting):
            p = table["protocol"]
            where = f"{setting} ({p['cases']} cases, robot {p['robot']})"
            for row in table["rows"]:
                lines.append(_row_cells(row["label"], row["summary"], prefix=[where]))
        if paper_reference:
            for entry in PAPER_TABLE.get(setting, []):
                lines.append(_paper_row(*entry).replace("| ", f"| {setting} | ", 1))
    sources = ", ".join(sorted({t["protocol"]["data"] for t in tables}))
    lines += ["", f"Data: {sources}. Rows marked (paper): Li et al., ICRA 2021, real volumes, no robot."]
    return "\n".join(lines) + "\n"


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj)}")


def write_outputs(evaluation: Evaluation, out: str | Path) -> tuple[Path, Path]:
    """Write ``table.md`` and ``table.json`` under ``out``; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "table.md", out / "table.json"
    md.write_text(markdown_table(evaluation))
    js.write_text(json.dumps(evaluation.to_dict(), indent=2, default=_json_default) + "\n")
    return md, js


# -- command line -------------------------------------------------------------------------
def add_data_arguments(parser: argparse.ArgumentParser) -> None:
    """``--volumes FILE ...`` / ``--phantom N``: other test data than the cohort's split."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--volumes", nargs="+", default=None, metavar="FILE",
                       help="test volumes (.mha/.nrrd/.nii/.npz with .goal.json) instead of the cohort's test split")
    group.add_argument("--phantom", type=int, default=None, metavar="N",
                       help="N analytic phantom volumes (1 mm) instead of the cohort (quick looks)")


def data_from_arguments(args: argparse.Namespace) -> list[Any] | None:
    """The volumes named by :func:`add_data_arguments` (None: the cohort's test split)."""
    if args.volumes:
        return list(args.volumes)
    if args.phantom:
        from sono_mj.phantom import phantom_volumes

        return phantom_volumes(int(args.phantom), voxel_mm=1.0)
    return None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m eval.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", action="append", default=[], metavar="[LABEL=]PATH",
                        help="a training checkpoint (file, checkpoint dir or run dir); repeatable; "
                        "'LABEL=PATH' names the row, e.g. 'SonoRL w/ conf=runs/conf'")
    parser.add_argument("--policy", action="append", default=[], choices=("random", "expert"),
                        help="baseline rows (repeatable); default: both, before any checkpoint")
    parser.add_argument("--no-baselines", action="store_true", help="only the checkpoints (no random/expert rows)")
    parser.add_argument("--setting", default="intra", choices=("intra", "inter"))
    parser.add_argument("--robot", default="none", choices=("none", "iiwa", "iiwa-kinematic"))
    parser.add_argument("--robot-option", action="append", default=[], metavar="KEY=VALUE",
                        help="an option of the robot backend (repeatable; VALUE read as JSON, else a string), "
                        "e.g. --robot-option probe_contact=face")
    parser.add_argument("--seed", type=int, default=0, help="seed of the start poses")
    parser.add_argument("--cases-per-volume", type=int, default=3)
    parser.add_argument("--max-volumes", type=int, default=None, help="use only the first N test volumes (quick runs)")
    add_data_arguments(parser)
    parser.add_argument("--max-steps", type=int, default=120)
    parser.add_argument("--voxel-mm", type=float, default=0.5, help="cohort voxel size")
    parser.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("ROWS", "COLS"),
                        help="image shape of the baselines' environment (checkpoints use their own)")
    parser.add_argument("--confidence", action="store_true",
                        help="also compute the ROI confidence per step and report the mean Δc per step")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads for the Q-networks (0: torch's default)")
    parser.add_argument("--out", default="results/eval", help="output directory for table.md and table.json")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--merge", nargs="+", default=None, metavar="DIR",
                        help="only combine earlier outputs (directories or table.json files, e.g. the intra and "
                        "inter evaluations) into one table in the paper's layout under --out")
    return parser


def parse_key_values(items: Sequence[str], flag: str) -> dict[str, Any]:
    """``["probe_contact=face", "move_time=0.3"]`` -> ``{"probe_contact": "face", "move_time": 0.3}``:
    each value is read as JSON (numbers, true/false, lists) and otherwise kept as a string."""
    options: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise SystemExit(f"{flag} {item!r}: expected KEY=VALUE")
        try:
            options[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            options[key.strip()] = value
    return options


def main(argv: Sequence[str] | None = None) -> int:
    use_headless_gl()  # before mujoco is first imported (robot="iiwa"); a user's MUJOCO_GL stays
    args = build_parser().parse_args(argv)
    if args.merge:
        tables = []
        for item in args.merge:
            path = Path(item)
            tables.append(json.loads((path / "table.json" if path.is_dir() else path).read_text()))
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "table.md").write_text(merged_table(tables))
        (out / "table.json").write_text(json.dumps({"tables": tables}, indent=2) + "\n")
        print((out / "table.md").read_text())
        print(f"wrote {out / 'table.md'} and {out / 'table.json'}", file=sys.stderr)
        return 0
    policies: list[tuple[EvalPolicy, str, str]] = []
    # --policy alone: just those baselines; otherwise both baselines beside the checkpoints
    baselines = args.policy or ([] if args.no_baselines else ["random", "expert"])
    for name in dict.fromkeys(baselines):
        policies.append((make_baseline(name), name, "baseline"))
    for spec in args.checkpoint:
        label, path = parse_checkpoint_spec(spec)
        policy = load_checkpoint_policy(path, label=label, device=args.device, threads=args.threads or None)
        policies.append((policy, "checkpoint", str(path)))
    if not policies:
        print("nothing to evaluate: give --policy or --checkpoint", file=sys.stderr)
        return 2
    env_kwargs: dict[str, Any] = {"image_shape": tuple(args.image_size)} if args.image_size else {}
    if args.confidence:
        env_kwargs["confidence"] = True
    if args.robot_option:
        env_kwargs["robot_options"] = parse_key_values(args.robot_option, "--robot-option")
    evaluation = evaluate(
        policies,
        setting=args.setting,
        robot=args.robot,
        seed=args.seed,
        volumes=data_from_arguments(args),
        voxel_mm=args.voxel_mm,
        cases_per_volume=args.cases_per_volume,
        max_steps=args.max_steps,
        max_volumes=args.max_volumes,
        progress=not args.no_progress,
        env_kwargs=env_kwargs,
    )
    md, js = write_outputs(evaluation, args.out)
    print(md.read_text())
    print(f"wrote {md} and {js}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
