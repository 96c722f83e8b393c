"""Replay memory: stacks, rewards, terminals across episode boundaries and wrap-around."""

from __future__ import annotations

import numpy as np
import pytest

from train.replay import ReplayMemory

K, H, W = 4, 3, 2


def frame(v: int) -> np.ndarray:
    return np.full((H, W), v, np.uint8)


class Stream:
    """Reference: keeps every transition explicitly (obs, a, r, next_obs, terminated)."""

    def __init__(self, mem: ReplayMemory, stream: int = 0, padding: str = "reset") -> None:
        self.mem, self.stream, self.padding = mem, stream, padding
        self.transitions: list[tuple] = []
        self.counter = 0

    def _first(self, v: int) -> np.ndarray:
        pad = frame(v) if self.padding == "reset" else frame(0)
        return np.stack([pad] * (K - 1) + [frame(v)])

    def episode(self, length: int, terminated_at_end: bool = True) -> None:
        self.counter += 1
        obs = self._first(self.counter)
        self.mem.start_episode(self.stream, obs)
        for t in range(length):
            self.counter += 1
            nxt = np.concatenate([obs[1:], frame(self.counter)[None]])
            a, r = self.counter % 10, float(self.counter) / 7
            term = terminated_at_end and t == length - 1
            self.mem.add(self.stream, a, r, term, nxt)
            self.transitions.append((obs, a, r, nxt, term, self.counter))
            obs = nxt


def newest_frames(batch_next: np.ndarray) -> np.ndarray:
    return batch_next[:, -1, 0, 0].astype(int)


@pytest.mark.parametrize("padding", ["reset", "zero"])
def test_stacks_rewards_terminals_across_episodes(padding: str) -> None:
    mem = ReplayMemory(capacity=200, frame_shape=(H, W), frame_stack=K, seed=0)
    ref = Stream(mem, padding=padding)
    for length in (1, 2, 5, 3, 9):
        ref.episode(length, terminated_at_end=length != 3)
    assert len(mem) == len(ref.transitions) == 20
    by_id = {t[5]: t for t in ref.transitions}
    batch = mem.sample(256)
    for i, fid in enumerate(newest_frames(batch.next_obs)):
        obs, a, r, nxt, term, _ = by_id[fid]
        np.testing.assert_array_equal(batch.obs[i], obs)
        np.testing.assert_array_equal(batch.next_obs[i], nxt)
        assert batch.actions[i] == a
        assert batch.rewards[i] == pytest.approx(r)
        assert batch.terminated[i] == float(term)
    # the first transition of an episode after a 1-step episode: repeated (or zero) padding
    first_of_third = ref.transitions[3]
    assert first_of_third[0][0, 0, 0] == (first_of_third[0][-1, 0, 0] if padding == "reset" else 0)
    assert set(newest_frames(batch.next_obs)) == set(by_id)  # every transition reachable


def test_episode_starts_are_not_transitions() -> None:
    mem = ReplayMemory(capacity=50, frame_shape=(H, W), frame_stack=K)
    ref = Stream(mem)
    ref.episode(2)
    ref.episode(2)
    # slots: [f1, f2, f3 | f4, f5, f6]; f1 and f4 begin episodes
    valid = mem.valid(np.zeros(6, int), np.arange(6))
    assert valid.tolist() == [False, True, True, False, True, True]


def test_wrap_around_overwrites_oldest_and_invalidates_broken_stacks() -> None:
    mem = ReplayMemory(capacity=10, frame_shape=(H, W), frame_stack=K, seed=1)
    ref = Stream(mem)
    ref.episode(30, terminated_at_end=False)  # 31 frames into 10 slots
    assert mem.size[0] == 10 and mem.head[0] == 31 % 10
    # slots hold frames 22..31; transitions whose stacks reach back K frames: next frames 26..31
    batch = mem.sample(200)
    assert sorted(set(newest_frames(batch.next_obs))) == list(range(26, 32))
    by_id = {t[5]: t for t in ref.transitions}
    for i, fid in enumerate(newest_frames(batch.next_obs)):
        np.testing.assert_array_equal(batch.obs[i], by_id[fid][0])
        np.testing.assert_array_equal(batch.next_obs[i], by_id[fid][3])
    assert len(mem) == 6


def test_wrap_around_with_short_episodes_keeps_early_transitions() -> None:
    mem = ReplayMemory(capacity=12, frame_shape=(H, W), frame_stack=K, seed=2)
    ref = Stream(mem)
    for _ in range(6):
        ref.episode(2)  # 3 frames per episode, 18 frames into 12 slots
    by_id = {t[5]: t for t in ref.transitions}
    batch = mem.sample(300)
    ids = set(newest_frames(batch.next_obs))
    # the last 4 episodes are fully in memory: frames 7..18, transitions to 8,9, 11,12, 14,15, 17,18
    assert ids == {8, 9, 11, 12, 14, 15, 17, 18}
    for i, fid in enumerate(newest_frames(batch.next_obs)):
        np.testing.assert_array_equal(batch.obs[i], by_id[fid][0])
        assert batch.terminated[i] == float(by_id[fid][4])


def test_streams_are_independent_and_keep_last() -> None:
    mem = ReplayMemory(capacity=40, frame_shape=(H, W), frame_stack=K, num_streams=2, seed=3)
    a, b = Stream(mem, 0), Stream(mem, 1)
    b.counter = 100
    a.episode(5)
    b.episode(7)
    batch = mem.sample(400)
    ids = set(newest_frames(batch.next_obs))
    assert ids == {t[5] for t in a.transitions} | {t[5] for t in b.transitions}
    assert all((s == 0) == (f < 100) for s, f in zip(batch.streams, newest_frames(batch.next_obs)))
    mem.keep_last(8)  # 4 slots per stream
    assert len(mem) == 0 + 0  # a stack needs K + 1 slots in memory: none left
    mem2 = ReplayMemory(capacity=40, frame_shape=(H, W), frame_stack=K, seed=3)
    c = Stream(mem2)
    c.episode(12)
    mem2.keep_last(7)
    assert sorted(set(newest_frames(mem2.sample(200).next_obs))) == [11, 12, 13]


def test_save_load_roundtrip(tmp_path) -> None:
    mem = ReplayMemory(capacity=30, frame_shape=(H, W), frame_stack=K, seed=4)
    Stream(mem).episode(40)
    mem.sample(5)
    mem.save(tmp_path / "r")
    other = ReplayMemory.load(tmp_path / "r")
    b1, b2 = mem.sample(16), other.sample(16)
    np.testing.assert_array_equal(b1.obs, b2.obs)
    np.testing.assert_array_equal(b1.slots, b2.slots)


def test_paper_capacity_fits_memory_budget() -> None:
    mem = ReplayMemory(capacity=100_000, frame_shape=(150, 150), frame_stack=4)
    assert mem.frames.nbytes == 2_250_000_000
    assert mem.nbytes < 2.5e9


def _snapshot(mem: ReplayMemory) -> dict:
    state = {name: getattr(mem, name).copy() for name in ReplayMemory._ARRAYS}
    state.update(head=mem.head.copy(), size=mem.size.copy(), started=mem._started.copy(), rng=mem.rng.bit_generator.state)
    return state


def _assert_same(mem: ReplayMemory, snap: dict) -> None:
    for name in ReplayMemory._ARRAYS:
        np.testing.assert_array_equal(getattr(mem, name), snap[name], err_msg=name)
    np.testing.assert_array_equal(mem.head, snap["head"])
    np.testing.assert_array_equal(mem.size, snap["size"])
    np.testing.assert_array_equal(mem._started, snap["started"])
    assert mem.rng.bit_generator.state == snap["rng"]


def _fill(mem: ReplayMemory, rng: np.random.Generator, steps: int) -> None:
    """``steps`` transitions on every stream, random frames, episodes of 1..9 steps."""
    for s in range(mem.num_streams):
        left = steps
        while left > 0:
            mem.start_episode(s, np.repeat(rng.integers(0, 256, (1, H, W), dtype=np.uint8), K, axis=0))
            n = min(left, int(rng.integers(1, 10)))
            obs = np.zeros((K, H, W), np.uint8)
            for t in range(n):
                obs = np.concatenate([obs[1:], rng.integers(0, 256, (1, H, W), dtype=np.uint8)])
                mem.add(s, int(rng.integers(10)), float(rng.normal()), t == n - 1, obs, int(rng.integers(-1, 10)))
            left -= n


def test_chunked_saves_write_only_new_slots_and_restore_exactly(tmp_path) -> None:
    """Each save_chunks writes the slots written since the previous one (wrap-around
    included); every manifest rebuilds the memory as it was then, bit for bit, samples
    included; chunks that newer ones supersede are dropped and deleted; a memory saved
    whole loads and its next chunk is the whole memory."""
    from train.replay import remove_unreferenced_chunks

    rng = np.random.default_rng(0)
    mem = ReplayMemory(capacity=2 * 50, frame_shape=(H, W), frame_stack=K, num_streams=2, seed=3)
    chunks = tmp_path / "chunks"
    snaps, infos = [], []
    # 30 transitions (+ episode starts) per stream, then 0 (nothing new), 25, 40 (wraps)
    for i, steps in enumerate([30, 0, 25, 40, 60]):
        _fill(mem, rng, steps)
        written = mem._unsaved.copy()
        mem.sample(4)  # moves the sampling generator, saved with the manifest
        infos.append(mem.save_chunks(tmp_path / f"ck{i}", chunks))
        snaps.append(_snapshot(mem))
        assert infos[-1]["chunk_slots"] == int(written.sum())
    assert infos[1] == {"chunk_bytes": 0, "chunk_slots": 0, "chunks": 1}  # no new slot, no chunk file
    slots_written = [i["chunk_slots"] for i in infos]
    assert slots_written[0] > 2 * 30 and slots_written[2] > 2 * 25 and slots_written[3] > 2 * 40
    assert slots_written[4] == 2 * 50  # > 50 writes per stream: the whole ring, once
    assert infos[2]["chunk_bytes"] < infos[4]["chunk_bytes"]
    for i, snap in enumerate(snaps):
        back = ReplayMemory.load(tmp_path / f"ck{i}")
        _assert_same(back, snap)
    # the newest checkpoint needs only the last chunk (it rewrote every slot)
    assert infos[4]["chunks"] == 1
    assert len(list(chunks.iterdir())) == 4
    assert remove_unreferenced_chunks(chunks, [tmp_path / "ck4" / "meta.json"]) == 3
    _assert_same(ReplayMemory.load(tmp_path / "ck4"), snaps[4])
    with pytest.raises(FileNotFoundError, match="chunk"):
        ReplayMemory.load(tmp_path / "ck3")
    # samples after a load continue as they would have
    b1 = ReplayMemory.load(tmp_path / "ck4").sample(16)
    b2 = mem.sample(16)
    np.testing.assert_array_equal(b1.obs, b2.obs)
    np.testing.assert_array_equal(b1.rewards, b2.rewards)
    # the whole-array layout still loads; its next chunk is the whole memory
    mem.save(tmp_path / "whole")
    old = ReplayMemory.load(tmp_path / "whole")
    _assert_same(old, _snapshot(mem))
    info = old.save_chunks(tmp_path / "ck5", chunks)
    assert info["chunk_slots"] == 2 * 50 and info["chunks"] == 1
    _assert_same(ReplayMemory.load(tmp_path / "ck5"), _snapshot(mem))
    # a chunk of the first chunked runs (one .npz file) loads too
    import json

    meta = json.loads((tmp_path / "ck5" / "meta.json").read_text())
    (only,) = meta["chunks"]
    np.savez(chunks / "chunk_000099.npz", **{f.name[: -len(".npy")]: np.load(f) for f in (chunks / only).iterdir()})
    meta["chunks"] = ["chunk_000099.npz"]
    (tmp_path / "ck5" / "meta.json").write_text(json.dumps(meta))
    _assert_same(ReplayMemory.load(tmp_path / "ck5"), _snapshot(mem))
