"""Policies as the evaluation sees them: baselines and trained Q-networks.

An :class:`EvalPolicy` has a ``label`` (the table's row name), ``env_kwargs`` (environment
settings it needs, e.g. the image size a checkpoint was trained on), ``reset(seed)``
called before each test case, and ``act(obs, env) -> int``.

* :class:`ExpertPolicy` -- the paper's oracle (``env.unwrapped.expert_action()``);
* :class:`RandomPolicy` -- uniform actions, reseeded per case;
* :class:`QNetworkPolicy` -- greedy actions of a SonoNet-16 Q-network loaded by
  :func:`load_checkpoint_policy` from a training run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sono_mj import policies
from sono_mj.task import NUM_ACTIONS


class EvalPolicy(Protocol):
    label: str
    env_kwargs: dict[str, Any]

    def reset(self, seed: int) -> None: ...

    def act(self, obs: np.ndarray, env: Any) -> int: ...


class ExpertPolicy:
    """The oracle that knows the goal (:class:`sono_mj.policies.ExpertPolicy`), labelled."""

    def __init__(self, label: str = "Expert (oracle)") -> None:
        self.label = label
        self.env_kwargs: dict[str, Any] = {}
        self._policy = policies.ExpertPolicy()

    def reset(self, seed: int) -> None:
        pass

    def act(self, obs: np.ndarray, env: Any) -> int:
        return int(self._policy(obs, env))


class RandomPolicy:
    """Uniform random actions (:class:`sono_mj.policies.RandomPolicy`); ``reset(seed)``
    makes every case reproducible."""

    def __init__(self, label: str = "Random", num_actions: int = NUM_ACTIONS) -> None:
        self.label = label
        self.env_kwargs: dict[str, Any] = {}
        self.num_actions = int(num_actions)
        self._policy = policies.RandomPolicy(self.num_actions, seed=0)

    def reset(self, seed: int) -> None:
        self._policy = policies.RandomPolicy(self.num_actions, seed=seed)

    def act(self, obs: np.ndarray, env: Any) -> int:
        return int(self._policy(obs, env))


class QNetworkPolicy:
    """Greedy policy of a Q-network ``(B, frames, H, W) uint8 -> (B, actions)``."""

    def __init__(self, network: Any, label: str = "SonoRL", env_kwargs: dict[str, Any] | None = None, device: str = "cpu",
                 threads: int | None = 1) -> None:
        """``threads``: torch CPU threads for inference (process-wide; None leaves torch's
        default). One is fastest for batch-1 forward passes and robust on a busy machine:
        with two threads on two shared cores OpenMP's spin-waiting made a forward pass
        take 0.25-0.35 s instead of 2.4 ms."""
        import torch

        if threads is not None and str(device).startswith("cpu"):
            torch.set_num_threads(int(threads))
        self.label = label
        self.env_kwargs = dict(env_kwargs or {})
        self.device = torch.device(device)
        self.network = network.to(self.device).eval()
        self.last_q: np.ndarray | None = None

    def reset(self, seed: int) -> None:
        self.last_q = None

    def act(self, obs: np.ndarray, env: Any) -> int:
        import torch

        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs)[None], device=self.device)
            q = self.network(x)[0].float().cpu().numpy()
        self.last_q = q
        return int(np.argmax(q))


# -- checkpoints ------------------------------------------------------------------------
#: Environment settings of a run that a checkpoint's policy needs (the rest stay the table's).
_ENV_SETTINGS = ("image_shape", "frame_stack", "probe", "action_code")


def checkpoint_env_kwargs(settings: dict[str, Any]) -> dict[str, Any]:
    """The environment keyword arguments a trained network needs, from its run settings
    (:func:`train.checkpoint.load_trained_network`); options left at the env's default
    (no action code) are omitted."""
    return {k: settings[k] for k in _ENV_SETTINGS if settings.get(k) not in (None, False)}


def load_checkpoint_policy(path: str | Path, label: str | None = None, device: str = "cpu", threads: int | None = 1) -> QNetworkPolicy:
    """A greedy :class:`QNetworkPolicy` from a run of ``train/``.

    ``path``: a run directory (its ``q_network.pt``, else ``checkpoints/latest``), a
    checkpoint directory or a ``.pt`` file written by ``train/``, loaded by
    :func:`train.checkpoint.load_trained_network` (the one loader of that format). The
    environment settings the network was trained with (image shape, frame stack, probe)
    come with it. The default label is ``SonoRL w/ conf`` or ``SonoRL w/o conf`` after the
    run's ``conf`` flag (the directory's name when the run recorded none).
    """
    from train.checkpoint import load_trained_network

    network, settings = load_trained_network(path, map_location=device)
    if label is None:
        label = "SonoRL w/ conf" if settings.get("conf") else ("SonoRL w/o conf" if "conf" in settings else Path(path).name)
    return QNetworkPolicy(network, label=label, env_kwargs=checkpoint_env_kwargs(settings), device=device, threads=threads)


def parse_checkpoint_spec(spec: str) -> tuple[str | None, str]:
    """``"label=PATH"`` -> ``(label, PATH)``; a bare ``PATH`` -> ``(None, PATH)``."""
    if "=" in spec:
        label, path = spec.split("=", 1)
        if label.strip() and not Path(spec).exists():
            return label.strip(), path.strip()
    return None, spec


def make_baseline(name: str) -> EvalPolicy:
    """``"expert"`` or ``"random"``."""
    if name == "expert":
        return ExpertPolicy()
    if name == "random":
        return RandomPolicy()
    raise ValueError(f"policy must be 'expert' or 'random', got {name!r}")
