"""``robot="none"`` with the arm's press on the images (``sono_mj.backends.kinematic``): the
tissue compressed as the iiwa's tissue model compresses it, without the arm."""

from __future__ import annotations

import numpy as np
import pytest

from sono_mj.compression import depth_map
from sono_mj.env import ProbeNavEnv
from sono_mj.exceptions import ConfigurationError
from sono_mj.imaging import sample_image
from sono_mj.phantom import make_phantom


@pytest.fixture(scope="module")
def volume():
    return make_phantom(voxel_mm=1.0, seed=0)


def _echo_rows(image: np.ndarray, level: int = 120) -> np.ndarray:
    bright = image >= level
    return np.where(bright.any(axis=0), bright.argmax(axis=0), -1)


def test_the_press_compresses_the_images_as_the_arms_tissue_model_does(volume):
    """At 5 N the image is the volume sampled at the depths of a 5 / 1500 m indentation of the
    30 mm layer; 10 N against 5 N moves the bone echo below the layer up by the extra
    indentation (3.3 mm, the same expectation as the arm's test); no press is the paper's plain image."""
    images, infos = {}, {}
    for force in (0.0, 5.0, 10.0):
        env = ProbeNavEnv(volumes=[volume], robot_options={"press_force": force})
        _, infos[force] = env.reset(seed=0)
        images[force] = env.unwrapped.image.copy()
        pose, probe = env.unwrapped.task.achieved, env.unwrapped.probe
        if force:
            assert infos[force]["indentation_mm"] == pytest.approx(force / 1.5)
            np.testing.assert_array_equal(images[force], sample_image(volume, pose, probe, depth_map(force / 1500.0, 0.030)))
            np.testing.assert_array_equal(env.unwrapped.goal_image(),
                                          sample_image(volume, volume.goal, probe, depth_map(force / 1500.0, 0.030)))
            _, _, _, _, info = env.step(0)
            assert info["indentation_mm"] == pytest.approx(force / 1.5) and not info.get("contact_lost", False)
        else:
            assert "indentation_mm" not in infos[force]
            np.testing.assert_array_equal(images[force], sample_image(volume, pose, probe))
    rows5, rows10 = _echo_rows(images[5.0]), _echo_rows(images[10.0])
    both = (rows5 >= 0) & (rows10 >= 0) & (rows5 * 80.0 / 150 > 32)
    assert both.sum() > 20
    assert float(np.median(rows5[both] - rows10[both])) * 80.0 / 150 == pytest.approx(10.0 / 1.5 - 5.0 / 1.5, abs=0.8)
    assert np.mean(np.abs(images[5.0].astype(float) - images[0.0])) > 2.0


def test_a_press_range_draws_each_episodes_force_from_the_episode_seed(volume):
    """``press_force=[1, 5]``: each reset draws its force uniformly in the range from the
    environment's generator (the same seeds give the same forces), every image and the goal
    image of that episode compressed by it."""
    envs = [ProbeNavEnv(volumes=[volume], robot_options={"press_force": [1.0, 5.0]}) for _ in range(2)]
    forces = []
    for seed in range(12):
        per_env = []
        for env in envs:
            _, info = env.reset(seed=seed)
            per_env.append(info["press_force"])
            assert info["indentation_mm"] == pytest.approx(info["press_force"] / 1.5)
            probe = env.unwrapped.probe
            np.testing.assert_array_equal(env.unwrapped.goal_image(), sample_image(
                volume, volume.goal, probe, depth_map(info["press_force"] / 1500.0, 0.030)))
        assert per_env[0] == per_env[1]
        forces.append(per_env[0])
    assert min(forces) >= 1.0 and max(forces) <= 5.0 and len(set(forces)) == len(forces)
    assert max(forces) - min(forces) > 2.0


@pytest.mark.parametrize("value", [-1.0, [5.0, 1.0], [1.0, 2.0, 3.0], "hard", float("nan"), []])
def test_a_press_that_is_not_a_force_or_a_range_is_refused_by_name(volume, value):
    with pytest.raises(ConfigurationError, match="press_force must be"):
        ProbeNavEnv(volumes=[volume], robot_options={"press_force": value})
