"""The iiwa 7 link meshes (assets/iiwa7/) against the URDF chain they come from.

Reference: the joint origins of the KUKA iiwa 7 URDF macro (iiwa_description, iiwa7.xacro),
transcribed here by hand: ``T(xyz) Rz(yaw) Ry(pitch) Rx(roll)`` per joint, the link frames
``link_i = link_{i-1} T_origin_i Rz(q_urdf_i)``, link_0 = the base. Each STL is in its link's frame
(with the macro's visual origin), so placed by this chain its vertices must coincide with the
vertices MuJoCo places in the DH bodies of assets/iiwa7.xml (fixed offsets) at any configuration.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
from scipy.spatial import ConvexHull, cKDTree

from sono_mj.robot.kinematics import JOINT_LIMITS, forward_kinematics
from sono_mj.robot.scene import ASSETS, IIWA_XML

PI = np.pi
#: (xyz, rpy) of joints 1..7 and the fixed ee joint, from iiwa7.xacro.
URDF_JOINTS = (
    ((0, 0, 0.15), (0, 0, 0)),
    ((0, 0, 0.19), (PI / 2, 0, PI)),
    ((0, 0.21, 0), (PI / 2, 0, PI)),
    ((0, 0, 0.19), (PI / 2, 0, 0)),
    ((0, 0.21, 0), (-PI / 2, PI, 0)),
    ((0, 0.06070, 0.19), (PI / 2, 0, 0)),
    ((0, 0.081, 0.06070), (-PI / 2, PI, 0)),
    ((0, 0, 0.045), (0, 0, 0)),
)
#: z of each link's visual origin (links 0..7).
URDF_VISUAL_Z = (0.0, 0.0075, 0.0, -0.026, 0.0, -0.026, 0.0, -0.0005)
#: q_urdf = sign * q_dh: the URDF's joint 4 axis points the other way.
URDF_SIGN = np.array([1, 1, 1, -1, 1, 1, 1])


def _origin(xyz, rpy) -> np.ndarray:
    r, p, y = rpy
    c, s = np.cos, np.sin
    rx = np.array([[1, 0, 0], [0, c(r), -s(r)], [0, s(r), c(r)]])
    ry = np.array([[c(p), 0, s(p)], [0, 1, 0], [-s(p), 0, c(p)]])
    rz = np.array([[c(y), -s(y), 0], [s(y), c(y), 0], [0, 0, 1]])
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rz @ ry @ rx, xyz
    return t


def urdf_link_frames(q_urdf: np.ndarray) -> list[np.ndarray]:
    """link_0 .. link_7 and link_ee frames in the base frame."""
    frames = [np.eye(4)]
    for i, (xyz, rpy) in enumerate(URDF_JOINTS):
        turn = np.eye(4)
        if i < 7:
            turn[:3, :3] = [[np.cos(q_urdf[i]), -np.sin(q_urdf[i]), 0], [np.sin(q_urdf[i]), np.cos(q_urdf[i]), 0], [0, 0, 1]]
        frames.append(frames[-1] @ _origin(xyz, rpy) @ turn)
    return frames


def read_stl_vertices(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    n = int(np.frombuffer(raw, np.uint32, 1, 80)[0])
    rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    return np.unique(np.frombuffer(raw, rec, n, 84)["v"].reshape(-1, 3).astype(np.float64), axis=0)


@pytest.fixture(scope="module")
def arm():
    model = mujoco.MjModel.from_xml_path(str(IIWA_XML))
    return model, mujoco.MjData(model)


def test_urdf_chain_is_the_dh_chain(arm):
    """The URDF flange (link_ee) is the DH flange at random configurations (positions and axes)."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-1.0, 1.0, 7) * JOINT_LIMITS
        ee = urdf_link_frames(URDF_SIGN * q)[-1]
        t = forward_kinematics(q)
        np.testing.assert_allclose(ee[:3, 3], t[:3, 3], atol=1e-9)
        np.testing.assert_allclose(ee[:3, 2], t[:3, 2], atol=1e-9)


@pytest.mark.parametrize("kind", ["visual", "hull"])
def test_meshes_sit_where_the_urdf_chain_puts_them(arm, kind):
    """MuJoCo's placed mesh vertices coincide (1e-6 m) with the STL vertices placed by the URDF chain."""
    model, data = arm
    rng = np.random.default_rng(5)
    folder = "visual" if kind == "visual" else "collision"
    stl = [read_stl_vertices(ASSETS / "iiwa7" / folder / f"link_{i}.stl") for i in range(8)]
    for _ in range(4):
        q = rng.uniform(-1.0, 1.0, 7) * JOINT_LIMITS
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        frames = urdf_link_frames(URDF_SIGN * q)
        for i in range(8):
            geom = model.geom(("base" if i == 0 else f"link{i}") + ("_visual" if kind == "visual" else "_geom"))
            mesh = int(model.geom_dataid[geom.id])
            a, n = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
            placed = data.geom_xpos[geom.id] + model.mesh_vert[a : a + n] @ data.geom_xmat[geom.id].reshape(3, 3).T
            frame = frames[i] @ _origin((0, 0, URDF_VISUAL_Z[i]), (0, 0, 0))
            reference = stl[i] @ frame[:3, :3].T + frame[:3, 3]
            dist, _ = cKDTree(reference).query(placed)
            assert dist.max() < 1e-6, (kind, i, dist.max())
            assert len(placed) == len(reference)


def test_visual_meshes_lie_within_the_collision_hulls():
    """Every decimated visual vertex is inside its link's collision polytope (1 mm tolerance)."""
    for i in range(8):
        v = read_stl_vertices(ASSETS / "iiwa7" / "visual" / f"link_{i}.stl")
        eq = ConvexHull(read_stl_vertices(ASSETS / "iiwa7" / "collision" / f"link_{i}.stl")).equations
        outside = (v @ eq[:, :3].T + eq[:, 3]).max(axis=1)
        assert outside.max() < 1e-3, (i, outside.max())


def test_the_meshes_fit_the_size_budget_and_keep_their_licence():
    folder = ASSETS / "iiwa7"
    assert sum(p.stat().st_size for p in folder.rglob("*.stl")) < 3.0e6
    assert "BSD" in (folder / "LICENSE").read_text() or "Redistribution" in (folder / "LICENSE").read_text()
