"""The simulated acquisition sweep: recorded as PLUS files, reconstructed, against the truth."""

from __future__ import annotations

import numpy as np
import pytest

from sono_mj.acquire import Acquisition, SweepPlan, acquire, compare, make_robot, write_acquisition
from sono_mj.exceptions import ConfigurationError
from sono_mj.imaging import LinearProbe, pixel_positions
from sono_mj.plus import image_to_frame, read_device_set, read_sequence
from sono_mj.pose import ProbePose
from sono_mj.reconstruct import reconstruct

PROBE = LinearProbe(width=0.06, depth=0.06, shape=(120, 120))
#: two 20 mm passes 30 mm apart over the middle of the 1 mm phantom: 82 frames
PLAN = SweepPlan(passes=2, pass_spacing_mm=30.0, margin_mm=70.0)


def sweep(phantom, tmp_path, plan: SweepPlan) -> tuple[Acquisition, dict]:
    acq = acquire(phantom, make_robot("none"), plan, probe=PROBE, seed=1)
    seq, config = write_acquisition(acq, tmp_path, spacing_mm=1.0)
    rec = reconstruct(read_sequence(seq), read_device_set(config), method="sdw", radius_mm=1.0)
    assert rec.default_up == "+z"  # the probe looked down -z of the world
    return acq, compare(rec.to_volume("+z"), phantom)


def test_noise_free_sweep_reconstructs_the_truth(phantom, tmp_path):
    acq, agreement = sweep(phantom, tmp_path, PLAN)
    assert len(acq.images) == 2 * 41 and acq.move_ok.all()
    assert agreement["ncc"] >= 0.95
    assert agreement["bone_columns"] > 100 and agreement["bone_surface_within_1mm"] >= 0.95
    noisy_acq, noisy = sweep(phantom, tmp_path / "noisy", SweepPlan(**{**PLAN.__dict__, "noise_mm": 1.0, "noise_deg": 1.0}))
    assert noisy["ncc"] < agreement["ncc"] - 0.05  # the loss of 1 mm / 1 deg tracking noise shows
    np.testing.assert_array_equal(noisy_acq.true_poses, acq.true_poses)  # noise only in the tracking


def test_recording_maps_pixels_where_the_imaging_sampled_them(phantom, tmp_path):
    """The written ImageToProbe and ProbeToReference put each pixel where sample_image looked."""
    acq = acquire(phantom, make_robot("none"), SweepPlan(passes=1, margin_mm=75.0), probe=PROBE)
    seq_path, config_path = write_acquisition(acq, tmp_path, spacing_mm=1.0)
    matrices, valid, _ = image_to_frame(read_sequence(seq_path), read_device_set(config_path), "Reference")
    assert valid.all()
    k = len(acq.images) // 2
    expected = pixel_positions(ProbePose.from_matrix(acq.true_poses[k]), PROBE) * 1e3  # (rows, cols, 3) mm
    for row, col in [(0, 0), (119, 0), (0, 119), (60, 33)]:
        np.testing.assert_allclose((matrices[k] @ [col, row, 0, 1])[:3], expected[row, col], atol=1e-4)


def test_latency_shifts_the_tracked_poses_back_along_the_pass(phantom):
    plan = SweepPlan(passes=1, margin_mm=75.0, latency_ms=100.0)  # 2 frames at 20 Hz
    acq = acquire(phantom, make_robot("none"), plan, probe=PROBE)
    np.testing.assert_allclose(acq.tracked_poses[5:, :3, 3], acq.true_poses[3:-2, :3, 3], atol=1e-9)


@pytest.mark.parametrize("bad", [{"speed_mm_s": 0.0}, {"passes": 0}, {"noise_mm": -1.0}, {"latency_ms": -5.0}])
def test_bad_plans(bad):
    with pytest.raises(ConfigurationError):
        SweepPlan(**bad)


def test_margin_longer_than_the_volume(phantom):
    with pytest.raises(ConfigurationError, match="shorter along y than twice the margin"):
        acquire(phantom, make_robot("none"), SweepPlan(margin_mm=100.0), probe=PROBE)
