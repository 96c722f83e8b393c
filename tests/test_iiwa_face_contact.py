"""The probe's face contact model (``probe_contact="face"``): the curved array face, as
spheres along its arc, touches the skin with a soft contact and gel friction
(docs/robot.md, "Probe contact models").

On the analytic curved back: with the face on, only the face's spheres collide (the tip
does not), the touch sensor is MuJoCo's contact solution; tilting to 30 deg in 5 deg steps
in plane (about x_P: the face rolls on its arc) and out of plane (about y_P: onto the
face's edge), then sliding while tilted, keeps contact (no loss longer than a few ms, none
at the settled state), the force at 5 +- 1 N, the tracking within 0.5 mm / 0.5 deg, and the
face centre where the contact geometry puts it (``contact_lift``: 6 mm above the skin at
30 deg in plane, where the tip model holds it at 0.27 mm), while the probe frame (the
central beam's entry into the skin) stays on the commanded skin point.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from sono_mj.backends import make_backend
from sono_mj.exceptions import ConfigurationError
from sono_mj.pose import ProbePose, rotation_about
from sono_mj.robot.scene import FACE_ARC_RADIUS, FACE_SPHERE_RADIUS, SceneOptions, build_scene, face_contact_spheres
from sono_mj.task import horizontal_direction
from tests.test_iiwa_kinematics import curved_back
from tests.test_iiwa_tracking import LOST_MS

import sono_mj


@pytest.fixture(scope="module")
def face():
    volume = curved_back()
    surface = sono_mj.extract_surface(volume)
    backend = make_backend("iiwa", check_reachability=False, probe_contact="face")
    backend.load(volume, surface)
    yield volume, surface, backend
    backend.close()


def _centre_start(volume, surface, yaw: float = 0.3) -> ProbePose:
    x, y = volume.lower[0] + 0.5 * volume.size[0], volume.lower[1] + 0.5 * volume.size[1]
    return ProbePose.upright(np.array([x, y, surface.height(x, y)]), yaw)


def probe_contacts(backend) -> tuple[set[str], float]:
    """Names of the probe geoms in contact and their summed normal force (MuJoCo's contact
    solution, independent of the touch sensor)."""
    m, d = backend.model, backend.data
    probe = m.body("probe").id
    names, total, wrench = set(), 0.0, np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        for g in (c.geom1, c.geom2):
            if m.geom_bodyid[g] == probe:
                names.add(m.geom(g).name)
                mujoco.mj_contactForce(m, d, i, wrench)
                total += wrench[0]
    return names, total


def test_the_face_spheres_touch_the_arc_from_inside():
    c = face_contact_spheres()
    assert c.shape == (21, 3)
    # every sphere's surface reaches the arc (radius R about (y, z) = (0, -R)) and stays inside it
    dist = np.hypot(c[:, 1], c[:, 2] + FACE_ARC_RADIUS) + FACE_SPHERE_RADIUS
    np.testing.assert_allclose(dist, FACE_ARC_RADIUS, atol=1e-12)
    assert np.abs(c[:, 0]).max() + FACE_SPHERE_RADIUS == pytest.approx(0.011)  # the face's 22 mm thickness


def test_the_face_collides_and_the_tip_does_not(face):
    volume, surface, backend = face
    result = backend.reset(_centre_start(volume, surface))
    assert result.status == "ok", result.info
    names, force = probe_contacts(backend)
    assert names and all(n.startswith("probe_face_contact") for n in names), names
    assert result.info["contact_force"] == pytest.approx(5.0, abs=1.0)
    assert force == pytest.approx(result.info["contact_force"], abs=0.05)  # the touch site covers the face
    m = backend.model
    assert m.geom_contype[m.geom("probe_tip").id] == 0 and m.geom_conaffinity[m.geom("probe_tip").id] == 0
    # the soft contact lets the face sink a fraction of a millimetre at 5 N
    depth = [-backend.data.contact[i].dist for i in range(backend.data.ncon)]
    assert 0.05e-3 < max(depth) < 1e-3


def test_the_tip_model_collides_with_the_tip_only():
    volume = curved_back()
    surface = sono_mj.extract_surface(volume)
    backend = make_backend("iiwa", check_reachability=False)
    assert backend.probe_contact == "tip"
    backend.load(volume, surface)
    try:
        assert backend.reset(_centre_start(volume, surface)).status == "ok"
        names, _ = probe_contacts(backend)
        assert names == {"probe_tip"}
        assert not any(n.startswith("probe_face_contact") for n in (backend.model.geom(g).name for g in range(backend.model.ngeom)))
    finally:
        backend.close()


@pytest.mark.parametrize("axis", ["x", "y"])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_tilting_to_30_deg_and_sliding_keeps_contact_and_force(face, axis, sign):
    volume, surface, backend = face
    start = _centre_start(volume, surface)
    assert backend.reset(start).status == "ok"
    pose, checked = start, []
    moves = [("tilt", k) for k in range(6)] + [("slide", k) for k in range(4)]
    for kind, k in moves:
        if kind == "tilt":
            pose = ProbePose(pose.position, pose.rotation @ rotation_about(axis, sign * np.deg2rad(5.0)))
        else:
            p = pose.position + 4e-3 * horizontal_direction(pose.x_axis if k % 2 == 0 else pose.y_axis)
            p[2] = surface.height(p[0], p[1])
            pose = ProbePose(p, pose.rotation)
        result = backend.move(pose)
        info = result.info
        assert result.status == "ok", (kind, k, info["failure"])
        assert info["contact_force"] == pytest.approx(5.0, abs=1.0), (kind, k)
        assert not info["contact_lost"] and info["contact_lost_ms"] <= LOST_MS, (kind, k, info["contact_lost_ms"])
        assert info["tangential_error_mm"] < 0.5 and info["tracking_error_deg"] < 0.5, (kind, k)
        names, force = probe_contacts(backend)
        assert force == pytest.approx(info["contact_force"], abs=0.05)
        # the achieved pose is the coupling point: the beam from the face centre enters the skin
        # at the commanded point; the face centre rests where the contact geometry on the skin
        # puts it (the servo aims there)
        assert abs(info["normal_offset_mm"]) < 0.3, (kind, k, info["normal_offset_mm"])
        expected = backend._rest_lift(backend._foot(pose)) * 1e3
        assert info["face_height_mm"] == pytest.approx(expected, abs=0.5), (kind, k)
        checked.append(info["face_height_mm"])
    if axis == "x":  # rolled 30 deg in plane on the 50 mm arc: R (1 - cos 30 deg) = 6.7 mm on a plane
        assert 4.5 < checked[5] < 7.0, checked
        assert all(n.startswith("probe_face_contact") for n in names)
    else:  # onto the edge row at x_P = +-9 mm: 9 mm sin 30 + r (1 - cos 30) = 4.8 mm on a plane
        assert 3.8 < checked[5] < 5.2, checked


def test_contact_lift_of_the_two_models(face):
    _, _, backend = face
    n = np.array([0.0, 0.0, 1.0])
    for deg in (0.0, 10.0, 30.0):
        rot = rotation_about("x", np.deg2rad(180.0)) @ rotation_about("x", np.deg2rad(deg))  # z_P down, rolled in plane
        lift = backend.contact_lift(rot, n) + backend._sink
        exact = FACE_ARC_RADIUS * (1 - np.cos(np.deg2rad(deg)))
        assert exact - 0.25e-3 <= lift <= exact + 1e-12  # the spheres' envelope: at most 0.25 mm inside the arc
    assert backend._sink == pytest.approx(SceneOptions().face_sink_per_newton * 5.0)
    tip = make_backend("iiwa")
    tip._contact_centres, tip._contact_radius, tip._sink = np.array([[0.0, 0.0, -0.002]]), 0.002, 0.0
    rot = rotation_about("x", np.deg2rad(180.0)) @ rotation_about("y", np.deg2rad(30.0))
    assert tip.contact_lift(rot, n) == pytest.approx(0.002 * (1 - np.cos(np.deg2rad(30.0))), abs=1e-12)


def test_probe_contact_is_an_option_and_is_checked():
    assert make_backend("iiwa", probe_contact="face").probe_contact == "face"
    assert make_backend("iiwa", probe_contact="face").options.probe_contact == "face"
    with pytest.raises(ConfigurationError, match="probe_contact"):
        make_backend("iiwa", probe_contact="capsule")
    volume = curved_back()
    with pytest.raises(ConfigurationError, match="probe_contact"):
        build_scene(sono_mj.extract_surface(volume), np.zeros(3), options=SceneOptions(probe_contact="box"))


def test_sliding_the_face_drags_gel_friction(face, monkeypatch):
    """While the face slides 5 mm over the skin its contacts carry tangential (friction) force up
    to the Coulomb limit mu = 0.1 of their normal force: the impedance has to push it along."""
    volume, surface, backend = face
    start = _centre_start(volume, surface)
    assert backend.reset(start).status == "ok"
    m, d = backend.model, backend.data
    probe = m.body("probe").id
    ratios = []
    step = mujoco.mj_step

    def watched(model, data, nstep=1):
        step(model, data, nstep=nstep)
        wrench, normal, tangential = np.zeros(6), 0.0, np.zeros(3)
        for i in range(data.ncon):
            c = data.contact[i]
            if probe in (model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]):
                mujoco.mj_contactForce(model, data, i, wrench)
                frame = c.frame.reshape(3, 3)
                normal += wrench[0]
                tangential += wrench[1] * frame[1] + wrench[2] * frame[2]
        if normal > 1.0:
            ratios.append(float(np.linalg.norm(tangential)) / normal)

    monkeypatch.setattr(mujoco, "mj_step", watched)
    p = start.position + 5e-3 * horizontal_direction(start.y_axis)
    p[2] = surface.height(p[0], p[1])
    result = backend.move(ProbePose(p, start.rotation))
    monkeypatch.setattr(mujoco, "mj_step", step)
    assert result.status == "ok" and result.info["tangential_error_mm"] < 0.5
    mu = SceneOptions().contact_friction
    assert max(ratios) == pytest.approx(mu, abs=0.01)  # slipping: on the cone
    assert max(ratios) <= mu + 1e-3 and np.median(ratios) > 0.3 * mu


def _tilt_and_slide_on_the_cohort() -> tuple[list[float], int]:
    """The tilt test of tests/test_iiwa_tracking.py on a cohort back with the face model:
    tangential errors (mm) of its 40 moves and the re-aims they took."""
    from sono_mj.task import apply_action
    from tests.test_iiwa_tracking import load, random_start

    volume, surface = load("cohort")
    backend = make_backend("iiwa", probe_contact="face")
    backend.load(volume, surface)
    rng = np.random.default_rng(7)
    errors, reaims = [], 0
    for action in (4, 5, 6, 7):
        commanded = random_start(volume, surface, rng)
        assert backend.reset(commanded, rng).status == "ok"
        for move in [action] * 6 + [0, 2, 1, 3]:
            commanded, _ = apply_action(commanded, move, 5e-3, np.deg2rad(5.0), surface)
            result = backend.move(commanded)
            assert result.status == "ok", result.info
            errors.append(result.info["tangential_error_mm"])
            reaims += result.info["reaims"]
    backend.close()
    return errors, reaims


def test_the_face_is_reaimed_onto_the_commanded_point(monkeypatch):
    """Tilted 30 deg from upright on the cohort's sloped back (up to 48 deg to the skin
    normal) and sliding, the face's friction leaves its beam up to ~1 mm off the commanded
    point; the re-aim brings every move within the 0.5 mm of the tracking bar."""
    import sono_mj.backends.iiwa as iiwa

    errors, reaims = _tilt_and_slide_on_the_cohort()
    assert max(errors) < 0.5 and reaims > 0
    monkeypatch.setattr(iiwa, "REAIM_TRIES", 0)  # the control: without it the same moves miss
    errors, reaims = _tilt_and_slide_on_the_cohort()
    assert max(errors) > 0.8 and reaims == 0
