"""Confidence maps: this package's solver against MONAI's, on the same images, same run.

``run(quick)`` returns, at 150 x 150 and 300 x 300, medians (ms) for
:class:`sono_mj.confidence.ConfidenceMapSolver` (per-shape set-up done once, outside
the timing, as in an environment), its SciPy/SuperLU reference backend and MONAI's
``UltrasoundConfidenceMap`` (mode "B"), each timed in a loop of its own over the same
images: per image MONAI, then ours (``confidence_after_monai_ms_*``: caches and the
second core cold after MONAI's 0.1 s), then ours again without reuse of the map
(``confidence_ms_*``: warm caches, as in a stream of frames); ``confidence_speedup_*``
is ``monai_ms / confidence_ms``, ``confidence_speedup_after_monai_*`` the cold ratio;
the SuperLU reference in a loop of its own; the one-off set-up time per shape; and the
largest |ours - MONAI| seen. Nothing is cached between calls but the per-shape set-up
(``_last``, the repeated-image shortcut, is cleared). The one-off function
:func:`sono_mj.confidence.confidence_map` (what a user tries first; it caches the
per-shape set-up across calls) is timed in a loop of its own that alternates it, image
by image, with the stream solver: ``confidence_one_off_ms_*`` and
``confidence_stream_ms_*`` from that loop, ``one_off_ratio_*`` = one-off / stream
(1.0: no cost for the one-off form), ``confidence_one_off_first_ms_*`` its first call
at a shape (the set-up it then keeps).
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


def _loop(fn, images) -> list[float]:
    times = []
    for img in images:
        t = time.perf_counter()
        fn(img)
        times.append(time.perf_counter() - t)
    return times


def run(quick: bool = False) -> dict:
    from monai.data import UltrasoundConfidenceMap

    from sono_mj.confidence import ConfidenceMapSolver, confidence_map

    repeats = {150: 5, 300: 3} if quick else {150: 25, 300: 9}
    rng = np.random.default_rng(0)
    monai = UltrasoundConfidenceMap(alpha=2.0, beta=90.0, gamma=0.05, mode="B", sink_mode="all")
    ours = ConfidenceMapSolver()
    reference = ConfidenceMapSolver(backend="superlu")
    out: dict = {"confidence_backend": ours.backend}
    for n, reps in repeats.items():
        images = [_bone_like((n, n), rng) for _ in range(reps + 1)]
        t0 = time.perf_counter()
        ours(images[-1])  # per-shape set-up: ordering, pattern, symbolic factorisation (and JIT at first use)
        out[f"confidence_setup_ms_{n}"] = round((time.perf_counter() - t0) * 1e3, 1)
        reference(images[-1])
        monai(images[-1])  # warm-up
        images = images[:-1]
        t_monai, t_after, t_ours, diff = [], [], [], 0.0
        # Interleaved, so that both see the same machine: this host's speed for
        # memory-bound work drifts by up to 1.5x over seconds (shared caches).
        for img in images:
            t = time.perf_counter()
            b = monai(img)
            t_monai.append(time.perf_counter() - t)
            t = time.perf_counter()
            a = ours(img)  # straight after MONAI: caches and the second core cold
            t_after.append(time.perf_counter() - t)
            ours._last = None  # no reuse of the map: the next call solves again
            t = time.perf_counter()
            ours(img)  # the same work with warm caches, as in a stream of frames
            t_ours.append(time.perf_counter() - t)
            ours._last = None
            diff = max(diff, float(np.abs(a - b).max()))
        t_ref = _loop(reference, images)
        t = time.perf_counter()
        confidence_map(images[0])  # the one-off's first call at this shape: its set-up
        out[f"confidence_one_off_first_ms_{n}"] = round((time.perf_counter() - t) * 1e3, 1)
        t_one, t_stream = [], []
        for img in images:  # alternated, so that both see the same moments of the machine
            t = time.perf_counter()
            confidence_map(img)
            t_one.append(time.perf_counter() - t)
            t = time.perf_counter()
            ours(img)
            t_stream.append(time.perf_counter() - t)
            ours._last = None
        out[f"confidence_ms_{n}"] = _median_ms(t_ours)
        out[f"confidence_after_monai_ms_{n}"] = _median_ms(t_after)
        out[f"confidence_superlu_ms_{n}"] = _median_ms(t_ref)
        out[f"monai_ms_{n}"] = _median_ms(t_monai)
        out[f"confidence_speedup_{n}"] = round(float(np.median(t_monai) / np.median(t_ours)), 1)
        out[f"confidence_speedup_after_monai_{n}"] = round(float(np.median(t_monai) / np.median(t_after)), 1)
        out[f"confidence_max_abs_diff_{n}"] = float(f"{diff:.3g}")
        out[f"confidence_one_off_ms_{n}"] = _median_ms(t_one)
        out[f"confidence_stream_ms_{n}"] = _median_ms(t_stream)
        out[f"one_off_ratio_{n}"] = round(float(np.median(t_one) / np.median(t_stream)), 2)
    return out


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2))
