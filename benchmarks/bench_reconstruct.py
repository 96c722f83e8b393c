"""Volume reconstruction speed: frames per second, 820 x 616 frames into a 0.5 mm grid.

Times are the process's CPU time (``time.process_time``; every kernel is single-threaded),
so that the figures hold on a machine shared with other jobs, where wall time mostly
measures the share of a core the scheduler gave us.

The recording is the PLUS spine phantom (``data/plus_spine_phantom``, 21 frames of
820 x 616 pixels, its device set's 0.5 mm grid of 147 x 106 x 104 voxels). For each
method, interleaved over the repeats so that all see the same machine:

* ``reconstruct_<m>_fps``: frames / CPU time of the pasting loop (``stats['paste_cpu_s']``);
* ``reconstruct_<m>_total_fps``: frames / CPU time of the whole ``reconstruct`` call
  (chain, grid, pasting, averaging, PLUS's STICK hole filling where the method has it);
* ``reconstruct_numpy_nearest_fps``: the baseline, nearest-neighbour pasting written with
  NumPy (``np.bincount`` per frame), and ``reconstruct_nearest_speedup`` the ratio.

``<m>`` is ``nearest`` and ``linear`` (PLUS-compatible) and ``sdw`` (radius 1 mm).
Medians. Beside the speeds, each method's agreement with PLUS's own reconstruction
(``SpinePhantomFreehandReconstructed.mha``): ``reconstruct_<m>_ncc`` over the voxels both
fill, ``_nonzero_fraction`` (PLUS's: ``reconstruct_plus_nonzero_fraction``),
``_both_fraction`` and ``_mean_abs_diff`` (gray levels, where both fill).
``python -m benchmarks.bench_reconstruct [--quick]`` prints the JSON.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "data" / "plus_spine_phantom"


def _numpy_nearest(sequence, matrices, valid, grid) -> np.ndarray:
    rows, cols = sequence.frame_shape
    j, i = np.mgrid[0:rows, 0:cols]
    pixels = np.stack([i.ravel(), j.ravel(), np.ones(i.size)]).astype(float)
    vsum = np.zeros(int(np.prod(grid.shape)))
    count = np.zeros_like(vsum)
    for n in np.flatnonzero(valid):
        idx = np.floor(grid.index_from_frame(matrices[n]) @ pixels + 0.5).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.array(grid.shape)[:, None]), axis=0)
        flat = np.ravel_multi_index(idx[:, inside], grid.shape)
        vsum += np.bincount(flat, sequence.images[n].ravel()[inside], minlength=vsum.size)
        count += np.bincount(flat, minlength=vsum.size)
    return np.divide(vsum, count, out=np.zeros_like(vsum), where=count > 0)


def _plus_volume() -> np.ndarray:
    """PLUS's own reconstruction of the recording, ``(x, y, z)`` in its Reference frame."""
    import SimpleITK as sitk

    return np.transpose(sitk.GetArrayFromImage(sitk.ReadImage(str(DATA / "SpinePhantomFreehandReconstructed.mha"))), (2, 1, 0))


def agreement(ours: np.ndarray, plus: np.ndarray) -> dict:
    """NCC over the voxels both fill (non-zero), fractions filled, mean |difference| there."""
    if ours.shape != plus.shape:
        return {"shape_mismatch": [list(ours.shape), list(plus.shape)]}
    a, b = ours.astype(float), plus.astype(float)
    both = (a > 0) & (b > 0)
    x, y = a[both] - a[both].mean(), b[both] - b[both].mean()
    return {
        "ncc": round(float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum())), 4),
        "nonzero_fraction": round(float((a > 0).mean()), 4),
        "both_fraction": round(float(both.mean()), 4),
        "mean_abs_diff": round(float(np.abs(a[both] - b[both]).mean()), 2),
    }


def run(quick: bool = False) -> dict:
    from sono_mj.plus import image_to_frame, read_device_set, read_sequence
    from sono_mj.reconstruct import grid_from_frames, clip_rectangle, reconstruct

    sequence = read_sequence(DATA / "SpinePhantomFreehand.igs.mha")
    device_set = read_device_set(DATA / "PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml")
    config = device_set.reconstruction
    variants = {
        "nearest": (dataclasses.replace(device_set, reconstruction=dataclasses.replace(config, interpolation="nearest")), "plus"),
        "linear": (device_set, "plus"),
        "sdw": (device_set, "sdw"),
    }
    matrices, valid, _ = image_to_frame(sequence, device_set)
    grid = grid_from_frames(matrices[valid], clip_rectangle(config, sequence.frame_shape), np.asarray(config.output_spacing))
    frames = int(valid.sum())
    plus = _plus_volume()
    out: dict = {"reconstruct_frames": frames, "reconstruct_frame_shape": list(sequence.frame_shape), "reconstruct_grid": list(grid.shape)}
    out["reconstruct_plus_nonzero_fraction"] = round(float((plus > 0).mean()), 4)
    for name, (ds, method) in variants.items():  # JIT compilation outside the timing; agreement with PLUS
        rec = reconstruct(sequence, ds, method=method)
        out.update({f"reconstruct_{name}_{k}": v for k, v in agreement(rec.data, plus).items()})
    repeats = 2 if quick else 5
    paste: dict[str, list[float]] = {k: [] for k in variants}
    total: dict[str, list[float]] = {k: [] for k in variants}
    baseline: list[float] = []
    for r in range(repeats):
        for name, (ds, method) in variants.items():
            if name == "sdw" and r >= 2:
                continue  # 20-30x the work of the others: two repeats
            t = time.process_time()
            rec = reconstruct(sequence, ds, method=method)
            total[name].append(time.process_time() - t)
            paste[name].append(rec.stats["paste_cpu_s"])
        t = time.process_time()
        _numpy_nearest(sequence, matrices, valid, grid)
        baseline.append(time.process_time() - t)
    for name in variants:
        out[f"reconstruct_{name}_fps"] = round(frames / float(np.median(paste[name])), 1)
        out[f"reconstruct_{name}_total_fps"] = round(frames / float(np.median(total[name])), 1)
    out["reconstruct_numpy_nearest_fps"] = round(frames / float(np.median(baseline)), 1)
    out["reconstruct_nearest_speedup"] = round(out["reconstruct_nearest_fps"] / out["reconstruct_numpy_nearest_fps"], 1)
    return out


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2))
