"""Run every benchmark and print one JSON object of figures (medians).

``python -m benchmarks.run [--quick] [--only env,robot,...]``. Each
``benchmarks/bench_<name>.py`` exposes ``run(quick: bool = False) -> dict``; its figures
are merged under their own keys. A benchmark that fails reports ``"<name>_error"``
instead of stopping the others.
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import platform
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (a smoke check of the harness)")
    parser.add_argument("--only", default="", help="comma-separated benchmark names, e.g. env,confidence")
    args = parser.parse_args(argv)
    names = sorted(m.name[len("bench_") :] for m in pkgutil.iter_modules([str(Path(__file__).parent)]) if m.name.startswith("bench_"))
    if args.only:
        wanted = set(args.only.split(","))
        names = [n for n in names if n in wanted]
    figures: dict = {"machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()}}
    for name in names:
        t0 = time.perf_counter()
        try:
            module = importlib.import_module(f"benchmarks.bench_{name}")
            figures.update(module.run(quick=args.quick))
        except Exception as err:  # noqa: BLE001 - one failing benchmark must not hide the others
            figures[f"{name}_error"] = f"{type(err).__name__}: {err}"
        figures.setdefault("benchmark_seconds", {})[name] = round(time.perf_counter() - t0, 1)
    print(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
