"""Joint 7's stop: from every start heading the goal's heading is reachable the short way."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from sono_mj.backends.iiwa import IiwaBackend
from sono_mj.phantom import make_phantom
from sono_mj.pose import ProbePose
from sono_mj.surface import extract_surface


def test_reset_picks_the_wrist_that_can_turn_to_the_goal():
    volume = make_phantom(voxel_mm=1.0, seed=0)
    surface = extract_surface(volume)
    backend = IiwaBackend()
    backend.load(volume, surface)
    q7_stop = backend.model.jnt_range[6, 1]
    centre = volume.lower + 0.5 * volume.size
    p = [centre[0], centre[1], surface.height(centre[0], centre[1])]
    flipped = 0
    for yaw in np.linspace(0.0, 2 * np.pi, 16, endpoint=False):
        start = ProbePose.upright(p, yaw)
        result = backend.reset(start, np.random.default_rng(0))
        assert result.ok, result.status
        q = result.info["joint_positions"]
        q7_at_goal = backend._q7_to_goal(q[6], start)
        assert abs(q7_at_goal) < q7_stop, (np.rad2deg(yaw), np.rad2deg(q7_at_goal))
        assert abs(result.info["contact_force"] - 5.0) < 1.0
        flipped += abs(q[4]) > 1.0  # the wrist-flipped family has q5 far from 0
    assert flipped >= 1  # some start headings need the flip (otherwise this tests nothing)
    backend.close()
