import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sono_mj  # noqa: F401  (registers the environment)
from sono_mj.exceptions import ConfigurationError
from sono_mj.phantom import phantom_volumes
from sono_mj.pose import ProbePose
from sono_mj.surface import extract_surface
from sono_mj.volume import load_volume

INFO_KEYS = {
    "probe_pose", "commanded_pose", "goal_pose", "position_error_mm", "orientation_error_deg", "tilt_deg",
    "step_size_mm", "step_size_deg", "confidence", "is_success", "event", "delta_d", "delta_theta", "delta_c",
}


@pytest.fixture(scope="module")
def volumes():
    return phantom_volumes(2)


def make(volumes, **kw):
    return gym.make("SonoMJ/ProbeNav-v0", volumes=volumes, **kw)


def test_spaces_and_check_env(volumes):
    env = make(volumes)
    assert env.observation_space == gym.spaces.Box(0, 255, (4, 150, 150), np.uint8)
    assert env.action_space == gym.spaces.Discrete(10)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (4, 150, 150) and obs.dtype == np.uint8
    assert INFO_KEYS <= set(info)
    assert info["confidence"] is None
    np.testing.assert_allclose(info["probe_pose"], info["commanded_pose"])
    assert np.all(obs[0] == obs[3])  # the first observation repeats the first frame


def test_same_seed_same_episode(volumes):
    def rollout(seed):
        env = make(volumes)
        obs, info = env.reset(seed=seed)
        env.action_space.seed(seed)
        trace = [obs.copy()]
        for _ in range(25):
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            trace.append((obs.copy(), r, info["probe_pose"].copy()))
            if term or trunc:
                break
        return trace

    a, b, c = rollout(7), rollout(7), rollout(8)
    assert len(a) == len(b)
    np.testing.assert_array_equal(a[0], b[0])
    for x, y in zip(a[1:], b[1:]):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1] == y[1]
        np.testing.assert_array_equal(x[2], y[2])
    assert not np.array_equal(a[0], c[0])


def test_start_pose_distribution(volumes):
    env = make(volumes)
    vol = volumes[0]
    for seed in range(30):
        _, info = env.reset(seed=seed, options={"volume_index": 0})
        pose = ProbePose.from_matrix(info["probe_pose"])
        frac = (pose.position - vol.lower) / vol.size
        assert 0.3 <= frac[0] <= 0.7 and 0.2 <= frac[1] <= 0.8
        assert pose.tilt == pytest.approx(0.0, abs=1e-9)
        assert pose.position[2] == pytest.approx(env.unwrapped.get_surface(0).height(*pose.position[:2]))


def test_frame_stack_shifts(volumes):
    env = make(volumes)
    obs0, _ = env.reset(seed=0)
    obs1, *_ = env.step(0)
    np.testing.assert_array_equal(obs1[:3], obs0[1:])
    np.testing.assert_array_equal(obs1[3], env.unwrapped.image)


def test_expert_reaches_the_goal(volumes):
    env = make(volumes)
    successes = 0
    for seed in range(4):
        env.reset(seed=seed)
        while True:
            _, _, term, trunc, info = env.step(env.unwrapped.expert_action())
            if term or trunc:
                break
        successes += info["event"] == "goal"
    assert successes >= 3


def test_test_mode_does_not_stop_at_goal(volumes):
    env = make(volumes, mode="test")
    env.reset(seed=0)
    events = []
    while True:
        _, _, term, trunc, info = env.step(env.unwrapped.expert_action())
        events.append(info["event"])
        if term or trunc:
            break
    assert "goal" not in events and info["event"] in ("step_size_zero", "max_steps", "out_of_patient")
    assert info["is_success"]


def test_out_of_patient_ends_the_episode(volumes):
    env = make(volumes)
    vol = volumes[0]
    corner = vol.lower + np.array([0.002, 0.002, 0.0])
    surface = env.unwrapped.get_surface(0)
    start = ProbePose.upright([corner[0], corner[1], surface.height(corner[0], corner[1])], yaw=0.0)
    env.reset(seed=0, options={"volume_index": 0, "start_pose": start})
    _, r, term, _, info = env.step(1)  # -x' goes further off the volume
    assert info["event"] == "out_of_patient" and r == -1.0 and term


def test_render_rgb_array(volumes):
    env = make(volumes, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (150, 150, 3) and frame.dtype == np.uint8 and frame.std() > 1


def test_bad_options(volumes):
    with pytest.raises(ConfigurationError, match="robot"):
        make(volumes, robot="ur5")
    with pytest.raises(ConfigurationError, match="mode"):
        make(volumes, mode="eval")
    env = make(volumes)
    with pytest.raises(ConfigurationError, match="volume_index"):
        env.reset(options={"volume_index": 5})


def test_confidence_term_is_the_change_of_the_roi_mean(volumes):
    """info["confidence"] is c_t of the frame the agent sees (the ROI mean of its map, by
    the other solver backend), delta_c its change, and the reward of a move is the reward
    without the confidence term plus delta_c (same seed, same actions)."""
    from sono_mj.confidence import ConfidenceMapSolver

    with_c, without = make(volumes, confidence=True), make(volumes)
    obs, info = with_c.reset(seed=0)
    obs_plain, info_plain = without.reset(seed=0)
    np.testing.assert_array_equal(obs, obs_plain)
    assert info_plain["confidence"] is None
    c_t = ConfidenceMapSolver(backend="superlu").roi_mean  # SciPy's solve, not the env's solver
    prev = c_t(obs[-1])
    assert 0.05 < prev < 0.95 and info["confidence"] == pytest.approx(prev, abs=1e-9)
    moves_with_change = 0
    for action in (0, 2, 4, 6, 8, 1, 3, 5):
        obs, r, term, trunc, info = with_c.step(action)
        _, r_plain, term_plain, _, info_plain = without.step(action)
        now = c_t(obs[-1])
        assert info["confidence"] == pytest.approx(now, abs=1e-9)
        assert info["delta_c"] == pytest.approx(now - prev, abs=1e-9)
        assert info["event"] == info_plain["event"] and term == term_plain
        if info["event"] in ("move", "robot_failure"):
            assert r - r_plain == pytest.approx(now - prev, abs=1e-9)
            moves_with_change += abs(now - prev) > 1e-4
        prev = now
        if term or trunc:
            break
    assert moves_with_change >= 2


def test_runs_on_the_real_plus_volume(plus_path):
    vol = load_volume(plus_path, up="-z")
    surface = extract_surface(vol)
    centre = (vol.lower + vol.upper) / 2
    goal = ProbePose.upright([centre[0], centre[1], surface.height(centre[0], centre[1])], yaw=np.pi / 2)
    vol = vol.with_goal(goal)
    # The freehand phantom volume is mostly empty: relax the out-of-patient threshold.
    env = make([vol], task_options={"min_nonzero_fraction": 0.05, "start_x": (0.45, 0.55), "start_y": (0.4, 0.6)})
    obs, info = env.reset(seed=0)
    assert obs.any()
    for _ in range(30):
        obs, r, term, trunc, info = env.step(env.unwrapped.expert_action())
        assert np.isfinite(r)
        if term or trunc:
            break
    assert info["position_error_mm"] < 15
