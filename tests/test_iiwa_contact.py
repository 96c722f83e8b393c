"""Contact that matters: tissue compression in the image, contact loss, the force option, the cost."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from sono_mj.compression import TissueModel, compressed_depth, depth_map, probe_image
from sono_mj.env import ProbeNavEnv
from sono_mj.exceptions import ConfigurationError
from sono_mj.imaging import LinearProbe, sample_image, sample_plane
from sono_mj.phantom import make_phantom
from sono_mj.pose import ProbePose
from tests.conftest import linear_volume


def test_compression_map_is_the_documented_piecewise_linear_depth():
    z = np.array([0.0, 0.01, 0.02, 0.026, 0.027, 0.04])
    # delta = 4 mm, D = 30 mm: z' = z 30/26 above 26 mm, z + 4 mm below
    np.testing.assert_allclose(compressed_depth(z, 0.004, 0.03), [0.0, 0.3 / 26, 0.6 / 26, 0.030, 0.031, 0.044], atol=1e-12)
    np.testing.assert_array_equal(compressed_depth(z, 0.0, 0.03), z)
    assert depth_map(0.0, 0.03) is None
    tissue = TissueModel()
    assert tissue.indentation(5.0) == pytest.approx(5.0 / 1500.0)
    assert tissue.indentation(-1.0) == 0.0 and tissue.indentation(1e4) == pytest.approx(0.015)
    with pytest.raises(ConfigurationError, match="stiffness"):
        TissueModel(stiffness=0.0)



def test_tissue_option_from_a_command_line_mapping():
    """``--robot-option 'tissue={"stiffness": 3000}'`` reaches the backend's tissue model;
    unknown or non-numeric fields are refused by name."""
    from sono_mj.backends import make_backend

    backend = make_backend("iiwa", tissue={"stiffness": 3000, "layer_depth": 0.02})
    assert backend.tissue == TissueModel(stiffness=3000.0, layer_depth=0.02)
    assert backend.nominal_contact()["indentation_mm"] == pytest.approx(5.0 / 3000.0 * 1e3)
    assert TissueModel.from_options(None) == TissueModel()
    with pytest.raises(ConfigurationError, match="stifness"):
        TissueModel.from_options({"stifness": 3000})
    with pytest.raises(ConfigurationError, match="number"):
        TissueModel.from_options({"stiffness": "hard"})
    with pytest.raises(ConfigurationError, match="mapping"):
        TissueModel.from_options(3000.0)  # type: ignore[arg-type]

def test_compressed_image_samples_the_volume_at_the_remapped_depths():
    """On a volume linear in x, y, z (trilinear interpolation exact) the compressed image is
    the linear function at p + y y_P + z'(z) z_P, computed here directly."""
    volume = linear_volume(coeffs=(0.0, 0.0, 2000.0), offset=10.0, shape=(60, 60, 60))
    probe = LinearProbe(width=0.02, depth=0.04, shape=(40, 20))
    centre = volume.origin + 0.5 * (np.array(volume.shape) - 1) * volume.spacing
    pose = ProbePose.upright(centre + np.array([0, 0, 0.025]), 0.3)
    got = sample_plane(volume, pose, probe, depth_map(0.005, 0.03))
    yz = probe.plane_points
    z = compressed_depth(yz[..., 1], 0.005, 0.03)
    world = pose.position + yz[..., :1] * pose.y_axis + z[..., None] * pose.z_axis
    np.testing.assert_allclose(got, 10.0 + 2000.0 * world[..., 2], atol=1e-3)
    plain = sample_plane(volume, pose, probe)
    assert np.abs(got - plain).max() > 5.0  # 5 mm of indentation moves gray values (2 per mm)


@pytest.fixture(scope="module")
def env():
    volume = make_phantom(voxel_mm=1.0, seed=0)
    env = ProbeNavEnv(volumes=[volume], robot="iiwa", robot_options={"check_reachability": False}, max_steps=20)
    yield env
    env.close()


def _start(env) -> ProbePose:
    env.reset(seed=0)
    return env.unwrapped.task.achieved


def _echo_rows(image: np.ndarray, level: int = 120) -> np.ndarray:
    """Row of the first pixel brighter than ``level`` in each column (-1: none)."""
    bright = image >= level
    return np.where(bright.any(axis=0), bright.argmax(axis=0), -1)


def test_pressing_10_n_compresses_the_image_against_5_n(env):
    start = _start(env)
    backend = env.unwrapped.backend
    images, infos = {}, {}
    for force in (5.0, 10.0):
        backend.set_press_force(force)
        _, info = env.reset(seed=0, options={"start_pose": start})
        images[force], infos[force] = env.unwrapped.image.copy(), info
    backend.set_press_force(5.0)
    for force in (5.0, 10.0):
        assert infos[force]["contact_force"] == pytest.approx(force, abs=1.0)
        assert infos[force]["indentation_mm"] == pytest.approx(infos[force]["contact_force"] / 1.5, rel=1e-9)
    # the bone echo (below the 30 mm layer) moves up by the extra indentation, ~3.3 mm = 6 rows
    rows5, rows10 = _echo_rows(images[5.0]), _echo_rows(images[10.0])
    both = (rows5 >= 0) & (rows10 >= 0) & (rows5 * 80.0 / 150 > 32)
    assert both.sum() > 20
    shift_mm = float(np.median(rows5[both] - rows10[both])) * 80.0 / 150
    expected = infos[10.0]["indentation_mm"] - infos[5.0]["indentation_mm"]
    assert shift_mm == pytest.approx(expected, abs=0.8)
    assert np.mean(np.abs(images[10.0].astype(float) - images[5.0])) > 2.0
    # no force, no deformation: the tissue image is the plain sample at the pose
    image0, _ = probe_image(env.unwrapped.volume, start, env.unwrapped.probe, {"indentation_mm": 0.0, "compression_depth_mm": 30.0})
    np.testing.assert_array_equal(image0, sample_image(env.unwrapped.volume, start, env.unwrapped.probe))


def test_the_goal_image_is_compressed_as_under_the_nominal_press(env):
    """SSIM and goal images compare like with like: the goal's tissue under 5 N, not undeformed."""
    _start(env)
    base = env.unwrapped
    goal = base.volume.goal
    expected = sample_image(base.volume, goal, base.probe, depth_map(5.0 / 1500.0, 0.030))
    np.testing.assert_array_equal(base.goal_image(), expected)
    assert np.abs(expected.astype(float) - sample_image(base.volume, goal, base.probe)).mean() > 2.0


def test_lifting_off_blanks_the_image_and_the_episode_goes_on(env):
    start = _start(env)
    backend = env.unwrapped.backend
    env.reset(seed=0, options={"start_pose": start})
    backend.set_press_force(0.0)  # the arm stops pressing: the face rests on the gel without force
    _, _, terminated, truncated, info = env.step(0)
    assert info["contact_force"] < 1.0 and info["contact_lost"] and info["indentation_mm"] == 0.0
    assert info["event"] == "contact_lost" and info["move_status"] == "ok"
    assert not terminated and not truncated
    assert not env.unwrapped.image.any()  # blank
    assert info["cost"] >= 1.0 and info["cost_terms"]["contact_lost"] == 1.0
    backend.set_press_force(5.0)
    _, _, terminated, _, info = env.step(1)
    assert not info["contact_lost"] and info["contact_force"] == pytest.approx(5.0, abs=1.0)
    assert info["event"] == "move" and not terminated and env.unwrapped.image.any()
    assert info["cost"] == 0.0


def test_the_cost_counts_excess_force_and_tilt(env):
    start = _start(env)
    backend = env.unwrapped.backend
    backend.force_limit, backend.tilt_limit_deg = 4.0, 2.0
    try:
        env.reset(seed=0, options={"start_pose": start})
        _, _, _, _, info = env.step(4)  # +rx: 5 deg of tilt
        terms = info["cost_terms"]
        assert info["move_status"] == "ok", info["move_status"]
        n = env.unwrapped.task.surface.normal(*info["probe_pose"][:2, 3])
        tilt = np.rad2deg(np.arccos(-info["probe_pose"][:3, 2] @ n))
        assert terms["tilt_excess_deg"] == pytest.approx(tilt - 2.0, abs=1e-6) and tilt > 4.0
        assert terms["excess_force_n"] == pytest.approx(info["contact_force"] - 4.0, abs=1e-9)
        assert info["cost"] == pytest.approx(terms["tilt_excess_deg"] + terms["excess_force_n"], abs=1e-9)
    finally:
        backend.force_limit, backend.tilt_limit_deg = 10.0, 30.0


def test_press_force_is_an_option_and_is_checked():
    from sono_mj.backends import make_backend

    assert make_backend("iiwa").press_force == 5.0
    assert make_backend("iiwa", press_force=8.0).press_force == 8.0
    with pytest.raises(ConfigurationError, match="press_force"):
        make_backend("iiwa", press_force=-1.0)
