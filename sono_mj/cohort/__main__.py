"""Command line of the cohort.

    python -m sono_mj.cohort build   [--seed N] [--voxel-mm 0.5] [--cache-dir DIR] [--quiet] [--workers N]
    python -m sono_mj.cohort preview [--out docs/cohort_preview.png] [--seed N] [--voxel-mm 0.5]
                                     [--subjects 0 5 10 15]
    python -m sono_mj.cohort splits  [--seed N]
    python -m sono_mj.cohort prune   [--cache-dir DIR] [--dry-run]   (old generator versions)
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from sono_mj.exceptions import SonoMJError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sono_mj.cohort", description="synthetic lumbar-spine cohort")
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="generate the cohort into the cache (reused when valid)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--voxel-mm", type=float, default=0.5, help="voxel size in mm (0.5 as the paper; 1.0/2.0 fast)")
    b.add_argument("--cache-dir", default=None, help="cache root (default: $SONO_MJ_CACHE or the user cache dir)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument("--workers", type=int, default=1, help="processes (0: one per CPU)")
    p = sub.add_parser("preview", help="write the preview PNG")
    p.add_argument("--out", default="docs/cohort_preview.png")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--voxel-mm", type=float, default=0.5)
    p.add_argument("--subjects", type=int, nargs="+", default=[0, 5, 10, 15])
    r = sub.add_parser("prune", help="delete cached cohorts of other generator versions")
    r.add_argument("--cache-dir", default=None)
    r.add_argument("--dry-run", action="store_true")
    s = sub.add_parser("splits", help="print the split layout as JSON")
    s.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        if args.command == "build":
            from sono_mj.cohort.cache import build_cohort

            t0 = time.perf_counter()
            folder = build_cohort(
                seed=args.seed, voxel_mm=args.voxel_mm, cache_dir=args.cache_dir, progress=not args.quiet, workers=args.workers
            )
            print(f"cohort ready in {folder} ({time.perf_counter() - t0:.1f} s)")
        elif args.command == "preview":
            from sono_mj.cohort.preview import preview_figure

            out = preview_figure(args.out, subjects=tuple(args.subjects), seed=args.seed, voxel_mm=args.voxel_mm)
            print(f"wrote {out}")
        elif args.command == "prune":
            from sono_mj.cohort.cache import prune

            for folder in prune(args.cache_dir, dry_run=args.dry_run):
                print(("would remove " if args.dry_run else "removed ") + str(folder))
        else:
            from sono_mj.cohort.splits import SETTINGS, split_ids

            layout = {st: {part: split_ids(st, part, args.seed) for part in ("train", "test")} for st in SETTINGS}
            print(json.dumps(layout))
    except SonoMJError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
