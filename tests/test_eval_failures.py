"""``python -m eval.failures``: where failed episodes end, checked on hand-made poses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from eval.failures import CLASSES, failure_class, goal_frame_offset, longest_spin_deg, main


def _pose(yaw_deg: float, position_mm=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A probe pointing down (z_P = -z), its array axis y_P turned ``yaw_deg`` about world z."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    y = np.array([c, s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    m = np.eye(4)
    m[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    m[:3, 3] = np.asarray(position_mm) * 1e-3
    return m


def test_offset_is_the_probe_position_in_the_goal_frame() -> None:
    goal = _pose(90.0, (10.0, 20.0, 30.0))  # the goal array axis y_G along world +y
    along = goal[:3, 1] * 0.020
    across = goal[:3, 0] * 0.005
    probe = _pose(90.0)
    probe[:3, 3] = goal[:3, 3] + along + across
    np.testing.assert_allclose(goal_frame_offset(probe, goal), [5.0, 20.0, 0.0], atol=1e-9)


@pytest.mark.parametrize(("success", "offset", "heading", "expected"), [
    (True, (30.0, 30.0, 0.0), 170.0, "success"),
    (False, (2.0, 22.0, 1.0), 3.0, "beside along the spine"),
    (False, (-11.0, -25.0, 0.0), -14.0, "beside along the spine"),
    (False, (20.0, 22.0, 0.0), 3.0, "aligned elsewhere"),
    (False, (2.0, 4.0, 0.0), 3.0, "aligned elsewhere"),  # close, yet failed: tilted
    (False, (2.0, 22.0, 0.0), 160.0, "turned round"),
    (False, (2.0, 22.0, 0.0), -121.0, "turned round"),
    (False, (2.0, 22.0, 0.0), 90.0, "transverse"),
    (False, (2.0, 22.0, 0.0), -16.0, "transverse"),
])
def test_failure_classes(success: bool, offset, heading: float, expected: str) -> None:
    assert failure_class(success, offset, heading) == expected


def test_spin_is_the_rotation_of_one_run_of_identical_turns_across_the_wrap() -> None:
    headings = [170.0 - 5.0 * i for i in range(81)]  # 80 turns of -5 deg, through -180/180
    headings = [(h + 180.0) % 360.0 - 180.0 for h in headings]
    assert longest_spin_deg(headings, [9] * 80) == pytest.approx(400.0)
    broken = [9] * 40 + [2] + [9] * 39  # a translation in between (heading unchanged there)
    h2 = headings[:41] + [headings[40]] + [(headings[40] - 5.0 * i + 180.0) % 360.0 - 180.0 for i in range(1, 40)]
    assert longest_spin_deg(h2, broken) == pytest.approx(200.0)
    back_and_forth = [8, 9] * 40
    h3 = [0.0] + [5.0 if i % 2 == 0 else 0.0 for i in range(80)]
    assert longest_spin_deg(h3, back_and_forth) == pytest.approx(5.0)


def test_cli_classifies_every_case_and_the_expert_succeeds(tmp_path: Path) -> None:
    out = tmp_path / "failures"
    assert main(["--phantom", "1", "--policy", "expert", "--policy", "random", "--max-steps", "60", "--out", str(out), "--no-progress"]) == 0
    results = json.loads((out / "failures.json").read_text())["results"]
    expert, random = results
    assert expert["counts"]["success"] == 3 and expert["cases"] == 3
    assert sum(random["counts"].values()) == 3 and set(random["counts"]) == set(CLASSES)
    for e in random["episodes"]:
        assert e["class"] == failure_class(e["success"], e["offset_mm"], e["heading_deg"])
    assert "| Expert (oracle) | 3 | 3 |" in (out / "failures.md").read_text()
