"""Synthetic cohort generation speed: seconds per volume (median) at 0.5 mm and coarser voxels.

``python -m benchmarks.bench_cohort [--quick]`` prints the JSON. One volume of the paper's
size (about 350 x 397 x 274 voxels of 0.5 mm) must take at most 10 s on one core.
Also times writing one volume to the cache format (compressed .npz + goal sidecar).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run(quick: bool = False) -> dict:
    from sono_mj.cohort import generate_volume
    from sono_mj.volume import save_volume

    repeats = 1 if quick else 3
    ids = [(0, 0), (5, 1), (11, 0)]
    figures: dict = {}
    it = iter(range(10**6))
    for voxel in (0.5, 1.0, 2.0):
        key = f"{voxel:g}".replace(".", "p")
        figures[f"cohort_s_per_volume_{key}mm"] = round(
            _median_s(lambda: generate_volume(*ids[next(it) % len(ids)], voxel_mm=voxel), repeats), 3
        )
    vol = generate_volume(0, 0, voxel_mm=0.5)
    figures["cohort_volume_shape_0p5mm"] = list(vol.shape)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "v.npz"
        figures["cohort_save_s_0p5mm"] = round(_median_s(lambda: save_volume(vol, path, extra=vol.metadata), 1), 3)
        figures["cohort_file_mb_0p5mm"] = round(path.stat().st_size / 1e6, 2)
    return figures


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2))
