"""Learning curves of training runs: success of the greedy policy on the test split (solid)
and on training volumes (dashed), from each run directory's ``curve.csv``.

    python docs/make_learning_curves.py "label=runs/quick-el" "label2=runs/other" --out docs/learning_curves.png
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def read_curve(run_dir: Path) -> dict[str, list[tuple[int, float, int]]]:
    """split -> [(interaction step, success rate, cases)]."""
    series: dict[str, list[tuple[int, float, int]]] = {}
    with (run_dir / "curve.csv").open(newline="") as f:
        for row in csv.DictReader(f):
            series.setdefault(row["split"], []).append((int(row["global_step"]), float(row["success_rate"]), int(row["cases"])))
    return series


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", metavar="[LABEL=]RUN_DIR")
    parser.add_argument("--out", default="docs/learning_curves.png")
    parser.add_argument("--title", default="Greedy policy during training (eval.evaluate protocol)")
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    for i, spec in enumerate(args.runs):
        label, _, path = spec.rpartition("=") if "=" in spec else ("", "", spec)
        run = Path(path)
        series = read_curve(run)
        color = f"C{i}"
        name = label or run.name
        if "test" in series:
            xs, ys, _ = zip(*series["test"])
            ax.plot(xs, [100 * y for y in ys], "-o", color=color, ms=3, label=f"{name}: test split")
        if "train" in series:
            xs, ys, _ = zip(*series["train"])
            ax.plot(xs, [100 * y for y in ys], "--", color=color, alpha=0.6, label=f"{name}: training volumes")
        if "test_final" in series:
            x, y, n = series["test_final"][-1]
            ax.plot([x], [100 * y], "*", color=color, ms=12)
            ax.annotate(f"{100 * y:.0f} % ({n} cases)", (x, 100 * y), textcoords="offset points", xytext=(-30, 8), fontsize=8, color=color)
    ax.set_xlabel("interaction steps (RL phase)")
    ax.set_ylim(-2, 102)
    save_success_figure(fig, ax, args.title, args.out, legend_loc="upper left")
    return 0


def save_success_figure(fig, ax, title: str, out: str, legend_loc: str) -> None:
    """The success axis, grid, title and legend of the docs' learning figures; writes ``out``."""
    ax.set_ylabel("success (< 10 mm, < 10 deg) %")
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc=legend_loc)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    raise SystemExit(main())
