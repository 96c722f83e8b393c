"""Make the iiwa 7 meshes of ``assets/iiwa7/`` from the KUKA LBR iiwa 7 R800 link meshes.

Usage (a one-off; the results are committed, users do not need to run it)::

    pip install -e .[tools]        # fast-simplification
    python tools/make_iiwa_meshes.py /path/to/iiwa7   # folder with visual/, collision/, iiwa7.xacro, LICENSE

What it writes:

* ``assets/iiwa7/visual/link_<i>.stl``: the visual meshes, vertices welded within ``WELD``, then
  decimated by quadric edge collapse
  (``fast_simplification``, the Fast-Quadric-Mesh-Simplification library) to ``VISUAL_FRACTION``
  of their triangles (at least ``MIN_TRIANGLES``), vertices in the URDF link frame, metres;
* ``assets/iiwa7/collision/link_<i>.stl``: the convex hull (scipy/qhull) of each collision mesh,
  decimated to about ``HULL_TRIANGLES`` triangles, its faces then moved out to touch the collision
  mesh again (:func:`circumscribed_hull`: it contains every collision-mesh vertex); MuJoCo collides mesh geoms
  through their convex hull, so these are the arm's (cheap, convex) collision shapes;
* ``assets/iiwa7/LICENSE`` (BSD 2-Clause, must travel with the meshes) and a README;
* on stdout, for every link, the fixed transform from the DH body frame of ``assets/iiwa7.xml``
  (body ``link<i>`` = DH frame ``{i-1}`` turned by ``q_i``) to the URDF link frame (with the
  visual origin of the macro), as MJCF ``pos``/``quat`` attributes, and the sign that maps the
  DH joint angle to the URDF's (``q_urdf = sign q_dh``).

The transform: with both chains at ``q = 0``, ``T_offset_i = T_dh_i^-1 T_urdf_i`` where ``T_dh_i`` is
the MJCF body frame (numpy DH of :mod:`sono_mj.robot.kinematics`) and ``T_urdf_i`` the product of
the macro's joint origins ``T(xyz) Rz(y) Ry(p) Rx(r)`` up to link ``i`` (link_0 = the base frame).
``tests/test_iiwa_meshes.py`` checks it at random configurations against an independent URDF chain.
"""

from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull, HalfspaceIntersection

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sono_mj.robot.kinematics import DH_ALPHA, DH_D  # noqa: E402

OUT = REPO / "assets" / "iiwa7"
VISUAL_FRACTION = 0.45
MIN_TRIANGLES = 4000
HULL_TRIANGLES = 120
WELD = 5e-4


def read_stl(path: Path, weld: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """Binary STL -> (vertices (n, 3) float64, triangles (m, 3) int).

    Vertices closer than about ``weld`` (m, a grid of that spacing) are merged into their mean;
    triangles that become degenerate or duplicate are dropped (orientation kept). Welding at
    0.5 mm lets the quadric decimation collapse the meshes' seams.
    """
    raw = path.read_bytes()
    count = int(np.frombuffer(raw, np.uint32, 1, 80)[0])
    rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    corners = np.frombuffer(raw, rec, count, 84)["v"].reshape(-1, 3).astype(np.float64)
    _, inverse = np.unique(np.round(corners / weld).astype(np.int64), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    verts = np.zeros((inverse.max() + 1, 3))
    np.add.at(verts, inverse, corners)
    verts /= np.bincount(inverse)[:, None]
    faces = inverse.reshape(-1, 3)
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    return verts, faces[np.sort(first)]


def write_stl(path: Path, verts: np.ndarray, faces: np.ndarray, name: str) -> None:
    """Binary STL with per-face normals."""
    tri = verts[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    rec = np.zeros(len(faces), np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")]))
    rec["n"], rec["v"] = normal, tri
    header = name.encode()[:80].ljust(80, b" ")
    path.write_bytes(header + np.uint32(len(faces)).tobytes() + rec.tobytes())


def convex_hull(verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hull vertices and outward-oriented triangles."""
    hull = ConvexHull(verts)
    used = np.unique(hull.simplices)
    remap = -np.ones(len(verts), int)
    remap[used] = np.arange(len(used))
    faces = remap[hull.simplices]
    v = verts[used]
    centre = v.mean(axis=0)
    tri = v[faces]
    flip = np.einsum("ij,ij->i", np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), tri[:, 0] - centre) < 0
    faces[flip] = faces[flip][:, ::-1]
    return v, faces


def circumscribed_hull(points: np.ndarray, coarse: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A convex polytope with the face normals of ``hull(coarse)`` that contains ``points``.

    Each face plane ``n . x + b = 0`` of the coarse hull is moved to touch ``points``
    (``b = -max_j n . p_j``), and the polytope is the intersection of these half-spaces
    (scipy ``HalfspaceIntersection``, qhull); so every point lies inside it, and its faces
    are at most the coarse hull's error away from the points' own hull.
    """
    eq = ConvexHull(coarse).equations
    eq = np.unique(np.round(eq, 9), axis=0)
    eq[:, 3] = -(points @ eq[:, :3].T).max(axis=0)
    corners = HalfspaceIntersection(eq, points.mean(axis=0)).intersections
    return convex_hull(corners)


def _expr(text: str) -> float:
    return float(eval(text.replace("${", "(").replace("}", ")").replace("PI", "np.pi"), {"np": np}))  # noqa: S307


def urdf_origins(xacro: Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Joint origins (4x4, joints 1..7 and ee) and visual origins (links 0..7) from the macro."""
    text = xacro.read_text()
    vec = lambda s: np.array([_expr(t) for t in re.findall(r"\$\{[^}]*\}|\S+", s)])  # noqa: E731
    joints = []
    for m in re.finditer(r'<joint name="\$\{robot_name\}_joint_(\d|ee)".*?<origin xyz="([^"]*)" rpy="([^"]*)"', text, re.S):
        joints.append(transform(vec(m.group(2)), vec(m.group(3))))
    visuals = [transform(vec(m.group(1)), vec(m.group(2)))
               for m in re.finditer(r'<visual>\s*<origin xyz="([^"]*)" rpy="([^"]*)"', text)]
    return joints, visuals


def transform(xyz: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    """URDF origin: ``T(xyz) Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rz @ ry @ rx, xyz
    return t


def dh_body_frames() -> list[np.ndarray]:
    """MJCF body frames at q = 0 in the base frame: body link<i> = DH frame {i-1}; index 0 = base."""
    frames, t = [np.eye(4)], np.eye(4)
    for i in range(7):
        frames.append(t.copy())
        step = np.eye(4)
        ca, sa = np.cos(DH_ALPHA[i]), np.sin(DH_ALPHA[i])
        step[:3, :3] = [[1, 0, 0], [0, ca, -sa], [0, sa, ca]]
        step[2, 3] = DH_D[i]
        t = t @ step
    return frames


def mat2quat(r: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.empty(4)
    mujoco.mju_mat2Quat(q, r.reshape(-1))
    return q


def main(src: Path) -> None:
    (OUT / "visual").mkdir(parents=True, exist_ok=True)
    (OUT / "collision").mkdir(parents=True, exist_ok=True)
    import fast_simplification

    joints, visuals = urdf_origins(src / "iiwa7.xacro")
    assert len(joints) == 8 and len(visuals) == 8, (len(joints), len(visuals))
    urdf = [np.eye(4)]
    for t in joints[:7]:
        urdf.append(urdf[-1] @ t)
    dh = dh_body_frames()
    for i in range(8):
        v, f = read_stl(src / "visual" / f"link_{i}.stl", weld=WELD)
        target = max(MIN_TRIANGLES, int(VISUAL_FRACTION * len(f)))
        if target < len(f):
            v, f = fast_simplification.simplify(v, f, target_count=target)
        write_stl(OUT / "visual" / f"link_{i}.stl", v, f, f"iiwa7 link_{i} visual, decimated")
        cv, _ = read_stl(src / "collision" / f"link_{i}.stl")
        hv, hf = convex_hull(cv)
        if len(hf) > HULL_TRIANGLES:
            dv, _ = fast_simplification.simplify(hv, hf, target_reduction=1.0 - HULL_TRIANGLES / len(hf))
            hv, hf = circumscribed_hull(cv, dv)
        write_stl(OUT / "collision" / f"link_{i}.stl", hv, hf, f"iiwa7 link_{i} convex hull of the collision mesh")
        offset = np.linalg.inv(dh[i]) @ urdf[i] @ visuals[i]
        sign = 0 if i == 0 else int(np.sign(dh[i][:3, 2] @ urdf[i][:3, 2]))
        pos = " ".join(f"{x:.6g}" for x in np.where(np.abs(offset[:3, 3]) < 1e-12, 0.0, offset[:3, 3]))
        quat = " ".join(f"{x:.12g}" for x in np.where(np.abs(mat2quat(offset[:3, :3])) < 1e-12, 0.0, mat2quat(offset[:3, :3])))
        print(f'link_{i}: visual {len(f)} triangles, hull {len(hf)}; pos="{pos}" quat="{quat}" sign {sign}')
    shutil.copyfile(src / "LICENSE", OUT / "LICENSE")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("/work/shared/assets/iiwa7"))
