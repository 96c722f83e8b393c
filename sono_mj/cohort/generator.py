"""One synthetic scan: subject anatomy + scan set-up -> a :class:`sono_mj.Volume` with its goal.

World frame of a scan (docs/cohort.md): x lateral (+x = the patient's right), y along the spine
(+y cranial), z up out of the back. The patient lies prone on the bed (z = 0 is about the
bed), shifted by a few mm and turned by a few degrees about z; the volume is the box a
robotic sweep covered, centred near L3 with a random offset, its top just above the
highest skin point. Voxels are cubes of ``voxel_mm``.

The goal is the paramedian sagittal lamina view (PSL) of ``GOAL_LEVEL`` on ``GOAL_SIDE``
(see :func:`psl_goal` and docs/cohort.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from sono_mj.cohort import anatomy
from sono_mj.cohort.anatomy import DEG, MM, PART_KINDS, REFLECTIVITY, SHADOW_DB, SubjectParams
from sono_mj.cohort.render import SEPTUM_ECHO, DURA_ECHO, LF_ECHO, Lines, RenderInputs, render
from sono_mj.exceptions import ConfigurationError, GoalError
from sono_mj.pose import ProbePose
from sono_mj.volume import Volume

#: Bumped whenever the generated volumes change (part of the cache key).
GENERATOR_VERSION = "5"

#: The goal: PSL over the laminae of L3 on the patient's left, 5 deg medial tilt.
GOAL_LEVEL = "L3"
GOAL_SIDE = "left"
GOAL_MEDIAL_TILT = 5.0 * DEG
#: Lateral position (m from the midline, vertebra frame) of the lamina point the beam aims at.
GOAL_LAMINA_OFFSET = 10.0 * MM

#: Mean volume size (mm) of the paper's data: 350 x 397 x 274 voxels of 0.5 mm.
PAPER_SIZE_MM = (175.0, 198.5, 137.0)
#: Half the default image width: the goal keeps at least this from the volume's x/y edges.
GOAL_EDGE_MARGIN = 0.040

VOXEL_RANGE_MM = (0.25, 4.0)


@dataclass(frozen=True)
class ScanParams:
    """Set-up of one scan of a subject (drawn by :func:`sample_scan`)."""

    scan: int
    size: np.ndarray  # (3,) m
    centre_offset: np.ndarray  # (2,) m, volume centre relative to the nominal L3 position
    shift: np.ndarray  # (2,) m, patient shift on the bed
    yaw: float  # rad, patient yaw on the bed
    gain_db: float
    dynamic_range: float  # dB
    max_depth: float  # m below the skin
    margins: np.ndarray  # (4,) m: footprint margins x-, x+, y-, y+
    margin_wave: np.ndarray  # (2,) m amplitude, rad phase of the footprint's lateral edges
    patches: np.ndarray  # (n, 4): x, y (fraction of extent), radius (m), loss (dB)

    def to_dict(self) -> dict:
        return {
            "size_mm": np.round(self.size / MM, 2).tolist(),
            "shift_mm": np.round(self.shift / MM, 2).tolist(),
            "yaw_deg": round(self.yaw / DEG, 3),
            "gain_db": round(self.gain_db, 2),
            "dynamic_range_db": round(self.dynamic_range, 2),
        }


def sample_scan(seed: int, subject: int, scan: int) -> ScanParams:
    """Draw scan ``scan`` of ``subject`` (independent of the voxel size)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2, int(subject), int(scan)]))
    size = np.array(PAPER_SIZE_MM) * MM * (1.0 + rng.uniform(-0.05, 0.05, 3))
    n_patches = int(rng.integers(1, 4))
    patches = np.column_stack(
        [
            rng.uniform(0.05, 0.95, n_patches),
            rng.uniform(0.05, 0.95, n_patches),
            rng.uniform(6.0, 14.0, n_patches) * MM,
            rng.uniform(6.0, 16.0, n_patches),
        ]
    )
    return ScanParams(
        scan=int(scan),
        size=size,
        centre_offset=np.array([rng.uniform(-6.0, 6.0), rng.uniform(-10.0, 10.0)]) * MM,
        shift=rng.uniform(-4.0, 4.0, 2) * MM,
        yaw=float(rng.uniform(-4.0, 4.0)) * DEG,
        gain_db=float(rng.uniform(-3.0, 3.0)),
        dynamic_range=float(rng.uniform(47.0, 55.0)),
        max_depth=float(rng.uniform(100.0, 120.0)) * MM,
        margins=rng.uniform(0.0, 5.0, 4) * MM,
        margin_wave=np.array([rng.uniform(0.0, 3.0) * MM, rng.uniform(0, 2 * np.pi)]),
        patches=patches,
    )


@dataclass
class PatientPlacement:
    """How the patient lies on the bed in a scan: shifted by ``params.shift`` and turned by
    ``params.yaw`` about z, so ``world = Rz(yaw) @ patient + (shift, 0)``; ``skin`` is
    the skin surface in the patient frame. The one definition of these maps (the scan
    set-up in :func:`make_scan` and :class:`Scan` use it)."""

    params: ScanParams
    skin: anatomy.Skin

    def world_from_patient(self, p: np.ndarray) -> np.ndarray:
        shift3 = np.array([self.params.shift[0], self.params.shift[1], 0.0])
        return anatomy.rigid(anatomy._rz(self.params.yaw), shift3, p)

    def patient_from_world_xy(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of the placement in the xy plane: ``Rz(-yaw) @ ((x, y) - shift)``."""
        c, s = np.cos(self.params.yaw), np.sin(self.params.yaw)
        dx, dy = x - self.params.shift[0], y - self.params.shift[1]
        return c * dx + s * dy, -s * dx + c * dy

    def skin_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Exact world skin height at world (x, y)."""
        u, v = self.patient_from_world_xy(np.asarray(x, float), np.asarray(y, float))
        return self.skin.height(u, v)


@dataclass
class Scan(PatientPlacement):
    """A scan before rendering: grid, anatomy maps, goal. ``skin_z`` is the exact skin."""

    subject: SubjectParams
    params: ScanParams
    voxel: float
    origin: np.ndarray  # world position of voxel (0, 0, 0)
    shape: tuple[int, int, int]
    spine: list[anatomy.Vertebra]
    skin: anatomy.Skin
    skin_z: np.ndarray  # (nx, ny) world z of the skin at the column centres
    footprint: np.ndarray  # (nx, ny) bool: columns the sweep covered
    inputs: RenderInputs
    goal: ProbePose
    goal_target: np.ndarray  # world point on the lamina the goal's central beam hits
    level: str
    side: str


def _check_args(subject: int, scan: int, voxel_mm: float) -> None:
    if int(subject) != subject or subject < 0:
        raise ConfigurationError(f"subject must be a non-negative integer, got {subject!r}")
    if int(scan) != scan or scan < 0:
        raise ConfigurationError(f"scan must be a non-negative integer, got {scan!r}")
    if not (VOXEL_RANGE_MM[0] <= float(voxel_mm) <= VOXEL_RANGE_MM[1]):
        raise ConfigurationError(
            f"voxel_mm must be in [{VOXEL_RANGE_MM[0]}, {VOXEL_RANGE_MM[1]}] mm, got {voxel_mm!r}"
        )


def _minmod_gradient(h: np.ndarray, spacing: float, axis: int) -> np.ndarray:
    """Gradient that ignores height jumps: the smaller one-sided difference (0 at sign change)."""
    fwd = np.diff(h, axis=axis, append=np.take(h, [-1], axis=axis)) / spacing
    bwd = np.diff(h, axis=axis, prepend=np.take(h, [0], axis=axis)) / spacing
    fwd = np.where(np.isfinite(fwd), fwd, 0.0)
    bwd = np.where(np.isfinite(bwd), bwd, 0.0)
    g = np.where(np.abs(fwd) < np.abs(bwd), fwd, bwd)
    return np.where(fwd * bwd > 0, g, 0.0)


def psl_goal(
    spine: list[anatomy.Vertebra],
    skin_height: Callable[[float, float], float],
    world_from_patient: Callable[[np.ndarray], np.ndarray],
    level: str = GOAL_LEVEL,
    side: str = GOAL_SIDE,
    tilt: float = GOAL_MEDIAL_TILT,
) -> tuple[ProbePose, np.ndarray]:
    """The PSL goal pose over ``level``'s lamina on ``side`` and the lamina point it aims at.

    Target: the dorsal lamina surface at ``GOAL_LAMINA_OFFSET`` lateral of the midline, at
    the lamina's cranio-caudal centre. Orientation: the array (y_P) along the spine's
    cranio-caudal axis at that level projected on the skin (pointing caudally, so the image
    shows cranial on the left), the face following the skin's slope along the spine, the
    beam tilted ``tilt`` towards the midline about the array axis. Position: where that
    central beam enters the skin (z = skin height there).
    """
    if side not in ("left", "right"):
        raise ConfigurationError(f"goal side must be 'left' or 'right', got {side!r}")
    vert = next((v for v in spine if v.level == level), None)
    if vert is None or not vert.is_lumbar:
        raise ConfigurationError(f"goal level must be one of L1..L5, got {level!r}")
    sgn = -1.0 if side == "left" else 1.0  # the patient's left is -u
    a = sgn * GOAL_LAMINA_OFFSET * vert.scale
    b = vert.lamina_b
    c = vert.lamina_c - anatomy.LAMINA_LATERAL_SLOPE * (abs(a) - 2 * MM * vert.scale)
    target = world_from_patient(vert.to_patient(np.array([a, b, c])))
    midline = world_from_patient(vert.to_patient(np.array([0.0, b, c])))
    cranial = world_from_patient(vert.centre + vert.rotation[:, 1]) - world_from_patient(vert.centre)
    y_h = -np.array([cranial[0], cranial[1], 0.0])
    y_h /= np.linalg.norm(y_h)
    medial = float(np.sign((midline - target)[:2] @ np.array([-y_h[1], y_h[0]]))) or 1.0

    pos = np.array([target[0], target[1], float(skin_height(target[0], target[1]))])
    rot = np.eye(3)
    for _ in range(6):
        eps = 2.0 * MM
        slope = (skin_height(*(pos[:2] + eps * y_h[:2])) - skin_height(*(pos[:2] - eps * y_h[:2]))) / (2 * eps)
        y_p = y_h + np.array([0.0, 0.0, float(slope)])
        y_p /= np.linalg.norm(y_p)
        x_p = np.cross(y_p, [0.0, 0.0, -1.0])
        x_p /= np.linalg.norm(x_p)
        z_p = np.cross(x_p, y_p)
        rot0 = np.column_stack([x_p, y_p, z_p])
        ang = tilt * medial  # x_P = (-y_h[1], y_h[0], 0): a positive angle tips z_P towards +x_P
        ca, sa = np.cos(ang), np.sin(ang)
        rot = rot0 @ np.array([[ca, 0, sa], [0, 1, 0], [-sa, 0, ca]])
        beam = rot[:, 2]
        # entry point of the beam through the target on the skin: target - t * beam
        t = (pos[2] - target[2]) / max(-beam[2], 1e-6)
        p = target - t * beam
        pos = np.array([p[0], p[1], float(skin_height(p[0], p[1]))])
    return ProbePose(pos, rot), target


def make_scan(
    subject: int,
    scan: int,
    seed: int = 0,
    voxel_mm: float = 0.5,
    level: str = GOAL_LEVEL,
    side: str = GOAL_SIDE,
) -> Scan:
    """Everything about one scan except the voxels (cheap: a fraction of a second)."""
    _check_args(subject, scan, voxel_mm)
    sub = anatomy.sample_subject(seed, subject)
    prm = sample_scan(seed, subject, scan)
    voxel = float(voxel_mm) * MM
    spine = anatomy.build_spine(sub)
    skin = anatomy.build_skin(sub, spine)

    placement = PatientPlacement(prm, skin)
    world_from_patient = placement.world_from_patient

    # grid
    n = np.maximum(8, np.rint(prm.size / voxel).astype(int) + 1)
    nx, ny, nz = (int(v) for v in n)
    centre_xy = prm.centre_offset
    x0 = centre_xy[0] - 0.5 * (nx - 1) * voxel
    y0 = centre_xy[1] - 0.5 * (ny - 1) * voxel
    xs = x0 + voxel * np.arange(nx)
    ys = y0 + voxel * np.arange(ny)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    U, V = placement.patient_from_world_xy(X, Y)
    skin_z = skin.height(U, V)
    top = float(skin_z.max()) + 1.5 * MM
    z0 = top - (nz - 1) * voxel
    # snap z0 to the voxel lattice of the cohort (keeps grids of one scan nested across sizes)
    origin = np.array([x0, y0, z0])

    # bone: dorsal surfaces of all parts, rasterised with a maximum
    h = 0.6 * voxel  # < one cell: every cell under a surface receives a sample
    samples = anatomy.PartSamples()
    for vert in spine:
        anatomy.vertebra_surfaces(vert, h, samples)
    pts, kinds = samples.concatenate()
    pts_w = world_from_patient(pts)
    bone_z, winner = anatomy.splat_max(pts_w, pts_w[:, 2], x0, y0, voxel, voxel, (nx, ny))
    kind = np.where(winner >= 0, kinds[np.maximum(winner, 0)], -1)
    # close one-cell pits of the rasterised surface (ragged rims would show as streaks)
    low = z0 - 1.0
    closed = ndimage.grey_closing(np.where(np.isfinite(bone_z), bone_z, low), size=(3, 3))
    filled = (closed > low) & ~np.isfinite(bone_z)
    if filled.any():  # a filled cell takes the kind of its highest neighbour
        kind_near = ndimage.maximum_filter(np.where(np.isfinite(bone_z), kind, -1), size=3)
        kind = np.where(filled, kind_near, kind)
    bone_z = np.where(closed > low, closed, -np.inf)
    has_bone = np.isfinite(bone_z)
    refl = np.zeros((nx, ny))
    shadow = np.zeros((nx, ny))
    for idx, name in enumerate(PART_KINDS):
        refl[kind == idx] = REFLECTIVITY[name]
        shadow[kind == idx] = SHADOW_DB[name]
    bz_filled = np.where(has_bone, bone_z, np.nan)
    gx = _minmod_gradient(bz_filled, voxel, 0)
    gy = _minmod_gradient(bz_filled, voxel, 1)
    cos_inc = 1.0 / np.sqrt(1.0 + gx**2 + gy**2)
    bone_amp = np.where(has_bone, refl * (0.2 + 0.8 * cos_inc**2), 0.0)

    # canal sheets: ligamentum flavum and posterior dura
    lf_pts, dura_pts = [], []
    for vert in spine:
        lf, du = anatomy.canal_sheets(vert, h)
        lf_pts.append(lf)
        dura_pts.append(du)
    lf_w = world_from_patient(np.concatenate(lf_pts))
    du_w = world_from_patient(np.concatenate(dura_pts))
    lf_z, _ = anatomy.splat_max(lf_w, lf_w[:, 2], x0, y0, voxel, voxel, (nx, ny), fill=np.nan)
    dura_z, _ = anatomy.splat_max(du_w, du_w[:, 2], x0, y0, voxel, voxel, (nx, ny), fill=np.nan)
    lf_z = np.where(np.isfinite(lf_z), lf_z, np.nan)
    dura_z = np.where(np.isfinite(dura_z), dura_z, np.nan)
    # the canal contents only exist above the anterior complex
    below = has_bone & (np.nan_to_num(lf_z, nan=-1.0) < bone_z + 1.0 * MM)
    lf_z[below] = np.nan
    dura_z[has_bone & (np.nan_to_num(dura_z, nan=-1.0) < bone_z + 1.5 * MM)] = np.nan

    # soft tissue layers
    mu, _ = skin.midline(V)
    ul = np.abs(U - mu)  # lateral distance from the midline
    bone_depth = np.where(has_bone, skin_z - bone_z, np.inf)
    fat = sub.fat_thickness * (1.0 + 0.25 * np.clip(-V / 0.1, 0, 1.5)) * (1.0 + 0.35 * (ul / 0.09) ** 2)
    fat = np.minimum(fat, np.maximum(0.6 * np.minimum(bone_depth, 0.2), 3.0 * MM))
    muscle_amp = sub.muscle_echo * (1.0 + 0.15 * np.cos(np.clip(ul / 0.06, 0, np.pi)))
    fat_amp = np.full((nx, ny), sub.fat_echo)

    sk = (skin_z - z0) / voxel
    lines: list[Lines] = []
    # intermuscular septa (multifidus | longissimus, longissimus | iliocostalis): sheets from
    # the fascia down-medially to the bone, drawn per column at the depth they cross it
    for u_top, u_bot, depth_bot in ((32.0 * MM, 19.0 * MM, None), (62.0 * MM, 44.0 * MM, 0.055)):
        frac = (u_top - ul) / (u_top - u_bot)
        on = (frac >= 0) & (frac <= 1)
        deep = np.where(np.isfinite(bone_depth), bone_depth, fat + 0.035) if depth_bot is None else fat + depth_bot
        dc = fat + frac * (deep - fat)
        lines.append(Lines(np.where(on, sk - dc / voxel, np.nan), sigma=np.full((nx, ny), 0.45 * MM / voxel), amp=np.where(on, SEPTUM_ECHO, 0.0)))
    lines.append(Lines((lf_z - z0) / voxel, sigma=0.5 * MM / voxel, amp=np.full((nx, ny), LF_ECHO)))
    lines.append(Lines((dura_z - z0) / voxel, sigma=0.4 * MM / voxel, amp=np.full((nx, ny), DURA_ECHO)))

    # footprint of the sweep
    wave = prm.margin_wave[0] * (1 + np.sin(2 * np.pi * (Y - y0) / 0.12 + prm.margin_wave[1])) / 2
    footprint = (X >= xs[0] + prm.margins[0] + wave) & (X <= xs[-1] - prm.margins[1] - wave[::-1])
    footprint &= (Y >= ys[0] + prm.margins[2]) & (Y <= ys[-1] - prm.margins[3])
    # column gain: scan gain, contact loss on steep skin and near the sweep edges, patches
    gsx, gsy = np.gradient(skin_z, voxel)
    slope = np.degrees(np.arctan(np.hypot(gsx, gsy)))
    gain = prm.gain_db - 0.4 * np.maximum(slope - 15.0, 0.0)
    edge = ndimage.distance_transform_edt(footprint) * voxel
    gain -= 14.0 * np.clip(1.0 - edge / (6.0 * MM), 0.0, 1.0) ** 2
    goal, target = psl_goal(spine, placement.skin_height, world_from_patient, level=level, side=side)
    for fx, fy, rad, loss in prm.patches:
        px, py = xs[0] + fx * (xs[-1] - xs[0]), ys[0] + fy * (ys[-1] - ys[0])
        if np.hypot(px - goal.position[0], py - goal.position[1]) < 3.0 * rad + 0.02:
            continue  # the expert's goal image was acquired with good coupling
        gain -= loss * np.exp(-((X - px) ** 2 + (Y - py) ** 2) / (2 * rad**2))
    inputs = RenderInputs(
        shape=(nx, ny, nz),
        voxel=voxel,
        z0=z0,
        skin_z=skin_z,
        fat=fat,
        muscle_amp=muscle_amp,
        fat_amp=fat_amp,
        bone_z=np.where(has_bone, bone_z, -np.inf),
        bone_amp=bone_amp,
        shadow_db=shadow,
        dura_z=dura_z,
        lf_z=lf_z,
        lines=lines,
        gain_db=gain,
        footprint=footprint,
        fat_attenuation=sub.fat_attenuation,
        muscle_attenuation=sub.muscle_attenuation,
        max_depth=prm.max_depth,
        dynamic_range=prm.dynamic_range,
        speckle_seed=np.random.SeedSequence([int(seed), 3, int(subject), int(scan)]),
    )
    return Scan(
        subject=sub,
        params=prm,
        voxel=voxel,
        origin=origin,
        shape=(nx, ny, nz),
        spine=spine,
        skin=skin,
        skin_z=skin_z,
        footprint=footprint,
        inputs=inputs,
        goal=goal,
        goal_target=target,
        level=level,
        side=side,
    )


def volume_from_scan(scan: Scan, seed: int) -> Volume:
    """Render ``scan`` into a :class:`Volume` with its goal and metadata."""
    data = render(scan.inputs)
    g = scan.goal.position
    lower, upper = scan.origin[:2], scan.origin[:2] + scan.voxel * (np.array(scan.shape[:2]) - 1)
    if np.any(g[:2] - lower < GOAL_EDGE_MARGIN) or np.any(upper - g[:2] < GOAL_EDGE_MARGIN):
        raise GoalError(
            f"subject {scan.subject.subject} scan {scan.params.scan}: goal {np.round(g * 1e3, 1).tolist()} mm is "
            f"within {GOAL_EDGE_MARGIN * 1e3:.0f} mm of the volume's x/y edges"
        )
    meta = {
        "subject": scan.subject.subject,
        "scan": scan.params.scan,
        "level": scan.level,
        "side": scan.side,
        "seed": int(seed),
        "voxel_mm": round(scan.voxel / MM, 6),
        "generator_version": GENERATOR_VERSION,
        "goal_medial_tilt_deg": round(GOAL_MEDIAL_TILT / DEG, 3),
        "goal_target_m": np.round(scan.goal_target, 6).tolist(),
        "subject_params": scan.subject.to_dict(),
        "scan_params": scan.params.to_dict(),
    }
    name = f"sub{scan.subject.subject:02d}_scan{scan.params.scan}"
    return Volume(
        data=data,
        spacing=np.full(3, scan.voxel),
        origin=scan.origin,
        goal=scan.goal,
        name=name,
        metadata=meta,
    )


def generate_volume(subject: int, scan: int, seed: int = 0, voxel_mm: float = 0.5, *, level: str = GOAL_LEVEL, side: str = GOAL_SIDE) -> Volume:
    """A synthetic 3-D ultrasound volume of the lumbar spine with its PSL goal.

    Args:
        subject: virtual patient id (the default cohort uses 0..16).
        scan: scan id of that patient (0, 1, 2 in the cohort).
        seed: cohort seed; the same (subject, scan, seed, voxel_mm) gives the same bytes.
        voxel_mm: isotropic voxel size in mm (0.5 as the paper; 1.0 or 2.0 for fast runs).
        level, side: the goal's level and side (default L3, the patient's left).

    Returns:
        uint8 :class:`Volume` indexed [i, j, k] along world x, y, z, skin on the high-z side,
        gray 0 above the skin and outside the swept extent; ``goal`` the PSL pose on the skin;
        ``metadata`` with subject, scan, level, side, seed and the drawn parameters.
    """
    return volume_from_scan(make_scan(subject, scan, seed, voxel_mm, level=level, side=side), seed)
