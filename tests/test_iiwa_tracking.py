"""IK-tracked poses match the commanded actions (the issue's "How good" list).

On three volumes (the real PLUS phantom, an analytic curved back and a patient of the
synthetic cohort, the skin the agents are trained on), from random starts in
the task's start region, every one of the 10 actions at every step size 5..1 mm / deg:
the settled probe is within 0.5 mm (tangential) and 0.5 deg of the commanded pose, its
face within 1 mm of the commanded skin point along the normal, pressing 5 +- 1 N, no
joint outside its range and no contact loss longer than a few milliseconds. The achieved
pose is checked against the numpy DH chain (independent of MuJoCo's kinematics) and the
force against MuJoCo's contact solution (independent of the touch sensor). The joint
torques the motion needs come from inverse dynamics of the recorded trajectory (gravity
included), against the iiwa 7's published limits.
"""

from __future__ import annotations

import copy
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import mujoco
import numpy as np
import pytest

import sono_mj
from sono_mj.backends import make_backend
from sono_mj.pose import ProbePose, orientation_error
from sono_mj.robot.kinematics import JOINT_LIMITS, JOINT_TORQUES, forward_kinematics
from sono_mj.robot.scene import SceneOptions
from sono_mj.task import apply_action
from tests.test_iiwa_kinematics import curved_back

PLUS = Path(__file__).resolve().parents[1] / "data" / "plus_spine_phantom" / "SpinePhantomFreehandReconstructed.mha"
TOOL = np.eye(4)  # flange -> probe face: turned 90 deg about z (the mount), 0.160 m along z
TOOL[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
TOOL[2, 3] = 0.160
LOST_MS = 10.0  # "no loss of contact longer than a few milliseconds": at most five 2 ms steps
#: The tolerances hold on skin up to this slope. The PLUS phantom is a block: a plateau
#: with 70-85 deg walls (13 % of its start region), where a 2 mm height field and the
#: bilinear surface differ by millimetres (docs/robot.md, known limits).
MAX_SLOPE_DEG = 45.0


def load(name: str):
    if name == "plus":
        if not PLUS.exists():
            pytest.skip(f"real PLUS volume not found at {PLUS}")
        volume = sono_mj.load_volume(PLUS, up="-z")
    elif name == "cohort":
        from sono_mj.cohort import generate_volume

        volume = generate_volume(0, 0, voxel_mm=1.0)
    else:
        volume = curved_back()
    return volume, sono_mj.extract_surface(volume)


@pytest.fixture(scope="module", params=["curved-back", "plus", "cohort"])
def scene(request):
    volume, surface = load(request.param)
    # The cohort's backs have the spine's groove and steeper flanks than the other two: the
    # stiff 2 mm tip drops out there for up to 14 ms per move, the curved face does not
    # (docs/robot.md, "Probe contact models").
    backend = make_backend("iiwa", probe_contact="face" if request.param == "cohort" else None)
    backend.load(volume, surface)
    yield volume, surface, backend
    backend.close()


def slope_deg(surface, position) -> float:
    return float(np.rad2deg(np.arccos(surface.normal(position[0], position[1])[2])))


def random_start(volume, surface, rng, flat_within_mm: float = 15.0) -> ProbePose:
    """Uniform in the start region, any yaw; rejected where the skin within
    ``flat_within_mm`` (the reach of a few actions) is steeper than MAX_SLOPE_DEG."""
    lo, size = volume.lower, volume.size
    ring = flat_within_mm * 1e-3 * np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1], [0.7, 0.7], [-0.7, 0.7], [0.7, -0.7], [-0.7, -0.7]])
    for _ in range(1000):
        x = lo[0] + rng.uniform(0.3, 0.7) * size[0]
        y = lo[1] + rng.uniform(0.2, 0.8) * size[1]
        if all(slope_deg(surface, (x + dx, y + dy)) <= MAX_SLOPE_DEG for dx, dy in ring):
            break
    return ProbePose.upright(np.array([x, y, surface.height(x, y)]), rng.uniform(0, 2 * np.pi))


def probe_force(backend) -> float:
    """Normal force on the probe (its tip, or the face's spheres) from MuJoCo's contact
    solution, not the touch sensor."""
    m, d = backend.model, backend.data
    probe = m.body("probe").id
    total = 0.0
    wrench = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        if probe in (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]):
            mujoco.mj_contactForce(m, d, i, wrench)
            total += wrench[0]
    return total


def check_move(backend, surface, commanded: ProbePose, result, dynamic: bool = True, moving: bool = True) -> dict:
    assert result.status == "ok", result.info
    achieved, info = result.achieved, result.info
    q = info["joint_positions"]
    assert q.shape == (7,)
    assert np.all(np.abs(q) <= JOINT_LIMITS + 1e-6), q
    # achieved pose = DH forward kinematics of the joints (independent reference)
    t = forward_kinematics(q, TOOL)
    np.testing.assert_allclose(achieved.rotation, t[:3, :3], atol=1e-9)
    beam = achieved.position - (backend.base_pos + t[:3, 3])
    if backend.probe_contact == "face":
        # the achieved pose is where the central beam (z_P) from the face centre enters the skin
        depth = float(beam @ t[:3, 2])
        np.testing.assert_allclose(beam, depth * t[:3, 2], atol=1e-9)
        # the face rests up to 15 mm above the skin on the cohort's backs, or sinks < 1 mm into it
        assert -1e-3 < depth < 15e-3
    else:
        np.testing.assert_allclose(beam, 0.0, atol=1e-9)
    dp = achieved.position - commanded.position
    n = surface.normal(commanded.position[0], commanded.position[1])
    normal = float(dp @ n)
    tangential = float(np.linalg.norm(dp - normal * n))
    angle = float(np.rad2deg(orientation_error(achieved, commanded)))
    assert tangential < 0.5e-3, f"tangential error {tangential * 1e3:.3f} mm"
    assert abs(normal) < 1e-3, f"normal offset {normal * 1e3:.3f} mm"
    assert angle < 0.5, f"orientation error {angle:.3f} deg"
    assert info["ik_converged"]
    assert info["tracking_error_mm"] == pytest.approx(np.linalg.norm(dp) * 1e3, abs=1e-9)
    assert info["tracking_error_deg"] == pytest.approx(angle, abs=1e-6)
    force = info["contact_force"]
    if dynamic:
        assert force == pytest.approx(5.0, abs=1.0)
        assert probe_force(backend) == pytest.approx(force, abs=0.05)
        if moving:  # a reset places the probe on the skin, then lets it settle in
            assert info["contact_lost_ms"] <= LOST_MS
    return {"tangential_mm": tangential * 1e3, "normal_mm": abs(normal) * 1e3, "deg": angle, "force_err": abs(force - 5.0)}


def test_every_action_at_every_step_size_tracks_the_command(scene):
    volume, surface, backend = scene
    rng = np.random.default_rng(5)
    worst: dict[str, float] = {}
    moves = 0
    for _ in range(2):  # two random starts, each runs the whole 10 x 5 grid
        commanded = random_start(volume, surface, rng)
        result = backend.reset(commanded, rng)
        assert result.status == "ok"
        assert result.info["contact_force"] == pytest.approx(5.0, abs=1.0)
        for level in (5, 4, 3, 2, 1):
            for action in rng.permutation(10):
                new, violated = apply_action(commanded, int(action), level * 1e-3, np.deg2rad(level), surface)
                assert not violated  # at most 5 x 5 deg of tilt from upright
                result = backend.move(new)
                for key, value in check_move(backend, surface, new, result).items():
                    worst[key] = max(worst.get(key, 0.0), value)
                commanded = new
                moves += 1
    assert moves == 100
    print(f"\n{volume.name}: worst over {moves} moves: " + ", ".join(f"{k} {v:.3f}" for k, v in worst.items()))


def test_tilts_up_to_30_deg_in_every_direction(scene, request):
    volume, surface, backend = scene
    if backend.probe_contact == "face":
        # Measured on this cohort back (the 40 moves below): tilted 30 deg from upright on
        # the sloped skin (up to 48 deg to its normal), then sliding 5 mm, the re-aimed face
        # tracks within 0.29 mm (1.05 mm without the re-aim: tests/test_iiwa_face_contact.py),
        # but presses up to 6.14 N in the sequence at 46-48 deg to the normal: the known limit
        # of docs/robot.md's contact-model rows.
        request.applymarker(pytest.mark.xfail(strict=True, reason="face contact: force > 6 N at 46-48 deg to the skin normal on the cohort"))
    rng = np.random.default_rng(7)
    for action in (4, 5, 6, 7):  # +-theta about x_P, +-theta about y_P
        commanded = random_start(volume, surface, rng)
        assert backend.reset(commanded, rng).status == "ok"
        for _ in range(6):
            commanded, violated = apply_action(commanded, action, 5e-3, np.deg2rad(5.0), surface)
            assert not violated
            check_move(backend, surface, commanded, backend.move(commanded))
        assert np.rad2deg(commanded.tilt) == pytest.approx(30.0, abs=1e-6)
        # and slide along the skin while tilted
        for move in (0, 2, 1, 3):
            commanded, _ = apply_action(commanded, move, 5e-3, np.deg2rad(5.0), surface)
            check_move(backend, surface, commanded, backend.move(commanded))


def test_kinematic_option_realises_the_ik_solution():
    volume, surface = load("curved-back")
    backend = make_backend("iiwa-kinematic")
    assert backend.name == "iiwa-kinematic" and not backend.dynamics
    backend.load(volume, surface)
    rng = np.random.default_rng(9)
    commanded = random_start(volume, surface, rng)
    backend.reset(commanded, rng)
    for level in (5, 3, 1):
        for action in range(10):
            commanded, _ = apply_action(commanded, action, level * 1e-3, np.deg2rad(level), surface)
            stats = check_move(backend, surface, commanded, backend.move(commanded), dynamic=False)
            assert stats["tangential_mm"] < 0.05 and stats["deg"] < 0.05
    backend.close()


def test_reset_at_any_yaw_presses_5_newton(scene):
    volume, surface, backend = scene
    rng = np.random.default_rng(3)
    start = random_start(volume, surface, rng)
    for yaw in np.deg2rad(np.arange(0.0, 360.0, 20.0)):
        commanded = ProbePose.upright(start.position, yaw)
        result = backend.reset(commanded, rng)
        check_move(backend, surface, commanded, result, moving=False)


def inverse_dynamics(model: mujoco.MjModel, recorded: dict) -> np.ndarray:
    """Joint torques ``(K, 7)`` that realise the recorded steps: ``mj_inverse`` of each
    state with the realised acceleration ``(qvel_next - qvel) / dt`` (discrete-time inverse
    of the integrator). Gravity is in the bias force: the scene's gravity compensation is
    produced by the actuators (actgravcomp), so nothing passive carries it."""
    model = copy.copy(model)
    model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_INVDISCRETE
    assert not np.any(model.jnt_actgravcomp == 0)
    data = mujoco.MjData(model)
    torques = np.empty_like(recorded["qvel"])
    for k in range(len(torques)):
        data.qpos[:], data.qvel[:] = recorded["qpos"][k], recorded["qvel"][k]
        data.qacc[:] = (recorded["qvel_next"][k] - recorded["qvel"][k]) / model.opt.timestep
        mujoco.mj_inverse(model, data)
        torques[k] = data.qfrc_inverse
    return torques


def assert_within_torque_limits(torques: np.ndarray, limits: np.ndarray) -> None:
    peak = np.abs(torques).max(axis=0)
    assert np.all(peak <= limits), f"peak torques {np.round(peak, 2)} N m exceed {np.round(limits, 2)} N m"


def scan_sequence(volume, surface, seed: int, count: int) -> tuple[ProbePose, list[ProbePose]]:
    rng = np.random.default_rng(seed)
    commanded = random_start(volume, surface, rng)
    start, sequence = commanded, []
    while len(sequence) < count:
        level = int(rng.integers(1, 6))
        new, violated = apply_action(commanded, int(rng.integers(10)), level * 1e-3, np.deg2rad(level), surface)
        if not violated:
            sequence.append(new)
            commanded = new
    return start, sequence


def test_the_torques_the_motion_needs_are_within_the_iiwa_limits():
    """Frictionless skin here: with the gel friction (elliptic cone) the forward solver stops at
    its tolerance on about half the steps (mj_inverse then differs by up to 0.25 N m), so the
    inverse dynamics would not be an exact reference; 0.5 N of friction at the face changes
    the joint torques by < 0.5 N m against peaks of tens of N m."""
    volume, surface = load("curved-back")
    backend = make_backend("iiwa", check_reachability=False, scene_options=SceneOptions(contact_friction=0.0))
    backend.load(volume, surface)
    start, sequence = scan_sequence(volume, surface, seed=12, count=30)
    backend.reset(start, np.random.default_rng(0))
    backend.start_recording()
    steps = []
    for commanded in sequence:
        result = backend.move(commanded)
        assert result.ok, result.info["failure"]
        steps.append(result.info["physics_steps"])
    recorded = backend.recorded()
    assert len(recorded["qpos"]) == sum(steps)
    torques = inverse_dynamics(backend.model, recorded)
    # the inverse dynamics reproduces what the actuators produced (the recording is complete):
    # exactly where the forward contact solver converged, within a fraction of a N m where it
    # stopped at its iteration limit (a few steps where contacts come and go) ...
    diff = np.abs(torques - recorded["qfrc_actuator"]).max(axis=1)
    assert np.mean(diff < 1e-6) > 0.99 and diff.max() < 0.5, (np.mean(diff < 1e-6), diff.max())
    # ... gravity is in it: at rest joint 2 holds the arm's weight (tens of N m) ...
    assert np.abs(torques[:, 1]).min() > 10.0
    # ... and it stays within the published torques (176 176 110 110 110 40 40 N m)
    assert_within_torque_limits(torques, JOINT_TORQUES)
    peak = np.abs(torques).max(axis=0)
    print(f"\npeak torques {np.round(peak, 2)} N m, {np.round(100 * peak / JOINT_TORQUES, 1)} % of the limits")
    # limits just below the measured peak: the check fails, and so does the backend's motion check
    joint = int(np.argmax(peak / JOINT_TORQUES))
    lowered = JOINT_TORQUES.copy()
    lowered[joint] = 0.99 * peak[joint]
    with pytest.raises(AssertionError, match="exceed"):
        assert_within_torque_limits(torques, lowered)
    crossing = int(np.flatnonzero(np.abs(torques[:, joint]) >= lowered[joint])[0])
    move = int(np.searchsorted(np.cumsum(steps), crossing, side="right"))
    backend.reset(start, np.random.default_rng(0))
    backend.model.jnt_actfrcrange[joint] = (-lowered[joint], lowered[joint])
    try:
        for commanded in sequence[:move]:
            assert backend.move(commanded).ok
        result = backend.move(sequence[move])
    finally:
        backend.model.jnt_actfrcrange[joint] = (-JOINT_TORQUES[joint], JOINT_TORQUES[joint])
    assert result.status == "torque_limit"
    assert result.info["failure"]["step"] == crossing - sum(steps[:move])
    assert result.info["failure"]["detail"].startswith(f"joint{joint + 1} saturates")
    backend.close()
