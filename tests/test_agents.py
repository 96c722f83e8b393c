"""The committed networks under agents/ load as eval.evaluate loads them, with the image
size they were trained on, and give the greedy action of their own weights."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from eval.policy import load_checkpoint_policy

AGENTS = sorted(p for p in (Path(__file__).resolve().parents[1] / "agents").iterdir() if (p / "q_network.pt").exists())


def test_agents_are_committed() -> None:
    assert {p.name for p in AGENTS} >= {"quick-intra-iiwa-noconf-s0", "dagger-aug-intra-s0", "memory-dagger-intra-s0", "memory-dagger-aug-inter-s0"}


@pytest.mark.parametrize("agent", AGENTS, ids=lambda p: p.name)
def test_agent_loads_with_its_training_image_size(agent: Path) -> None:
    policy = load_checkpoint_policy(agent, threads=None)
    assert tuple(policy.env_kwargs["image_shape"]) == (64, 64)
    # the observation the protocol's environment gives it: its frame stack, and a code row
    # above each image where the network reads the moves (sono_mj.env.coded_frame)
    frames = int(policy.env_kwargs.get("frame_stack", 4))
    rows = 64 + int(bool(policy.env_kwargs.get("action_code", False)))
    assert frames == policy.network.in_channels
    obs = np.random.default_rng(0).integers(0, 255, (frames, rows, 64), dtype=np.uint8)
    action = policy.act(obs, None)
    blob = torch.load(agent / "q_network.pt", map_location="cpu", weights_only=True)
    from train.sononet import SonoNet16

    net = SonoNet16(**blob["net_config"])
    net.load_state_dict(blob["state_dict"])
    with torch.no_grad():
        assert action == int(net.eval()(torch.from_numpy(obs[None])).argmax())


#: A part of an agent's folder name and the config.json field and value it stands for
#: (the README and docs cite the networks by these names).
NAME_PARTS = {"conf": ("conf", True), "noconf": ("conf", False), "iiwa": ("robot", "iiwa"), "none": ("robot", "none")}


@pytest.mark.parametrize("agent", [p for p in AGENTS if (p / "config.json").exists()], ids=lambda p: p.name)
def test_agent_name_says_how_it_was_trained(agent: Path) -> None:
    """A folder named ``...-conf-...`` / ``...-noconf-...`` was trained with / without the
    confidence-aware reward, one named ``...-iiwa-...`` / ``...-none-...`` (its RL phase)
    with the arm in the loop / with ``robot="none"``."""
    config = json.loads((agent / "config.json").read_text())
    for part in agent.name.split("-"):
        if part in NAME_PARTS:
            field, value = NAME_PARTS[part]
            assert config.get(field) == value, f"{agent.name}: config.json has {field}={config.get(field)!r}"
