"""The simulated acquisition sweep: recorded as PLUS files, reconstructed, against the truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sono_mj.acquire import (Acquisition, SweepPlan, acquire, acquire_patient, bone_threshold, compare, first_bone_depth, make_robot,
                             write_acquisition)
from sono_mj.exceptions import ConfigurationError
from sono_mj.imaging import LinearProbe, pixel_positions
from sono_mj.plus import image_to_frame, read_device_set, read_sequence
from sono_mj.pose import ProbePose
from sono_mj.reconstruct import reconstruct
from sono_mj.volume import Volume, load_volume, save_volume

PROBE = LinearProbe(width=0.06, depth=0.06, shape=(120, 120))
#: two 20 mm passes 30 mm apart over the middle of the 1 mm phantom: 82 frames
PLAN = SweepPlan(passes=2, pass_spacing_mm=30.0, margin_mm=70.0)
#: the analytic phantom's bone is gray 240, its tissue below 200 (the cohort's default quantile rule does not fit it)
PHANTOM_BONE = 200.0


def sweep(phantom, tmp_path, plan: SweepPlan) -> tuple[Acquisition, dict]:
    acq = acquire(phantom, make_robot("none"), plan, probe=PROBE, seed=1)
    seq, config = write_acquisition(acq, tmp_path, spacing_mm=1.0)
    rec = reconstruct(read_sequence(seq), read_device_set(config), method="sdw", radius_mm=1.0)
    assert rec.default_up == "+z"  # the probe looked down -z of the world
    return acq, compare(rec.to_volume("+z"), phantom, bone_gray=PHANTOM_BONE)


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


# -- acquired patients (the truth's grid, its goal) and the comparison's rules -------------
def test_acquired_patient_lies_on_the_truth_grid_with_its_goal(phantom, tmp_path):
    patient, report = acquire_patient(phantom, make_robot("none"), tmp_path, PLAN, method="plus", probe=PROBE, bone_gray=PHANTOM_BONE)
    assert patient.shape == phantom.shape
    np.testing.assert_allclose(patient.origin, phantom.origin, atol=1e-9)
    np.testing.assert_allclose(patient.spacing, phantom.spacing)
    np.testing.assert_allclose(patient.goal.matrix, phantom.goal.matrix)
    loaded = load_volume(tmp_path / "reconstructed.mha")  # what eval.evaluate --volumes reads
    np.testing.assert_array_equal(loaded.data, patient.data)
    np.testing.assert_allclose(loaded.goal.matrix, phantom.goal.matrix, atol=1e-9)
    agreement = report["agreement"]
    assert agreement["ncc"] >= 0.95 and abs(agreement["skin_median_mm"]) <= 0.25  # reconstructed clipped to the images
    assert report["reconstruction"]["clip_to_image"]
    assert json.loads((tmp_path / "report.json").read_text())["frames"] == 82


def test_compare_measures_a_one_voxel_lift_of_the_skin(phantom):
    """The truth moved up by one voxel (1 mm): skin +1 mm everywhere, bone +1 mm (so not within 0.5)."""
    lifted = np.zeros_like(phantom.data)
    lifted[:, :, 1:] = phantom.data[:, :, :-1]
    agreement = compare(Volume(lifted, phantom.spacing, phantom.origin), phantom, bone_gray=PHANTOM_BONE)
    assert agreement["skin_median_mm"] == pytest.approx(1.0, abs=1e-6)
    assert agreement["bone_columns"] > 100 and agreement["bone_surface_median_mm"] == pytest.approx(1.0)
    same = compare(phantom, phantom, bone_gray=PHANTOM_BONE)
    assert same["skin_median_mm"] == 0.0 and same["bone_surface_within_1mm"] == 1.0 and same["ncc"] == pytest.approx(1.0)


def test_bone_threshold_rule():
    data = np.zeros((4, 4, 4), dtype=np.uint8)
    data[..., :2] = np.arange(1, 33).reshape(4, 4, 2)  # non-zero 1..32, 32 zeros
    truth = Volume(data, np.full(3, 1e-3))
    assert bone_threshold(truth, bone_quantile=0.5) == pytest.approx(16.5)  # numpy's linear quantile of 1..32
    assert bone_threshold(truth, bone_gray=7.0) == 7.0
    for bad in ({"bone_gray": 0.0}, {"bone_gray": float("nan")}, {"bone_quantile": 1.0}):
        with pytest.raises(ConfigurationError, match="bone_"):
            bone_threshold(truth, **bad)
    with pytest.raises(ConfigurationError, match="no non-zero gray value"):
        bone_threshold(np.zeros(5))  # e.g. a reconstruction that covers none of the truth


def test_bone_echo_is_a_bright_voxel_with_acoustic_shadow_below():
    """One column per case (z up, 1 mm voxels, tissue 50): an echo of 240 with shadow (5)
    below is bone; the same echo with tissue below is a speckle peak; outside the volume
    counts as shadow; of two echoes the higher one with shadow wins."""
    col = lambda: np.full(40, 50.0)  # noqa: E731
    bone = col(); bone[:20] = 5.0; bone[20] = 240.0
    speckle = col(); speckle[25] = 240.0
    bottom = col(); bottom[1] = 240.0  # 3-10 mm below voxel 1 is below the volume
    both = col(); both[:10] = 5.0; both[10] = 240.0; both[30] = 240.0  # bone at 10, speckle at 30
    data = np.stack([bone, speckle, bottom, both])[:, None, :]
    heights = first_bone_depth(data, 1e-3, threshold=200.0, shadow_gray=0.35 * 50.0)[:, 0]
    np.testing.assert_allclose(heights[[0, 2, 3]], [0.020, 0.001, 0.010])
    assert np.isnan(heights[1])
    with pytest.raises(ConfigurationError, match="shadow_mm"):
        first_bone_depth(data, 1e-3, 200.0, 17.5, shadow_mm=(10.0, 3.0))


def test_compare_ignores_speckle_peaks_and_a_dimmer_reconstruction(phantom):
    """Bright isolated voxels 5 mm above the bone (tissue, not shadow, below them) move no
    bone surface; a reconstruction whose gray values are all 0.7 times the truth's finds
    the same bone surface by its own threshold, where one gray for both finds none."""
    truth = phantom.data
    bone_top = first_bone_depth(truth.astype(float), 1e-3, PHANTOM_BONE, 0.35 * np.median(truth[truth > 0]))
    i, j = np.nonzero(np.isfinite(bone_top))
    k = np.round(bone_top[i, j] / 1e-3).astype(int) + 5
    speckled = truth.copy()
    speckled[i[::3], j[::3], k[::3]] = 255
    peaks = compare(Volume(speckled, phantom.spacing, phantom.origin), phantom, bone_gray=PHANTOM_BONE)
    assert peaks["bone_columns"] > 100 and peaks["bone_found_fraction"] == 1.0 and peaks["bone_surface_within_1mm"] == 1.0
    assert peaks["bone_surface_median_mm"] == 0.0
    dim = Volume(np.round(truth * 0.7).astype(np.uint8), phantom.spacing, phantom.origin)
    own = compare(dim, phantom)
    assert own["bone_gray_reconstructed"] == pytest.approx(0.7 * own["bone_gray"], abs=1.0)
    assert own["bone_columns_truth"] > 100 and own["bone_found_fraction"] == 1.0 and own["bone_surface_within_1mm"] == 1.0
    assert compare(dim, phantom, bone_gray=PHANTOM_BONE)["bone_found_fraction"] == 0.0


def test_eval_acquired_runs_the_same_starts_on_truth_and_patient(phantom, tmp_path):
    from eval.acquired import main

    save_volume(phantom, tmp_path / "truth.npz")
    out = tmp_path / "out"
    # one pass at 1 mm per frame (the phantom's voxel), long enough to hold the start region
    main(["--volumes", str(tmp_path / "truth.npz"), "--passes", "1", "--margin-mm", "20", "--speed-mm-s", "20", "--cases-per-volume", "1",
          "--image-pixels", "80",
          "--voxel-mm", "1", "--bone-gray", "200", "--out", str(out), "--no-progress"])
    table = json.loads((out / "table.json").read_text())
    truth, acquired = table["truth"], table["acquired"]
    assert truth["protocol"]["start_seeds"] == acquired["protocol"]["start_seeds"]
    assert [r["summary"]["successes"] for r in truth["rows"]] == [1]  # the expert, on the phantom
    assert [r["summary"]["successes"] for r in acquired["rows"]] == [1]  # and on its acquired twin
    assert (out / "patients" / "truth" / "reconstructed.goal.json").exists()


@pytest.mark.parametrize("method, radius_mm", [("plus", None), ("sdw", 1.0), ("sdw", 2.0)])
def test_clipping_to_the_images_keeps_the_skin_where_the_images_begin(phantom, tmp_path, method, radius_mm):
    """PLUS's splatting (and the paper's sdw within its radius) gives the air above the probe
    face a share of the first image rows, so the skin the environment extracts sits about a
    voxel (linear) or the radius (sdw) above the truth's; with ``clip_to_image`` a voxel only
    takes pixels of frames whose imaged region it lies in: the skin within 0.25 mm of the
    truth's (median over the columns), the image agreement no worse."""
    from sono_mj.acquire import acquired_patient

    acq = acquire(phantom, make_robot("none"), PLAN, probe=PROBE, seed=1)
    seq, config = write_acquisition(acq, tmp_path, spacing_mm=1.0, grid=phantom)
    agreement = {}
    for clip in (False, True):
        rec = reconstruct(read_sequence(seq), read_device_set(config), method=method, radius_mm=radius_mm, clip_to_image=clip)
        agreement[clip] = compare(acquired_patient(rec, phantom), phantom, bone_gray=PHANTOM_BONE)
        assert rec.stats["clip_to_image"] == clip
    print(f"\n{method} r={radius_mm}: skin {agreement[False]['skin_median_mm']:+.2f} -> {agreement[True]['skin_median_mm']:+.2f} mm, "
          f"NCC {agreement[False]['ncc']:.3f} -> {agreement[True]['ncc']:.3f}")
    assert agreement[False]["skin_median_mm"] >= 0.5
    assert abs(agreement[True]["skin_median_mm"]) <= 0.25
    assert agreement[True]["ncc"] >= agreement[False]["ncc"] - 0.005
