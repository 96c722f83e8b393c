"""Navigation on patients made by the robot's acquisition sweep, beside the ground truth.

Each test volume (the ground truth) is swept by :func:`sono_mj.acquire.acquire_patient`
(a tracked recording written as PLUS files, reconstructed onto the truth's voxel grid,
the truth's goal carried over); then every policy runs the evaluation protocol of
:mod:`eval.evaluate` (same seeded starts, test-time termination) once on the truths and
once on the reconstructions, and the table puts the two side by side, with the
reconstructions' agreement with the truth (NCC, skin, bone surface) per volume.

Usage::

    python -m eval.acquired --setting intra --voxel-mm 1.0 --out results/acquired \\
        [--checkpoint agents/dagger-aug-intra-s0] [--acquire-robot none|iiwa|iiwa-kinematic] \\
        [--method plus|sdw] [--noise-mm 1 --noise-deg 1] [--volumes FILE ...] [--max-volumes N]

writes ``table.md`` and ``table.json`` under ``--out``; the recordings and the
reconstructed patients (``.mha`` with goal sidecars, usable with ``eval.evaluate
--volumes``) under ``--out/patients/<volume>/``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence


from eval.evaluate import Evaluation, _json_default, evaluate
from eval.policy import EvalPolicy, load_checkpoint_policy, make_baseline, parse_checkpoint_spec
from sono_mj.acquire import (BONE_QUANTILE, SweepPlan, acquire_patient, add_plan_arguments, add_probe_arguments, make_robot,
                             plan_from_arguments, recording_probe)
from sono_mj.imaging import ConvexProbe, LinearProbe
from sono_mj.volume import Volume, load_volume


def acquire_patients(
    truths: Sequence[Volume],
    out: str | Path,
    plan: SweepPlan = SweepPlan(),
    robot: str = "none",
    method: str = "plus",
    seed: int = 0,
    bone_gray: float | None = None,
    probe: LinearProbe | ConvexProbe | None = None,
    progress: bool = True,
) -> tuple[list[Volume], list[dict[str, Any]]]:
    """One acquired patient per truth (``out/<truth name>/``); returns them and their reports."""
    backend = make_robot(robot)
    patients, reports = [], []
    try:
        for i, truth in enumerate(truths):
            if progress:
                print(f"acquiring {truth.name} ({i + 1}/{len(truths)})", file=sys.stderr)
            patient, report = acquire_patient(truth, backend, Path(out) / truth.name, plan, method=method, seed=seed + i,
                                              probe=probe, bone_gray=bone_gray, progress=progress)
            patients.append(patient)
            reports.append(report)
    finally:
        backend.close()
    return patients, reports


def side_by_side(truth: Evaluation, acquired: Evaluation, reports: Sequence[dict[str, Any]], names: Sequence[str]) -> str:
    """Markdown: success and errors per policy on the truths and on the acquired patients."""
    p = truth.protocol
    lines = [
        "# Navigation on acquired patients (robot sweep -> PLUS recording -> reconstruction) beside the ground truth",
        "",
        f"{len(names)} volumes x {p['cases_per_volume']} seeded starts = {p['cases']} cases (seed {p['seed']}), the same "
        f"starts on both; navigation robot `{p['robot']}`; success: {p['success']}.",
        "",
        "| Method | success, truth | success, acquired | position error (mm), truth | acquired | orientation error (°), truth | acquired | same outcome |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for a, b in zip(truth.rows, acquired.rows):
        st, sa = a.summary, b.summary
        same = sum(x.success == y.success for x, y in zip(a.cases, b.cases))
        lines.append(
            f"| {a.label} | {100 * st['success_rate']:.0f} % ({st['successes']}/{st['cases']}) "
            f"| {100 * sa['success_rate']:.0f} % ({sa['successes']}/{sa['cases']}) "
            f"| {st['position_error_mm']['mean']:.1f} | {sa['position_error_mm']['mean']:.1f} "
            f"| {st['orientation_error_deg']['mean']:.1f} | {sa['orientation_error_deg']['mean']:.1f} | {same}/{len(a.cases)} |"
        )
    lines += [
        "",
        "Reconstructions against their truth (`sono_mj.acquire.compare`: NCC where both are non-zero; skin = the "
        "environment's surface, reconstruction minus truth; bone = the first echo down each column, a voxel >= its volume's "
        "threshold with acoustic shadow below; found = the truth's bone columns where the reconstruction has bone too):",
        "",
        "| volume | frames | NCC | covered | skin median (mm) | skin within 1 mm | bone columns (truth) | found | bone within 1 mm | bone gray (truth / rec.) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, r in zip(names, reports):
        g = r["agreement"]
        lines.append(
            f"| {name} | {r['frames']} | {g['ncc']:.3f} | {100 * g['covered_fraction_of_truth']:.0f} % | {g['skin_median_mm']:+.2f} "
            f"| {100 * g['skin_within_1mm']:.0f} % | {g['bone_columns_truth']} | {100 * g['bone_found_fraction']:.0f} % "
            f"| {100 * g['bone_surface_within_1mm']:.0f} % | {g['bone_gray']:.0f} / {g['bone_gray_reconstructed']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.acquired", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", action="append", default=[], metavar="[LABEL=]PATH", help="a trained agent (repeatable)")
    p.add_argument("--policy", action="append", default=[], choices=("random", "expert"), help="baselines (default: expert)")
    p.add_argument("--setting", default="intra", choices=("intra", "inter"))
    p.add_argument("--voxel-mm", type=float, default=1.0, help="cohort voxel size (default 1 mm, the committed agents')")
    p.add_argument("--volumes", nargs="+", default=None, metavar="FILE", help="ground-truth volumes with goals instead of the cohort's test split")
    p.add_argument("--max-volumes", type=int, default=None)
    p.add_argument("--cases-per-volume", type=int, default=3)
    p.add_argument("--seed", type=int, default=0, help="seed of the start poses and of the tracking noise")
    p.add_argument("--robot", default="none", choices=("none", "iiwa", "iiwa-kinematic"), help="navigation robot")
    p.add_argument("--acquire-robot", default="none", choices=("none", "iiwa", "iiwa-kinematic"), help="robot of the sweep")
    p.add_argument("--method", default="plus", choices=("plus", "sdw"), help="reconstruction (default plus: linear splat + STICK)")
    p.add_argument("--bone-gray", type=float, default=None, help=f"bone echo threshold, both volumes (default each volume's own {100 * BONE_QUANTILE:g}th percentile)")
    add_plan_arguments(p)
    add_probe_arguments(p)
    p.add_argument("--out", default="results/acquired")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.volumes:
        truths = [load_volume(v) for v in args.volumes]
    else:
        from sono_mj.env import default_volumes

        truths = default_volumes(args.setting, "test", voxel_mm=args.voxel_mm)
    truths = truths[: args.max_volumes] if args.max_volumes else truths
    out = Path(args.out)
    patients, reports = acquire_patients(truths, out / "patients", plan_from_arguments(args), robot=args.acquire_robot,
                                         method=args.method, seed=args.seed, bone_gray=args.bone_gray,
                                         probe=recording_probe(args.probe, args.image_pixels), progress=not args.no_progress)
    policies: list[tuple[EvalPolicy, str, str]] = [(make_baseline(n), n, "baseline") for n in dict.fromkeys(args.policy or ["expert"])]
    for spec in args.checkpoint:
        label, path = parse_checkpoint_spec(spec)
        policies.append((load_checkpoint_policy(path, label=label), "checkpoint", str(path)))
    common = dict(setting=args.setting, robot=args.robot, seed=args.seed, voxel_mm=args.voxel_mm,
                  cases_per_volume=args.cases_per_volume, progress=not args.no_progress)
    on_truth = evaluate(policies, volumes=truths, **common)
    on_acquired = evaluate(policies, volumes=patients, **common)
    names = [t.name for t in truths]
    table = side_by_side(on_truth, on_acquired, reports, names)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(table)
    content = {"truth": on_truth.to_dict(), "acquired": on_acquired.to_dict(), "reports": reports, "volumes": names,
               "command": "python -m eval.acquired " + " ".join(argv if argv is not None else sys.argv[1:])}
    (out / "table.json").write_text(json.dumps(content, indent=2, default=_json_default) + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
