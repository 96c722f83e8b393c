"""The patient's body around the skin patch (sono_mj.robot.scene.add_body)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from sono_mj.phantom import curved_back
from sono_mj.robot.control import robot_contact_status
from sono_mj.robot.kinematics import JOINT_LIMITS
from sono_mj.robot.scene import BODY_PARTS, SceneOptions, build_scene, default_base_pose
from sono_mj.surface import extract_surface


@pytest.fixture(scope="module")
def scenes():
    volume = curved_back()
    surface = extract_surface(volume)
    base, yaw = default_base_pose(surface)
    return volume, surface, build_scene(surface, base, yaw), build_scene(surface, base, yaw, SceneOptions(body=False))


def test_the_body_stays_below_the_skin_patch(scenes):
    """Ray casts down onto the patch hit the height field first, everywhere on the volume."""
    volume, surface, model, _ = scenes
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    patient = model.geom("patient").id
    for x in np.linspace(volume.lower[0], volume.lower[0] + volume.size[0], 9):
        for y in np.linspace(volume.lower[1], volume.lower[1] + volume.size[1], 9):
            geom = np.zeros(1, np.int32)
            mujoco.mj_ray(model, data, np.array([x, y, surface.height(x, y) + 0.3]), np.array([0, 0, -1.0]), None, 1, -1, geom)
            assert geom[0] == patient
    for name, *_ in BODY_PARTS:
        g = model.geom(name)
        assert g.contype[0] == model.geom("bed").contype[0] and g.conaffinity[0] == model.geom("bed").conaffinity[0]


def test_the_arm_collision_check_includes_the_body(scenes):
    """Configurations where an arm link enters the trunk are collisions 'touches trunk'; the
    contact point lies inside the trunk ellipsoid (its own equation), and without the body the
    same configurations have no contact with it."""
    _, _, model, bare = scenes
    data, bare_data = mujoco.MjData(model), mujoco.MjData(bare)
    trunk = model.geom("trunk")
    rng = np.random.default_rng(0)
    found = 0
    for _ in range(400):
        q = rng.uniform(-1.0, 1.0, 7) * JOINT_LIMITS
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_collision(model, data)
        pairs = np.asarray(data.contact.geom[: data.ncon]).reshape(-1, 2)
        hits = [i for i, pair in enumerate(pairs) if trunk.id in pair and (model.geom_contype[pair] == 2).any()]
        if not hits:
            continue
        status = robot_contact_status(model, data)
        assert status is not None and status[0] == "collision"  # the patient first
        found += "trunk" in status[1]
        for i in hits:
            c = data.contact[i]
            inside = c.pos - (c.dist / 2) * c.frame[:3]  # a point of the penetration, not its surface midpoint
            local = (inside - data.geom_xpos[trunk.id]) @ data.geom_xmat[trunk.id].reshape(3, 3)
            assert np.sum((local / trunk.size) ** 2) < 1.0 + 1e-6 or c.dist > -1e-4
        bare_data.qpos[:7] = q
        mujoco.mj_kinematics(bare, bare_data)
        mujoco.mj_collision(bare, bare_data)
        names = {bare.geom(int(g)).name for g in np.asarray(bare_data.contact.geom[: bare_data.ncon]).ravel()}
        assert "trunk" not in names
    assert found >= 3
