"""Distributed experience for ``train.dqn`` on Ray (the Ape-X layout: many actors, one
learner, one replay memory).

    python -m train.dqn --robot iiwa --conf --preset quick --actors 4 [--address auto|ray://HOST:PORT]

:class:`ActorPool` stands where the trainer's :class:`train.dqn.Rollout` stands: ``--actors
N`` starts N Ray actors (:class:`ExperienceActor`, one CPU each), each stepping its own
``--num-envs`` environments (robot, confidence map and all, the maps on one thread) through
the trainer's own :func:`train.dqn.collect_step` -- the one collection code path, the same
function the single-process trainer calls -- into a :class:`TransitionRecorder` that
ships the transitions to the learner; the learner writes them into its replay memory, one
stream per actor environment (environment ``i`` of actor ``a`` is stream ``a * E + i``).

Schedule. Every actor always has one request of ``--actor-chunk`` steps (per environment)
in flight; the learner takes whichever request finishes first, stores it, makes the
training steps the paper's ratio owes (one per ``--train-frequency`` = 10 interaction
steps of the global count) and sends that actor its next request. So the learner waits
for the actors when they are slow, and the actors wait for the learner (their next
request is not sent) when it is slow; the global ratio is exact and each actor is at most
one chunk ahead.

Networks. Each request carries the learner's weights when they changed: they are
published (``ray.put``, once for all actors) every ``--actor-sync`` = K training steps.

Exploration: the paper's epsilon schedule on the *global* interaction count (each request
carries ``epsilon_at(global step)``), not Ape-X's fixed per-actor epsilons
``eps_i = 0.4 ** (1 + 7 i / (N - 1))``: the paper's schedule is part of the method being
reproduced, it keeps ``--actors N`` comparable with ``--num-envs N`` (the same exploration
at the same global step), and Ape-X's spread of fixed epsilons was designed for hundreds
of actors with prioritised replay, with no decay to anneal.

Determinism. Each actor environment follows the seeded episodes of the same global
environment index of a ``--num-envs N*E`` run (``episode_seed(.., seed, a * E + i, e)``)
and each actor draws its actions from its own seeded generator, but which network version
an actor acts with and the order in which chunks reach the replay memory depend on timing:
distributed runs are not bit-reproducible. ``--resume`` restores the learner exactly
(networks, optimiser, counters, replay memory) and starts the actors on fresh episodes.
"""

from __future__ import annotations

import os
import sys
from dataclasses import asdict
from functools import partial
from typing import Any

import numpy as np

from train.replay import ReplayMemory

#: An operation on the replay memory recorded in an actor: ("start", stream, obs (k, H, W))
#: or ("add", stream, action, reward, terminated, newest frame (H, W), expert action).
Op = tuple


def connect(address: str | None = None, num_cpus: int | None = None) -> bool:
    """Join Ray: the running session, the cluster at ``address`` (``auto``,
    ``ray://HOST:PORT``) or, by default, a new local cluster on this machine. Returns
    whether this call started the session (its caller shuts it down)."""
    import ray

    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        # workers start on demand: prestarted ones compete with the GCS and the raylet for the
        # cores, and on a busy 2-core machine the node then misses Ray's 30 s start-up deadline
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                 _system_config={"enable_worker_prestart": False, "prestart_worker_first_driver": False})
    return True


class TransitionRecorder:
    """Stands for the replay memory in an actor: :class:`train.dqn.Rollout` calls
    :meth:`start_episode` / :meth:`add` on it as on :class:`~train.replay.ReplayMemory`; it
    keeps the calls in order (of ``add`` only the newest frame, all the memory stores) for
    :func:`apply_ops` on the learner."""

    def __init__(self) -> None:
        self.ops: list[Op] = []

    def start_episode(self, stream: int, obs: np.ndarray) -> None:
        self.ops.append(("start", int(stream), np.array(obs, dtype=np.uint8)))

    def add(self, stream: int, action: int, reward: float, terminated: bool, next_obs: np.ndarray, expert_action: int = -1) -> None:
        self.ops.append(("add", int(stream), int(action), float(reward), bool(terminated), np.array(next_obs[-1], dtype=np.uint8),
                         int(expert_action)))

    def drain(self) -> list[Op]:
        ops, self.ops = self.ops, []
        return ops


def apply_ops(replay: ReplayMemory, ops: list[Op], offset: int) -> int:
    """Replay an actor's recorded calls on the learner's memory, its stream ``s`` as
    ``offset + s``; returns the transitions added. ``ReplayMemory.add`` stores only
    ``next_obs[-1]``, so the newest frame stands for the whole stack (a broadcast view)."""
    added = 0
    stack = (replay.frame_stack,)
    for op in ops:
        if op[0] == "start":
            replay.start_episode(offset + op[1], op[2])
        else:
            _, stream, action, reward, terminated, frame, expert = op
            replay.add(offset + stream, action, reward, terminated, np.broadcast_to(frame, stack + frame.shape), expert)
            added += 1
    return added


class ExperienceActor:
    """One Ray actor: ``cfg.num_envs`` environments in this process (a synchronous vector
    env, confidence maps on one thread), a CPU copy of the Q-network, its own seeded action
    generator, and :func:`train.dqn.collect_step` to act."""

    def __init__(self, cfg_fields: dict[str, Any], index: int) -> None:
        import torch
        from gymnasium.vector import AutoresetMode, SyncVectorEnv

        from sono_mj.backends import use_headless_gl
        from train.dqn import TRAIN_SEEDS, Config, Rollout, _make_env, env_kwargs

        use_headless_gl()
        torch.set_num_threads(1)
        self.cfg = Config(**cfg_fields)
        n = self.cfg.num_envs
        kwargs = env_kwargs(self.cfg, "train", n)
        if self.cfg.conf:
            kwargs["confidence_options"] = {"parallel": False}  # one core per actor
        self.envs = SyncVectorEnv([partial(_make_env, self.cfg.env_id, kwargs) for _ in range(n)],
                                  autoreset_mode=AutoresetMode.DISABLED)
        self.recorder = TransitionRecorder()
        # environment i of actor `index` follows the episodes of global environment index * n + i
        self.rollout = Rollout(self.envs, seed=self.cfg.seed + index * n, purpose=TRAIN_SEEDS, replay=self.recorder)  # type: ignore[arg-type]
        self.rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([2, self.cfg.seed, index + 1])))
        self.policy: Any = None
        self.expert: Any = None

    def spaces(self) -> tuple[Any, Any]:
        return self.envs.single_action_space, self.envs.single_observation_space

    def start(self, episode: list[int] | None, advance: bool) -> dict[str, Any]:
        """Begin fresh episodes (``episode``: the episode counters to continue from;
        ``advance``: end the current ones first, as :meth:`Rollout.restart`)."""
        if episode is not None:
            self.rollout.episode = np.asarray(episode, dtype=np.int64).copy()
        if advance:
            self.rollout.restart()
        else:
            self.rollout.reset()
        return {"ops": self.recorder.drain(), "episode": self.rollout.episode.tolist()}

    def run(self, steps: int, mode: str, epsilon: float, weights: dict[str, Any] | None) -> dict[str, Any]:
        """``steps`` collection steps of every environment: ``mode`` "expert"
        (demonstrations) or "agent" (epsilon-greedy on the latest weights)."""
        from sono_mj.policies import ExpertPolicy
        from train.dqn import GreedyQPolicy, collect_step
        from train.sononet import SonoNet16

        import torch

        if weights is not None:
            net = SonoNet16(**weights["net_config"])
            net.load_state_dict(weights["state_dict"])
            self.policy = GreedyQPolicy(net.eval(), torch.device("cpu"))
        if mode == "expert" and self.expert is None:
            self.expert = ExpertPolicy(self.cfg.turn_round_deg)
        finished: list[dict[str, Any]] = []
        for _ in range(int(steps)):
            if mode == "expert":
                finished += collect_step(self.rollout, self.rng, self.cfg, expert=self.expert)[1]
            else:
                finished += collect_step(self.rollout, self.rng, self.cfg, epsilon=epsilon, policy=self.policy)[1]
        return {"ops": self.recorder.drain(), "finished": finished, "steps": int(steps) * self.cfg.num_envs,
                "episode": self.rollout.episode.tolist()}

    def close(self) -> None:
        self.envs.close()


class ActorPool:
    """The learner's side: N :class:`ExperienceActor` on Ray in place of the trainer's
    :class:`~train.dqn.Rollout` (the methods ``train.dqn.train`` calls: :meth:`reset`,
    :meth:`restart`, :meth:`state_dict`, :meth:`restore`, :meth:`collect`, :meth:`close`,
    and ``num_envs`` / ``single_*_space`` of a vector env). See the module docstring."""

    def __init__(self, cfg: Any) -> None:
        import ray

        if cfg.actors < 1 or cfg.actor_chunk < 1 or cfg.actor_sync < 1:
            raise SystemExit(f"--actors, --actor-chunk and --actor-sync must be >= 1, got {cfg.actors}, {cfg.actor_chunk}, {cfg.actor_sync}")
        self.cfg = cfg
        # a local cluster gets a logical CPU per actor even on fewer cores (they then share them)
        self.started_ray = connect(cfg.address, None if cfg.address else max(os.cpu_count() or 1, cfg.actors))
        cpus = ray.cluster_resources().get("CPU", 0)
        if cpus < cfg.actors:
            raise SystemExit(f"--actors {cfg.actors}: the Ray cluster has {cpus:g} CPUs, one per actor is needed")
        if not cfg.address and cfg.actors > (os.cpu_count() or 1):
            print(f"--actors {cfg.actors} on {os.cpu_count()} cores: the actors and the learner share them", file=sys.stderr)
        remote = ray.remote(num_cpus=1)(ExperienceActor)
        self.actors = [remote.remote(asdict(cfg), a) for a in range(cfg.actors)]
        self.per_actor = int(cfg.num_envs)
        self.num_envs = cfg.actors * self.per_actor  # replay streams
        self.single_action_space, self.single_observation_space = ray.get(self.actors[0].spaces.remote())
        self.replay: ReplayMemory | None = None
        self.obs = None  # observations stay in the actors
        self.episode = np.zeros(self.num_envs, dtype=np.int64)
        self.inflight: dict[Any, int] = {}  # request -> actor index
        self.weights_ref: Any = None
        self.version = 0
        self.actor_version = [-1] * cfg.actors
        self.synced_at = -(10**18)
        self.transitions_per_actor = [0] * cfg.actors

    def attach(self, replay: ReplayMemory) -> "ActorPool":
        self.replay = replay
        return self

    def _streams(self, a: int) -> slice:
        return slice(a * self.per_actor, (a + 1) * self.per_actor)

    def _apply(self, a: int, result: dict[str, Any]) -> None:
        assert self.replay is not None, "attach() the replay memory first"
        self.transitions_per_actor[a] += apply_ops(self.replay, result["ops"], a * self.per_actor)
        self.episode[self._streams(a)] = result["episode"]

    def _drain(self) -> None:
        """Store every request still in flight (nothing an actor stepped is dropped: a
        gap would join two pieces of an episode in the replay memory)."""
        import ray

        for ref, a in list(self.inflight.items()):
            self._apply(a, ray.get(ref))
        self.inflight.clear()

    def _start(self, advance: bool, episode: np.ndarray | None = None) -> None:
        import ray

        self._drain()
        refs = [actor.start.remote(None if episode is None else episode[self._streams(a)].tolist(), advance)
                for a, actor in enumerate(self.actors)]
        for a, result in enumerate(ray.get(refs)):
            self._apply(a, result)

    # -- the Rollout interface
    def reset(self) -> None:
        self._start(advance=False)

    def restart(self) -> None:
        self._start(advance=True)

    def state_dict(self) -> dict[str, Any]:
        return {"episode": self.episode.copy(), "actors": self.cfg.actors, "obs": None}

    def restore(self, state: dict[str, Any]) -> bool:
        """Fresh episodes after the saved ones (the actors' episodes in flight are not
        rebuilt: a distributed run resumes the learner exactly, not the actors); False."""
        episode = np.asarray(state.get("episode", []), dtype=np.int64)
        if episode.shape != (self.num_envs,):
            episode = np.zeros(self.num_envs, dtype=np.int64)
        print(f"--actors {self.cfg.actors}: the actors start new episodes after the checkpoint's", file=sys.stderr)
        self._start(advance=True, episode=episode)
        return False

    def collect(self, rollout: Any, act_rng: Any, cfg: Any, epsilon: float | None = None, policy: Any = None,
                expert: Any = None, updates: int = 0) -> tuple[int, list[dict[str, Any]]]:
        """:func:`train.dqn.collect_step`'s contract for the pool: every idle actor gets a
        request (the learner's weights when they are newer than the actor's), then the
        first finished request is stored. Returns its interaction steps and finished
        episodes (``env``: the replay stream)."""
        import ray

        if policy is not None and updates - self.synced_at >= cfg.actor_sync:
            net = policy.q_net
            state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
            self.weights_ref = ray.put({"net_config": net.config(), "state_dict": state})
            self.version += 1
            self.synced_at = updates
        mode = "expert" if expert is not None else "agent"
        busy = set(self.inflight.values())
        for a, actor in enumerate(self.actors):
            if a in busy:
                continue
            weights = None
            if mode == "agent" and self.actor_version[a] != self.version:
                weights, self.actor_version[a] = self.weights_ref, self.version
            ref = actor.run.remote(cfg.actor_chunk, mode, 0.0 if epsilon is None else float(epsilon), weights)
            self.inflight[ref] = a
        (ref,), _ = ray.wait(list(self.inflight), num_returns=1)
        a = self.inflight.pop(ref)
        result = ray.get(ref)
        self._apply(a, result)
        for ep in result["finished"]:
            ep["env"] = a * self.per_actor + int(ep["env"])
        return result["steps"], result["finished"]

    def close(self) -> None:
        import ray

        for actor in self.actors:
            ray.kill(actor)
        self.actors = []
        self.inflight.clear()
        if self.started_ray:
            ray.shutdown()
