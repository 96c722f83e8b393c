"""Confidence maps: this package's solver against MONAI's, on the same images, same run.

``run(quick)`` returns medians (ms) at 150 x 150 and 300 x 300 for
:class:`sono_mj.confidence.ConfidenceMapSolver` (per-shape set-up done once, outside
the timing, as in an environment), its SciPy/SuperLU fallback, and MONAI's
``UltrasoundConfidenceMap`` (mode "B"); the speed-up ours/MONAI; the one-off set-up
time per shape; and the largest |ours - MONAI| seen. Every repeat uses a new image
(so no solver can profit from caching a factorisation of identical values).
``python -m benchmarks.bench_confidence [--quick]`` prints the JSON.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np


def _bone_like(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Speckle, two sloping bright lines (laminae) with acoustic shadows, a bright line."""
    h, w = shape
    img = rng.gamma(2.0, 20.0, size=shape)
    rows = np.arange(h)[:, None]
    cols = np.arange(w)[None, :]
    for k in range(2):
        r0, slope = rng.uniform(0.3, 0.6), rng.uniform(-0.2, 0.2)
        c0, c1 = int(w * (0.1 + 0.45 * k)), int(w * (0.45 + 0.45 * k))
        line = r0 * h + slope * (cols - c0)
        inside = (cols >= c0) & (cols < c1)
        img = np.where(inside & (np.abs(rows - line) < 1.5), 250.0, img)
        img = np.where(inside & (rows > line + 1.5), img * 0.08, img)
    img[int(rng.uniform(0.1, 0.25) * h), :] = 255.0
    return np.clip(img, 0, 255).astype(np.uint8)


def _median_ms(times: list[float]) -> float:
    return round(float(np.median(times)) * 1e3, 2)


def run(quick: bool = False) -> dict:
    from monai.data import UltrasoundConfidenceMap

    from sono_mj.confidence import ConfidenceMapSolver

    repeats = {150: 3, 300: 2} if quick else {150: 15, 300: 7}
    rng = np.random.default_rng(0)
    monai = UltrasoundConfidenceMap(alpha=2.0, beta=90.0, gamma=0.05, mode="B", sink_mode="all")
    ours = ConfidenceMapSolver()
    fallback = ConfidenceMapSolver()
    fallback.backend = "superlu"
    out: dict = {"confidence_backend": ours.backend}
    for n, reps in repeats.items():
        images = [_bone_like((n, n), rng) for _ in range(reps + 1)]
        t0 = time.perf_counter()
        ours(images[-1])  # per-shape set-up: ordering, pattern, symbolic factorisation
        out[f"confidence_setup_ms_{n}"] = round((time.perf_counter() - t0) * 1e3, 1)
        fallback(images[-1])
        monai(images[-1])  # warm-up
        t_ours, t_fb, t_monai, diff = [], [], [], 0.0
        for img in images[:-1]:  # interleaved so that load from others hits all alike
            t = time.perf_counter()
            a = ours(img)
            t_ours.append(time.perf_counter() - t)
            t = time.perf_counter()
            fallback(img)
            t_fb.append(time.perf_counter() - t)
            t = time.perf_counter()
            b = monai(img)
            t_monai.append(time.perf_counter() - t)
            diff = max(diff, float(np.abs(a - b).max()))
        out[f"confidence_ms_{n}"] = _median_ms(t_ours)
        out[f"confidence_superlu_ms_{n}"] = _median_ms(t_fb)
        out[f"monai_ms_{n}"] = _median_ms(t_monai)
        out[f"confidence_speedup_{n}"] = round(float(np.median(t_monai) / np.median(t_ours)), 1)
        out[f"confidence_max_abs_diff_{n}"] = float(f"{diff:.3g}")
    return out


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2))
