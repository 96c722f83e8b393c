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
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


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

    @classmethod
    def load(cls, directory: str | Path) -> "ReplayMemory":
        """Inverse of :meth:`save`."""
        directory = Path(directory)
        meta = json.loads((directory / "meta.json").read_text())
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
        mem.head = np.asarray(meta["head"], dtype=np.int64)
        mem.size = np.asarray(meta["size"], dtype=np.int64)
        mem._started = np.asarray(meta["started"], dtype=np.bool_)
        mem.rng = np.random.Generator(np.random.PCG64())
        mem.rng.bit_generator.state = meta["rng"]
        return mem
