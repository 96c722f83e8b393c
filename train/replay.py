"""Replay memory that stores every image once and rebuilds the 4-frame stacks on sampling.

Layout: one circular buffer of ``capacity // num_streams`` *slots* per stream (one stream
per parallel environment, so the frames of an episode are contiguous). A slot holds one
frame (the newest frame of an observation) and, when it is reached by a transition, the
action, reward and ``terminated`` flag of the step that produced it.

* ``start_episode(stream, obs)`` writes the first observation of an episode. When its
  older frames repeat the newest one (gymnasium's ``FrameStackObservation(padding_type=
  "reset")``) only that frame is stored; otherwise (e.g. zero padding) all ``k`` frames are
  stored in ``k`` slots, so the rebuilt stack is always exactly the environment's.
* ``add(stream, action, reward, terminated, next_obs)`` stores ``next_obs[-1]``.
* ``back[j]`` is the distance of slot ``j`` from its episode's first slot (capped at ``k``);
  rebuilding a stack clamps every frame index at the episode start, so no stack ever
  mixes two episodes.
* A slot ``j`` is a sampleable transition ``(s, a, r, s', terminated)`` when it was reached
  by a step and every slot its two stacks read (``j - min(back[j], k) .. j``) is still in
  memory, i.e. not yet overwritten by the wrap-around of the write head.

Truncated episodes (step limit) are stored with ``terminated=False``: the TD target
bootstraps from the final observation, which is what time-limit truncation calls for.

Memory: ``capacity * H * W`` bytes of frames plus 11 bytes per slot; 100k slots at
150 x 150 are 2.25 GB (2.10 GiB).

Persistence in chunks (what checkpoints use, :meth:`ReplayMemory.save_chunks`): the slots
written since the previous save -- per stream one circular run of slots ending at the
write head, because :meth:`_write` is the only writer -- go into one new chunk file; a
small manifest (``meta.json``: counters, sampling generator, the chunk files) names the
chunks that rebuild the arrays. Replaying those chunks oldest first onto a fresh memory
gives back every array bit for bit: the newest chunk holding a slot has its last write,
and a slot in no chunk was never written (it keeps its initial value). A chunk all of
whose slots newer chunks hold is no longer named. :meth:`save` / :meth:`load` of the
whole arrays remain (``load`` reads both layouts).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np


#: Name of a chunk written by :meth:`ReplayMemory.save_chunks`: a directory of ``.npy``
#: files (``chunk_<n>``; ``chunk_<n>.npz``, one zip, from the first chunked runs, still loads).
CHUNK_NAME = re.compile(r"^chunk_(\d+)(\.npz)?$")


def fsync_path(path: Path) -> None:
    """Flush a file or directory to disk, best effort (some file systems refuse to open
    or fsync a directory: nothing more can be done there)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@dataclass
class Batch:
    """A minibatch: ``obs``/``next_obs`` uint8 ``(B, k, H, W)``, ``actions`` int64 ``(B,)``,
    ``rewards`` float32 ``(B,)``, ``terminated`` float32 ``(B,)``; ``expert_actions`` int64
    ``(B,)``, the expert's action in ``obs`` (-1 where none was recorded); ``discounts``
    float32 ``(B,)``, the factor of the bootstrap term (``gamma ** m`` for an ``m``-step
    return, see :meth:`ReplayMemory.sample`); ``streams``/``slots`` say where each
    transition lies (for tests and debugging)."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    streams: np.ndarray
    slots: np.ndarray
    expert_actions: np.ndarray
    discounts: np.ndarray


class ReplayMemory:
    """Frame-deduplicating circular replay memory (see the module docstring).

    Args:
        capacity: total number of slots over all streams (the paper: 100k).
        frame_shape: ``(H, W)`` of one image.
        frame_stack: ``k``, frames per observation (the paper: 4).
        num_streams: independent episode streams (one per parallel environment).
        seed: seed of the sampling generator (its state is part of :meth:`state_dict`).
    """

    _ARRAYS = ("frames", "actions", "rewards", "terminated", "has_transition", "back", "expert_actions")

    def __init__(
        self,
        capacity: int,
        frame_shape: tuple[int, int],
        frame_stack: int = 4,
        num_streams: int = 1,
        seed: int = 0,
    ) -> None:
        if num_streams < 1 or capacity < num_streams * (frame_stack + 2):
            raise ValueError(f"capacity {capacity} too small for {num_streams} streams of {frame_stack}-frame stacks")
        self.capacity = int(capacity)
        self.frame_shape = (int(frame_shape[0]), int(frame_shape[1]))
        self.frame_stack = int(frame_stack)
        self.num_streams = int(num_streams)
        self.slots = self.capacity // self.num_streams
        shape = (self.num_streams, self.slots)
        self.frames = np.zeros(shape + self.frame_shape, dtype=np.uint8)
        self.actions = np.zeros(shape, dtype=np.int16)
        self.expert_actions = np.full(shape, -1, dtype=np.int16)
        self.rewards = np.zeros(shape, dtype=np.float32)
        self.terminated = np.zeros(shape, dtype=np.bool_)
        self.has_transition = np.zeros(shape, dtype=np.bool_)
        self.back = np.zeros(shape, dtype=np.uint8)
        self.head = np.zeros(self.num_streams, dtype=np.int64)  # next slot to write
        self.size = np.zeros(self.num_streams, dtype=np.int64)  # slots in memory (<= slots)
        self._started = np.zeros(self.num_streams, dtype=np.bool_)
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self._init_chunks()

    def _init_chunks(self, unsaved: int = 0) -> None:
        #: slots written per stream since the last :meth:`save_chunks` (<= slots): the run
        #: ``head - unsaved .. head - 1`` (mod slots)
        self._unsaved = np.full(self.num_streams, int(unsaved), dtype=np.int64)
        #: the chunks that rebuild the last saved arrays, oldest first: (file name, segments)
        #: with segments ``(n, 3)`` rows ``(stream, first slot, count)``
        self._chunks: list[tuple[str, np.ndarray]] = []

    # ------------------------------------------------------------------ writing
    def _write(self, stream: int, frame: np.ndarray, back: int, action: int, reward: float, terminated: bool, has_t: bool,
               expert_action: int = -1) -> None:
        j = int(self.head[stream])
        self.frames[stream, j] = frame
        self.back[stream, j] = back
        self.actions[stream, j] = action
        self.expert_actions[stream, j] = expert_action
        self.rewards[stream, j] = reward
        self.terminated[stream, j] = terminated
        self.has_transition[stream, j] = has_t
        self.head[stream] = (j + 1) % self.slots
        self.size[stream] = min(self.size[stream] + 1, self.slots)
        self._unsaved[stream] = min(self._unsaved[stream] + 1, self.slots)

    def start_episode(self, stream: int, obs: np.ndarray) -> None:
        """Store the first observation ``obs`` (``(k, H, W)`` uint8) of an episode."""
        obs = np.asarray(obs)
        self._check_obs(obs)
        self._started[stream] = True
        if all(np.array_equal(obs[i], obs[-1]) for i in range(self.frame_stack - 1)):
            self._write(stream, obs[-1], 0, 0, 0.0, False, False)
        else:  # explicit padding frames: store all k so the rebuilt stack equals obs
            for i in range(self.frame_stack):
                self._write(stream, obs[i], i, 0, 0.0, False, False)

    def add(self, stream: int, action: int, reward: float, terminated: bool, next_obs: np.ndarray, expert_action: int = -1) -> None:
        """Store the transition that led from the stream's last observation to ``next_obs``;
        ``expert_action``: the expert's action in that last observation (-1: unknown)."""
        next_obs = np.asarray(next_obs)
        self._check_obs(next_obs)
        prev = (int(self.head[stream]) - 1) % self.slots
        if not self._started[stream]:
            raise RuntimeError("add() before start_episode()")
        back = min(int(self.back[stream, prev]) + 1, self.frame_stack)
        self._write(stream, next_obs[-1], back, int(action), float(reward), bool(terminated), True, int(expert_action))

    def _check_obs(self, obs: np.ndarray) -> None:
        if obs.shape != (self.frame_stack,) + self.frame_shape:
            raise ValueError(f"observation shape {obs.shape} != {(self.frame_stack,) + self.frame_shape}")

    def keep_last(self, n: int) -> None:
        """Forget all but the newest ``n`` slots (split evenly over the streams).

        Used after pre-training: the paper initialises the replay memory with 5k
        demonstrations out of the 100k used for pre-training.
        """
        per_stream = max(0, int(n) // self.num_streams)
        self.size = np.minimum(self.size, per_stream)

    # ------------------------------------------------------------------ reading
    def _positions(self, stream: np.ndarray, slot: np.ndarray) -> np.ndarray:
        oldest = (self.head[stream] - self.size[stream]) % self.slots
        return (slot - oldest) % self.slots

    def valid(self, stream: np.ndarray | int, slot: np.ndarray | int) -> np.ndarray:
        """Whether slot ``slot`` of ``stream`` is a sampleable transition."""
        stream = np.asarray(stream, dtype=np.int64)
        slot = np.asarray(slot, dtype=np.int64)
        pos = self._positions(stream, slot)
        reach = np.minimum(self.back[stream, slot].astype(np.int64), self.frame_stack)
        return (pos < self.size[stream]) & self.has_transition[stream, slot] & (pos >= reach)

    def __len__(self) -> int:
        """Number of sampleable transitions."""
        total = 0
        for s in range(self.num_streams):
            slots = np.arange(self.slots)
            total += int(self.valid(np.full(self.slots, s), slots).sum())
        return total

    def stacks(self, stream: np.ndarray, slot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(obs, next_obs)`` of the transitions ending in ``slot`` (no validity check)."""
        k = self.frame_stack
        stream = np.asarray(stream, dtype=np.int64)
        slot = np.asarray(slot, dtype=np.int64)
        dist = np.arange(k, -1, -1, dtype=np.int64)[None, :]  # k, k-1, ..., 0 back from slot
        dist = np.minimum(dist, self.back[stream, slot].astype(np.int64)[:, None])
        idx = (slot[:, None] - dist) % self.slots
        frames = self.frames[stream[:, None], idx]  # (B, k+1, H, W)
        return frames[:, :k], frames[:, 1:]

    def sample(self, batch_size: int, n_step: int = 1, gamma: float = 1.0) -> Batch:
        """``batch_size`` transitions drawn uniformly (with replacement) from memory.

        With ``n_step = n > 1`` each transition ``(s_t, a_t)`` carries the ``m``-step return
        ``r_t + gamma r_{t+1} + ... + gamma^{m-1} r_{t+m-1}``, ``next_obs = s_{t+m}``, the
        ``terminated`` flag of step ``t+m-1`` and ``discounts = gamma^m``, where ``m <= n``
        stops early at the end of the episode (termination or truncation) or at the newest
        slot in memory. ``n_step = 1`` is the ordinary one-step transition
        (``discounts = gamma``)."""
        if n_step < 1:
            raise ValueError(f"n_step must be >= 1, got {n_step}")
        total = int(self.size.sum())
        if total == 0:
            raise RuntimeError("sample() from an empty replay memory")
        cum = np.cumsum(self.size)
        streams = np.empty(batch_size, dtype=np.int64)
        slots = np.empty(batch_size, dtype=np.int64)
        todo = np.arange(batch_size)
        for _ in range(1000):
            u = self.rng.integers(0, total, size=todo.size)
            s = np.searchsorted(cum, u, side="right")
            pos = u - (cum[s] - self.size[s])
            j = (self.head[s] - self.size[s] + pos) % self.slots
            ok = self.valid(s, j)
            streams[todo[ok]] = s[ok]
            slots[todo[ok]] = j[ok]
            todo = todo[~ok]
            if todo.size == 0:
                break
        else:
            raise RuntimeError("replay memory holds no sampleable transition")
        rewards = self.rewards[streams, slots].astype(np.float64)
        terminated = self.terminated[streams, slots].copy()
        discounts = np.full(batch_size, float(gamma))
        last = slots.copy()
        alive = ~terminated
        pos = self._positions(streams, slots)
        for i in range(1, n_step):
            nxt = (slots + i) % self.slots
            # the next step of the same episode: written after `last` and reached by a step
            alive &= (pos + i < self.size[streams]) & self.has_transition[streams, nxt]
            if not alive.any():
                break
            rewards[alive] += discounts[alive] * self.rewards[streams[alive], nxt[alive]]
            discounts[alive] *= gamma
            last[alive] = nxt[alive]
            terminated[alive] = self.terminated[streams[alive], nxt[alive]]
            alive &= ~terminated
        obs, _ = self.stacks(streams, slots)
        _, next_obs = self.stacks(streams, last) if n_step > 1 else self.stacks(streams, slots)
        return Batch(
            obs=obs,
            actions=self.actions[streams, slots].astype(np.int64),
            rewards=rewards.astype(np.float32),
            next_obs=next_obs,
            terminated=terminated.astype(np.float32),
            streams=streams,
            slots=slots,
            expert_actions=self.expert_actions[streams, slots].astype(np.int64),
            discounts=discounts.astype(np.float32),
        )

    # ------------------------------------------------------------------ persistence
    @property
    def nbytes(self) -> int:
        """Bytes held by the arrays."""
        return int(sum(getattr(self, name).nbytes for name in self._ARRAYS))

    def state_dict(self) -> dict:
        """Small state (counters and the sampling generator); the arrays go through :meth:`save`."""
        return {
            "capacity": self.capacity,
            "frame_shape": list(self.frame_shape),
            "frame_stack": self.frame_stack,
            "num_streams": self.num_streams,
            "head": self.head.tolist(),
            "size": self.size.tolist(),
            "started": self._started.tolist(),
            "rng": self.rng.bit_generator.state,
        }

    def save(self, directory: str | Path) -> None:
        """Write the memory into ``directory`` (created): one ``.npy`` per array + ``meta.json``.

        Only slots in memory are meaningful; the whole arrays are written (uncompressed,
        so a full 100k memory takes 2.25 GB on disk)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        for name in self._ARRAYS:
            np.save(directory / f"{name}.npy", getattr(self, name), allow_pickle=False)
        (directory / "meta.json").write_text(json.dumps(self.state_dict()))

    def _unsaved_segments(self) -> np.ndarray:
        """``(n, 3)`` rows ``(stream, first slot, count)``: the slots written since the last
        :meth:`save_chunks`, as at most two contiguous runs per stream."""
        rows = []
        for s in range(self.num_streams):
            n = int(self._unsaved[s])
            if n == 0:
                continue
            first = (int(self.head[s]) - n) % self.slots
            if first + n <= self.slots:
                rows.append((s, first, n))
            else:
                rows += [(s, first, self.slots - first), (s, 0, first + n - self.slots)]
        return np.asarray(rows, dtype=np.int64).reshape(-1, 3)

    def _covered(self, segments: np.ndarray) -> np.ndarray:
        mask = np.zeros((self.num_streams, self.slots), dtype=np.bool_)
        for s, first, n in segments:
            mask[s, first : first + n] = True
        return mask

    def _needed_chunks(self, chunks: list[tuple[str, np.ndarray]]) -> list[tuple[str, np.ndarray]]:
        """The chunks, oldest first, that still hold a slot no newer chunk holds."""
        covered = np.zeros((self.num_streams, self.slots), dtype=np.bool_)
        keep = []
        for name, segments in reversed(chunks):
            mask = self._covered(segments)
            if (mask & ~covered).any():
                keep.append((name, segments))
                covered |= mask
        return keep[::-1]

    def save_chunks(self, directory: str | Path, chunk_dir: str | Path) -> dict[str, int]:
        """Write the slots written since the last call (or since the memory was made or
        loaded) as a new chunk ``chunk_<n>/`` in ``chunk_dir`` (``segments.npy`` and one
        ``<array>.<k>.npy`` per array and segment: plain ``.npy`` files written straight
        from the memory's contiguous slices, no copy, no checksum pass), and the manifest
        ``meta.json`` (counters, sampling generator, chunks oldest first, ``chunk_dir``
        relative to ``directory``) into ``directory``. Everything is fsynced; the chunk is
        written under a temporary name and renamed. Returns ``{"chunk_bytes",
        "chunk_slots", "chunks"}`` (size and slots of the new chunk, chunks named)."""
        directory, chunk_dir = Path(directory), Path(chunk_dir)
        directory.mkdir(parents=True, exist_ok=True)
        chunk_dir.mkdir(parents=True, exist_ok=True)
        segments = self._unsaved_segments()
        chunks = list(self._chunks)
        chunk_bytes = 0
        if len(segments):
            taken = [int(m.group(1)) for m in (CHUNK_NAME.match(p.name) for p in chunk_dir.iterdir()) if m]
            name = f"chunk_{max(taken, default=-1) + 1:06d}"
            arrays = {"segments": segments}
            for k, (s, first, n) in enumerate(segments):
                for field in self._ARRAYS:  # contiguous views: nothing is copied
                    arrays[f"{field}.{k}"] = getattr(self, field)[s, first : first + n]
            tmp = chunk_dir / f".{name}.tmp-{os.getpid()}"
            if tmp.exists():
                shutil.rmtree(tmp)
            tmp.mkdir()
            for key, array in arrays.items():
                with open(tmp / f"{key}.npy", "wb") as fh:
                    np.save(fh, array, allow_pickle=False)
                    fh.flush()
                    os.fsync(fh.fileno())
                chunk_bytes += (tmp / f"{key}.npy").stat().st_size
            fsync_path(tmp)
            os.replace(tmp, chunk_dir / name)
            fsync_path(chunk_dir)
            chunks.append((name, segments))
        chunks = self._needed_chunks(chunks)
        meta = {**self.state_dict(), "chunk_dir": os.path.relpath(chunk_dir, directory), "chunks": [n for n, _ in chunks]}
        with open(directory / "meta.json", "w") as fh:
            fh.write(json.dumps(meta))
            fh.flush()
            os.fsync(fh.fileno())
        self._chunks = chunks
        self._unsaved[:] = 0
        return {"chunk_bytes": int(chunk_bytes), "chunk_slots": int(segments[:, 2].sum()) if len(segments) else 0,
                "chunks": len(chunks)}

    @classmethod
    def load(cls, directory: str | Path) -> "ReplayMemory":
        """Inverse of :meth:`save` and of :meth:`save_chunks` (``directory`` holds the
        manifest ``meta.json``)."""
        directory = Path(directory)
        meta = json.loads((directory / "meta.json").read_text())
        if "chunks" in meta:
            return cls._load_chunks(directory, meta)
        mem = cls.__new__(cls)
        mem.capacity = int(meta["capacity"])
        mem.frame_shape = tuple(meta["frame_shape"])  # type: ignore[assignment]
        mem.frame_stack = int(meta["frame_stack"])
        mem.num_streams = int(meta["num_streams"])
        mem.slots = mem.capacity // mem.num_streams
        for name in cls._ARRAYS:
            path = directory / f"{name}.npy"
            if name == "expert_actions" and not path.exists():  # memories saved before expert labels
                mem.expert_actions = np.full(mem.actions.shape, -1, dtype=np.int16)
                continue
            setattr(mem, name, np.load(path, allow_pickle=False))
        mem._set_counters(meta)
        mem._init_chunks(unsaved=mem.slots)  # the next chunk holds the whole memory
        return mem

    def _set_counters(self, meta: dict) -> None:
        self.head = np.asarray(meta["head"], dtype=np.int64)
        self.size = np.asarray(meta["size"], dtype=np.int64)
        self._started = np.asarray(meta["started"], dtype=np.bool_)
        self.rng = np.random.Generator(np.random.PCG64())
        self.rng.bit_generator.state = meta["rng"]

    @classmethod
    def _load_chunks(cls, directory: Path, meta: dict) -> "ReplayMemory":
        mem = cls(int(meta["capacity"]), tuple(meta["frame_shape"]), int(meta["frame_stack"]), int(meta["num_streams"]))
        chunk_dir = directory / meta["chunk_dir"]
        for name in meta["chunks"]:
            path = chunk_dir / name
            if not path.exists():
                raise FileNotFoundError(f"{directory / 'meta.json'}: replay chunk {path} is missing")
            if path.suffix == ".npz":
                with np.load(path, allow_pickle=False) as archive:
                    segments = mem._apply_chunk(lambda key: archive[key], archive["segments"])
            else:
                segments = mem._apply_chunk(lambda key: np.load(path / f"{key}.npy", allow_pickle=False),
                                            np.load(path / "segments.npy", allow_pickle=False))
            mem._chunks.append((name, segments))
        mem._set_counters(meta)
        return mem

    def _apply_chunk(self, read: Callable[[str], np.ndarray], segments: np.ndarray) -> np.ndarray:
        for k, (s, first, n) in enumerate(segments):
            for field in self._ARRAYS:
                getattr(self, field)[s, first : first + n] = read(f"{field}.{k}")
        return segments


def referenced_chunks(manifests: Iterable[str | Path]) -> set[Path]:
    """The chunk files the manifests (``meta.json`` files of :meth:`ReplayMemory.save_chunks`)
    name, resolved."""
    names: set[Path] = set()
    for manifest in manifests:
        manifest = Path(manifest)
        try:
            meta = json.loads(manifest.read_text())
        except (OSError, ValueError):
            continue
        for name in meta.get("chunks", ()):
            names.add((manifest.parent / meta["chunk_dir"] / name).resolve())
    return names


def remove_unreferenced_chunks(chunk_dir: str | Path, manifests: Iterable[str | Path]) -> int:
    """Delete the chunk files (and stale temporary files) in ``chunk_dir`` that none of
    ``manifests`` names; returns how many were deleted."""
    chunk_dir = Path(chunk_dir)
    if not chunk_dir.is_dir():
        return 0
    keep = referenced_chunks(manifests)
    removed = 0
    for path in chunk_dir.iterdir():
        stale_tmp = path.name.startswith(".chunk_") and f".tmp-{os.getpid()}" not in path.name
        if (CHUNK_NAME.match(path.name) and path.resolve() not in keep) or stale_tmp:
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed += 1
    return removed
