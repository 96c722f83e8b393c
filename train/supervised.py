"""What the images allow: the supervised bound of an image-only agent, and DAgger.

    python -m train.supervised --setting intra --out runs/supervised-intra

A SonoNet-16 is trained by plain supervised learning (cross-entropy) to predict the
expert's action from the 4-frame state, on many states of the setting's *training*
volumes, and tested on states of its *test* volumes. Its accuracy bounds what an agent
that sees only images can do, and its mistakes say which cue is missing:

* ``accuracy``: the predicted action is the expert's (the argmax of the one-step
  ``delta d + delta theta``, :meth:`sono_mj.task.NavigationTask.action_scores`);
* ``near_optimal``: the predicted action scores within ``0.25`` of the expert's (several
  actions are often almost as good: a move along x' and one along y' at 45 deg);
* ``improving``: the predicted action reduces the pose error (score > 0);
* ``opposite``: the predicted action is the expert's reversed (``+y'`` for ``-y'``): the
  network knows the axis but not the direction, e.g. which way along the spine L3 lies;
* the same figures per bin of the distance to the goal along the spine (``|dy|``).

Three sets of states are scored: ``train_seen`` (the newest training states, which the
network was trained on: how well it fits), ``train_heldout`` (fresh states of the same
training volumes, never trained on: how well it generalises to new states of known scans)
and ``test`` (states of the test volumes: new scans). ``train_heldout`` against ``test``
separates memorised states from memorised scans.

States come from episodes that mix the expert with random actions (``--expert-prob``),
so they cover the poses a learning agent visits. ``--dagger-rounds K`` then runs DAgger
(Ross et al., 2011): each round the current network drives (with ``--dagger-epsilon``
random actions), the expert labels the states it visits, they join the data set and the
network is trained again. Finally the network's greedy policy is run closed-loop with
:func:`eval.evaluate.evaluate`'s protocol on the test split and on the training volumes.
``--robot iiwa`` images every state (training, held-out, test and closed loop) at the
pose the arm reaches, with the tissue compressed under the probe, as a DQN trained with
the arm sees it.

States are stored one frame each (:class:`FrameStacks`: a 16-frame state takes 1/16 of
its stacked size). The run directory ``--out`` holds:

* ``supervised.json``: the report, rewritten after every round and at the end;
* ``checkpoint.pt`` and ``checkpoint-states-round<r>.npz``: the checkpoint of the last
  finished round ``r`` (network, round, RNG states, report so far, the arguments; the
  training, test and held-out states), written atomically after every round, older
  rounds' states files deleted; it is kept when the run ends (the states can be
  re-scored);
* ``q_network.pt``: the final network (:func:`train.checkpoint.load_trained_network`).

``--volumes FILE...`` trains on one's own volumes instead of the built-in cohort: there
is no test split then, so no test states and the closed loop runs on those volumes.
``--no-closed-loop`` ends with the network: ``train.dqn --imitation`` runs this command
to start its Q-network and evaluates the result itself.

A killed run loses at most the round it was in: ``--resume`` with the same arguments
(and ``--out``) continues after the checkpointed round and ends with the network and
report of an uninterrupted run (collection and training seeds are per round; the
report's ``seconds`` count the run's own time, its ``resumed_after_rounds`` list the
resumes). It is refused, naming the flags, when a result-changing argument differs (all
but ``--out``, ``--threads``, ``--no-progress``), and when ``--out`` has no checkpoint.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F

import sono_mj  # noqa: F401  (registers SonoMJ/ProbeNav-v0)
from sono_mj.backends import use_headless_gl
from sono_mj.task import NUM_ACTIONS, heading_deg, turn_round
from train.aux import POSE_TARGET_SIZE, aux_pose_loss, goal_in_probe
from train.sononet import SonoNet16

#: Bins of the distance to the goal along the spine (mm) for the per-bin figures.
DY_BINS_MM = (0.0, 10.0, 25.0, 50.0, 1e9)
NEAR_OPTIMAL = 0.25

Behaviour = Callable[[np.ndarray], int]


class FrameStacks:
    """States of ``frame_stack`` (K) stacked frames, stored as one frame per state.

    Consecutive states of an episode share K - 1 frames (the environment's frame deque,
    :class:`sono_mj.env.ProbeNavEnv`, holds the reset frame K times after a reset and
    appends one frame per step), so only the newest frame of each state is kept:

    * ``frames`` ``(M, h, w)`` uint8: ``frames[m]`` is the newest frame of state ``m``;
    * ``episode_start`` ``(M,)`` int64: the index (into ``frames``) of the first state of
      state ``m``'s episode;

    and state ``m`` is ``frames[clip(m - K + 1 + arange(K), episode_start[m], m)]``, oldest
    frame first: the reset frame repeated at the start of an episode, as the environment
    gives it. A 16-frame state of 65 x 64 bytes takes 66 kB in full and 4.2 kB here.

    The object is array-like, shape ``(N, K, h, w)``, uint8: it presents the states
    ``first .. M - 1`` as ``0 .. N - 1`` (``first`` > 0 for a lazy tail, :meth:`window`),
    indexing with an int, a slice or an integer (or boolean) index array returns the
    stacks as a new ``ndarray``, and ``np.asarray`` materialises all of them.
    """

    def __init__(self, frames: np.ndarray, episode_start: np.ndarray, frame_stack: int, first: int = 0) -> None:
        if frames.ndim != 3:
            raise ValueError(f"frames must be (M, h, w), got shape {frames.shape}")
        if episode_start.shape != (len(frames),):
            raise ValueError(f"episode_start must be ({len(frames)},), got shape {episode_start.shape}")
        if frame_stack < 1 or not 0 <= first <= len(frames):
            raise ValueError(f"frame_stack {frame_stack} and first {first} must be >= 1 and in 0..{len(frames)}")
        self.frames, self.episode_start, self.frame_stack, self.first = frames, episode_start, int(frame_stack), int(first)
        self._offsets = np.arange(1 - self.frame_stack, 1, dtype=np.int64)  # -K+1 .. 0

    def __len__(self) -> int:
        return len(self.frames) - self.first

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (len(self), self.frame_stack, *self.frames.shape[1:])

    @property
    def dtype(self) -> np.dtype:
        return self.frames.dtype

    @property
    def ndim(self) -> int:
        return 4

    @property
    def nbytes(self) -> int:
        """Bytes held by the store this object reads (``frames`` and ``episode_start``)."""
        return int(self.frames.nbytes + self.episode_start.nbytes)

    def positions(self, states: np.ndarray) -> np.ndarray:
        """``(B, K)`` indices into ``frames`` of the stacks of the (absolute) ``states``."""
        states = np.asarray(states, dtype=np.int64)
        return np.maximum(states[:, None] + self._offsets, self.episode_start[states][:, None])

    def __getitem__(self, key: Any) -> np.ndarray:
        if isinstance(key, tuple):
            head, rest = key[0], key[1:]
            stacks = self[head]
            return stacks[rest] if isinstance(head, (int, np.integer)) else stacks[(slice(None),) + rest]
        n = len(self)
        if isinstance(key, (int, np.integer)):
            i = int(key) + n if key < 0 else int(key)
            if not 0 <= i < n:
                raise IndexError(f"state {int(key)} out of range for {n} states")
            return self.frames[self.positions(np.array([self.first + i]))[0]]
        if isinstance(key, slice):
            index = np.arange(*key.indices(n), dtype=np.int64)
        else:
            index = np.asarray(key)
            if index.dtype == bool:
                if index.shape != (n,):
                    raise IndexError(f"boolean index of shape {index.shape} for {n} states")
                index = np.flatnonzero(index)
            elif not np.issubdtype(index.dtype, np.integer) or index.ndim != 1:
                raise IndexError(f"index states with an int, a slice or a 1-d integer array, got {key!r}")
            index = np.where(index < 0, index + n, index).astype(np.int64)
            if index.size and (index.min() < 0 or index.max() >= n):
                raise IndexError(f"state index out of range for {n} states")
        return self.frames[self.positions(index + self.first)]

    def window(self, start: int | None, stop: int | None = None) -> FrameStacks:
        """States ``start:stop`` (slice rules, negative counts from the end) as a
        :class:`FrameStacks` over the same store: nothing is copied (``data["obs"][-n:]``
        would materialise ``n`` full stacks)."""
        lo, hi, _ = slice(start, stop).indices(len(self))
        hi = max(lo, hi)
        return FrameStacks(self.frames[:self.first + hi], self.episode_start[:self.first + hi], self.frame_stack, self.first + lo)

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        if copy is False:
            raise ValueError("FrameStacks builds the stacks from its frames: a copy cannot be avoided")
        stacks = self[:]
        return stacks if dtype is None else stacks.astype(dtype, copy=False)

    def __repr__(self) -> str:
        return f"FrameStacks(shape={self.shape}, nbytes={self.nbytes})"


#: The per-state arrays of a state set beside its observations.
STATE_ARRAYS = ("scores", "expert", "offset_mm", "heading_deg", "goal_in_probe")


def state_arrays(data: dict[str, Any]) -> dict[str, np.ndarray]:
    """The plain arrays of a state set (:func:`collect_states`' dict): ``frames`` and
    ``episode_start`` of its :class:`FrameStacks` and the per-state :data:`STATE_ARRAYS`
    (views, no copy; the inverse is :func:`states_from_arrays`)."""
    obs = data["obs"]
    if not isinstance(obs, FrameStacks) or obs.first != 0:
        raise ValueError("a state set's obs must be a whole FrameStacks (not a window of one)")
    return {"frames": obs.frames, "episode_start": obs.episode_start, **{k: data[k] for k in STATE_ARRAYS}}


def states_from_arrays(arrays: dict[str, np.ndarray], frame_stack: int) -> dict[str, Any]:
    """The state set of :func:`state_arrays`' arrays (views, no copy)."""
    return {"obs": FrameStacks(arrays["frames"], arrays["episode_start"], frame_stack), **{k: arrays[k] for k in STATE_ARRAYS}}


def collect_states(env: gym.Env, num_states: int, behaviour: Behaviour | None, expert_prob: float, seed: int,
                   progress: bool = True, desc: str = "states") -> dict[str, Any]:
    """``num_states`` states of ``env`` with the expert's scores of every action.

    Each step takes the expert's action with probability ``expert_prob``, otherwise
    ``behaviour(obs)`` (``None``: a uniform random action). Episode ``e`` is reset with
    the seed ``SeedSequence([3, seed, e])``. Returns ``obs`` (a :class:`FrameStacks`: each
    frame stored once) and the per-state :data:`STATE_ARRAYS`; every observation of the
    environment is checked to be the stack that ``obs`` rebuilds.
    """
    from tqdm.auto import tqdm

    base = env.unwrapped
    rng = np.random.default_rng(np.random.SeedSequence([4, seed]))
    h, w = base.observation_space.shape[1:]
    frames = np.empty((num_states, h, w), dtype=np.uint8)
    episode_start = np.empty(num_states, dtype=np.int64)
    stacks = FrameStacks(frames, episode_start, base.frame_stack)
    scores = np.empty((num_states, NUM_ACTIONS), dtype=np.float32)
    offsets = np.empty((num_states, 3), dtype=np.float32)
    headings = np.empty(num_states, dtype=np.float32)
    targets = np.empty((num_states, POSE_TARGET_SIZE), dtype=np.float32)
    episode, start = 0, 0
    obs, info = env.reset(seed=int(np.random.SeedSequence([3, seed, episode]).generate_state(1)[0]))
    for n in tqdm(range(num_states), desc=desc, unit="state", disable=not progress, file=sys.stderr):
        frames[n], episode_start[n] = obs[-1], start
        if not np.array_equal(frames[stacks.positions(np.array([n]))[0]], obs):
            raise RuntimeError(f"state {n}: the observation is not the previous one shifted by one frame "
                               "(FrameStacks needs an environment that appends one frame per step)")
        scores[n] = base.expert_scores()
        probe_pose, goal_pose = np.asarray(info["probe_pose"]), np.asarray(info["goal_pose"])
        offsets[n] = (probe_pose[:3, 3] - goal_pose[:3, 3]) * 1e3
        headings[n] = heading_deg(probe_pose[:3, :3], goal_pose[:3, :3])
        targets[n] = goal_in_probe(probe_pose, goal_pose)
        if rng.random() < expert_prob:
            action = int(np.argmax(scores[n]))
        elif behaviour is None:
            action = int(rng.integers(NUM_ACTIONS))
        else:
            action = int(behaviour(obs))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            episode, start = episode + 1, n + 1
            obs, info = env.reset(seed=int(np.random.SeedSequence([3, seed, episode]).generate_state(1)[0]))
    return {"obs": stacks, "scores": scores, "expert": scores.argmax(axis=1), "offset_mm": offsets, "heading_deg": headings,
            "goal_in_probe": targets}


def turn_round_labels(data: dict[str, Any], threshold_deg: float) -> np.ndarray:
    """The expert's actions of ``data`` with one sense for the far turns
    (:func:`sono_mj.task.turn_round` on the stored headings): ``+rz`` wherever the probe is
    turned more than ``threshold_deg`` from the goal's heading and the expert turns. 150 deg
    covers the turned-round views only; 90 deg the transverse ones as well (docs/training.md,
    "One sense for the far turns": 44 % -> 74 % of the intra-patient test cases), 45 deg more
    of them ("45 deg labels")."""
    return turn_round(data["expert"], data["heading_deg"], threshold_deg)


class StateSet:
    """The training states of all DAgger rounds in arrays allocated once for ``capacity``
    states (:func:`state_arrays`: ``frames``, ``episode_start`` and the per-state arrays):
    growing them by concatenation would hold the old and the new copy at once. An
    appended set's ``episode_start`` indices are offset by the states already held."""

    def __init__(self, first: dict[str, Any], capacity: int) -> None:
        if capacity < len(first["expert"]):
            raise ValueError(f"capacity {capacity} < the {len(first['expert'])} states given")
        self.frame_stack = first["obs"].frame_stack
        self.arrays = {k: np.empty((capacity,) + v.shape[1:], dtype=v.dtype) for k, v in state_arrays(first).items()}
        self.size = 0
        self.append(first)

    def append(self, extra: dict[str, Any]) -> None:
        arrays = state_arrays(extra)
        if extra["obs"].frame_stack != self.frame_stack:
            raise ValueError(f"states of {extra['obs'].frame_stack} frames appended to states of {self.frame_stack}")
        n = len(arrays["expert"])
        if self.size + n > len(self.arrays["expert"]):
            raise ValueError(f"{self.size} + {n} states exceed the capacity {len(self.arrays['expert'])}")
        for k, v in arrays.items():
            self.arrays[k][self.size:self.size + n] = v + self.size if k == "episode_start" else v
        self.size += n

    def view(self) -> dict[str, Any]:
        """The states collected so far (views, no copy)."""
        return states_from_arrays({k: v[:self.size] for k, v in self.arrays.items()}, self.frame_stack)


def last_states(data: dict[str, Any], n: int) -> dict[str, Any]:
    """The newest ``n`` states of ``data`` (views; the observations a lazy
    :meth:`FrameStacks.window`)."""
    return {k: v.window(-n) if isinstance(v, FrameStacks) else v[-n:] for k, v in data.items()}


def predict(net: torch.nn.Module, obs: np.ndarray | FrameStacks, batch: int = 256) -> np.ndarray:
    """Greedy actions of ``net`` (eval mode) for states ``(N, K, h, w)`` (an array or a
    :class:`FrameStacks`, read ``batch`` states at a time)."""
    net.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, len(obs), batch):
            out.append(net(torch.from_numpy(obs[i:i + batch])).argmax(1).numpy())
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


def action_metrics(pred: np.ndarray, data: dict[str, Any]) -> dict[str, Any]:
    """The figures of the module docstring for predictions ``pred`` on ``data``."""
    scores, expert = data["scores"], data["expert"]
    chosen = scores[np.arange(len(pred)), pred]
    best = scores.max(axis=1)

    def figures(mask: np.ndarray) -> dict[str, float]:
        if not mask.any():
            return {"states": 0}
        return {
            "states": int(mask.sum()),
            "accuracy": float(np.mean(pred[mask] == expert[mask])),
            "near_optimal": float(np.mean(chosen[mask] >= best[mask] - NEAR_OPTIMAL)),
            "improving": float(np.mean(chosen[mask] > 0)),
            "opposite": float(np.mean(pred[mask] == (expert[mask] ^ 1))),
        }

    everything = figures(np.ones(len(pred), dtype=bool))
    dy = np.abs(data["offset_mm"][:, 1])
    everything["by_dy_mm"] = {
        f"{lo:g}-{hi:g}" if hi < 1e8 else f">{lo:g}": figures((dy >= lo) & (dy < hi)) for lo, hi in zip(DY_BINS_MM[:-1], DY_BINS_MM[1:])
    }
    heading = np.abs(data["heading_deg"])
    bins = {"aligned <45": heading < 45, "transverse 45-135": (heading >= 45) & (heading <= 135), "reversed >135": heading > 135}
    far = dy >= DY_BINS_MM[-2]
    everything["by_heading"] = {name: figures(mask) for name, mask in bins.items()}
    everything["far_by_heading"] = {name: figures(far & mask) for name, mask in bins.items()}
    translation = expert < 4
    everything["expert_translation"] = figures(translation)
    everything["expert_rotation"] = figures(~translation)
    return everything


def train_classifier(net: torch.nn.Module, data: dict[str, Any], epochs: int, lr: float, batch_size: int,
                     seed: int, progress: bool = True, augment: bool = False, code_rows: int = 0,
                     labels: np.ndarray | None = None, aux_weight: float = 0.0, code_dropout: float = 0.0,
                     compression_mm: float = 0.0) -> list[float]:
    """Cross-entropy on ``labels`` (default: the expert's actions; ``augment`` and
    ``compression_mm``: :func:`train.augment.training_augmentation` on every batch, the
    tissue pressed by up to ``compression_mm``, alone or with the rest; ``code_dropout``: the action codes
    of that fraction of the states dropped, :func:`train.augment.drop_action_codes`), plus
    ``aux_weight`` times the auxiliary pose loss (:mod:`train.aux`; the network needs
    ``aux_outputs``); returns the mean loss of each epoch."""
    from tqdm.auto import tqdm

    from train.augment import drop_action_codes, training_augmentation

    augmentation = training_augmentation(augment, compression_mm, code_rows)
    rng = np.random.default_rng(np.random.SeedSequence([5, seed]))
    optimizer = torch.optim.Adam(net.parameters(), lr=lr)
    n = len(data["expert"])
    steps = max(1, n // batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=lr, total_steps=epochs * steps)
    labels = torch.from_numpy((data["expert"] if labels is None else labels).astype(np.int64))
    aux_targets = torch.from_numpy(data["goal_in_probe"]) if aux_weight > 0 else None
    losses = []
    for epoch in range(epochs):
        net.train()
        order = rng.permutation(n)
        total = 0.0
        bar = tqdm(range(steps), desc=f"epoch {epoch + 1}/{epochs}", unit="batch", disable=not progress, file=sys.stderr)
        for b in bar:
            idx = np.sort(order[b * batch_size:(b + 1) * batch_size])
            states = torch.from_numpy(data["obs"][idx])
            if augmentation is not None:
                states = augmentation(states, rng)
            if code_dropout > 0:
                states = drop_action_codes(states, rng, code_dropout)
            states = states.contiguous(memory_format=torch.channels_last)
            if aux_targets is None:
                loss = F.cross_entropy(net(states), labels[idx])
            else:
                logits, aux = net.forward_aux(states)
                loss = F.cross_entropy(logits, labels[idx]) + aux_weight * aux_pose_loss(aux, aux_targets[idx])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            total += float(loss.detach())
            if b % 50 == 0:
                bar.set_postfix(loss=f"{total / (b + 1):.3f}")
        losses.append(total / steps)
    return losses


def greedy_behaviour(net: torch.nn.Module, epsilon: float, seed: int) -> Behaviour:
    """The network's greedy action, a uniform random one with probability ``epsilon``."""
    from train.dqn import GreedyQPolicy

    rng = np.random.default_rng(np.random.SeedSequence([6, seed]))
    greedy = GreedyQPolicy(net, torch.device("cpu"))
    return lambda obs: int(rng.integers(NUM_ACTIONS)) if rng.random() < epsilon else int(greedy(obs[None])[0])


def closed_loop(net: torch.nn.Module, setting: str, split: str, voxel_mm: float, image_shape: tuple[int, int],
                max_volumes: int | None, progress: bool, action_code: bool = False, frame_stack: int = 4,
                robot: str = "none", volumes: Sequence[str] | None = None) -> dict[str, Any]:
    """The greedy policy of ``net`` under :func:`eval.evaluate.evaluate`'s protocol, the
    probe moved by ``robot`` (the backend it was trained with), on the setting's ``split``
    or on ``volumes``."""
    from eval.evaluate import evaluate
    from eval.policy import QNetworkPolicy
    from train.dqn import row_figures

    env_kwargs: dict[str, Any] = {"image_shape": tuple(image_shape), "frame_stack": int(frame_stack)}
    if action_code:
        env_kwargs["action_code"] = True
    policy = QNetworkPolicy(net, label="supervised", env_kwargs=env_kwargs, threads=None)
    result = evaluate([(policy, "checkpoint", "supervised")], setting=setting, split=split, voxel_mm=voxel_mm,
                      max_volumes=max_volumes, progress=progress, robot=robot, volumes=volumes)
    return {"split": split, "robot": robot, **row_figures(result.rows[0].summary)}


def make_env(args: argparse.Namespace, split: str, **extra: Any) -> gym.Env:
    """The run's environment on ``split``: every state is imaged at the pose that
    ``args.robot`` reaches (with the iiwa the probe presses and the tissue is compressed,
    so an imitator trained with ``none`` meets images it never saw)."""
    source = {"volumes": list(args.volumes)} if args.volumes else {"setting": args.setting, "split": split}
    return gym.make("SonoMJ/ProbeNav-v0", **source, voxel_mm=args.voxel_mm,
                    image_shape=tuple(args.image_shape), frame_stack=args.frame_stack, mode="train", robot=args.robot,
                    **({"action_code": True} if args.action_code else {}), **extra)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m train.supervised", description=__doc__.split("\n\n")[0])
    parser.add_argument("--setting", default="intra", choices=("intra", "inter"))
    parser.add_argument("--robot", default="none", choices=("none", "iiwa", "iiwa-kinematic"),
                        help="pose backend of every collected state and of the closed-loop evaluation")
    parser.add_argument("--voxel-mm", type=float, default=1.0)
    parser.add_argument("--image-shape", type=int, nargs=2, default=(64, 64))
    parser.add_argument("--width", type=float, default=0.5, help="SonoNet-16 channel multiplier")
    parser.add_argument("--states", type=int, default=40_000, help="training states (expert/random mixture)")
    parser.add_argument("--test-states", type=int, default=8_000, help="states of the test volumes")
    parser.add_argument("--heldout-states", type=int, default=3_000, help="fresh states of the training volumes, never trained on")
    parser.add_argument("--expert-prob", type=float, default=0.5, help="probability of the expert's action while collecting")
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--augment", action="store_true", help="augment the training batches (train/augment.py)")
    parser.add_argument("--augment-compression-mm", type=float, default=0.0, metavar="MM",
                        help="press the tissue of each state by an indentation ~ U(0, MM) mm as the arm's 5 N press does "
                        "(3.3 mm; train.augment.compress_rows; 0: off); without --augment the press is the only change")
    parser.add_argument("--action-code", action="store_true", help="frames carry the move that produced them (sono_mj.env.coded_frame)")
    parser.add_argument("--frame-stack", type=int, default=4, help="frames stacked in a state (the paper: 4; more is a longer memory)")
    parser.add_argument("--code-dropout", type=float, default=0.0, metavar="P",
                        help="drop the action codes of this fraction of the training states (train.augment.drop_action_codes)")
    parser.add_argument("--coord-conv", action="store_true", help="two input channels with each pixel's row and column (train/sononet.py)")
    parser.add_argument("--turn-round-deg", type=float, default=0.0,
                        help="label +rz where the probe is turned more than this from the goal's heading and the expert turns "
                        "(0: off; 45 is the best measured, docs/training.md)")
    parser.add_argument("--aux-pose", type=float, default=0.0, metavar="W",
                        help="weight of the auxiliary goal-in-probe-frame regression (train/aux.py; 0: off)")
    parser.add_argument("--volumes", nargs="+", default=None, metavar="FILE",
                        help="train on these volume files instead of the built-in cohort's training split (no test split then: "
                             "no test states, the closed loop on these volumes only)")
    parser.add_argument("--extra-patients", type=int, default=0, help="fresh generated patients beside the training volumes")
    parser.add_argument("--extra-scans", type=int, default=0, help="further scans of each training subject (never a test volume)")
    parser.add_argument("--dagger-rounds", type=int, default=0)
    parser.add_argument("--dagger-states", type=int, default=20_000, help="states added per DAgger round")
    parser.add_argument("--dagger-epsilon", type=float, default=0.1)
    parser.add_argument("--dagger-epochs", type=int, default=3)
    parser.add_argument("--eval-max-volumes", type=int, default=None, help="closed-loop evaluation on the first N volumes only")
    parser.add_argument("--closed-loop", action=argparse.BooleanOptionalAction, default=True,
                        help="end with the greedy policy closed-loop under eval.evaluate's protocol (--no-closed-loop: the "
                             "network only, e.g. as the start of train.dqn --imitation, which evaluates its own)")
    parser.add_argument("--init", default=None, help="start from this network (a q_network.pt written by this command)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--out", default="runs/supervised")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out after its last checkpointed round (the same arguments; --threads may differ)")
    return parser


#: The round checkpoint in ``--out``: the network, round, RNG states, report so far, the
#: result-changing arguments, and the name of the states file it was written with.
CHECKPOINT = "checkpoint.pt"
#: The states of a round checkpoint (``np.savez``): ``train.*`` (the :class:`StateSet`),
#: ``test.*`` and ``heldout.*``, each :func:`state_arrays`.
STATES_FILE = "checkpoint-states-round{round}.npz"
#: Arguments that leave a run's results alone: a resumed run may give other values.
#: (Bit-identity also needs the same machine and torch thread count.)
RESUME_FREE = ("resume", "out", "no_progress", "threads", "closed_loop")
STATE_PARTS = ("train", "test", "heldout")


def result_arguments(args: argparse.Namespace) -> dict[str, Any]:
    """The arguments of ``args`` that change the results (all but :data:`RESUME_FREE`),
    JSON-normalised (``--image-shape`` parsed as a list and its default tuple compare equal)."""
    return {k: json.loads(json.dumps(v)) for k, v in sorted(vars(args).items()) if k not in RESUME_FREE}


def save_round(out: Path, round_: int, args: argparse.Namespace, net: SonoNet16, states: StateSet,
               test: dict[str, Any] | None, heldout: dict[str, Any], report: dict[str, Any]) -> None:
    """Checkpoint the run after round ``round_`` in ``out``: first the states file
    (:data:`STATES_FILE`, written under a temporary name, fsynced and renamed into place),
    then :data:`CHECKPOINT` naming it (:func:`train.checkpoint.atomic_torch_save`), then
    the states files of older rounds are deleted. A kill at any moment leaves the
    checkpoint naming a complete states file."""
    from train.checkpoint import atomic_torch_save, atomic_write, rng_state

    name = STATES_FILE.format(round=round_)
    arrays: dict[str, np.ndarray] = {}
    for part, data in zip(STATE_PARTS, (states.view(), test, heldout)):
        if data is None:  # --volumes: no test split
            continue
        arrays.update({f"{part}.{k}": v for k, v in state_arrays(data).items()})
    atomic_write(out / name, lambda fh: np.savez(fh, **arrays))  # streamed: no in-memory copy of the states
    atomic_torch_save({"round": round_, "args": result_arguments(args), "net_config": net.config(), "state_dict": net.state_dict(),
                       "rng": rng_state(), "report": report, "states_file": name}, out / CHECKPOINT)
    for old in out.glob(STATES_FILE.format(round="*")):
        if old.name != name:
            old.unlink()


def load_round(out: Path, args: argparse.Namespace, parser: argparse.ArgumentParser) -> dict[str, Any]:
    """The checkpoint that :func:`save_round` wrote in ``out``, its states under
    ``"states"`` (``{"train", "test", "heldout"}``, each a :func:`collect_states` dict);
    ``parser.error`` when there is none or when it was written with other
    result-changing arguments than ``args`` (naming them)."""
    path = out / CHECKPOINT
    if not path.is_file():
        parser.error(f"--resume: no checkpoint {path} (a run writes it after its first round; start without --resume)")
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)  # our own file: NumPy RNG states
    saved, given = checkpoint["args"], result_arguments(args)
    differ = [k for k in sorted(set(saved) | set(given)) if saved.get(k) != given.get(k)]
    if differ:
        parser.error(f"--resume: {path} was written with other arguments: "
                     + "; ".join(f"--{k.replace('_', '-')} {saved.get(k)!r} there, {given.get(k)!r} here" for k in differ))
    with np.load(out / checkpoint["states_file"]) as z:
        arrays = {k: z[k] for k in z.files}
    checkpoint["states"] = {
        part: states_from_arrays({k.split(".", 1)[1]: v for k, v in arrays.items() if k.startswith(part + ".")}, args.frame_stack)
        if f"{part}.frames" in arrays else None  # no test states with --volumes
        for part in STATE_PARTS
    }
    return checkpoint


def main(argv: Sequence[str] | None = None) -> int:
    from train.checkpoint import atomic_torch_save, atomic_write_bytes, set_rng_state

    parser = build_parser()
    args = parser.parse_args(argv)
    use_headless_gl()  # before mujoco is first imported (--robot iiwa); a user's MUJOCO_GL stays
    if args.code_dropout and not args.action_code:
        parser.error("--code-dropout drops action codes: it needs --action-code")
    if args.augment_compression_mm < 0:
        parser.error(f"--augment-compression-mm is an indentation depth: it must be >= 0, got {args.augment_compression_mm}")
    if args.volumes and (args.extra_patients or args.extra_scans):
        parser.error("--extra-patients and --extra-scans come from the built-in cohort: they do not go with --volumes")
    out = Path(args.out)
    resumed = load_round(out, args, parser) if args.resume else None
    init_blob = torch.load(args.init, map_location="cpu", weights_only=True) if args.init and resumed is None else None
    if init_blob is not None:
        config = init_blob["net_config"]
        if (config["in_channels"], bool(config.get("action_code"))) != (args.frame_stack, args.action_code):
            parser.error(f"--init {args.init}: the network reads {config['in_channels']} frames, action code "
                         f"{bool(config.get('action_code'))}; the run asks for --frame-stack {args.frame_stack}, action code {args.action_code}")
    progress = not args.no_progress
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out.mkdir(parents=True, exist_ok=True)
    shape = tuple(args.image_shape)
    capacity = args.states + args.dagger_rounds * args.dagger_states
    if resumed is None:
        report: dict[str, Any] = {"args": vars(args), "rounds": []}
        t0 = time.perf_counter()
        train_env = make_env(args, "train", extra_patients=args.extra_patients, extra_scans=args.extra_scans)
        states = StateSet(collect_states(train_env, args.states, None, args.expert_prob, args.seed, progress, "training states"), capacity)
        test = (None if args.volumes else
                collect_states(make_env(args, "test"), args.test_states, None, args.expert_prob, args.seed + 1000, progress, "test states"))
        heldout_env = make_env(args, "train") if (args.extra_patients or args.extra_scans) else train_env
        heldout = collect_states(heldout_env, args.heldout_states, None, args.expert_prob, args.seed + 777, progress, "held-out states")
        net = SonoNet16(args.frame_stack, NUM_ACTIONS, args.width, action_code=args.action_code, coord_conv=args.coord_conv,
                        aux_outputs=POSE_TARGET_SIZE if args.aux_pose > 0 else 0)
        if init_blob is not None:
            net = SonoNet16(**init_blob["net_config"])
            net.load_state_dict(init_blob["state_dict"])
        first_round = 0
    else:
        report = resumed["report"]
        report.setdefault("resumed_after_rounds", []).append(resumed["round"])
        t0 = time.perf_counter() - report["rounds"][-1]["seconds"]  # "seconds" go on counting the run's own time
        first_round = resumed["round"] + 1
        train_env = (make_env(args, "train", extra_patients=args.extra_patients, extra_scans=args.extra_scans)
                     if first_round <= args.dagger_rounds else None)
        states = StateSet(resumed["states"]["train"], capacity)
        test, heldout = resumed["states"]["test"], resumed["states"]["heldout"]
        net = SonoNet16(**resumed["net_config"])
        net.load_state_dict(resumed["state_dict"])
        set_rng_state(resumed["rng"])
        print(f"resuming {out} after round {resumed['round']} ({states.size} training states)", file=sys.stderr)
        del resumed
    data = states.view()
    net.channels_last()
    for round_ in range(first_round, args.dagger_rounds + 1):
        if round_ > 0:
            extra = collect_states(train_env, args.dagger_states, greedy_behaviour(net, args.dagger_epsilon, args.seed + round_),
                                   0.0, args.seed + round_, progress, f"DAgger round {round_}")
            states.append(extra)
            del extra
            data = states.view()
        epochs = args.epochs if round_ == 0 else args.dagger_epochs
        losses = [] if epochs == 0 else train_classifier(net, data, epochs, args.lr, args.batch_size,
                                  args.seed + round_, progress, args.augment, int(args.action_code),
                                  turn_round_labels(data, args.turn_round_deg), args.aux_pose, args.code_dropout,
                                  args.augment_compression_mm)
        seen = last_states(data, args.test_states)
        entry = {
            "round": round_, "training_states": len(data["expert"]), "losses": losses,
            "train_seen": action_metrics(predict(net, seen["obs"]), seen),
            "train_heldout": action_metrics(predict(net, heldout["obs"]), heldout),
            "test": None if test is None else action_metrics(predict(net, test["obs"]), test),
            "seconds": time.perf_counter() - t0,
        }
        report["rounds"].append(entry)
        figures = (f"test {entry['test']['accuracy']:.3f}; near-optimal held-out {entry['train_heldout']['near_optimal']:.3f} "
                   f"test {entry['test']['near_optimal']:.3f}; opposite test {entry['test']['opposite']:.3f}"
                   if test is not None else f"near-optimal held-out {entry['train_heldout']['near_optimal']:.3f} (no test split)")
        print(f"round {round_}: {entry['training_states']} states; accuracy seen {entry['train_seen']['accuracy']:.3f} "
              f"held-out {entry['train_heldout']['accuracy']:.3f} {figures}", file=sys.stderr)
        atomic_write_bytes(out / "supervised.json", json.dumps(report, indent=2).encode())
        save_round(out, round_, args, net, states, test, heldout, report)
    atomic_torch_save({"net_config": net.config(), "state_dict": net.state_dict(), "image_shape": list(shape),
                       "frame_stack": args.frame_stack},
                      out / "q_network.pt")
    if args.closed_loop:
        report["closed_loop"] = [closed_loop(net, args.setting, split, args.voxel_mm, shape, args.eval_max_volumes, progress, args.action_code,
                                             args.frame_stack, args.robot, args.volumes)
                                 for split in (("train",) if args.volumes else ("test", "train"))]
    report["seconds"] = time.perf_counter() - t0
    atomic_write_bytes(out / "supervised.json", json.dumps(report, indent=2).encode())
    print(json.dumps({"rounds": [{k: r[k] for k in ("round", "training_states")} | {"test_accuracy": r["test"] and r["test"]["accuracy"]}
                                 for r in report["rounds"]], "closed_loop": report.get("closed_loop")}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
