"""What a training checkpoint's replay memory costs: whole arrays against chunks.

``python -m benchmarks.bench_checkpoint [--quick]`` prints the figures as JSON. A memory of
the paper's size (100k slots of 150 x 150, one stream; ``--quick``: 10k) is filled with
the pre-training demonstrations, then written the two ways a checkpoint can, each to disk
with fsync (as :func:`train.checkpoint.save_checkpoint` does), medians of ``repeats``:

* ``checkpoint_whole_s`` / ``_gb``: :meth:`ReplayMemory.save`, every array whole (what each
  checkpoint wrote before chunks);
* ``checkpoint_first_chunk_s`` / ``_gb``: the first :meth:`ReplayMemory.save_chunks` after
  the demonstrations (the whole memory, once);
* ``checkpoint_chunk_s`` / ``_gb``: a checkpoint after ``checkpoint_interval_steps`` (20k,
  the paper preset's ``--checkpoint-interval``; ``--quick`` 2k) more interaction steps:
  only those slots, median over 10 such checkpoints;
* ``checkpoint_chunk_empty_s``: a checkpoint with nothing new (pre-training checkpoints);
* ``checkpoint_whole_over_chunk``: the time ratio, whole / chunk, in the same run;
* ``checkpoint_disk_keep2_gb``: the chunk files two kept checkpoints name after those 10
  checkpoints (twice the memory's capacity written), against
  ``checkpoint_disk_keep2_whole_gb`` for two whole copies.

The page cache is not dropped between writes (no root needed), so the times are those of
a machine with free memory; fsync makes each include the write to the disk.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from train.replay import ReplayMemory, remove_unreferenced_chunks

SHAPE = (150, 150)
K = 4


def _fsync_tree(path: Path) -> None:
    for f in path.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())


def _add(mem: ReplayMemory, frames: np.ndarray, steps: int, offset: int) -> None:
    """``steps`` transitions in episodes of 60 steps, frames cycled from ``frames``."""
    obs = np.repeat(frames[offset % len(frames)][None], K, axis=0)
    for t in range(steps):
        if t % 60 == 0:
            mem.start_episode(0, obs)
        obs = np.concatenate([obs[1:], frames[(offset + t) % len(frames)][None]])
        mem.add(0, t % 10, 0.1, t % 60 == 59, obs, t % 10)  # episode ends: starts add slots


def _size_gb(paths: list[Path]) -> float:
    return sum(p.stat().st_size for p in paths) / 1e9


def run(quick: bool = False) -> dict:
    capacity = 10_000 if quick else 100_000
    interval = capacity // 5
    repeats = 1 if quick else 3
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (64, *SHAPE), dtype=np.uint8)
    root = Path(tempfile.mkdtemp(prefix="bench_checkpoint_", dir=os.environ.get("BENCH_TMP")))
    figures: dict = {"checkpoint_capacity": capacity, "checkpoint_interval_steps": interval}
    try:
        mem = ReplayMemory(capacity, SHAPE, K, 1)
        _add(mem, frames, capacity, 0)  # the demonstrations fill the memory
        whole = []
        for r in range(repeats):
            d = root / f"whole{r}"
            t0 = time.perf_counter()
            mem.save(d)
            _fsync_tree(d)
            whole.append(time.perf_counter() - t0)
        figures["checkpoint_whole_s"] = float(np.median(whole))
        figures["checkpoint_whole_gb"] = _size_gb(list((root / "whole0").iterdir()))
        for r in range(repeats):
            shutil.rmtree(root / f"whole{r}")

        chunks = root / "chunks"
        t0 = time.perf_counter()
        info = mem.save_chunks(root / "ck0", chunks)
        figures["checkpoint_first_chunk_s"] = time.perf_counter() - t0
        figures["checkpoint_first_chunk_gb"] = info["chunk_bytes"] / 1e9
        t_empty = []
        for r in range(repeats):
            t0 = time.perf_counter()
            mem.save_chunks(root / f"empty{r}", chunks)
            t_empty.append(time.perf_counter() - t0)
        figures["checkpoint_chunk_empty_s"] = float(np.median(t_empty))
        t_chunk, gb_chunk, manifests = [], [], [root / "ck0" / "meta.json"]
        for i in range(1, 11):  # 10 checkpoints of `interval` steps
            _add(mem, frames, interval, capacity + i * interval)
            t0 = time.perf_counter()
            info = mem.save_chunks(root / f"ck{i}", chunks)
            t_chunk.append(time.perf_counter() - t0)
            gb_chunk.append(info["chunk_bytes"] / 1e9)
            manifests.append(root / f"ck{i}" / "meta.json")
            remove_unreferenced_chunks(chunks, manifests[-2:])  # keep = 2
        figures["checkpoint_chunk_s"] = float(np.median(t_chunk))
        figures["checkpoint_chunk_gb"] = float(np.median(gb_chunk))
        figures["checkpoint_whole_over_chunk"] = figures["checkpoint_whole_s"] / float(np.median(t_chunk))
        figures["checkpoint_disk_keep2_gb"] = _size_gb([f for p in chunks.iterdir() if not p.name.startswith(".") for f in p.iterdir()])
        figures["checkpoint_disk_keep2_whole_gb"] = 2 * figures["checkpoint_whole_gb"]
        # the last checkpoint restores the memory exactly
        back = ReplayMemory.load(root / "ck10")
        figures["checkpoint_restore_exact"] = bool(all(np.array_equal(getattr(back, n), getattr(mem, n)) for n in ReplayMemory._ARRAYS))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return figures


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2))
