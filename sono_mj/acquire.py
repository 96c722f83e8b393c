"""The robot's acquisition sweep: a tracked recording of a ground-truth volume.

``python -m sono_mj.acquire VOLUME --out DIR [--robot iiwa|iiwa-kinematic|none]
[--continuous] [--passes 3] [--pass-spacing-mm 30] [--speed-mm-s 10] [--rate-hz 20]
[--noise-mm 0] [--noise-deg 0] [--latency-ms 0] [--method sdw|plus]`` sweeps the probe
along the spine (world +y) over ``VOLUME`` (any file ``load_volume`` reads, e.g. a cohort
volume), in parallel passes across the lumbar region, records the image at every
achieved pose with the robot's forward kinematics as tracking, writes the recording as a
PLUS sequence with its device set, reconstructs it (:mod:`sono_mj.reconstruct`) and
compares the result with the ground truth (see ``docs/reconstruction.md``).

Defaults and why: 10 mm/s at 20 frames/s (0.5 mm between frames, the volumes' voxel);
the image plane across the sweep (the probe's array along world x, as the paper's
sweeps along the spine); passes 30 mm apart, centred on the volume's midline, so that
three 80 mm wide images overlap by 50 mm; the paper's impedance (2000 N/m in the skin
plane, 50 N/m along the probe, 5 N pressing) for the iiwa scene, whatever the
environment uses; the linear probe (an affine ``ImageToProbe``), 320 x 320 pixels
(0.25 mm, finer than the voxels).

Two ways to drive the robot, both through the backend's public interface:

* stop-and-go (default; any backend: ``load``, ``reset``, ``move``, ``close``): each
  frame's command is the next point of the pass on the skin, oriented along the skin
  normal; the recorded pose is the ``achieved`` pose the backend reports after the move
  (forward kinematics of the settled arm). The speed sets the frame spacing and the
  timestamps, the probe stops at every frame.
* continuous (``continuous=True``, ``--continuous``; the iiwa backends'
  ``move_along``): each pass is one path through via points ``VIA_MM`` apart on the pass,
  run at ``speed_mm_s`` (ramps of ``RAMP_S`` at both ends), and one frame is sampled
  every ``1 / rate_hz`` s of simulated time at the pose the arm has then (forward
  kinematics of its joints): frames 0.5 mm apart while the probe moves at 10 mm/s, closer
  on the ramps. The beam follows the skin normal smoothed over ``NORMAL_SMOOTHING_MM``
  (central differences of the height over +-5 mm): the probe face does not follow the
  voxel facets of the skin, and the arm is not shaken by them at speed (with the local
  normal the analytic phantom's sweep lagged by up to 5 mm and lost contact; see
  ``docs/reconstruction.md``).

Optional tracking errors are added to the recorded pose only (the image is sampled at
the true pose): Gaussian position noise (``noise_mm`` standard deviation per axis), a
random rotation (rotation vector with ``noise_deg`` standard deviation per axis), and a
latency (the pose recorded with frame ``k`` is the true pose ``latency`` earlier,
positions interpolated linearly).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

from sono_mj.exceptions import ConfigurationError, ImagingError, ReachabilityError, SimulationError
from sono_mj.imaging import ConvexProbe, LinearProbe, make_probe, sample_image
from sono_mj.plus import read_device_set, read_sequence, write_sequence
from sono_mj.pose import ProbePose
from sono_mj.reconstruct import Reconstruction, reconstruct, save_reconstruction
from sono_mj.scan_conversion import ScanConversion
from sono_mj.surface import SurfaceMap, extract_surface
from sono_mj.volume import Volume, load_volume

#: The paper's impedance: stiffness in the skin plane and along the probe (N/m), pressing force (N).
PAPER_IMPEDANCE = {"k_tangential": 2000.0, "k_normal": 50.0, "press_force": 5.0}
#: Default bone rule of :func:`compare`: a voxel is bone echo from the 99.5th percentile of the volume's own
#: gray values where both volumes fill (the cohort's specular bone echo is its brightest ~0.5 %; tissue speckle
#: reaches the 99th percentile) ...
BONE_QUANTILE = 0.995
#: ... if the tissue from this far to this far below it (mm) is acoustic shadow: its mean gray is under
#: ``SHADOW_FRACTION`` times the volume's median gray where both fill. Bone reflects nearly all the sound, so the
#: column below its echo is dark; a speckle peak has tissue below it.
SHADOW_MM = (3.0, 10.0)
SHADOW_FRACTION = 0.35
#: Continuous sweeps: via points of a pass this far apart (mm; the iiwa's knots are 2 mm apart) ...
VIA_MM = 2.0
#: ... the beam along the skin normal from height differences over +- this distance (mm) ...
NORMAL_SMOOTHING_MM = 5.0
#: ... and the speed ramped up and down over this time (s) at the ends of a pass (1.25 mm at 10 mm/s).
RAMP_S = 0.25


@dataclass(frozen=True)
class SweepPlan:
    """Where and how fast the probe sweeps (mm, s)."""

    speed_mm_s: float = 10.0
    rate_hz: float = 20.0
    passes: int = 3
    pass_spacing_mm: float = 30.0
    margin_mm: float = 10.0
    noise_mm: float = 0.0
    noise_deg: float = 0.0
    latency_ms: float = 0.0
    continuous: bool = False

    def __post_init__(self) -> None:
        if not (self.speed_mm_s > 0 and self.rate_hz > 0 and self.passes >= 1 and self.pass_spacing_mm >= 0 and self.margin_mm >= 0):
            raise ConfigurationError(f"sweep needs speed, rate > 0, passes >= 1, spacing and margin >= 0, got {self}")
        if self.noise_mm < 0 or self.noise_deg < 0 or self.latency_ms < 0:
            raise ConfigurationError(f"tracking noise and latency must be >= 0, got {self.noise_mm} mm, {self.noise_deg} deg, {self.latency_ms} ms")

    @property
    def step_mm(self) -> float:
        return self.speed_mm_s / self.rate_hz


def skin_pose(surface: SurfaceMap, x: float, y: float, smooth_mm: float = 0.0) -> ProbePose:
    """Probe on the skin at world (x, y): beam along the inward normal, array along world x.

    ``smooth_mm > 0``: the normal of the height's central differences over ``+- smooth_mm``
    (``n ~ (-dh/dx, -dh/dy, 1)``, the mean slope over ``2 smooth_mm``) instead of the
    surface's own normal (differences over half its grid spacing)."""
    z_axis = -surface.normal(x, y, smooth_mm * 1e-3 if smooth_mm > 0 else None)
    y_axis = np.array([1.0, 0.0, 0.0]) - z_axis[0] * z_axis
    y_axis /= np.linalg.norm(y_axis)
    x_axis = np.cross(y_axis, z_axis)
    return ProbePose(np.array([x, y, float(surface.height(x, y))]), np.column_stack([x_axis, y_axis, z_axis]))


def plan_passes(volume: Volume, plan: SweepPlan) -> list[tuple[float, np.ndarray]]:
    """``(x, ys)`` of each pass (m): along +y inside the volume less the margin, passes centred on its midline."""
    lo, hi = volume.lower * 1e3 + plan.margin_mm, volume.upper * 1e3 - plan.margin_mm
    if hi[1] <= lo[1]:
        raise ConfigurationError(f"{volume.name}: the volume is shorter along y than twice the margin {plan.margin_mm} mm")
    ys = np.arange(lo[1], hi[1] + 1e-9, plan.step_mm) * 1e-3
    centre = 0.5 * (volume.lower[0] + volume.upper[0]) * 1e3
    xs = centre + (np.arange(plan.passes) - (plan.passes - 1) / 2) * plan.pass_spacing_mm
    return [(float(x) * 1e-3, ys) for x in xs]


def image_to_probe_mm(geometry: LinearProbe | ScanConversion) -> np.ndarray:
    """PLUS ``ImageToProbe`` (mm per pixel): pixel (col i, row j) -> probe ``(0, y_P, z_P)``
    of ``geometry.plane_points[j, i]``, read off the regular pixel grid (the linear probe's
    image or a scan-converted convex one; a beam-space convex image is not affine)."""
    if isinstance(geometry, ConvexProbe):
        raise ImagingError("a beam-space convex image has no affine ImageToProbe: record ScanConversion(probe) images")
    points = geometry.plane_points * 1e3
    origin, along_col, along_row = points[0, 0], points[0, 1] - points[0, 0], points[1, 0] - points[0, 0]
    j, i = np.indices(points.shape[:2])
    if not np.allclose(points, origin + i[..., None] * along_col + j[..., None] * along_row, atol=1e-9):
        raise ImagingError(f"{type(geometry).__name__}: pixels are not a regular grid; no affine ImageToProbe")
    return np.array([[0.0, 0.0, 1.0, 0.0], [along_col[0], along_row[0], 0.0, origin[0]], [along_col[1], along_row[1], 0.0, origin[1]], [0, 0, 0, 1.0]])


@dataclass
class Acquisition:
    """A recorded sweep: frames, true and tracked probe poses (4 x 4, m), per-frame info."""

    images: np.ndarray
    true_poses: np.ndarray
    tracked_poses: np.ndarray
    timestamps: np.ndarray
    pass_index: np.ndarray
    move_ok: np.ndarray
    probe: LinearProbe | ScanConversion
    info: dict[str, Any] = field(default_factory=dict)


def _tracking_errors(true_poses: np.ndarray, timestamps: np.ndarray, pass_index: np.ndarray, plan: SweepPlan, rng: np.random.Generator) -> np.ndarray:
    tracked = true_poses.copy()
    if plan.latency_ms > 0:
        for p in np.unique(pass_index):
            k = np.flatnonzero(pass_index == p)
            t = timestamps[k] - plan.latency_ms * 1e-3
            for axis in range(3):
                tracked[k, axis, 3] = np.interp(t, timestamps[k], true_poses[k, axis, 3])
    if plan.noise_mm > 0:
        tracked[:, :3, 3] += rng.normal(scale=plan.noise_mm * 1e-3, size=(len(tracked), 3))
    if plan.noise_deg > 0:
        turn = Rotation.from_rotvec(np.deg2rad(rng.normal(scale=plan.noise_deg, size=(len(tracked), 3)))).as_matrix()
        tracked[:, :3, :3] = np.matmul(turn, tracked[:, :3, :3])
    return tracked


def acquire(volume: Volume, backend: Any, plan: SweepPlan = SweepPlan(), probe: LinearProbe | ConvexProbe | None = None, seed: int = 0,
            progress: bool = False) -> Acquisition:
    """Sweep ``backend``'s probe over ``volume`` (the ground truth) and record every frame.

    A convex probe's beam-space image is scan-converted (:class:`ScanConversion`, square
    pixels of its depth step) before it is recorded, so that the recording has an affine
    ``ImageToProbe`` and PLUS's clipping fan (``acq.probe`` is then the conversion).

    Each pass starts with ``backend.reset`` at its first point. Stop-and-go: every further
    frame is a ``backend.move`` to the next point; a move the robot refuses leaves the
    probe where it was: that frame is recorded at the pose reached (``move_ok`` False,
    counted). Continuous (``plan.continuous``): the rest of the pass is one
    ``backend.move_along`` at ``plan.speed_mm_s`` sampled at ``plan.rate_hz``; a frame per
    sample at its achieved pose, time stamped with its simulated time; a pass the robot
    cannot run raises (``ReachabilityError`` / ``SimulationError``, naming the pass).
    ``info["distance_to_reference_mm"]``: the achieved probe face's distance from the
    commanded skin point of the same instant (median, max).
    """
    probe = probe or LinearProbe(shape=(320, 320))
    converter = ScanConversion(probe) if isinstance(probe, ConvexProbe) else None
    surface = extract_surface(volume)
    backend.load(volume, surface)
    rng = np.random.default_rng(seed)
    images, poses, stamps, passes, ok, forces = [], [], [], [], [], []
    todo = plan_passes(volume, plan)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=None if plan.continuous else sum(len(ys) for _, ys in todo), desc="acquire", unit="frame", file=sys.stderr)
    if plan.continuous and not hasattr(backend, "move_along"):
        raise ConfigurationError(f"a continuous sweep needs a backend with move_along (iiwa, iiwa-kinematic), got {getattr(backend, 'name', backend)!r}")
    errors = []

    def record(p: int, pose: ProbePose, time_s: float, ok_: bool, force: Any) -> None:
        image = sample_image(volume, pose, probe)
        images.append(converter.convert(image) if converter is not None else image)
        poses.append(pose.matrix)
        stamps.append(p * 1000.0 + time_s)
        passes.append(p)
        ok.append(ok_)
        forces.append(float(force) if np.isscalar(force) else np.nan)
        if bar is not None:
            bar.update()

    for p, (x, ys) in enumerate(todo):
        if plan.continuous:
            start = backend.reset(skin_pose(surface, x, float(ys[0]), NORMAL_SMOOTHING_MM), rng)
            if not start.ok:
                raise ReachabilityError(f"{volume.name}: pass {p} cannot start at {np.round(start.achieved.position * 1e3, 1).tolist()} mm: {start.status}")
            every = max(1, int(round(VIA_MM / plan.step_mm)))
            vias = [skin_pose(surface, x, float(y), NORMAL_SMOOTHING_MM) for y in [*ys[every::every], *([ys[-1]] if (len(ys) - 1) % every else [])]]
            try:
                samples = backend.move_along(vias, plan.speed_mm_s * 1e-3, plan.rate_hz, ramp_time=RAMP_S)
            except (ReachabilityError, SimulationError) as err:
                raise type(err)(f"{volume.name}: pass {p} (x = {x * 1e3:.1f} mm): {err}") from None
            for sample in samples:
                record(p, sample.pose, sample.time_s, True, sample.contact_force)
                errors.append(np.linalg.norm(sample.pose.position - sample.reference.position) * 1e3)
            continue
        for k, y in enumerate(ys):
            command = skin_pose(surface, x, float(y))
            result = backend.reset(command, rng) if k == 0 else backend.move(command)
            record(p, result.achieved, k / plan.rate_hz, result.status == "ok", result.info.get("contact_force"))
    if bar is not None:
        bar.close()
    true_poses, timestamps, pass_index = np.array(poses), np.array(stamps), np.array(passes)
    tracked = _tracking_errors(true_poses, timestamps, pass_index, plan, rng)
    info = {"plan": asdict(plan), "robot": getattr(backend, "name", "?"), "moves_refused": int(len(ok) - sum(ok))}
    if errors:
        info["distance_to_reference_mm"] = {"median": float(np.median(errors)), "max": float(np.max(errors))}
    if np.isfinite(forces).any():
        info["contact_force_n"] = {"median": float(np.nanmedian(forces)), "min": float(np.nanmin(forces)), "max": float(np.nanmax(forces))}
    return Acquisition(np.array(images), true_poses, tracked, timestamps, pass_index, np.array(ok), converter or probe, info)


def write_acquisition(acq: Acquisition, folder: str | Path, spacing_mm: float, grid: Volume | None = None) -> tuple[Path, Path]:
    """The recording as PLUS files: ``sweep.igs.mha`` (per-frame ``ProbeToReference``, mm) and ``sweep_config.xml``.

    ``grid``: reconstruct onto this volume's voxel grid (``OutputOrigin`` and
    ``OutputExtent`` in the configuration; ``Reference`` is the world frame), e.g. the
    ground truth's, so that the reconstruction is a patient on the same grid; ``None``:
    the grid covers the frames (PLUS's rule), ``spacing_mm`` isotropic.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    to_mm = acq.tracked_poses.copy()
    to_mm[:, :3, 3] *= 1e3
    sequence = write_sequence(folder / "sweep.igs.mha", acq.images, {"ProbeToReference": to_mm}, timestamps=acq.timestamps)
    matrix = " ".join(f"{v:.9g}" for v in image_to_probe_mm(acq.probe).reshape(-1))
    spacing = f"{spacing_mm} {spacing_mm} {spacing_mm}"
    placement = ""
    if grid is not None:
        spacing = " ".join(f"{v:.9g}" for v in grid.spacing * 1e3)
        extent = " ".join(f"0 {n - 1}" for n in grid.shape)
        placement = f' OutputOrigin="{" ".join(f"{v:.9g}" for v in grid.origin * 1e3)}" OutputExtent="{extent}"'
    if isinstance(acq.probe, ScanConversion):
        placement += "".join(f' {k}="{v}"' for k, v in acq.probe.plus_fan().items())
    config = folder / "sweep_config.xml"
    config.write_text(
        '<PlusConfiguration version="2.1">\n  <CoordinateDefinitions>\n'
        f'    <Transform From="Image" To="Probe" Matrix="{matrix}"/>\n  </CoordinateDefinitions>\n'
        f'  <VolumeReconstruction OutputSpacing="{spacing}"{placement} Interpolation="LINEAR"\n'
        '    CompoundingMode="MEAN" FillHoles="ON" ReferenceCoordinateFrame="Reference" ImageCoordinateFrame="Image">\n'
        '    <HoleFilling><HoleFillingElement Type="STICK" StickLengthLimit="9" NumberOfSticksToUse="1"/></HoleFilling>\n'
        "  </VolumeReconstruction>\n</PlusConfiguration>\n"
    )
    return sequence, config


def first_bone_depth(data: np.ndarray, spacing_z: float, threshold: float, shadow_gray: float,
                     shadow_mm: tuple[float, float] = SHADOW_MM) -> np.ndarray:
    """Per (x, y) column of ``data`` (z up), the height (m above voxel 0) of the first bone echo
    going down, NaN if none: the highest voxel ``>= threshold`` under which the voxels
    ``shadow_mm[0]`` to ``shadow_mm[1]`` deeper average below ``shadow_gray`` (the echo's
    acoustic shadow; outside the volume counts as shadow)."""
    near, far = (max(1, int(round(mm * 1e-3 / spacing_z))) for mm in shadow_mm)
    if far < near:
        raise ConfigurationError(f"shadow_mm must be an increasing (near, far) pair of depths, got {shadow_mm!r}")
    # running sums along z with ``far`` zero voxels below the volume: deeper[z] = mean of data[z - far .. z - near]
    padded = np.concatenate([np.zeros(data.shape[:2] + (far,), np.float64), data.astype(np.float64)], axis=2)
    sums = np.concatenate([np.zeros(data.shape[:2] + (1,)), np.cumsum(padded, axis=2)], axis=2)
    z = np.arange(data.shape[2])
    deeper = (sums[:, :, z + far - near + 1] - sums[:, :, z]) / (far - near + 1)
    bone = (data >= threshold) & (deeper < shadow_gray)
    has = bone.any(axis=2)
    top = data.shape[2] - 1 - np.argmax(bone[:, :, ::-1], axis=2)
    return np.where(has, top * spacing_z, np.nan)


def bone_threshold(values: np.ndarray | Volume, bone_gray: float | None = None, bone_quantile: float = BONE_QUANTILE) -> float:
    """The gray value from which a voxel counts as bone echo: ``bone_gray`` if given,
    else the ``bone_quantile`` quantile of the non-zero ``values`` (a volume's data or
    some of its voxels: a rule that follows each volume's gray scale instead of a fixed number)."""
    if bone_gray is not None:
        if not (np.isfinite(bone_gray) and bone_gray > 0):
            raise ConfigurationError(f"bone_gray must be a positive gray value, got {bone_gray!r}")
        return float(bone_gray)
    if not 0.0 < bone_quantile < 1.0:
        raise ConfigurationError(f"bone_quantile must lie in (0, 1), got {bone_quantile!r}")
    data = np.asarray(values.data if isinstance(values, Volume) else values)
    if not (data > 0).any():
        raise ConfigurationError("bone_threshold: no non-zero gray value to take a quantile of")
    return float(np.quantile(data[data > 0], bone_quantile))


def compare(reconstructed: Volume, truth: Volume, bone_gray: float | None = None, bone_quantile: float = BONE_QUANTILE) -> dict[str, float]:
    """Agreement of a reconstruction with the ground truth where it is covered.

    The truth is sampled (trilinear) at the reconstruction's voxel centres (both in the
    world frame); NCC over the voxels both fill (non-zero); the bone surface is the first
    bone echo down each column (:func:`first_bone_depth`: a voxel >= :func:`bone_threshold`
    with acoustic shadow below it), in each volume by its own threshold (``bone_gray`` for
    both if given: compounding averages the specular echo with its neighbours, so a
    reconstruction's brightest voxels are dimmer than the truth's) over the voxels both
    fill; reported: the truth's bone columns, the fraction of them where the
    reconstruction finds bone too, and the distance where both do; the
    skin is what the environment uses (:func:`sono_mj.surface.extract_surface` of each),
    compared over the columns both footprints cover (signed: reconstruction minus truth).
    """
    idx = np.stack(np.indices(reconstructed.shape), axis=0).reshape(3, -1).astype(float)
    world = reconstructed.origin[:, None] + idx * reconstructed.spacing[:, None]
    coords = (world - truth.origin[:, None]) / truth.spacing[:, None]
    expected = map_coordinates(truth.data.astype(np.float32), coords, order=1, cval=0.0).reshape(reconstructed.shape)
    ours = reconstructed.data.astype(np.float32)
    both = (ours > 0) & (expected > 0)
    a, b = ours[both] - ours[both].mean(), expected[both] - expected[both].mean()
    ncc = float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum())) if both.any() else float("nan")
    dz = reconstructed.spacing[2]
    heights, thresholds = [], []
    for data in (ours, expected):
        values = data[both]
        thresholds.append(bone_threshold(values, bone_gray, bone_quantile) if values.size else float("nan"))
        shadow = SHADOW_FRACTION * float(np.median(values)) if values.size else 0.0
        heights.append(first_bone_depth(np.where(both, data, 0), dz, thresholds[-1], shadow))
    h_ours, h_truth = heights
    diff = np.abs(h_ours - h_truth)[np.isfinite(h_ours) & np.isfinite(h_truth)] * 1e3
    truth_columns = int(np.isfinite(h_truth).sum())
    skin_ours, skin_truth = extract_surface(reconstructed), extract_surface(truth)
    xs, ys = np.meshgrid(skin_ours.xs, skin_ours.ys, indexing="ij")
    on_both = skin_ours.footprint & np.asarray(skin_truth.inside(xs, ys))
    skin = (skin_ours.heights - np.asarray(skin_truth.height(xs, ys)))[on_both] * 1e3
    return {
        "ncc": ncc,
        "covered_fraction_of_truth": float(both.sum() * np.prod(reconstructed.spacing) / max(1e-12, (truth.data > 0).sum() * np.prod(truth.spacing))),
        "mean_abs_gray_diff": float(np.abs(ours[both] - expected[both]).mean()) if both.any() else float("nan"),
        "bone_gray": thresholds[1],
        "bone_gray_reconstructed": thresholds[0],
        "bone_columns_truth": truth_columns,
        "bone_found_fraction": float(diff.size / truth_columns) if truth_columns else float("nan"),
        "bone_columns": int(diff.size),
        "bone_surface_median_mm": float(np.median(diff)) if diff.size else float("nan"),
        # 1e-6 mm of slack: a one-voxel step of 1 mm is 1.0000000002 mm in floating point
        "bone_surface_within_1mm": float((diff <= 1.0 + 1e-6).mean()) if diff.size else float("nan"),
        "skin_columns": int(skin.size),
        "skin_median_mm": float(np.median(skin)) if skin.size else float("nan"),
        "skin_within_1mm": float((np.abs(skin) <= 1.0).mean()) if skin.size else float("nan"),
        "footprint_fraction_of_truth": float(skin_ours.footprint.sum() * np.prod(reconstructed.spacing[:2]) / (skin_truth.footprint.sum() * np.prod(truth.spacing[:2]))),
    }


def acquired_patient(rec: Reconstruction, truth: Volume, name: str | None = None) -> Volume:
    """The reconstruction as a patient: world-aligned (``Reference`` is the world frame,
    so ``up = "+z"``), with the ground truth's goal. The environment extracts its skin
    from the reconstruction's own non-zero voxels (the paper's rule, as for any volume)."""
    volume = rec.to_volume("+z", name=name or f"{truth.name}-acquired")
    return volume.with_goal(truth.goal)


def acquire_patient(
    truth: Volume,
    backend: Any,
    folder: str | Path,
    plan: SweepPlan = SweepPlan(),
    method: str = "sdw",
    probe: LinearProbe | ConvexProbe | None = None,
    seed: int = 0,
    same_grid: bool = True,
    progress: bool = False,
    bone_gray: float | None = None,
) -> tuple[Volume, dict[str, Any]]:
    """Sweep ``truth``, write the recording to ``folder``, reconstruct it, save the patient.

    ``same_grid``: reconstruct on the truth's voxel grid (so the environment's start
    region, a fraction of the volume's extent, is the same place on both); otherwise the
    grid covers the frames at the truth's smallest spacing. Writes
    ``folder/reconstructed.mha`` (+ goal sidecar) and ``folder/report.json``; returns
    the patient and the report.
    """
    folder = Path(folder)
    acq = acquire(truth, backend, plan, probe=probe, seed=seed, progress=progress)
    seq_path, config_path = write_acquisition(acq, folder, float(truth.spacing.min() * 1e3), grid=truth if same_grid else None)
    # the patient's skin is where the images begin: no share of the first rows for the air above the face
    rec = reconstruct(read_sequence(seq_path), read_device_set(config_path), method=method, progress=progress, clip_to_image=True)
    source = {"sequence": str(seq_path), "ground_truth": str(truth.metadata.get("source", truth.name))}
    out = save_reconstruction(rec, folder / "reconstructed.mha", up="+z", goal=truth.goal, source=source)
    patient = acquired_patient(rec, truth)
    report = {"out": str(out), "frames": int(len(acq.images)), **acq.info, "reconstruction": rec.stats,
              "agreement": compare(patient, truth, bone_gray=bone_gray)}
    (folder / "report.json").write_text(json.dumps(report, indent=2))
    return patient, report


def make_robot(robot: str, stiffness: tuple[float, float] | None = None) -> Any:
    """The backend by name; the iiwa gets the paper's impedance unless ``stiffness`` (N/m) says otherwise."""
    from sono_mj.backends import make_backend

    if robot == "none":
        return make_backend("none")
    from sono_mj.robot.scene import SceneOptions

    impedance = dict(PAPER_IMPEDANCE)
    if stiffness is not None:
        impedance["k_tangential"], impedance["k_normal"] = stiffness
    return make_backend(robot, scene_options=SceneOptions(**impedance), check_reachability=False)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sono_mj.acquire", description=__doc__.splitlines()[0])
    p.add_argument("volume", help="ground-truth volume (any format load_volume reads)")
    p.add_argument("--out", required=True, help="output folder (sweep.igs.mha, sweep_config.xml, reconstruction)")
    p.add_argument("--robot", default="iiwa", choices=["iiwa", "iiwa-kinematic", "none"])
    p.add_argument("--stiffness", type=float, nargs=2, default=None, metavar=("TANGENTIAL", "NORMAL"), help="N/m (default the paper's 2000 50)")
    add_plan_arguments(p)
    p.add_argument("--method", default="sdw", choices=["sdw", "plus"], help="reconstruction (default the paper's sdw)")
    add_probe_arguments(p)
    p.add_argument("--frames-grid", action="store_true", help="grid covering the frames instead of the truth's grid")
    p.add_argument("--bone-gray", type=float, default=None, help=f"bone echo threshold of the comparison, both volumes (default: each volume's own {100 * BONE_QUANTILE:g}th percentile)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    truth = load_volume(args.volume)
    backend = make_robot(args.robot, tuple(args.stiffness) if args.stiffness else None)
    try:
        _, report = acquire_patient(truth, backend, args.out, plan_from_arguments(args), method=args.method, seed=args.seed,
                                    probe=recording_probe(args.probe, args.image_pixels), same_grid=not args.frames_grid, progress=True, bone_gray=args.bone_gray)
    finally:
        backend.close()
    print(json.dumps(report, indent=2))
    return 0


def recording_probe(kind: str = "linear", pixels: int = 320) -> LinearProbe | ConvexProbe:
    """The recording probe: the 80 mm linear one, or the C5-1B-class convex one
    (:class:`~sono_mj.imaging.ConvexProbe` defaults), on ``pixels`` x ``pixels`` (beam space for the convex)."""
    return make_probe(kind, shape=(int(pixels), int(pixels)))


PLAN_FIELDS = ("speed_mm_s", "rate_hz", "passes", "pass_spacing_mm", "margin_mm", "noise_mm", "noise_deg", "latency_ms", "continuous")


def add_plan_arguments(parser: argparse.ArgumentParser) -> None:
    """``--speed-mm-s``, ``--rate-hz``, ..., ``--continuous``: the :class:`SweepPlan` fields, with its defaults."""
    defaults = SweepPlan()
    for name in PLAN_FIELDS:
        flag = "--" + name.replace("_", "-")
        if name == "continuous":
            parser.add_argument(flag, action="store_true", help="one continuous path per pass at the speed, a frame every 1 / rate s (iiwa robots)")
        else:
            parser.add_argument(flag, type=int if name == "passes" else float, default=getattr(defaults, name))


def add_probe_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--probe", default="linear", choices=["linear", "convex"],
                        help="recording probe: linear 80 x 80 mm, or convex (C5-1B class: R 50 mm, 70 deg, 90 mm; scan-converted)")
    parser.add_argument("--image-pixels", type=int, default=320, help="rows = columns of each frame (beam space for the convex probe)")


def plan_from_arguments(args: argparse.Namespace) -> SweepPlan:
    return SweepPlan(**{k: getattr(args, k) for k in PLAN_FIELDS})


if __name__ == "__main__":
    sys.exit(main())
