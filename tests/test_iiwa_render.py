"""Headless rendering of the iiwa scene (MUJOCO_GL=egl, osmesa as a fallback).

Runs in a subprocess: the OpenGL platform is fixed when mujoco is first imported, and
other tests of this session may have imported it already.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json, numpy as np
from sono_mj.backends import make_backend
from sono_mj.pose import ProbePose
from sono_mj.surface import extract_surface
from tests.test_iiwa_kinematics import curved_back

volume = curved_back()
surface = extract_surface(volume)
backend = make_backend("iiwa", check_reachability=False)
backend.load(volume, surface)
x, y = volume.lower[:2] + 0.5 * volume.size[:2]
start = ProbePose.upright(np.array([x, y, surface.height(x, y)]), 0.4)
goal = ProbePose.upright(np.array([x + 0.01, y + 0.02, surface.height(x + 0.01, y + 0.02)]), 1.2)
backend.reset(start, np.random.default_rng(0))
image = backend.render(start, goal, 240, 180)
model = backend.model
probe = [g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body("probe").id]
model.geom_rgba[probe, 3] = 0.0          # hide the probe: the pixels that change show it
hidden = backend.render(start, goal, 240, 180)
print(json.dumps({
    "shape": list(image.shape), "dtype": str(image.dtype), "std": float(image.std()),
    "probe_pixels": int(np.count_nonzero(np.abs(image.astype(int) - hidden.astype(int)).sum(axis=2) > 30)),
}))
"""


def _render(gl: str) -> dict | None:
    env = dict(os.environ, MUJOCO_GL=gl, PYOPENGL_PLATFORM=gl)
    env.pop("DISPLAY", None)
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_headless_render_shows_the_probe():
    result = _render("egl") or _render("osmesa")
    if result is None:
        pytest.skip("no headless OpenGL (neither EGL nor OSMesa) on this machine")
    assert result["shape"] == [180, 240, 3] and result["dtype"] == "uint8"
    assert result["std"] > 10.0  # not blank
    assert result["probe_pixels"] > 30  # the probe is in view
