"""The MJCF iiwa against the published DH chain (docs/robot.md); the scene geometry against the volume."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from sono_mj.exceptions import ConfigurationError
from sono_mj.robot.control import FastSurface, min_jerk
from sono_mj.robot.kinematics import DH_D, JOINT_LIMITS, forward_kinematics, joint_frames
from sono_mj.robot.scene import IIWA_XML, PROBE_XML, build_scene, default_base_pose
from sono_mj.surface import extract_surface
from sono_mj.phantom import curved_back  # noqa: F401  (re-exported for the other iiwa tests)


def test_mjcf_flange_matches_dh_over_random_configurations():
    model = mujoco.MjModel.from_xml_path(str(IIWA_XML))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    flange = model.site("flange").id
    for _ in range(200):
        q = rng.uniform(-1.0, 1.0, 7) * JOINT_LIMITS
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        t = forward_kinematics(q)
        np.testing.assert_allclose(data.site_xpos[flange], t[:3, 3], atol=1e-9, rtol=0)
        np.testing.assert_allclose(data.site_xmat[flange].reshape(3, 3), t[:3, :3], atol=1e-9, rtol=0)
        # every joint axis is the z axis of the DH frame before it
        frames = joint_frames(q)
        for i in range(7):
            np.testing.assert_allclose(data.xaxis[model.joint(f"joint{i + 1}").id], frames[i][:3, 2], atol=1e-9)
            np.testing.assert_allclose(data.xanchor[model.joint(f"joint{i + 1}").id], frames[i][:3, 3], atol=1e-9)


def test_published_facts_in_the_model():
    model = mujoco.MjModel.from_xml_path(str(IIWA_XML))
    assert forward_kinematics(np.zeros(7))[2, 3] == pytest.approx(1.266, abs=1e-12)
    assert DH_D.sum() == pytest.approx(1.266)
    np.testing.assert_allclose(model.jnt_range[:, 1], JOINT_LIMITS, atol=1e-5)
    np.testing.assert_allclose(model.jnt_actfrcrange[:, 1], [176, 176, 110, 110, 110, 40, 40])
    masses = [model.body(n).mass[0] for n in ["base"] + [f"link{i}" for i in range(1, 8)]]
    np.testing.assert_allclose(masses, [4.86, 3.40, 3.43, 4.00, 3.43, 2.13, 2.31, 0.34])
    assert model.key("home").name == "home"
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    assert data.ncon == 0  # no self contact at home
    assert data.site_xmat[model.site("flange").id].reshape(3, 3)[2, 2] == pytest.approx(-1.0, abs=1e-4)


def test_forward_kinematics_rejects_bad_input():
    with pytest.raises(ConfigurationError, match="7 finite"):
        forward_kinematics(np.zeros(6))
    with pytest.raises(ConfigurationError, match="7 finite"):
        forward_kinematics(np.full(7, np.nan))


@pytest.fixture(scope="module")
def back_scene():
    volume = curved_back()
    surface = extract_surface(volume)
    base, yaw = default_base_pose(surface)
    return volume, surface, base, build_scene(surface, base, yaw)


def test_scene_probe_site_is_dh_chain_times_probe_offset(back_scene):
    _, _, base, model = back_scene
    probe = mujoco.MjModel.from_xml_path(str(PROBE_XML))
    offset = probe.site("probe_face").pos.copy()
    assert np.allclose(offset, [0, 0, 0.160])
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    tool = np.eye(4)  # the mount turns the probe 90 deg about the flange axis
    tool[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    tool[:3, 3] = offset
    for _ in range(50):
        q = rng.uniform(-1.0, 1.0, 7) * JOINT_LIMITS
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        t = forward_kinematics(q, tool)
        np.testing.assert_allclose(data.site_xpos[model.site("probe_face").id], base + t[:3, 3], atol=1e-9)
        np.testing.assert_allclose(data.site_xmat[model.site("probe_face").id].reshape(3, 3), t[:3, :3], atol=1e-9)


def test_height_field_is_the_volume_surface_in_place(back_scene):
    volume, surface, _, model = back_scene
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    patient = model.geom("patient").id
    rng = np.random.default_rng(2)
    points = volume.lower[:2] + rng.uniform(0.02, 0.98, (100, 2)) * volume.size[:2]
    worst = 0.0
    for x, y in points:
        geom = np.zeros(1, np.int32)
        top = surface.height(x, y) + 0.5
        dist = mujoco.mj_ray(model, data, np.array([x, y, top]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geom)
        assert geom[0] == patient
        worst = max(worst, abs(top - dist - surface.height(x, y)))
    # 2 mm triangles against the bilinear surface: well below the 1 mm normal tolerance
    assert worst < 2e-4


def test_fast_surface_equals_surface_map(back_scene):
    volume, surface, _, _ = back_scene
    fast = FastSurface(surface)
    rng = np.random.default_rng(3)
    for x, y in volume.lower[:2] - 0.01 + rng.uniform(0, 1, (200, 2)) * (volume.size[:2] + 0.02):
        assert fast.height(x, y) == pytest.approx(surface.height(x, y), abs=1e-12)
        np.testing.assert_allclose(fast.normal(x, y), surface.normal(x, y), atol=1e-9)
        p, frame = fast.frame(x, y)
        np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(frame[:, 2], surface.normal(x, y), atol=1e-9)


def test_min_jerk_profile():
    assert min_jerk(0.0) == (0.0, 0.0, 0.0)
    assert min_jerk(1.0)[0] == pytest.approx(1.0)
    assert min_jerk(0.5) == pytest.approx((0.5, 1.875, 0.0))
    ts = np.linspace(0, 1, 2001)
    s = np.array([min_jerk(t)[0] for t in ts])
    sd = np.array([min_jerk(t)[1] for t in ts])
    np.testing.assert_allclose(np.gradient(s, ts), sd, atol=1e-5)
