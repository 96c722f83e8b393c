"""SonoRL's deep Q-network training (Li et al., ICRA 2021, Algorithm 1), in one file.

    python -m train.dqn --robot none --setting intra --preset quick --run-dir runs/quick

Read top to bottom: the configuration (every hyperparameter a named ``--flag`` whose
default is the paper's value) and its presets, the environments and the episode
bookkeeping, the losses, and :func:`train`, which runs

0. **imitation** (``--imitation``, on in the quick preset; not in the paper): DAgger
   imitation of the expert by ``python -m train.supervised`` (16 coded frames,
   augmentation, fresh generated patients, ``imitation_rounds`` DAgger rounds) in
   ``<run-dir>/imitation``; its network is the Q-network's start, as ``--init-network``
   would make it (docs/training.md: the DQfD pre-training alone gives ~20 % of the test
   cases, the imitator ~70 %);
1. **demonstrations**: the expert (``env.unwrapped.expert_action()``, the argmax of the
   one-step ``delta d + delta theta``) collects ``pretrain_demos`` (100k) transitions into
   the replay memory;
2. **pre-training**: ``pretrain_updates`` (10k) updates at ``pretrain_lr`` (0.01) with the
   DQfD loss (1-step TD + large-margin supervised term; the paper gives no loss), after
   which the memory keeps the newest ``demo_init`` (5k) demonstrations and the target
   network is set to the online one;
3. **reinforcement learning**: epsilon-greedy interaction (0.5 -> 0.1 over 100k steps),
   one update of batch 32 every 10 interaction steps (Adam, Huber TD loss, gamma 0.9),
   target network every 1k training steps, the learning-rate schedule 0.01 / 1e-3 / 5e-4
   / 1e-4 at 40k / 80k / 110k training steps, until ``iterations`` training steps
   (160k intra-patient, 200k inter-patient);
4. **evaluation** of the greedy policy against the random and expert policies on the
   training volumes and on the test split, both by :func:`eval.evaluate.evaluate`'s
   protocol (seeded starts, test-mode termination), written to ``summary.json``.

"Iterations" are read as training steps (network updates): the paper's learning-rate
schedule runs to 110k+ training steps, which 160k interaction steps (16k updates at one
per 10 steps) would never reach. The paper preset is therefore 1.6M interaction steps.

Seeds: episode ``e`` of environment ``i`` is reset with the seed
``derived_seed(0, seed + i, e)`` (:mod:`sono_mj.seeding`), so environment ``i``
of a run seeded ``s`` follows the same episodes as environment 0 of a run seeded
``s + i``, whatever the number of parallel environments, and worker processes
(``AsyncVectorEnv``) give exactly the results of in-process ones (``--vector sync``).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import random
import signal
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from functools import partial
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv, VectorEnv

from sono_mj.backends import use_headless_gl
from sono_mj.exceptions import ConfigurationError
from sono_mj.policies import ExpertPolicy
from sono_mj.seeding import derived_seed
from train.checkpoint import (atomic_torch_save, atomic_write_bytes, latest_checkpoint, load_checkpoint, load_trained_network, rng_state,
                              save_checkpoint, set_rng_state)
from train.replay import ReplayMemory
from train.schedules import epsilon_at, paper_lr_schedule
from train.sononet import SonoNet16, count_parameters
from train.volume_priority import VolumePriority, check_priority

TRAIN_SEEDS = 0  # purpose key of the training episodes' seeds (episode_seed)


# ====================================================================== configuration
def _arg(default: Any, help: str, **extra: Any) -> Any:
    return field(default=default, metadata={"help": help, **extra})


@dataclass
class Config:
    """Every knob of a run; defaults are the paper's values (Sec. III-C, IV-B)."""

    # -- experiment
    preset: str = _arg("paper", "paper: the full schedule; long: DAgger imitation + 20k RL updates, about 1.5 h on 2 CPU cores; "
                       "hour: the same with 10k RL updates, about 1 h; fast: hour with phase 0's fresh patients and the arm's press in RL too; "
                       "quick: with 2k RL updates, about 30 min; smoke: < 2 min",
                       choices=("paper", "long", "hour", "fast", "quick", "smoke"))
    robot: str = _arg("none", "pose backend", choices=("none", "iiwa", "iiwa-kinematic"))
    setting: str = _arg("intra", "cohort split", choices=("intra", "inter"))
    conf: bool = _arg(False, "confidence-aware reward (SonoRL w/ conf)")
    seed: int = _arg(0, "seed of everything (environment i uses seed + i)")
    run_dir: str | None = _arg(None, "run directory (default runs/<setting>-<robot>-<conf>-<preset>-s<seed>)", type=str)
    device: str = _arg("auto", "torch device", choices=("auto", "cpu", "cuda"))
    resume: bool = _arg(False, "continue the run in --run-dir from its latest checkpoint")
    num_envs: int = _arg(1, "parallel environments (worker processes when > 1)")
    vector: str = _arg("async", "vector env kind when num_envs > 1", choices=("async", "sync"))
    actors: int = _arg(0, "Ray actors stepping --num-envs environments each for this learner (Ape-X layout, train/distributed.py; 0: none)")
    address: str | None = _arg(None, "Ray cluster of the actors: auto or ray://HOST:PORT (default: a local one)", type=str)
    actor_chunk: int = _arg(10, "interaction steps per environment in one request to an actor")
    actor_sync: int = _arg(10, "training steps between refreshes of the actors' Q-networks (K)")
    threads: int = _arg(0, "torch CPU threads (0: torch's default)")
    channels_last: bool = _arg(True, "NHWC memory layout for the networks (faster convolutions on CPU)")
    amp: str = _arg("off", "autocast the forward passes of the updates", choices=("off", "bf16", "fp16"))
    # -- environment
    env_id: str = _arg("SonoMJ/ProbeNav-v0", "gymnasium id of the environment")
    volumes: tuple[str, ...] | None = _arg(None, "volume files instead of the built-in cohort", type=str, nargs="+")
    voxel_mm: float = _arg(0.5, "voxel size of the built-in cohort (mm)")
    probe: str = _arg("linear", "probe model", choices=("linear", "convex"))
    image_shape: tuple[int, int] = _arg((150, 150), "image rows, columns", type=int, nargs=2)
    frame_stack: int = _arg(4, "frames stacked in a state")
    action_code: bool = _arg(False, "each frame carries the move that produced it (sono_mj.env.coded_frame): images cannot tell mirrored moves apart")
    max_steps: int = _arg(120, "episode step limit")
    # -- network
    width: float = _arg(1.0, "SonoNet-16 channel multiplier")
    coord_conv: bool = _arg(False, "two input channels with each pixel's row and column (CoordConv): the global average pooling hides where a structure lies")
    # -- DQN (Algorithm 1)
    iterations: int | None = _arg(None, "training steps (network updates); default 160k intra, 200k inter", type=int)
    train_frequency: int = _arg(10, "interaction steps per training step")
    batch_size: int = _arg(32, "minibatch size")
    gamma: float = _arg(0.9, "discount factor")
    target_update_interval: int = _arg(1000, "training steps between target-network updates")
    buffer_size: int = _arg(100_000, "replay memory capacity (frames)")
    demo_init: int = _arg(5000, "demonstrations kept in the replay memory after pre-training")
    learning_starts: int = _arg(0, "transitions in memory before RL updates start (0: batch size)")
    eps_start: float = _arg(0.5, "initial exploration rate")
    eps_end: float = _arg(0.1, "final exploration rate")
    eps_decay_steps: int = _arg(100_000, "interaction steps of the linear epsilon decay")
    lr_boundaries: tuple[int, ...] = _arg((40_000, 80_000, 110_000), "training steps where the learning rate changes", type=int, nargs="+")
    lr_values: tuple[float, ...] = _arg((1e-2, 1e-3, 5e-4, 1e-4), "learning rates (one more than boundaries)", type=float, nargs="+")
    td_loss: str = _arg("huber", "TD loss", choices=("huber", "mse"))
    grad_clip: float = _arg(0.0, "max gradient norm (0: off, as in the paper)")
    # -- demonstrations and pre-training
    pretrain_demos: int = _arg(100_000, "expert transitions collected for pre-training")
    demo_epsilon: float = _arg(0.0, "probability that a demonstration step executes a random action; the expert's action stays its label (DART)")
    pretrain_updates: int = _arg(10_000, "pre-training updates")
    pretrain_lr: float = _arg(1e-2, "pre-training learning rate")
    init_network: str | None = _arg(None, "start the Q-network from this trained network (a run directory or q_network.pt of "
                                    "train.supervised or train.dqn, e.g. an imitator); its architecture must match", type=str)
    imitation: bool = _arg(False, "phase 0: imitate the expert by DAgger (train.supervised, augmented, with fresh patients) in "
                           "<run-dir>/imitation and start the Q-network from that network (the quick preset)")
    imitation_robot: str = _arg("none", "pose backend of the imitation's states (none: 20x cheaper than the arm; the arm's press is "
                                "imitated by compression augmentation)", choices=("none", "iiwa", "iiwa-kinematic"))
    imitation_states: int = _arg(24_000, "imitation: expert/random states of the first round")
    imitation_epochs: int = _arg(4, "imitation: epochs of the first round")
    imitation_rounds: int = _arg(3, "imitation: DAgger rounds after the first (the network drives, the expert labels)")
    imitation_round_states: int = _arg(12_000, "imitation: states added per DAgger round")
    imitation_round_epochs: int = _arg(2, "imitation: epochs per DAgger round")
    imitation_extra_patients: int = _arg(60, "imitation: fresh generated patients beside the training volumes (never a test subject)")
    imitation_compression_mm: float = _arg(5.0, "imitation: tissue pressed by ~U(0, this) mm in the augmentation (the arm's 5 N: 3.3 mm)")
    imitation_test_states: int = _arg(4_000, "imitation: states of the test volumes for its per-state accuracy (reported, never used to pick)")
    turn_round_deg: float = _arg(0.0, "the expert of the demonstrations and labels turns +rz wherever the probe is turned more than "
                                 "this from the goal's heading (sono_mj.task.turn_round; train.supervised --turn-round-deg; 0: the paper's expert)")
    margin: float = _arg(0.8, "DQfD large-margin l(a_E, a) for a != a_E")
    margin_weight: float = _arg(1.0, "weight of the large-margin term in pre-training")
    # -- learning from fewer samples (all off in the paper preset; docs/training.md measures each)
    double: bool = _arg(False, "Double DQN target: the online network picks a', the target network values it")
    n_step: int = _arg(1, "n-step returns (1: the paper's one-step TD target)")
    dueling: bool = _arg(False, "dueling head: Q = V + A - mean(A)")
    head_norm: bool = _arg(True, "SonoNet-16's batch norm on the Q outputs (the published network has it)")
    expert_labels: bool = _arg(False, "the expert's action at every agent state supervises the large-margin term during RL (DAgger-style)")
    expert_label_weight: float = _arg(1.0, "weight of the large-margin term on expert labels during RL")
    augment: bool = _arg(False, "augment sampled states: gain, contrast, speckle re-draw, small shifts (train/augment.py)")
    augment_compression_mm: float = _arg(0.0, "press the tissue of sampled states by an indentation ~ U(0, this) mm "
                                         "(train.augment.compress_rows: the arm's 5 N press indents 3.3 mm; 0: off); "
                                         "alone the only transform, with --augment beside the others")
    press_force: tuple[float, float] = _arg((0.0, 0.0), "robot none: the training episodes' images compressed as the arm's press "
                                            "of a force ~ U(LOW, HIGH) N drawn per episode would compress them (the iiwa's tissue: "
                                            "5 N indents 3.3 mm; sono_mj.backends.kinematic); 0 0: the paper's undeformed images",
                                            type=float, nargs=2, metavar=("LOW", "HIGH"))
    extra_patients: int = _arg(0, "fresh virtual patients from the cohort generator beside the training volumes (never a test subject)")
    extra_scans: int = _arg(0, "further scans of each training subject beside the training volumes (never a test volume)")
    volume_priority: float = _arg(0.0, "RL episodes draw their volume with this share in proportion to its recent failure rate, "
                                  "the rest uniformly (train/volume_priority.py; 0: uniform, the paper)")
    volume_priority_decay: float = _arg(0.25, "weight of the newest episode in a volume's failure-rate score (exponential average)")
    # -- learning curves on the test split (never used to pick a checkpoint)
    curve_interval: int = _arg(0, "interaction steps between learning-curve evaluations (0: none)")
    curve_volumes: int = _arg(4, "volumes per learning-curve point (x 3 seeded starts), test split and training volumes")
    test_eval: bool = _arg(True, "final greedy / random / expert evaluation on the setting's test split (eval.evaluate's protocol)")
    test_eval_volumes: int = _arg(0, "test volumes of the final evaluation (0: all, 24 cases)")
    # -- logging, checkpoints, evaluation
    checkpoint_interval: int = _arg(20_000, "interaction steps (and pre-training updates x train_frequency) between checkpoints")
    checkpoint_keep: int = _arg(2, "complete checkpoints kept")
    log_interval: int = _arg(100, "training steps between TensorBoard loss scalars")
    eval_episodes: int = _arg(24, "cases per policy in the final evaluation on training volumes: ceil(N / 3) volumes x 3 seeded starts (0: none)")
    eval_pretrained: bool = _arg(False, "also evaluate the greedy policy right after pre-training")
    progress: bool = _arg(True, "tqdm progress bars")

    def resolved_iterations(self) -> int:
        if self.iterations is not None:
            return int(self.iterations)
        return 160_000 if self.setting == "intra" else 200_000

    def default_run_dir(self) -> str:
        return f"runs/{self.setting}-{self.robot}-{'conf' if self.conf else 'noconf'}-{self.preset}-s{self.seed}"


#: Overrides of the reduced presets (explicit flags override these in turn).
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # About 30 min on 2 CPU cores: 64x64 images, half-width SonoNet (240k parameters) reading
    # 16 frames that carry their moves, 1 mm cohort voxels; the Q-network starts from a
    # DAgger imitator (phase 0, 45 deg turn labels), then 500 DQfD updates on 5k
    # demonstrations and 20k interaction steps (2k training steps) of RL at small learning
    # rates with the expert's labels on the agent's states (docs/training.md).
    "quick": dict(
        image_shape=(64, 64), width=0.5, voxel_mm=1.0, frame_stack=16, action_code=True, turn_round_deg=45.0,
        imitation=True, pretrain_demos=5_000, pretrain_updates=500, pretrain_lr=1e-4, buffer_size=30_000, demo_init=2_000,
        iterations=2_000, target_update_interval=200, eps_decay_steps=10_000, expert_labels=True,
        lr_boundaries=(700, 1_400, 1_800), lr_values=(1e-4, 1e-4, 5e-5, 2.5e-5),
        checkpoint_interval=5_000, log_interval=20, eval_episodes=24, eval_pretrained=True,
    ),
    # < 2 min on 2 CPU cores: proves the install and the whole pipeline, learns nothing.
    "smoke": dict(
        image_shape=(32, 32), width=0.25, voxel_mm=1.0, max_steps=30,
        pretrain_demos=200, pretrain_updates=20, buffer_size=1_000, demo_init=100,
        iterations=30, target_update_interval=10, eps_decay_steps=300,
        lr_boundaries=(10, 20, 25), lr_values=(1e-2, 1e-3, 5e-4, 1e-4),
        checkpoint_interval=150, log_interval=5, eval_episodes=2, test_eval_volumes=1,
    ),
}
# About 1 h on 2 CPU cores: the quick preset with 5x its RL phase (100k interaction steps,
# 10k training steps, the schedules stretched alike); RL goes on improving on the
# imitator there (docs/training.md, "Phase 0 in the trainer").
PRESETS["hour"] = {**PRESETS["quick"], "iterations": 10_000, "eps_decay_steps": 50_000, "lr_boundaries": (3_500, 7_000, 9_000)}
# About 1.5 h on 2 CPU cores: 10x the quick preset's RL phase (200k interaction steps, 20k
# training steps, the schedules stretched alike), where the hour preset's curve had not
# flattened yet (docs/training.md, "The long preset").
PRESETS["long"] = {**PRESETS["quick"], "iterations": 20_000, "eps_decay_steps": 100_000, "lr_boundaries": (7_000, 14_000, 18_000)}
# About 1 h on 2 CPU cores: the hour preset with phase 0's 60 fresh generated patients in the
# RL phase too (never a test subject): RL then stops learning the inter-patient split's few
# training subjects by heart; and the arm's 5 N press (3.3 mm) in the learner's sampled states
# (U(0, 5) mm, the press only): trained with robot none, the network then reads the arm's
# compressed images as well (inter, three seeds: 76 % robot none, 72 % with the iiwa, against
# 75 % and 64 % without the press; docs/training.md, "The inter-patient split").
PRESETS["fast"] = {**PRESETS["hour"], "extra_patients": 60,  # as many as phase 0 trains on (imitation_extra_patients)
                   "augment_compression_mm": 5.0}  # as phase 0's imitation_compression_mm


def build_parser() -> argparse.ArgumentParser:
    """One ``--flag`` per :class:`Config` field (default None = "not given")."""
    parser = argparse.ArgumentParser(prog="python -m train.dqn", description=__doc__.split("\n\n")[0],
                                     epilog="Defaults are the paper's values; --preset quick/smoke override some (explicit flags win).")
    for f in fields(Config):
        meta = dict(f.metadata)
        name = "--" + f.name.replace("_", "-")
        help_text = f"{meta.pop('help')} (default: {f.default})"
        if isinstance(f.default, bool):
            parser.add_argument(name, action=argparse.BooleanOptionalAction, default=None, help=help_text)
            continue
        if "type" not in meta:
            meta["type"] = type(f.default[0]) if isinstance(f.default, tuple) else type(f.default)
            if isinstance(f.default, tuple):
                meta.setdefault("nargs", "+")
        parser.add_argument(name, default=None, help=help_text, **meta)
    return parser


def resolve_config(explicit: dict[str, Any], base: dict[str, Any] | None = None) -> Config:
    """Defaults (or ``base``, a saved config) <- preset <- explicitly given flags."""
    explicit = {k: v for k, v in explicit.items() if v is not None}
    values = asdict(Config()) if base is None else dict(base)
    preset = explicit.get("preset", values.get("preset", "paper"))
    if base is None or "preset" in explicit:
        values.update(PRESETS[preset])
    values.update(explicit)
    for f in fields(Config):  # lists from argparse / JSON back to tuples
        if isinstance(values.get(f.name), list):
            values[f.name] = tuple(values[f.name])
    return Config(**{k: v for k, v in values.items() if k in {f.name for f in fields(Config)}})


# ====================================================================== environments
def env_kwargs(cfg: Config, mode: str, num_envs: int = 1) -> dict[str, Any]:
    """Keyword arguments of ``gymnasium.make(cfg.env_id, ...)`` for one of ``num_envs``."""
    kwargs = dict(
        volumes=list(cfg.volumes) if cfg.volumes else None, setting=cfg.setting, split="train",
        voxel_mm=cfg.voxel_mm, robot=cfg.robot, confidence=cfg.conf, mode=mode, probe=cfg.probe,
        image_shape=tuple(cfg.image_shape), frame_stack=cfg.frame_stack, max_steps=cfg.max_steps,
    )
    if cfg.action_code:
        kwargs["action_code"] = True
    if mode == "train" and max(cfg.press_force) > 0:
        kwargs["robot_options"] = {"press_force": list(cfg.press_force)}
    if not cfg.volumes:
        for name in ("extra_patients", "extra_scans"):
            if getattr(cfg, name):
                kwargs[name] = getattr(cfg, name)
    if num_envs > 1 and cfg.vector != "sync" and cfg.conf:
        # One process per environment already uses the cores: one thread per confidence map.
        kwargs["confidence_options"] = {"parallel": False}
    return kwargs


def _make_env(env_id: str, kwargs: dict[str, Any]) -> gym.Env:
    import sono_mj  # noqa: F401  (registers SonoMJ/ProbeNav-v0 in worker processes)

    # other tasks opt in by id: "module:EnvId" makes gymnasium import the module first
    return gym.make(env_id, **kwargs)


def make_vector_env(cfg: Config, mode: str = "train", num_envs: int | None = None) -> VectorEnv:
    """``num_envs`` environments; resets are explicit (autoreset disabled, see :class:`Rollout`)."""
    n = cfg.num_envs if num_envs is None else num_envs
    thunks = [partial(_make_env, cfg.env_id, env_kwargs(cfg, mode, n)) for _ in range(n)]
    if n == 1 or cfg.vector == "sync":
        return SyncVectorEnv(thunks, autoreset_mode=AutoresetMode.DISABLED)
    return AsyncVectorEnv(thunks, autoreset_mode=AutoresetMode.DISABLED)


def episode_seed(purpose: int, seed: int, env_index: int, episode: int) -> int:
    """Seed of episode ``episode`` of environment ``env_index``: ``derived_seed(purpose,
    seed + env_index, episode)`` (:mod:`sono_mj.seeding`, the project's one seed rule;
    see the module docstring)."""
    return derived_seed(purpose, seed + env_index, episode)


def _info_value(info: dict[str, Any], key: str, i: int, default: Any = None) -> Any:
    if key not in info:
        return default
    mask = info.get("_" + key)
    if mask is not None and not mask[i]:
        return default
    return info[key][i]


class Rollout:
    """Steps a vector environment with explicit, seeded resets, feeds a replay memory and
    keeps per-episode statistics.

    Every environment's episode is a pure function of its reset seed, its volume
    probabilities and its actions, so the state of a rollout is the episode counters plus
    the actions taken since each environment's last reset (and the probabilities it was
    reset with); :meth:`restore` rebuilds the environments from that.

    With ``priority`` (a :class:`~train.volume_priority.VolumePriority`, set by the trainer
    for the RL phase) every finished episode updates its volume's score and every reset
    draws the volume from the priority's probabilities; otherwise uniformly.
    """

    def __init__(self, envs: VectorEnv, seed: int, purpose: int = TRAIN_SEEDS, replay: ReplayMemory | None = None) -> None:
        self.envs, self.n, self.seed, self.purpose, self.replay = envs, envs.num_envs, seed, purpose, replay
        self.episode = np.zeros(self.n, dtype=np.int64)
        self.actions: list[list[int]] = [[] for _ in range(self.n)]
        self.stats: list[dict[str, float]] = [{} for _ in range(self.n)]
        self.obs: np.ndarray | None = None
        self.priority: VolumePriority | None = None
        self.reset_p: list[np.ndarray | None] = [None] * self.n  # the volume probabilities of each current episode

    def _reset_options(self, mask: np.ndarray | None = None) -> dict[str, Any] | None:
        """Options of a reset now (the same for every environment it resets), noting the
        probabilities each reset environment drew its volume from."""
        p = None if self.priority is None else self.priority.probabilities()
        for i in range(self.n):
            if mask is None or mask[i]:
                self.reset_p[i] = p
        options: dict[str, Any] = {} if mask is None else {"reset_mask": mask}
        if p is not None:
            options["volume_probabilities"] = p
        return options or None

    def _reset_each(self, seeds: list[int], mask: np.ndarray | None, ps: list[np.ndarray | None]) -> np.ndarray:
        """Reset the environments of ``mask`` (None: all), environment ``i`` with seed
        ``seeds[i]`` and volume probabilities ``ps[i]``: one call per distinct ``ps[i]``
        (they differ only when :meth:`restore` rebuilds episodes begun at different times).
        Returns the observations."""
        chosen = np.ones(self.n, dtype=bool) if mask is None else mask
        groups: dict[bytes | None, list[int]] = {}
        for i in np.flatnonzero(chosen):
            groups.setdefault(None if ps[i] is None else ps[i].tobytes(), []).append(int(i))
        obs = None
        for n_call, members in enumerate(groups.values()):
            p = ps[members[0]]
            options: dict[str, Any] = {} if p is None else {"volume_probabilities": p}
            if mask is not None or n_call > 0:  # a full reset first, then the others again
                options["reset_mask"] = np.isin(np.arange(self.n), members)
            obs, _ = self.envs.reset(seed=seeds, options=options or None)
        return obs

    def _seeds(self) -> list[int]:
        return [episode_seed(self.purpose, self.seed, i, int(self.episode[i])) for i in range(self.n)]

    def _begin(self, i: int, obs: np.ndarray, info: dict[str, Any]) -> None:
        self.actions[i] = []
        self.stats[i] = {
            "return": 0.0, "length": 0, "improvement": 0.0, "conf_sum": 0.0, "conf_n": 0,
            "start_position_error_mm": float(_info_value(info, "position_error_mm", i, 0.0)),
            "start_orientation_error_deg": float(_info_value(info, "orientation_error_deg", i, 0.0)),
        }
        if self.replay is not None:
            self.replay.start_episode(i, obs[i])

    def reset(self) -> np.ndarray:
        """Start episode 0 of every environment."""
        obs, info = self.envs.reset(seed=self._seeds(), options=self._reset_options())
        for i in range(self.n):
            self._begin(i, obs, info)
        self.obs = obs
        return obs

    def restart(self) -> np.ndarray:
        """End every environment's current episode here (nothing is stored for it) and
        begin its next one: the first RL episode does not continue an expert's episode."""
        self.episode += 1
        obs, info = self.envs.reset(seed=self._seeds(), options=self._reset_options())
        for i in range(self.n):
            self._begin(i, obs, info)
        self.obs = obs
        return obs

    def step(self, actions: np.ndarray, expert_actions: np.ndarray | None = None) -> tuple[np.ndarray, list[dict[str, Any]]]:
        """One step of every environment; finished episodes are reset at once.

        ``expert_actions``: the expert's action in each current observation, stored with
        the transition (the large-margin term's labels). Returns the next observations
        (first observations of the new episodes where one ended) and a summary dict per
        finished episode.
        """
        actions = np.asarray(actions, dtype=np.int64)
        next_obs, rewards, terminated, truncated, info = self.envs.step(actions)
        finished: list[dict[str, Any]] = []
        for i in range(self.n):
            a, r = int(actions[i]), float(rewards[i])
            self.actions[i].append(a)
            st = self.stats[i]
            st["return"] += r
            st["length"] += 1
            st["improvement"] += float(_info_value(info, "delta_d", i, 0.0) or 0.0) + float(_info_value(info, "delta_theta", i, 0.0) or 0.0)
            c = _info_value(info, "confidence", i)
            if c is not None:
                st["conf_sum"] += float(c)
                st["conf_n"] += 1
            if self.replay is not None:
                self.replay.add(i, a, r, bool(terminated[i]), next_obs[i], -1 if expert_actions is None else int(expert_actions[i]))
            if terminated[i] or truncated[i]:
                pos = float(_info_value(info, "position_error_mm", i, math.nan))
                ori = float(_info_value(info, "orientation_error_deg", i, math.nan))
                finished.append({
                    "env": i, "episode": int(self.episode[i]), "return": st["return"], "length": st["length"],
                    "position_error_mm": pos, "orientation_error_deg": ori,
                    "start_position_error_mm": st["start_position_error_mm"],
                    "start_orientation_error_deg": st["start_orientation_error_deg"],
                    "success": bool(_info_value(info, "is_success", i, False)),  # the task's own criterion
                    "goal_reached": _info_value(info, "event", i) == "goal",
                    "event": str(_info_value(info, "event", i, "")),
                    "improvement_per_step": st["improvement"] / max(st["length"], 1),
                    "confidence": st["conf_sum"] / st["conf_n"] if st["conf_n"] else None,
                    "volume_index": int(_info_value(info, "volume_index", i, -1)),
                })
                if self.priority is not None:
                    self.priority.update(finished[-1]["volume_index"], finished[-1]["success"])
        done = np.logical_or(terminated, truncated)
        if done.any():
            self.episode[done] += 1
            next_obs, rinfo = self.envs.reset(seed=self._seeds(), options=self._reset_options(done))
            for i in np.flatnonzero(done):
                self._begin(int(i), next_obs, rinfo)
        self.obs = next_obs
        return next_obs, finished

    def state_dict(self) -> dict[str, Any]:
        return {"episode": self.episode.copy(), "actions": [list(a) for a in self.actions],
                "stats": copy.deepcopy(self.stats), "obs": None if self.obs is None else self.obs.copy(),
                "reset_p": [None if p is None else p.copy() for p in self.reset_p],
                "priority": None if self.priority is None else self.priority.state_dict()}

    def restore(self, state: dict[str, Any]) -> bool:
        """Rebuild the environments' current episodes by replaying their seeds and actions.

        Environments with shorter histories idle on a throw-away episode until their turn,
        so that all reach the present together. Returns whether the rebuilt observations
        equal the saved ones (False means the environment is not deterministic).
        """
        self.episode = np.asarray(state["episode"], dtype=np.int64).copy()
        history = [list(a) for a in state["actions"]]
        lengths = [len(a) for a in history]
        horizon = max(lengths)
        begin = [horizon - n for n in lengths]
        seeds = self._seeds()
        saved_p = state.get("reset_p") or [None] * self.n
        if self.priority is not None and state.get("priority") is not None:
            self.priority.load_state_dict(state["priority"])
        throwaway = [episode_seed(99, self.seed, i, 0) for i in range(self.n)]

        def ps(real: Sequence[bool]) -> list[np.ndarray | None]:  # a throw-away episode draws uniformly
            return [saved_p[i] if real[i] else None for i in range(self.n)]

        first = [begin[i] == 0 for i in range(self.n)]
        obs = self._reset_each([seeds[i] if first[i] else throwaway[i] for i in range(self.n)], None, ps(first))
        for t in range(horizon):
            acts = np.array([history[i][t - begin[i]] if t >= begin[i] else 0 for i in range(self.n)])
            obs, _, term, trunc, _ = self.envs.step(acts)
            start_now = np.array([begin[i] == t + 1 for i in range(self.n)])
            again = start_now | term | trunc
            if again.any():
                obs = self._reset_each([seeds[i] if start_now[i] else throwaway[i] for i in range(self.n)], again, ps(start_now))
        self.reset_p = [None if p is None else np.asarray(p, dtype=np.float64).copy() for p in saved_p]
        self.actions = history
        self.stats = copy.deepcopy(state["stats"])
        self.obs = obs
        return state["obs"] is None or bool(np.array_equal(obs, state["obs"]))


# ====================================================================== losses
def td_targets(target_net: torch.nn.Module, rewards: torch.Tensor, next_obs: torch.Tensor, terminated: torch.Tensor,
               discounts: torch.Tensor, online_net: torch.nn.Module | None = None) -> torch.Tensor:
    """``r + discount * (1 - terminated) * Q_target(s', a')`` with ``a' = argmax Q_target(s', .)``
    (DQN) or, given ``online_net``, ``a' = argmax Q_online(s', .)`` (Double DQN, van Hasselt
    et al. 2016; the online network in eval mode). ``discount`` is ``gamma ** m`` for an
    ``m``-step return ``r``."""
    with torch.no_grad():
        q_next = target_net(next_obs)
        if online_net is None:
            best = q_next.max(dim=1).values
        else:
            was_training = online_net.training
            online_net.eval()
            choice = online_net(next_obs).argmax(dim=1, keepdim=True)
            online_net.train(was_training)
            best = q_next.gather(1, choice).squeeze(1)
        return rewards + discounts * (1.0 - terminated) * best


def td_loss(q_sa: torch.Tensor, targets: torch.Tensor, kind: str) -> torch.Tensor:
    return F.smooth_l1_loss(q_sa, targets) if kind == "huber" else F.mse_loss(q_sa, targets)


def large_margin_loss(q_all: torch.Tensor, expert_actions: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's supervised term ``max_a [Q(s,a) + l(a_E,a)] - Q(s,a_E)``, ``l = margin`` for ``a != a_E``."""
    l = torch.full_like(q_all, margin)
    l.scatter_(1, expert_actions[:, None], 0.0)
    return ((q_all + l).max(dim=1).values - q_all.gather(1, expert_actions[:, None]).squeeze(1)).mean()


def to_device(array: np.ndarray, device: torch.device) -> torch.Tensor:
    """A host array on ``device``; for CUDA through pinned memory with a non-blocking copy."""
    tensor = torch.from_numpy(array)
    if device.type == "cuda":
        return tensor.pin_memory().to(device, non_blocking=True)
    return tensor.to(device)


AMP_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def dqn_update(q_net: torch.nn.Module, target_net: torch.nn.Module, optimizer: torch.optim.Optimizer, replay: ReplayMemory,
               cfg: Config, device: torch.device, lr: float, margin_weight: float = 0.0,
               augment: Callable[[torch.Tensor], torch.Tensor] | None = None,
               scaler: "torch.amp.GradScaler | None" = None) -> dict[str, torch.Tensor]:
    """One gradient step on a sampled minibatch: TD loss (``cfg.n_step``-step, Double DQN
    with ``cfg.double``) + ``margin_weight`` x the large-margin term on the transitions
    that carry an expert label (all demonstrations; agent transitions with
    ``cfg.expert_labels``). ``augment`` transforms the uint8 states before the networks;
    with ``cfg.amp`` the forward passes run under autocast (``scaler`` for fp16).

    Returns detached scalar tensors (no host synchronisation here: convert with ``float``
    only when logging)."""
    batch = replay.sample(cfg.batch_size, cfg.n_step, cfg.gamma)
    obs, next_obs = to_device(batch.obs, device), to_device(batch.next_obs, device)
    if augment is not None:
        obs, next_obs = augment(obs), augment(next_obs)
    actions, rewards = to_device(batch.actions, device), to_device(batch.rewards, device)
    terminated, discounts = to_device(batch.terminated, device), to_device(batch.discounts, device)
    for group in optimizer.param_groups:
        group["lr"] = lr
    amp = cfg.amp != "off"
    with torch.autocast(device.type, dtype=AMP_DTYPES.get(cfg.amp, torch.bfloat16), enabled=amp):
        targets = td_targets(target_net, rewards, next_obs, terminated, discounts, q_net if cfg.double else None).float()
        q_net.train()
        q_all = q_net(obs).float()
    q_sa = q_all.gather(1, actions[:, None]).squeeze(1)
    loss_td = td_loss(q_sa, targets, cfg.td_loss)
    loss = loss_td
    out = {"td_loss": loss_td.detach()}
    labelled = np.flatnonzero(batch.expert_actions >= 0)
    if margin_weight > 0 and labelled.size:
        idx = to_device(labelled, device)
        labels = to_device(batch.expert_actions[labelled], device)
        loss_margin = large_margin_loss(q_all[idx], labels, cfg.margin)
        loss = loss + margin_weight * loss_margin
        out["margin_loss"] = loss_margin.detach()
        out["expert_agreement"] = (q_all.detach()[idx].argmax(1) == labels).float().mean()
    optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
    else:
        loss.backward()
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(q_net.parameters(), cfg.grad_clip)
    if scaler is not None:
        scaler.step(optimizer)
        scaler.update()
    else:
        optimizer.step()
    out["loss"] = loss.detach()
    out["q_mean"] = q_sa.detach().mean()
    return out


# ====================================================================== policies
class GreedyQPolicy:
    """``argmax_a Q(s, a)`` (batch norm in eval mode); with ``epsilon`` and ``rng``, epsilon-greedy."""

    def __init__(self, q_net: torch.nn.Module, device: torch.device) -> None:
        self.q_net, self.device = q_net, device

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        self.q_net.eval()
        with torch.inference_mode():
            return self.q_net(torch.from_numpy(np.asarray(obs)).to(self.device)).cpu().numpy()

    def __call__(self, obs: np.ndarray, env: Any = None) -> np.ndarray:
        return self.q_values(obs).argmax(axis=1)


def epsilon_greedy(policy: GreedyQPolicy, obs: np.ndarray, epsilon: float, rng: np.random.Generator, num_actions: int) -> np.ndarray:
    """Random action with probability epsilon per environment, else greedy. Draws the same
    amount of randomness every call (exact resume)."""
    explore = rng.random(len(obs)) < epsilon
    random_actions = rng.integers(0, num_actions, size=len(obs))
    if explore.all():
        return random_actions
    return np.where(explore, random_actions, policy(obs))


def collect_step(rollout: Rollout, act_rng: np.random.Generator, cfg: Config, epsilon: float | None = None,
                 policy: GreedyQPolicy | None = None, expert: Any = None, updates: int = 0) -> tuple[int, list[dict[str, Any]]]:
    """Lines 12-20 of Algorithm 1 for every environment of ``rollout``: act, observe, store
    (the one collection step: the trainer's and each Ray actor's, train/distributed.py).

    With ``expert``, a demonstration: the expert's action, executed as a random one with
    probability ``cfg.demo_epsilon`` (DART) and stored with the expert's label; otherwise
    epsilon-greedy on ``policy`` (labelled by the expert with ``cfg.expert_labels``).
    ``updates`` (training steps so far) is for :meth:`train.distributed.ActorPool.collect`,
    which has this signature. Returns the interaction steps taken and the finished episodes.
    """
    envs = rollout.envs
    num_actions = int(envs.single_action_space.n)
    if expert is not None:
        labels = expert(rollout.obs, envs)
        actions = labels
        if cfg.demo_epsilon > 0:
            # off the expert's path, labelled by the expert: the states a policy that
            # errs reaches (cycles, overshoots) get a way back (Laskey et al. 2017, DART)
            noise = act_rng.random(len(labels)) < cfg.demo_epsilon
            actions = np.where(noise, act_rng.integers(0, num_actions, size=len(labels)), labels)
    else:
        actions = epsilon_greedy(policy, rollout.obs, epsilon, act_rng, num_actions)
        labels = ExpertPolicy(cfg.turn_round_deg)(rollout.obs, envs) if cfg.expert_labels else None
    _, finished = rollout.step(actions, labels)
    return envs.num_envs, finished


#: Where phase 0 (``--imitation``) runs ``train.supervised`` inside the run directory.
IMITATION_DIR = "imitation"


def imitation_argv(cfg: Config, out: Path) -> list[str]:
    """The ``python -m train.supervised`` arguments of the run's imitation phase: the run's
    images, network, expert (turn rule), setting, seed and threads, the ``imitation_*``
    sizes, augmentation on; no closed loop (the run evaluates its own network)."""
    argv = ["--setting", cfg.setting, "--robot", cfg.imitation_robot, "--voxel-mm", str(cfg.voxel_mm),
            "--image-shape", *(str(n) for n in cfg.image_shape), "--width", str(cfg.width), "--frame-stack", str(cfg.frame_stack),
            "--states", str(cfg.imitation_states), "--epochs", str(cfg.imitation_epochs), "--test-states", str(cfg.imitation_test_states),
            "--dagger-rounds", str(cfg.imitation_rounds), "--dagger-states", str(cfg.imitation_round_states),
            "--dagger-epochs", str(cfg.imitation_round_epochs), "--extra-patients", str(cfg.imitation_extra_patients),
            "--turn-round-deg", str(cfg.turn_round_deg), "--augment", "--augment-compression-mm", str(cfg.imitation_compression_mm),
            "--seed", str(cfg.seed), "--threads", str(cfg.threads), "--out", str(out), "--no-closed-loop"]
    argv += ["--action-code"] if cfg.action_code else []
    argv += ["--coord-conv"] if cfg.coord_conv else []
    argv += ["--volumes", *cfg.volumes] if cfg.volumes else []
    argv += [] if cfg.progress else ["--no-progress"]
    return argv


def check_imitation(cfg: Config) -> None:
    """Refuse, before any work, an ``--imitation`` run whose imitator could not start its
    Q-network (``train.supervised`` trains a plain SonoNet-16 on ProbeNav-v0 with the
    linear probe)."""
    clashes = [("--init-network", cfg.init_network is not None), ("--dueling", cfg.dueling), ("--no-head-norm", not cfg.head_norm),
               (f"--env-id {cfg.env_id}", cfg.env_id != "SonoMJ/ProbeNav-v0"), (f"--probe {cfg.probe}", cfg.probe != "linear"),
               ("--volumes with --imitation-extra-patients > 0 (generated patients come from the built-in cohort)",
                bool(cfg.volumes) and cfg.imitation_extra_patients > 0)]
    found = [name for name, clash in clashes if clash]
    if found:
        raise SystemExit(f"--imitation (train.supervised's network starts the Q-network) does not go with {', '.join(found)}")


def imitate(cfg: Config, run_dir: Path) -> Path:
    """Phase 0 (``--imitation``): DAgger imitation of the expert by ``train.supervised`` in
    ``run_dir / IMITATION_DIR``; returns that directory, whose ``q_network.pt`` starts the
    Q-network. With ``--resume`` a finished imitation is kept and an unfinished one
    continues after its last checkpointed round (``train.supervised --resume``)."""
    from train import supervised

    out = run_dir / IMITATION_DIR
    report = out / "supervised.json"
    if cfg.resume and (out / "q_network.pt").is_file() and report.is_file() and "seconds" in json.loads(report.read_text()):
        return out
    argv = imitation_argv(cfg, out)
    if cfg.resume and (out / supervised.CHECKPOINT).is_file():
        argv.append("--resume")
    supervised.main(argv)
    return out


def imitation_summary(out: Path) -> dict[str, Any]:
    """The imitation phase's figures from its ``supervised.json``: run time and the last
    round's per-state accuracy (test states when the run has a test split)."""
    report = json.loads((out / "supervised.json").read_text())
    last = report["rounds"][-1]
    return {"run_dir": str(out), "seconds": report.get("seconds"), "training_states": last["training_states"],
            "test_accuracy": last["test"]["accuracy"] if last.get("test") else None,
            "train_heldout_accuracy": last["train_heldout"]["accuracy"]}


def load_initial_network(q_net: SonoNet16, path: str | Path) -> None:
    """Copy the weights of the trained network at ``path`` into ``q_net`` (``--init-network``):
    the same architecture (frames, actions, width, dueling, head norm, action code, coordinate planes) or a
    :class:`~sono_mj.exceptions.ConfigurationError` naming the file and the difference; an
    auxiliary head of the source (``train.supervised --aux-pose``) is left behind."""
    source, _ = load_trained_network(path)
    wanted = {k: v for k, v in q_net.config().items() if k != "aux_outputs"}
    found = {k: v for k, v in source.config().items() if k != "aux_outputs"}
    if wanted != found:
        differ = sorted(k for k in set(wanted) | set(found) if wanted.get(k) != found.get(k))
        raise ConfigurationError(f"{path}: --init-network has another architecture than this run "
                                 f"({', '.join(f'{k}: {found.get(k)} there, {wanted.get(k)} here' for k in differ)})")
    state = {k: v for k, v in source.state_dict().items() if not k.startswith("aux_head.")}
    q_net.load_state_dict(state)


def load_q_network(path: str | Path, map_location: str | torch.device = "cpu") -> SonoNet16:
    """The trained Q-network from a run directory, its ``q_network.pt`` or a checkpoint
    directory, through :func:`train.checkpoint.load_trained_network` (the one loader)."""
    return load_trained_network(path, map_location)[0]


# ====================================================================== evaluation
def training_volume_evaluation(q_net: torch.nn.Module, cfg: Config, device: torch.device, episodes: int,
                               baselines: bool = True) -> dict[str, dict[str, Any]] | None:
    """The greedy policy (and with ``baselines`` the random and expert policies) on the
    training volumes, by :func:`eval.evaluate.evaluate`'s protocol (the one evaluation
    loop): the first ``ceil(episodes / 3)`` training volumes (``--volumes`` when given) x
    3 seeded starts, test-time termination. None for a task that is not ProbeNav-v0 (the
    protocol measures achieved probe poses)."""
    if cfg.env_id != "SonoMJ/ProbeNav-v0":
        return None
    volumes = list(cfg.volumes) if cfg.volumes else None
    return protocol_evaluation(q_net, cfg, device, "train", volumes=volumes, max_volumes=math.ceil(episodes / 3),
                               baselines=baselines)


def row_figures(summary: dict[str, Any]) -> dict[str, Any]:
    """The flat figures of one row of :func:`eval.evaluate.evaluate` (means over the cases)."""
    if not summary.get("cases"):
        return {"cases": 0}
    return {
        "cases": summary["cases"], "successes": summary["successes"], "success_rate": summary["success_rate"],
        "success_ci95": summary["success_ci95"],
        "position_error_mm": summary["position_error_mm"]["mean"], "orientation_error_deg": summary["orientation_error_deg"]["mean"],
        "improvement_per_step": summary["pose_improvement"]["mean"], "ssim": summary["ssim"]["mean"], "steps": summary["steps"]["mean"],
    }


def protocol_evaluation(q_net: torch.nn.Module, cfg: Config, device: torch.device, split: str = "test",
                        volumes: Sequence[Any] | None = None, max_volumes: int | None = None,
                        baselines: bool = False) -> dict[str, dict[str, Any]]:
    """The greedy policy (and with ``baselines`` the random and expert policies) under
    :func:`eval.evaluate.evaluate`'s protocol: the setting's ``split`` (or ``volumes``),
    3 seeded starts per volume (the seeds of Table I), test-time termination, errors of the
    achieved pose. No random generator of the run is touched."""
    from eval.evaluate import evaluate as run_protocol
    from eval.policy import ExpertPolicy as ProtocolExpert, QNetworkPolicy, RandomPolicy as ProtocolRandom

    env_kwargs = {"image_shape": tuple(cfg.image_shape), "frame_stack": cfg.frame_stack, "probe": cfg.probe}
    if cfg.action_code:
        env_kwargs["action_code"] = True
    policies: list[tuple[Any, str, str]] = [(QNetworkPolicy(q_net, label="greedy", device=str(device), threads=None), "checkpoint", "training")]
    if baselines:
        policies += [(ProtocolRandom(label="random"), "random", "baseline"), (ProtocolExpert(label="expert"), "expert", "baseline")]
    result = run_protocol(policies, setting=cfg.setting, robot=cfg.robot, seed=0, volumes=volumes, voxel_mm=cfg.voxel_mm,
                          max_steps=cfg.max_steps, max_volumes=max_volumes or None, progress=False, env_kwargs=env_kwargs, split=split)
    return {row.label: row_figures(row.summary) for row in result.rows}


def has_test_split(cfg: Config) -> bool:
    """Whether the run's data has a test split (the built-in cohort with ProbeNav-v0)."""
    return cfg.env_id == "SonoMJ/ProbeNav-v0" and not cfg.volumes


CURVE_FIELDS = ("global_step", "train_steps", "split", "cases", "successes", "success_rate", "position_error_mm",
                "orientation_error_deg", "improvement_per_step", "ssim", "steps")


def append_curve(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """Append learning-curve rows to ``curve.csv`` (header written once)."""
    import csv

    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CURVE_FIELDS, extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerows(rows)


def truncate_curve(path: Path, global_step: int) -> None:
    """Drop rows past ``global_step`` (a resumed run recomputes them)."""
    import csv

    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["global_step"]) < global_step]
    path.unlink()
    append_curve(path, rows)


# ====================================================================== training
class _StopFlag:
    """SIGINT / SIGTERM ask the loop to checkpoint and stop at the next safe point."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "_StopFlag":
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread
                pass
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:  # second signal: give up at once
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device available")
    return torch.device(name)


def _progress(total: int, initial: int, desc: str, enabled: bool, unit: str = "step"):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True, smoothing=0.05)


def learner_augmentation(cfg: Config) -> Any:
    """The :class:`train.augment.Augmentation` of the learner's sampled states (None: none):
    :func:`train.augment.training_augmentation` of ``--augment`` and ``--augment-compression-mm``
    (that flag alone: only the press)."""
    from train.augment import training_augmentation

    return training_augmentation(cfg.augment, cfg.augment_compression_mm, int(cfg.action_code), cfg.probe)


def train(cfg: Config) -> dict[str, Any]:
    """Run (or resume) Algorithm 1; returns the summary also written to ``summary.json``."""
    from torch.utils.tensorboard import SummaryWriter

    for name in ("n_step", "curve_volumes", "batch_size", "train_frequency", "imitation_states", "imitation_epochs"):
        if getattr(cfg, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    for name in ("extra_patients", "extra_scans", "curve_interval", "augment_compression_mm", "imitation_extra_patients",
                 "imitation_compression_mm", "imitation_rounds", "imitation_round_states", "imitation_round_epochs", "imitation_test_states"):
        if getattr(cfg, name) < 0:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 0, got {getattr(cfg, name)}")
    if not 0.0 <= cfg.demo_epsilon <= 1.0:
        raise SystemExit(f"--demo-epsilon must be in [0, 1], got {cfg.demo_epsilon}")
    if not (len(cfg.press_force) == 2 and 0.0 <= cfg.press_force[0] <= cfg.press_force[1] < math.inf):
        raise SystemExit(f"--press-force is a range LOW HIGH of forces (N) with 0 <= LOW <= HIGH, got {list(cfg.press_force)}")
    if max(cfg.press_force) > 0 and cfg.robot != "none":
        raise SystemExit(f"--press-force is the robot-free simulator's press; --robot {cfg.robot} presses with its own "
                         "(the iiwa's press_force option, 5 N)")
    try:  # before any work, not once the environments stand
        check_priority(cfg.volume_priority, cfg.volume_priority_decay)
    except ConfigurationError as error:
        raise SystemExit(str(error)) from None
    if cfg.volume_priority > 0 and cfg.actors > 0:
        raise SystemExit("--volume-priority draws each reset's volume in the learner's own rollout; it does not go with --actors")
    if cfg.imitation:
        check_imitation(cfg)
    run_dir = Path(cfg.run_dir or cfg.default_run_dir())
    iterations = cfg.resolved_iterations()
    ckpt_path = latest_checkpoint(run_dir) if cfg.resume else None
    if not cfg.resume and latest_checkpoint(run_dir) is not None:
        raise SystemExit(f"{run_dir} already holds a run: pass --resume to continue it or choose another --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    device = resolve_device(cfg.device)
    resolved = {**asdict(cfg), "run_dir": str(run_dir), "iterations": iterations, "interaction_steps": iterations * cfg.train_frequency,
                "device_resolved": str(device), "torch": torch.__version__, "gymnasium": gym.__version__}
    atomic_write_bytes(run_dir / "config.json", json.dumps(resolved, indent=2).encode())
    # -- phase 0 (--imitation): before any seeding, so that the rest is the run that
    # --init-network <run-dir>/imitation would make
    start_network = cfg.init_network
    if cfg.imitation:
        start_network = None if ckpt_path is not None else str(imitate(cfg, run_dir))
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    torch.manual_seed(cfg.seed)

    # -- line 1-3 of Algorithm 1: environments, networks, memory
    pool = None
    if cfg.actors > 0:  # the environments step in Ray actors (Ape-X layout)
        from train.distributed import ActorPool

        pool = ActorPool(cfg)
    envs = make_vector_env(cfg, mode="train") if pool is None else pool
    num_actions = int(envs.single_action_space.n)
    q_net = SonoNet16(cfg.frame_stack, num_actions, cfg.width, dueling=cfg.dueling, head_norm=cfg.head_norm,
                      action_code=cfg.action_code, coord_conv=cfg.coord_conv).to(device)
    if start_network:
        load_initial_network(q_net, start_network)
    if cfg.channels_last:
        q_net.channels_last()
    target_net = copy.deepcopy(q_net).eval()
    optimizer = torch.optim.Adam(q_net.parameters(), lr=cfg.pretrain_lr)
    scaler = torch.amp.GradScaler(device.type) if cfg.amp == "fp16" else None
    frame_shape = tuple(int(n) for n in envs.single_observation_space.shape[1:])  # image rows (+ the action code row)
    replay = ReplayMemory(cfg.buffer_size, frame_shape, cfg.frame_stack, envs.num_envs, seed=cfg.seed)
    act_rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([2, cfg.seed])))
    aug_rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([7, cfg.seed])))
    augmentation = learner_augmentation(cfg)
    augment = None if augmentation is None else (lambda x: augmentation(x.cpu(), aug_rng).to(device))  # noqa: E731
    lr_at = paper_lr_schedule(cfg.lr_boundaries, cfg.lr_values)
    policy = GreedyQPolicy(q_net, device)
    c = {"phase": "demos", "demo_steps": 0, "pretrain_steps": 0, "global_step": 0, "train_steps": 0,
         "pending_updates": 0, "transitions": 0, "episodes": 0, "curve_next": 0}
    recent: list[dict[str, Any]] = []  # last finished training episodes (progress bar)
    rollout = Rollout(envs, seed=cfg.seed, purpose=TRAIN_SEEDS, replay=replay) if pool is None else pool.attach(replay)
    collect = collect_step if pool is None else pool.collect
    # RL episodes only: the expert's demonstrations succeed everywhere and would say nothing
    priority = (VolumePriority(int(envs.get_attr("num_volumes")[0]), cfg.volume_priority, cfg.volume_priority_decay)
                if cfg.volume_priority > 0 else None)

    if ckpt_path is not None:
        state, saved_replay = load_checkpoint(ckpt_path, map_location=device)
        q_net.load_state_dict(state["q_net"])
        target_net.load_state_dict(state["target_net"])
        optimizer.load_state_dict(state["optimizer"])
        c.update(state["counters"])
        if c["phase"] == "rl":
            rollout.priority = priority
        set_rng_state(state["rng"])
        act_rng.bit_generator.state = state["act_rng"]
        if "aug_rng" in state:
            aug_rng.bit_generator.state = state["aug_rng"]
        recent = state["recent"]
        replay = saved_replay if saved_replay is not None else replay
        rollout.replay = replay
        if not rollout.restore(state["rollout"]):
            print("warning: the environments did not rebuild the saved observations exactly "
                  "(non-deterministic environment); training continues from the rebuilt ones", file=sys.stderr)
        obs = rollout.obs
        print(f"resumed {ckpt_path} at phase {c['phase']}, step {c['global_step']}, training step {c['train_steps']}", file=sys.stderr)
    else:
        obs = rollout.reset()
    print(f"SonoNet-16 x{cfg.width}: {count_parameters(q_net):,} parameters; device {device}; run dir {run_dir}", file=sys.stderr)
    # one event directory per phase, each with its own x axis (purged past the checkpoint on resume)
    writers = {
        "demo": SummaryWriter(str(run_dir / "tb" / "demo"), purge_step=c["demo_steps"] if ckpt_path else None),
        "pretrain": SummaryWriter(str(run_dir / "tb" / "pretrain"), purge_step=c["pretrain_steps"] if ckpt_path else None),
        "rl": SummaryWriter(str(run_dir / "tb" / "rl"), purge_step=c["global_step"] if ckpt_path else None),
    }
    writer = writers["rl"]

    def checkpoint(name: str) -> None:
        state = {"q_net": q_net.state_dict(), "target_net": target_net.state_dict(), "optimizer": optimizer.state_dict(),
                 "counters": dict(c), "rng": rng_state(), "act_rng": act_rng.bit_generator.state, "aug_rng": aug_rng.bit_generator.state, "recent": recent,
                 "rollout": rollout.state_dict(), "net_config": q_net.config(), "config": resolved}
        save_checkpoint(run_dir, name, state, replay, keep=cfg.checkpoint_keep)

    def log_episodes(finished: list[dict[str, Any]], prefix: str, step: int) -> None:
        w = writers["demo" if prefix == "demo" else "rl"]
        for ep in finished:
            c["episodes"] += 1
            for key in ("return", "length", "success", "position_error_mm", "orientation_error_deg", "improvement_per_step"):
                w.add_scalar(f"{prefix}/{key}", float(ep[key]), step)
            if ep["confidence"] is not None:
                w.add_scalar(f"{prefix}/confidence", ep["confidence"], step)
        if finished and priority is not None and prefix != "demo":  # the RL phase's draws
            p = priority.probabilities()
            w.add_scalar("volume_priority/max_probability_x_volumes", float(p.max() * p.size), step)
            w.add_scalar("volume_priority/mean_failure_score", float(priority.scores.mean()), step)

    with _StopFlag() as stop:
        # -- line 1: demonstrations of the expert fill the replay memory
        if c["phase"] == "demos":
            expert = ExpertPolicy(cfg.turn_round_deg)
            bar = _progress(cfg.pretrain_demos, c["demo_steps"], "demonstrations", cfg.progress)
            while c["demo_steps"] < cfg.pretrain_demos and not stop.requested:
                n, finished = collect(rollout, act_rng, cfg, expert=expert)
                c["demo_steps"] += n
                c["transitions"] += n
                log_episodes(finished, "demo", c["demo_steps"])
                bar.update(n)
            bar.close()
            if not stop.requested:
                c["phase"] = "pretrain"
                checkpoint(f"pretrain_{0:09d}")

        # -- line 2: pre-training on the demonstrations (DQfD: TD + large margin)
        if c["phase"] == "pretrain":
            bar = _progress(cfg.pretrain_updates, c["pretrain_steps"], "pre-training", cfg.progress, unit="update")
            every = max(1, cfg.checkpoint_interval // cfg.train_frequency)
            while c["pretrain_steps"] < cfg.pretrain_updates and not stop.requested:
                out = dqn_update(q_net, target_net, optimizer, replay, cfg, device, cfg.pretrain_lr, cfg.margin_weight, augment, scaler)
                c["pretrain_steps"] += 1
                if c["pretrain_steps"] % cfg.target_update_interval == 0:
                    target_net.load_state_dict(q_net.state_dict())
                if c["pretrain_steps"] % cfg.log_interval == 0 or c["pretrain_steps"] == cfg.pretrain_updates:
                    for key, value in out.items():
                        writers["pretrain"].add_scalar(f"pretrain/{key}", float(value), c["pretrain_steps"])
                    bar.set_postfix(loss=f"{float(out['loss']):.3f}", agree=f"{float(out.get('expert_agreement', 0)):.2f}")
                if c["pretrain_steps"] % every == 0 and c["pretrain_steps"] < cfg.pretrain_updates:
                    checkpoint(f"pretrain_{c['pretrain_steps']:09d}")
                bar.update(1)
            bar.close()
            if not stop.requested:
                # line 3 and the paper's "replay memory initialised with 5k demonstrations"
                replay.keep_last(cfg.demo_init)
                c["transitions"] = min(c["transitions"], cfg.demo_init)
                target_net.load_state_dict(q_net.state_dict())
                rollout.priority = priority
                obs = rollout.restart()
                c["phase"] = "rl"
                checkpoint(f"step_{0:09d}")
                if cfg.eval_pretrained:  # no RNG of the run is touched
                    pre: dict[str, Any] = {}
                    train_rows = training_volume_evaluation(q_net, cfg, device, cfg.eval_episodes, baselines=False) if cfg.eval_episodes > 0 else None
                    if train_rows is not None:
                        pre["train_volumes"] = train_rows["greedy"]
                        for key in ("success_rate", "position_error_mm", "orientation_error_deg", "improvement_per_step"):
                            writers["pretrain"].add_scalar(f"eval_greedy/{key}", pre["train_volumes"][key], c["pretrain_steps"])
                    if cfg.test_eval and has_test_split(cfg):
                        pre["test"] = protocol_evaluation(q_net, cfg, device, "test", max_volumes=cfg.test_eval_volumes)["greedy"]
                        writers["pretrain"].add_scalar("test_greedy/success_rate", pre["test"]["success_rate"], c["pretrain_steps"])
                        print(f"pre-trained greedy policy on the test split: {pre['test']['success_rate']:.0%} success "
                              f"({pre['test']['successes']}/{pre['test']['cases']})", file=sys.stderr)
                    atomic_write_bytes(run_dir / "eval_pretrained.json", json.dumps(pre, indent=2).encode())

        # -- line 4-29: epsilon-greedy interaction, a training step every K interaction steps
        if c["phase"] == "rl" and not stop.requested:
            total_steps = iterations * cfg.train_frequency
            bar = _progress(total_steps, min(c["global_step"], total_steps), "reinforcement learning", cfg.progress)
            starts = max(cfg.learning_starts, cfg.batch_size)
            t_last, step_last, upd_last = time.perf_counter(), c["global_step"], c["train_steps"]
            out: dict[str, torch.Tensor] = {}
            curve_path = run_dir / "curve.csv"
            if ckpt_path is not None:
                truncate_curve(curve_path, c["curve_next"])
            curve_data: dict[str, list[Any]] = {}
            rl_margin = cfg.expert_label_weight if cfg.expert_labels else 0.0
            while not stop.requested:
                # learning curve: the greedy policy on a subset of the test split and of the training volumes
                if cfg.curve_interval > 0 and has_test_split(cfg) and c["global_step"] >= c["curve_next"]:
                    if not curve_data:
                        from sono_mj.env import default_volumes

                        for split in ("test", "train"):
                            curve_data[split] = default_volumes(cfg.setting, split, cfg.voxel_mm)[: cfg.curve_volumes]
                    rows = []
                    for split, vols in curve_data.items():
                        fig = protocol_evaluation(q_net, cfg, device, split, volumes=vols)["greedy"]
                        rows.append({"global_step": c["global_step"], "train_steps": c["train_steps"], "split": split, **fig})
                        for key in ("success_rate", "position_error_mm", "orientation_error_deg"):
                            writer.add_scalar(f"curve_{split}/{key}", fig[key], c["global_step"])
                    append_curve(curve_path, rows)
                    c["curve_next"] = c["global_step"] + cfg.curve_interval
                    tqdm_write = getattr(bar, "write", print)
                    tqdm_write(f"curve at step {c['global_step']}: test {rows[0]['success_rate']:.0%}, train volumes {rows[1]['success_rate']:.0%}")
                # the training steps owed by the last interaction step (line 21-23), target (24-26)
                while c["pending_updates"] > 0 and c["train_steps"] < iterations:
                    lr = lr_at(c["train_steps"])
                    out = dqn_update(q_net, target_net, optimizer, replay, cfg, device, lr, rl_margin, augment, scaler)
                    c["pending_updates"] -= 1
                    c["train_steps"] += 1
                    if c["train_steps"] % cfg.target_update_interval == 0:
                        target_net.load_state_dict(q_net.state_dict())
                    if c["train_steps"] % cfg.log_interval == 0:
                        now = time.perf_counter()
                        dt = max(now - t_last, 1e-9)
                        for key, value in out.items():
                            writer.add_scalar(f"train/{key}", float(value), c["global_step"])
                        writer.add_scalar("train/lr", lr, c["global_step"])
                        writer.add_scalar("train/epsilon", epsilon_at(c["global_step"], cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps), c["global_step"])
                        writer.add_scalar("perf/steps_per_s", (c["global_step"] - step_last) / dt, c["global_step"])
                        writer.add_scalar("perf/updates_per_s", (c["train_steps"] - upd_last) / dt, c["global_step"])
                        t_last, step_last, upd_last = now, c["global_step"], c["train_steps"]
                if c["train_steps"] >= iterations:
                    break
                # line 12-20: act, observe, store
                eps = epsilon_at(c["global_step"], cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps)
                n, finished = collect(rollout, act_rng, cfg, epsilon=eps, policy=policy, updates=c["train_steps"])
                prev = c["global_step"]
                c["global_step"] += n
                c["transitions"] += n
                log_episodes(finished, "episode", c["global_step"])
                recent = (recent + finished)[-20:]
                if c["transitions"] >= starts:
                    c["pending_updates"] += c["global_step"] // cfg.train_frequency - prev // cfg.train_frequency
                if c["global_step"] // cfg.checkpoint_interval > prev // cfg.checkpoint_interval:
                    checkpoint(f"step_{c['global_step']:09d}")
                bar.update(n)
                if finished or c["global_step"] % 50 < n:
                    succ = np.mean([ep["success"] for ep in recent]) if recent else float("nan")
                    bar.set_postfix(eps=f"{eps:.2f}", loss=f"{float(out.get('loss', float('nan'))):.3f}", succ=f"{succ:.2f}", upd=c["train_steps"])
            bar.close()

        # final checkpoint (also when stopped by a signal)
        if c["phase"] == "rl":
            checkpoint(f"step_{c['global_step']:09d}")
        else:  # stopped by a signal before RL: "demos_..." < "pretrain_..." < "step_..."
            checkpoint(f"{c['phase']}_{max(c['pretrain_steps'], c['demo_steps']):09d}")
    envs.close()
    stopped = stop.requested or c["train_steps"] < iterations
    summary: dict[str, Any] = {"run_dir": str(run_dir), "counters": dict(c), "stopped_early": stopped}
    if cfg.imitation:
        summary["imitation"] = imitation_summary(run_dir / IMITATION_DIR)
    if priority is not None:  # where the RL episodes went
        summary["volume_priority"] = {"episodes": priority.episodes.tolist(), "failure_scores": priority.scores.round(4).tolist()}
    if not stopped:
        atomic_torch_save({"net_config": q_net.config(), "state_dict": q_net.state_dict(),
                           "image_shape": list(cfg.image_shape), "frame_stack": cfg.frame_stack}, run_dir / "q_network.pt")
        t0 = time.perf_counter()
        train_rows = training_volume_evaluation(q_net, cfg, device, cfg.eval_episodes) if cfg.eval_episodes > 0 else None
        if train_rows is not None:
            summary["eval"] = train_rows
            summary["eval_seconds"] = time.perf_counter() - t0
            for name, res in summary["eval"].items():
                for key in ("success_rate", "position_error_mm", "orientation_error_deg", "improvement_per_step"):
                    writer.add_scalar(f"eval_{name}/{key}", res[key], c["global_step"])
        if cfg.test_eval and has_test_split(cfg):
            summary["test"] = protocol_evaluation(q_net, cfg, device, "test", max_volumes=cfg.test_eval_volumes, baselines=True)
            g = summary["test"]["greedy"]
            append_curve(run_dir / "curve.csv", [{"global_step": c["global_step"], "train_steps": c["train_steps"], "split": "test_final", **g}])
            for name, res in summary["test"].items():
                writer.add_scalar(f"test_{name}/success_rate", res["success_rate"], c["global_step"])
        atomic_write_bytes(run_dir / "summary.json", json.dumps(summary, indent=2).encode())
    for w in writers.values():
        w.close()
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    use_headless_gl()  # before mujoco is first imported (robot="iiwa"); a user's MUJOCO_GL stays
    args = vars(build_parser().parse_args(argv))
    explicit = {k: v for k, v in args.items() if v is not None}
    base = None
    if explicit.get("resume"):
        run_dir = Path(explicit.get("run_dir") or resolve_config(explicit).default_run_dir())
        saved = run_dir / "config.json"
        if saved.exists():
            base = json.loads(saved.read_text())
            explicit["run_dir"] = str(run_dir)
    cfg = resolve_config(explicit, base)
    summary = train(cfg)
    print(json.dumps(summary.get("eval", summary["counters"]), indent=2))
    if "test" in summary:
        print(f"\ntest split ({cfg.setting}-patient, {summary['test']['greedy']['cases']} cases, robot {cfg.robot}), "
              "eval.evaluate's protocol:")
        for name, res in summary["test"].items():
            low, high = res["success_ci95"]
            print(f"  {name:7s} success {res['success_rate']:4.0%} ({res['successes']}/{res['cases']}; 95 % interval "
                  f"{low:.0%}-{high:.0%}), "
                  f"final error {res['position_error_mm']:.1f} mm / {res['orientation_error_deg']:.1f} deg")
    return 130 if summary["stopped_early"] else 0


if __name__ == "__main__":
    sys.exit(main())
