"""eval.states: every network is scored on the same states, and the figures are the
expert's own labels counted by hand."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import sono_mj  # noqa: F401
from eval.states import markdown, score_networks
from sono_mj.phantom import phantom_volumes
from train.sononet import SonoNet16
from train.supervised import collect_states


def _always(action: int, image_shape: tuple[int, int], path: Path) -> str:
    """A network whose greedy action is always ``action`` (the output batch norm's bias)."""
    net = SonoNet16(4, 10, 0.25).eval()
    with torch.no_grad():
        net.adaptation[-1].bias.zero_()
        net.adaptation[-1].bias[action] = 1e3
    torch.save({"net_config": net.config(), "state_dict": net.state_dict(), "image_shape": list(image_shape), "frame_stack": 4}, path)
    return str(path)


def test_constant_networks_score_the_share_of_their_action_among_the_expert_labels(tmp_path: Path) -> None:
    volumes = phantom_volumes(1, voxel_mm=2.0)
    specs = [f"up={_always(2, (32, 32), tmp_path / 'a.pt')}", f"small={_always(5, (24, 24), tmp_path / 'b.pt')}"]
    results = score_networks(specs, states=80, seed=3, voxel_mm=2.0, progress=False, volumes=volumes)
    env = gym.make("SonoMJ/ProbeNav-v0", volumes=volumes, image_shape=(32, 32), mode="train")
    expert = collect_states(env, 80, None, 0.5, 3, progress=False)["expert"]  # the same episodes
    assert [r["label"] for r in results] == ["up", "small"]
    assert results[0]["metrics"]["accuracy"] == np.mean(expert == 2)
    assert results[1]["metrics"]["accuracy"] == np.mean(expert == 5)  # other image size, same poses
    assert results[0]["metrics"]["states"] == 80 and results[1]["env"]["image_shape"] == (24, 24)
    assert 0 < np.mean(expert == 2) + np.mean(expert == 5) < 1
    table = markdown(results, "intra", 80, 3)
    assert table.count("\n| ") == 4 and f"| up | {100 * results[0]['metrics']['near_optimal']:.1f} % |" in table
