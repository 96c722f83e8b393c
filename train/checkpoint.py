"""Atomic checkpoints of a training run.

A checkpoint is a directory ``<run>/checkpoints/step_<n>/`` holding ``state.pt`` (network,
target network, optimiser, counters, RNG states, environment bookkeeping: everything but
the replay memory) and ``replay/meta.json``, the manifest of the replay memory. The
memory itself is written in chunks (:meth:`train.replay.ReplayMemory.save_chunks`): each
checkpoint adds one file under ``<run>/checkpoints/replay_chunks/`` with only the slots
written since the previous checkpoint, and its manifest names the chunks that rebuild
the memory exactly. It is written under a temporary name, fsynced and renamed into place
with ``os.replace``; then the text file ``<run>/checkpoints/latest`` is replaced (again
write-to-temporary + ``os.replace``) to name it. A run killed at any moment therefore
leaves ``latest`` naming a complete checkpoint; older ones beyond ``keep`` are deleted
only after the switch, and then the chunks no remaining checkpoint names. Checkpoints
written before chunks (a whole ``replay/`` directory of ``.npy`` arrays) still load.

The trained network of a run, ``<run>/q_network.pt``, and the networks inside checkpoints
are read by one loader, :func:`load_trained_network` (the trainer, the evaluation and the
renderer use it).
"""

from __future__ import annotations

import io
import json
import os
import random
import shutil
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np
import torch

from sono_mj.exceptions import ConfigurationError
from train.replay import ReplayMemory, fsync_path, remove_unreferenced_chunks
from train.sononet import SonoNet16

LATEST = "latest"
#: Directory (under ``<run>/checkpoints``) of the replay memory's chunk files.
CHUNKS = "replay_chunks"


def atomic_write(path: str | Path, write: Callable[[BinaryIO], Any]) -> None:
    """Create ``path`` with ``write(file)`` so that readers see either the old or the new
    file: written under a temporary name beside it, fsynced, renamed into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_path(path.parent)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_write`)."""
    atomic_write(path, lambda fh: fh.write(data))


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` through :func:`atomic_write_bytes`."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def rng_state() -> dict:
    """States of the global generators (Python, NumPy, torch CPU and CUDA)."""
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Inverse of :func:`rng_state`."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(run_dir: str | Path, name: str, state: dict, replay: ReplayMemory | None, keep: int = 2) -> Path:
    """Write checkpoint ``name`` atomically and point ``latest`` at it.

    Args:
        run_dir: the run directory.
        name: checkpoint directory name (e.g. ``step_000001000``).
        state: picklable state (tensors, numbers, NumPy arrays, RNG states).
        replay: the replay memory, or None.
        keep: complete checkpoints to keep (the newest ones).
    Returns:
        The checkpoint directory.
    """
    root = Path(run_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = root / name
    tmp = root / f".tmp-{name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    with open(tmp / "state.pt", "wb") as fh:
        torch.save(state, fh)
        fh.flush()
        os.fsync(fh.fileno())
    if replay is not None:
        replay.save_chunks(tmp / "replay", root / CHUNKS)  # fsyncs the chunk and the manifest
    fsync_path(tmp)
    if final.exists():  # same name written again (e.g. a resumed run ending at the same step)
        old = root / f".old-{name}-{os.getpid()}"
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    fsync_path(root)
    atomic_write_bytes(root / LATEST, name.encode())
    complete = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and p.name != CHUNKS)
    for old in complete[:-keep] if keep > 0 else []:
        if old.name != name:
            shutil.rmtree(old, ignore_errors=True)
    remaining = [p for p in root.iterdir() if p.is_dir() and p.name != CHUNKS]  # temporaries of other writers too
    remove_unreferenced_chunks(root / CHUNKS, [p / "replay" / "meta.json" for p in remaining])
    return final


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The checkpoint ``latest`` names, or None when the run has none."""
    root = Path(run_dir) / "checkpoints"
    try:
        name = (root / LATEST).read_text().strip()
    except FileNotFoundError:
        return None
    path = root / name
    return path if (path / "state.pt").exists() else None


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[dict, ReplayMemory | None]:
    """``(state, replay)`` of a checkpoint directory written by :func:`save_checkpoint`.

    The state is our own file, so it is unpickled with ``weights_only=False`` (it holds
    NumPy arrays and RNG states); only load checkpoints you wrote.
    """
    path = Path(path)
    state = torch.load(path / "state.pt", map_location=map_location, weights_only=False)
    replay = ReplayMemory.load(path / "replay") if (path / "replay").exists() else None
    return state, replay


#: The network file of a finished run (train.dqn, train.supervised):
#: ``{"net_config", "state_dict", "image_shape", "frame_stack"}``.
NETWORK_FILE = "q_network.pt"


def _require(blob: Any, keys: tuple[str, ...], where: Path) -> None:
    missing = [k for k in keys if not isinstance(blob, dict) or k not in blob]
    if missing:
        raise ConfigurationError(f"{where}: not a sono-mj network or checkpoint file (missing {', '.join(missing)})")


def load_trained_network(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[SonoNet16, dict[str, Any]]:
    """The Q-network of a run and the settings it was trained with: the one loader of the
    one format that train.dqn and train.supervised write.

    ``path``: a run directory (its ``q_network.pt``, else its ``checkpoints/latest``), a
    ``q_network.pt`` file (keys ``net_config``, ``state_dict``, ``image_shape``,
    ``frame_stack``), or a checkpoint directory / its ``state.pt`` (keys ``net_config``,
    ``q_net``, ``config``). Returns the network in eval mode and ``settings``: the run's
    configuration (the run's ``config.json`` beside a ``q_network.pt``, a checkpoint's
    own ``config``) with ``image_shape`` (a tuple) and ``frame_stack`` where known.
    Anything else is a :class:`~sono_mj.exceptions.ConfigurationError` naming the file.
    """
    path = Path(path)
    if path.is_file() and path.name == "state.pt":
        path = path.parent
    if path.is_dir() and not (path / "state.pt").exists():
        if (path / NETWORK_FILE).exists():
            path = path / NETWORK_FILE
        else:
            ckpt = latest_checkpoint(path)
            if ckpt is None:
                raise FileNotFoundError(f"{path}: no {NETWORK_FILE} and no checkpoints/latest")
            path = ckpt
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such network file or checkpoint")
    if path.is_dir():
        where = path / "state.pt"
        state = torch.load(where, map_location=map_location, weights_only=False)
        _require(state, ("net_config", "q_net"), where)
        net_config, weights, settings = state["net_config"], state["q_net"], dict(state.get("config") or {})
    else:
        where = path
        blob = torch.load(where, map_location=map_location, weights_only=True)
        _require(blob, ("net_config", "state_dict"), where)
        net_config, weights = blob["net_config"], blob["state_dict"]
        run_config = where.parent / "config.json"
        settings = json.loads(run_config.read_text()) if run_config.is_file() else {}
        settings.update({k: blob[k] for k in ("image_shape", "frame_stack") if k in blob})
    network = SonoNet16(**net_config)
    try:
        network.load_state_dict(weights)
    except RuntimeError as err:
        raise ConfigurationError(f"{where}: the weights do not fit SonoNet16({net_config}): {err}") from err
    if settings.get("image_shape") is not None:
        settings["image_shape"] = tuple(int(n) for n in settings["image_shape"])
    settings.setdefault("frame_stack", network.in_channels)
    if network.action_code:  # the network reads the env's action-code row: the env must write it
        settings["action_code"] = True
    return network.eval(), settings
