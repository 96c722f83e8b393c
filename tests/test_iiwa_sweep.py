"""Continuous sweeps: the iiwa runs a path at a stated speed and is sampled at a stated rate
(:meth:`IiwaBackend.move_along`), and ``sono_mj.acquire`` records one frame per sample.

On the analytic curved back (smooth skin): the samples are ``1 / rate`` apart in simulated
time, the achieved probe face stays within 0.5 mm of the commanded line and of the
commanded point of the same instant, moves ``speed / rate`` between frames at cruise speed,
presses 5 +- 1 N, and its pose is the numpy DH chain of the sample's joints (independent
of MuJoCo's kinematics). On the textured phantom: the continuous sweep, written as a PLUS
sequence and reconstructed, agrees with the truth where covered.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from sono_mj.acquire import SweepPlan, acquire, add_plan_arguments, compare, make_robot, plan_from_arguments, skin_pose, write_acquisition
from sono_mj.exceptions import ConfigurationError, PoseError, ReachabilityError, SimulationError
from sono_mj.imaging import LinearProbe
from sono_mj.plus import read_device_set, read_sequence
from sono_mj.reconstruct import reconstruct
from sono_mj.robot.kinematics import forward_kinematics
from sono_mj.surface import extract_surface
from tests.test_iiwa_kinematics import curved_back
from tests.test_iiwa_tracking import TOOL

SPEED, RATE, RAMP = 0.01, 20.0, 0.25  # 10 mm/s, 20 frames/s: 0.5 mm between frames
LENGTH = 0.02  # a 20 mm path along +y


@pytest.fixture(scope="module")
def back():
    volume = curved_back()
    surface = extract_surface(volume)
    backend = make_robot("iiwa")  # the paper's impedance: 2000 N/m, 50 N/m, 5 N
    backend.load(volume, surface)
    yield volume, surface, backend
    backend.close()


def line(volume, surface):
    """The commanded line: x at the volume's centre, y over LENGTH around it; via points 2 mm apart."""
    x, yc = volume.lower[:2] + 0.5 * volume.size[:2]
    ys = yc - LENGTH / 2 + np.arange(0.0, LENGTH + 1e-9, 0.002)
    return x, ys, [skin_pose(surface, x, float(y)) for y in ys]


@pytest.fixture(scope="module")
def swept(back):
    volume, surface, backend = back
    x, ys, poses = line(volume, surface)
    assert backend.reset(poses[0], np.random.default_rng(0)).ok
    backend.start_recording()
    samples = backend.move_along(poses[1:], SPEED, RATE, ramp_time=RAMP)
    recorded = backend.recorded()
    backend.stop_recording()
    return x, ys, poses, samples, recorded


def test_samples_are_one_period_apart_over_the_whole_path(swept):
    x, ys, poses, samples, _ = swept
    times = np.array([s.time_s for s in samples])
    duration = LENGTH / SPEED + RAMP  # constant speed between two ramps (the path: 20 mm to within microns)
    assert times[0] == 0.0
    np.testing.assert_allclose(np.diff(times), 1.0 / RATE, atol=1e-9)
    assert duration - 1.0 / RATE - 1e-3 < times[-1] <= duration + 1e-3  # samples until the path ends


def test_the_probe_follows_the_line_at_speed_pressing_5_newton(back, swept):
    volume, surface, backend = back
    x, ys, poses, samples, _ = swept
    times = np.array([s.time_s for s in samples])
    achieved = np.array([s.pose.position for s in samples])
    # on the commanded line: across it (x) and along the normal (face on the skin)
    assert np.abs(achieved[:, 0] - x).max() < 0.5e-3
    normal_offset = [(p - np.array([p[0], p[1], surface.height(p[0], p[1])])) @ surface.normal(p[0], p[1]) for p in achieved]
    assert np.abs(normal_offset).max() < 1e-3
    # ... and where it should be at that instant (no lag beyond 0.5 mm)
    reference = np.array([s.reference.position for s in samples])
    assert np.linalg.norm(achieved - reference, axis=1).max() < 0.5e-3
    # at speed: speed / rate between frames while cruising, from the start to the end point
    cruise = (times[1:] > RAMP + 0.05) & (times[1:] < times[-1] - RAMP - 0.05)
    spacing = np.linalg.norm(np.diff(achieved, axis=0), axis=1)[cruise]
    assert cruise.sum() >= 30
    np.testing.assert_allclose(spacing, SPEED / RATE, rtol=0.1)
    assert achieved[0, 1] == pytest.approx(ys[0], abs=0.5e-3) and achieved[-1, 1] == pytest.approx(ys[-1], abs=0.5e-3)
    # the press held: every sample's force (mean over its 50 ms) within 1 N of 5 N
    forces = np.array([s.contact_force for s in samples])
    assert np.abs(forces - 5.0).max() < 1.0, forces
    # the probe stops at the end: the backend's pose is the last via point's
    np.testing.assert_allclose(backend.ctrl.site_pose().position[:2], poses[-1].position[:2], atol=0.5e-3)


def test_tracking_poses_are_the_forward_kinematics_of_the_joints(back, swept):
    """The sample poses and the recorded steps' face poses against the numpy DH chain."""
    volume, surface, backend = back
    _, _, _, samples, recorded = swept
    for s in samples:
        t = forward_kinematics(s.joints, TOOL)
        np.testing.assert_allclose(s.pose.position, backend.base_pos + t[:3, 3], atol=1e-9)
        np.testing.assert_allclose(s.pose.rotation, t[:3, :3], atol=1e-9)
    assert len(recorded["face_pose"]) == len(recorded["qpos"]) > 1000
    for k in range(0, len(recorded["qpos"]), 97):
        t = forward_kinematics(recorded["qpos"][k], TOOL)
        np.testing.assert_allclose(recorded["face_pose"][k, :3, 3], backend.base_pos + t[:3, 3], atol=1e-9)
        np.testing.assert_allclose(recorded["face_pose"][k, :3, :3], t[:3, :3], atol=1e-9)


def test_bad_paths_raise_naming_the_value_and_leave_the_probe(back):
    volume, surface, backend = back
    x, ys, poses, = line(volume, surface)[:3]
    assert backend.reset(poses[0], np.random.default_rng(1)).ok
    q = backend.ctrl.q
    far = poses[-1].with_position(poses[-1].position + np.array([1.5, 0.0, 0.0]))
    with pytest.raises(ReachabilityError, match=r"cannot pass \[.*\] mm .*unreachable"):
        backend.move_along([poses[1], far], SPEED, RATE)
    np.testing.assert_allclose(backend.ctrl.q, q, atol=1e-12)
    for kwargs, error, text in (({"speed_m_s": 0.0}, ConfigurationError, "speed_m_s"),
                                ({"sample_rate_hz": float("nan")}, ConfigurationError, "sample_rate_hz"),
                                ({"sample_rate_hz": 1000.0}, ConfigurationError, "physics rate")):
        with pytest.raises(error, match=text):
            backend.move_along(poses[1:], **{"speed_m_s": SPEED, "sample_rate_hz": RATE, **kwargs})
    with pytest.raises(PoseError, match="ProbePose"):
        backend.move_along([np.eye(4)], SPEED, RATE)
    # a blown-up simulation: SimulationError, the probe back at its start, the backend usable
    backend.data.qvel[:] = np.nan
    with pytest.raises(SimulationError, match="unstable"):
        backend.move_along(poses[1:3], SPEED, RATE)
    np.testing.assert_allclose(backend.ctrl.q, q, atol=1e-12)
    assert len(backend.move_along(poses[1:3], SPEED, RATE)) > 1


def test_kinematic_option_samples_the_knots_path():
    volume = curved_back()
    surface = extract_surface(volume)
    backend = make_robot("iiwa-kinematic")
    backend.load(volume, surface)
    x, ys, poses = line(volume, surface)
    backend.reset(poses[0], np.random.default_rng(0))
    samples = backend.move_along(poses[1:], SPEED, RATE, ramp_time=RAMP)
    achieved = np.array([s.pose.position for s in samples])
    reference = np.array([s.reference.position for s in samples])
    assert np.linalg.norm(achieved - reference, axis=1).max() < 0.05e-3  # the IK knots 2 mm apart
    assert all(s.contact_force == 5.0 for s in samples)
    backend.close()


# -- the acquisition --------------------------------------------------------------------
PROBE = LinearProbe(width=0.06, depth=0.06, shape=(120, 120))


def test_continuous_sweep_reconstructs_the_phantom(phantom, tmp_path):
    """Two 20 mm passes 30 mm apart over the analytic phantom, continuous at 10 mm/s, 20 frames/s."""
    plan = SweepPlan(passes=2, pass_spacing_mm=30.0, margin_mm=70.0, continuous=True)
    backend = make_robot("iiwa")
    acq = acquire(phantom, backend, plan, probe=PROBE, seed=1)
    backend.close()
    for p in (0, 1):
        stamps = acq.timestamps[acq.pass_index == p] - 1000.0 * p
        np.testing.assert_allclose(np.diff(stamps), 1.0 / plan.rate_hz, atol=1e-9)
    assert len(acq.images) in (2 * 45, 2 * 45 + 1, 2 * 46)  # 20 mm at 10 mm/s + a 0.25 s ramp: 2.25 s of 20 frames/s
    assert acq.info["distance_to_reference_mm"]["max"] < 1.0
    assert abs(acq.info["contact_force_n"]["median"] - 5.0) < 0.5
    seq, config = write_acquisition(acq, tmp_path, spacing_mm=1.0)
    rec = reconstruct(read_sequence(seq), read_device_set(config), method="sdw", radius_mm=1.0)
    agreement = compare(rec.to_volume("+z"), phantom, bone_gray=200.0)
    assert agreement["ncc"] >= 0.97
    assert agreement["bone_columns"] > 100 and agreement["bone_surface_within_1mm"] >= 0.9


def test_continuous_mode_is_a_plan_flag_and_needs_move_along(phantom):
    import argparse

    parser = argparse.ArgumentParser()
    add_plan_arguments(parser)
    assert plan_from_arguments(parser.parse_args(["--continuous"])).continuous
    assert not plan_from_arguments(parser.parse_args([])).continuous
    with pytest.raises(ConfigurationError, match="move_along"):
        acquire(phantom, make_robot("none"), SweepPlan(passes=1, margin_mm=75.0, continuous=True), probe=PROBE)
