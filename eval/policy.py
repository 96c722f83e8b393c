"""Policies as the evaluation sees them: baselines and trained Q-networks.

An :class:`EvalPolicy` has a ``label`` (the table's row name), ``env_kwargs`` (environment
settings it needs, e.g. the image size a checkpoint was trained on), ``reset(seed)``
called before each test case, and ``act(obs, env) -> int``.

* :class:`ExpertPolicy` -- the paper's oracle (``env.unwrapped.expert_action()``);
* :class:`RandomPolicy` -- uniform actions, reseeded per case;
* :class:`QNetworkPolicy` -- greedy actions of a SonoNet-16 Q-network loaded by
  :func:`load_checkpoint_policy` from a training checkpoint.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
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
_NETWORK_KEYS = ("q_net", "q_network", "online", "online_network", "network", "model", "q", "policy", "net", "state_dict", "model_state_dict")
_CONFIG_KEYS = ("config", "args", "cfg", "hparams", "hyperparameters", "options")


def _is_state_dict(obj: Any) -> bool:
    import torch

    return isinstance(obj, Mapping) and len(obj) > 0 and all(isinstance(v, torch.Tensor) for v in obj.values())


def _find_state_dict(state: Any) -> Mapping[str, Any]:
    if _is_state_dict(state):
        return state
    if isinstance(state, Mapping):
        for key in _NETWORK_KEYS:
            if key in state and _is_state_dict(state[key]):
                return state[key]
        for key, value in state.items():  # any nested state dict that looks like SonoNet
            if _is_state_dict(value) and any(k.endswith("weight") for k in value) and "target" not in str(key):
                return value
    raise ValueError("no Q-network state dict found in the checkpoint (looked for keys " + ", ".join(_NETWORK_KEYS) + ")")


def _find_config(state: Any) -> dict[str, Any]:
    config: dict[str, Any] = {}
    if not isinstance(state, Mapping):
        return config
    for key in _CONFIG_KEYS:
        value = state.get(key)
        if isinstance(value, Mapping):
            config.update(value)
        elif value is not None and hasattr(value, "__dict__"):
            config.update(vars(value))
    return config


def resolve_checkpoint_file(path: str | Path) -> Path:
    """The ``state.pt`` (or ``.pt`` file) of a checkpoint given as a file, a checkpoint
    directory or a run directory (its ``checkpoints/latest``)."""
    path = Path(path)
    if path.is_file():
        return path
    if (path / "state.pt").is_file():
        return path / "state.pt"
    try:
        from train.checkpoint import latest_checkpoint

        latest = latest_checkpoint(path)
    except ImportError:
        latest = None
    if latest is not None:
        return latest / "state.pt"
    candidates = sorted(path.glob("*.pt")) if path.is_dir() else []
    if candidates:
        return candidates[-1]
    raise FileNotFoundError(f"{path}: not a checkpoint file, checkpoint directory or run directory with checkpoints/latest")


def network_from_state_dict(state_dict: Mapping[str, Any], config: Mapping[str, Any] | None = None) -> Any:
    """Rebuild :class:`train.sononet.SonoNet16` from its weights (width, frames and
    actions are read off the tensor shapes)."""
    from train.sononet import SonoNet16

    config = dict(config or {})
    convs = [(k, v) for k, v in state_dict.items() if k.endswith("weight") and getattr(v, "ndim", 0) == 4]
    if not convs:
        raise ValueError("the state dict holds no convolution weights")
    first, last = convs[0][1], convs[-1][1]
    in_channels = int(first.shape[1])
    num_outputs = int(last.shape[0])
    width = float(config.get("width", config.get("network_width", first.shape[0] / 16.0)))
    network = SonoNet16(in_channels=in_channels, num_outputs=num_outputs, width=width)
    network.load_state_dict(dict(state_dict), strict=True)
    return network


def _env_kwargs_from_config(config: Mapping[str, Any], in_channels: int) -> dict[str, Any]:
    kwargs: dict[str, Any] = {"frame_stack": in_channels}
    env_cfg = config.get("env_kwargs") or config.get("env") or {}
    if isinstance(env_cfg, Mapping):
        for key in ("image_shape", "probe", "probe_options", "frame_stack"):
            if key in env_cfg:
                kwargs[key] = env_cfg[key]
    for key in ("image_shape", "probe"):
        if key in config and config[key] is not None:
            kwargs[key] = config[key]
    if "image_size" in config and "image_shape" not in kwargs and config["image_size"]:
        size = config["image_size"]
        kwargs["image_shape"] = tuple(size) if isinstance(size, (list, tuple)) else (int(size), int(size))
    if "image_shape" in kwargs:
        kwargs["image_shape"] = tuple(int(n) for n in kwargs["image_shape"])
    return kwargs


def _read_run_config(path: Path, device: str) -> dict[str, Any]:
    """The training configuration stored with a checkpoint: the run's ``config.json``,
    updated by the ``config`` of a checkpoint's ``state.pt`` or ``q_network.pt``'s image
    shape / frame stack."""
    import torch

    config: dict[str, Any] = {}
    path = Path(path)
    # the run's config.json (train.dqn writes one per run directory)
    for folder in ([path] if path.is_dir() else []) + list(path.parents)[:3]:
        if (folder / "config.json").is_file():
            try:
                config.update(json.loads((folder / "config.json").read_text()))
            except (OSError, json.JSONDecodeError):
                pass
            break
    file = resolve_checkpoint_file(path)
    try:
        state = torch.load(file, map_location=device, weights_only=False)
    except Exception:  # noqa: BLE001  (unreadable extras only cost the env settings)
        return config
    config.update(_find_config(state))  # the checkpoint's own copy wins
    if isinstance(state, Mapping):
        for key in ("image_shape", "frame_stack", "probe"):
            if key in state and key not in config:
                config[key] = state[key]
        if "net_config" in state and isinstance(state["net_config"], Mapping):
            config.setdefault("width", state["net_config"].get("width"))
    return config


def load_checkpoint_policy(path: str | Path, label: str | None = None, device: str = "cpu", threads: int | None = 1) -> QNetworkPolicy:
    """A greedy :class:`QNetworkPolicy` from a checkpoint of ``train/``.

    ``path``: a run directory (its ``q_network.pt``, else ``checkpoints/latest``), a
    checkpoint directory (``state.pt``) or a ``.pt`` file. The network is loaded with
    :func:`train.dqn.load_q_network`; when that is not available (or cannot read the
    file) the state dict is found in the file and SonoNet-16 rebuilt from its tensor
    shapes. The environment settings the network was trained with (image shape, frame
    stack, probe) come from the stored run configuration. The default label is
    ``SonoRL w/ conf`` or ``SonoRL w/o conf`` after the run's ``conf`` flag.
    """
    import torch

    path = Path(path)
    file = path / "q_network.pt" if path.is_dir() and (path / "q_network.pt").exists() else resolve_checkpoint_file(path)
    config = _read_run_config(path if path.is_dir() else file, device)
    network = None
    try:
        from train.dqn import load_q_network

        network = load_q_network(path, map_location=device)
    except (ImportError, KeyError, RuntimeError, FileNotFoundError):
        network = None
    if network is None:
        state = torch.load(file, map_location=device, weights_only=False)
        network = network_from_state_dict(_find_state_dict(state), config)
    if label is None:
        label = "SonoRL w/ conf" if config.get("conf") else ("SonoRL w/o conf" if "conf" in config else path.name)
    env_kwargs = _env_kwargs_from_config(config, int(getattr(network, "in_channels", 4)))
    return QNetworkPolicy(network, label=label, env_kwargs=env_kwargs, device=device, threads=threads)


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
