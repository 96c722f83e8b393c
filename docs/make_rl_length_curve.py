"""Test-split success against the length of the RL phase, from `eval.evaluate` outputs:
one point per preset (RL training steps after the imitator), each training seed a dot,
the pooled rate of all its cases with its 95 % (Wilson) interval as the bar; points with
the same ``LABEL@`` form one line.

    python docs/make_rl_length_curve.py "w/ conf@0=results/imit-s{t}-none-s{e}" \\
        "w/ conf@2000=results/quick-conf-s{t}-none-s{e}" ... --out docs/rl_length.png

A point ``LABEL@STEPS:0,1=PATTERN`` takes those training seeds only. In each pattern
``{t}`` is the training seed and ``{e}`` the start seed of
``python -m eval.evaluate --seed E --out DIR`` (both 0, 1, 2 by default); every directory
holds the ``table.json`` that evaluation wrote, with one checkpoint row.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from docs.make_learning_curves import save_success_figure  # noqa: E402
from eval.metrics import success_interval  # noqa: E402


def successes(table: Path) -> tuple[int, int]:
    """(successes, cases) of the one checkpoint row of an ``eval.evaluate`` table.json."""
    if not table.is_file():
        raise SystemExit(f"{table}: no such file (run python -m eval.evaluate --out {table.parent} first)")
    rows = [r for r in json.loads(table.read_text())["rows"] if r["kind"] == "checkpoint"]
    if len(rows) != 1:
        raise SystemExit(f"{table}: expected one checkpoint row, found {len(rows)}")
    return int(rows[0]["summary"]["successes"]), int(rows[0]["summary"]["cases"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("points", nargs="+", metavar="STEPS=PATTERN")
    parser.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--start-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--goal", type=float, default=90.0, help="the issue's bar, drawn as a line (%%)")
    parser.add_argument("--paper", type=float, default=92.0, help="the paper's figure, drawn as a line (%%)")
    parser.add_argument("--title", default="SonoRL w/ conf, intra-patient test split (eval.evaluate protocol)")
    parser.add_argument("--dodge", type=float, default=250.0, help="x offset between series (steps)")
    parser.add_argument("--out", default="docs/rl_length.png")
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.0), dpi=120)
    series: dict[str, list[tuple[int, float]]] = {}
    for spec in args.points:
        head, _, pattern = spec.partition("=")
        label, _, steps = head.rpartition("@")
        steps, _, seeds = steps.partition(":")  # "20000:0,1": this point's training seeds only
        train_seeds = [int(t) for t in seeds.split(",")] if seeds else args.train_seeds
        index = list(series).index(label) if label in series else len(series)
        color = f"C{index}"
        x = int(steps) + args.dodge * index  # series side by side where they share a point
        total = cases = 0
        for t in train_seeds:
            per = [successes(Path(pattern.format(t=t, e=e)) / "table.json") for e in args.start_seeds]
            k, n = sum(p[0] for p in per), sum(p[1] for p in per)
            total, cases = total + k, cases + n
            ax.plot([x], [100 * k / n], "o", color=color, alpha=0.45, ms=5)
        lo, hi = success_interval(total, cases)
        rate = total / cases
        series.setdefault(label, []).append((x, 100 * rate))
        ax.errorbar([x], [100 * rate], yerr=[[100 * (rate - lo)], [100 * (hi - rate)]], fmt="s", color=color, capsize=4, ms=7)
        ax.annotate(f"{100 * rate:.0f} % ({total}/{cases})", (x, 100 * rate), textcoords="offset points",
                    xytext=(8, 8 if index % 2 else -16), fontsize=8, color=color)
        print(f"{label or 'points'}, {steps} RL steps: {total}/{cases} = {100 * rate:.1f} % [{100 * lo:.0f}-{100 * hi:.0f} %]")
    for i, (label, points) in enumerate(series.items()):
        xs, ys = zip(*sorted(points))
        ax.plot(xs, ys, "-", color=f"C{i}", alpha=0.6, label=f"{label or 'pooled'} (pooled; dots: one training seed each)")
    ax.axhline(args.paper, color="C3", ls=":", label=f"paper ({args.paper:.0f} %, 160k updates)")
    ax.axhline(args.goal, color="C2", ls="--", alpha=0.7, label=f"goal ({args.goal:.0f} %)")
    ax.set_xlabel("RL training steps after the imitator (10 interaction steps each)")
    ax.set_ylim(40, 100)
    ax.set_xlim(right=ax.get_xlim()[1] * 1.12)  # room for the last labels
    save_success_figure(fig, ax, args.title, args.out, legend_loc="lower right")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
