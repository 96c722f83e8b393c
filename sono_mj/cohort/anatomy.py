"""Subject anatomy of the synthetic lumbar cohort: parameters, vertebra chain, skin.

Everything is in metres and radians. Two frames:

* the *patient frame* (u, v, w): u lateral (+u = the patient's right), v along the spine
  (+v cranial, v = 0 at the centre of the L3 body), w up (out of the back, = world z);
* a vertebra's *local frame* (a, b, c): a lateral, b cranial, c posterior, origin at the
  centre of the vertebral body. ``patient = centre + rotation @ (a, b, c)``.

The world frame of a scan is the patient frame turned by the patient's yaw on the bed and
shifted (see :mod:`sono_mj.cohort.generator`).

Bone is described by its *dorsal surface*: the probe looks down (-z) from the back and an
ultrasound beam stops at the first bone it meets, so what the image needs is, for every
column (x, y), the height of the topmost bone surface. Each bony part (spinous process,
laminae, articular processes, transverse processes, body, disc, sacrum, ilium, ribs) is an
implicit height field ``c = h(a, b)`` over a rectangle of its local (a, b) plane (rounded
plates, ellipsoidal caps, cylinders: see :func:`_rounded_plate` and friends). The parts are
sampled on a fine (a, b) grid, carried to the world by the vertebra's rigid transform and
rasterised into a world height map with a maximum (:func:`splat_max`), which is exact for the
topmost surface, handles the vertebra's lordotic tilt, scoliotic tilt and axial rotation, and
costs a few hundred thousand points per volume instead of millions of voxels.

Sources of the numbers: the published lumbar sonoanatomy figures listed in docs/cohort.md (vertebral body size, disc
heights, vertebra spacing, spinous tip depths, lamina depth/slope/lateral position,
ligamentum flavum depth and its BMI dependence, facet and transverse-process positions,
interlaminar gap, segmental lordosis), see docs/cohort.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import PchipInterpolator

MM = 1e-3
DEG = np.pi / 180.0

#: Levels modelled, cranial to caudal ("S1" is the sacrum as one piece).
LEVELS = ("T11", "T12", "L1", "L2", "L3", "L4", "L5", "S1")

#: Centre-to-centre spacing (mm) from each level to the next caudal one (published: 33-36 mm
#: in the lumbar spine, less in the lower thoracic spine).
_SPACING = {"T11": 28.0, "T12": 31.0, "L1": 33.5, "L2": 34.5, "L3": 35.5, "L4": 35.5, "L5": 34.0}
#: Body half-height (mm): body heights ~24-26 mm, so that spacing - height = disc height 8-10 mm.
_BODY_HALF_HEIGHT = {"T11": 11.0, "T12": 11.5, "L1": 12.0, "L2": 12.5, "L3": 12.75, "L4": 12.75, "L5": 12.5}
#: Body half-width (mm): ~47 mm wide (39-59) in L2-L5.
_BODY_HALF_WIDTH = {"T11": 17.0, "T12": 18.5, "L1": 20.5, "L2": 22.0, "L3": 23.5, "L4": 24.5, "L5": 25.0}
#: Spinous tip depth below the skin (mm) at BMI 27 (published: L1..L5 ~23, 23, 27, 33, 37).
TIP_DEPTH = {"T11": 21.0, "T12": 22.0, "L1": 23.0, "L2": 23.0, "L3": 27.0, "L4": 33.0, "L5": 37.0, "S1": 40.0}
#: Spinous tip height above the lamina surface (mm): laminae 22-27 mm deeper than the tip
#: (measured from the skin-side ends); the tip of L5 is small.
_SP_HEIGHT = {"T11": 14.0, "T12": 16.0, "L1": 19.0, "L2": 20.0, "L3": 21.0, "L4": 21.0, "L5": 18.0}
#: Transverse-process tip (mm lateral): tips ~41-49 mm lateral, L3 the longest.
_TP_TIP = {"T11": 26.0, "T12": 24.0, "L1": 38.0, "L2": 43.0, "L3": 47.0, "L4": 45.0, "L5": 41.0}
#: Segmental lordosis weights (published: L1-2 4, L2-3 8, L3-4 12, L4-5 17, L5-S1 32 deg).
_LORDOSIS_WEIGHTS = {"T11": -1.0, "T12": 2.0, "L1": 4.0, "L2": 8.0, "L3": 12.0, "L4": 17.0, "L5": 32.0}

#: Bone reflectivity per part (relative amplitude of the specular echo).
REFLECTIVITY = {"bone": 1.0, "tp": 0.9, "body": 0.75, "disc": 0.45}
#: Shadow depth (dB) beneath a part: bone blocks the beam, a disc only partly.
SHADOW_DB = {"bone": 48.0, "tp": 48.0, "body": 48.0, "disc": 18.0}
PART_KINDS = ("bone", "tp", "body", "disc")
#: Lateral fall of the dorsal lamina surface (m per m) from the spinous base to the pillar.
LAMINA_LATERAL_SLOPE = 0.22


@dataclass(frozen=True)
class SubjectParams:
    """The parameters that make one virtual patient (drawn by :func:`sample_subject`)."""

    subject: int
    scale: float  # vertebra size factor
    spacing_scale: float  # vertebra spacing factor
    bmi: float
    lordosis: float  # rad, T12-S1 lying
    pelvic_tilt: float  # rad, sagittal angle of L3
    scoliosis_amplitude: float  # m, lateral deviation of the apex
    scoliosis_wavelength: float  # m
    scoliosis_phase: float  # rad
    rotation_per_m: float  # rad/m axial rotation per lateral deviation
    lamina_slope: float  # rad, intrinsic sagittal slope of the laminae
    lamina_half_length: float  # m, cranio-caudal half length of a lamina
    fat_thickness: float  # m, subcutaneous fat over the paraspinal muscles
    muscle_bulk: float  # factor on the paraspinal bulge
    bulge_offset: float  # m, lateral position of the muscle bulge crest
    fat_echo: float  # echogenicity amplitudes (relative)
    muscle_echo: float
    fat_attenuation: float  # dB/m two-way net (after TGC)
    muscle_attenuation: float
    per_level_jitter: dict[str, np.ndarray] = field(default_factory=dict)  # level -> (3,) rad
    depth_factor: float = 1.0  # individual factor on the soft-tissue depth over the spine

    def to_dict(self) -> dict:
        """JSON-friendly summary (mm, deg) for the volume metadata."""
        return {
            "scale": round(self.scale, 4),
            "spacing_scale": round(self.spacing_scale, 4),
            "bmi": round(self.bmi, 2),
            "lordosis_deg": round(self.lordosis / DEG, 2),
            "pelvic_tilt_deg": round(self.pelvic_tilt / DEG, 2),
            "scoliosis_mm": round(self.scoliosis_amplitude / MM, 2),
            "lamina_slope_deg": round(self.lamina_slope / DEG, 2),
            "fat_mm": round(self.fat_thickness / MM, 2),
            "muscle_bulk": round(self.muscle_bulk, 3),
            "depth_factor": round(self.depth_factor, 3),
        }


def sample_subject(seed: int, subject: int) -> SubjectParams:
    """Draw subject ``subject`` of the cohort of ``seed`` (independent of scan and voxel size)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1, int(subject)]))
    bmi = float(np.clip(rng.normal(26.5, 4.0), 18.5, 36.0))
    scale = float(np.clip(rng.normal(1.0, 0.05), 0.88, 1.12))
    jitter = {lvl: rng.normal(0.0, 1.0, 3) for lvl in LEVELS}
    fat = (15.0 + 0.75 * (bmi - 27.0)) * MM * float(np.clip(rng.normal(1.0, 0.12), 0.7, 1.3))
    return SubjectParams(
        subject=int(subject),
        scale=scale,
        spacing_scale=scale * float(np.clip(rng.normal(1.0, 0.025), 0.94, 1.06)),
        bmi=bmi,
        lordosis=float(rng.uniform(32.0, 52.0)) * DEG,
        pelvic_tilt=float(rng.normal(0.0, 3.0)) * DEG,
        scoliosis_amplitude=float(rng.uniform(-4.0, 4.0)) * MM,
        scoliosis_wavelength=float(rng.uniform(0.25, 0.4)),
        scoliosis_phase=float(rng.uniform(0, 2 * np.pi)),
        rotation_per_m=float(rng.uniform(0.3, 0.8)) * DEG / MM,
        lamina_slope=float(rng.uniform(18.0, 28.0)) * DEG,
        lamina_half_length=float(rng.normal(9.0, 0.6)) * MM * scale,
        fat_thickness=max(5.0 * MM, fat),
        muscle_bulk=float(np.clip(rng.normal(1.0, 0.15), 0.65, 1.4)),
        bulge_offset=float(rng.uniform(30.0, 40.0)) * MM,
        fat_echo=float(rng.uniform(0.3, 0.5)),
        muscle_echo=float(rng.uniform(0.8, 1.2)),
        fat_attenuation=float(rng.uniform(0.6, 1.2)) * 1e2,  # 0.6-1.2 dB/cm
        muscle_attenuation=float(rng.uniform(1.8, 2.6)) * 1e2,  # 1.8-2.6 dB/cm
        per_level_jitter=jitter,
        depth_factor=float(np.clip(rng.normal(1.0, 0.07), 0.85, 1.18)),
    )


# -- vertebra chain ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Vertebra:
    """One level: its pose in the patient frame and its (scaled) dimensions in metres."""

    level: str
    centre: np.ndarray  # (3,) patient frame
    rotation: np.ndarray  # (3, 3) local -> patient
    scale: float
    spacing_below: float  # m to the next caudal centre (0 for S1)
    spacing_above: float
    lamina_c: float  # c of the posterior lamina surface at the lamina centre
    lamina_b: float  # b of the lamina centre
    lamina_half_length: float
    lamina_slope: float
    canal_c: float  # c of the ligamentum flavum (posterior canal wall)

    def to_patient(self, local: np.ndarray) -> np.ndarray:
        """Local (..., 3) points to the patient frame."""
        return rigid(self.rotation, self.centre, local)

    @property
    def is_lumbar(self) -> bool:
        return self.level.startswith("L")


def rigid(rotation: np.ndarray, translation: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``rotation @ p + translation`` for points ``(..., 3)`` (explicit: faster than matmul here)."""
    p = np.asarray(points, dtype=float)
    out = np.empty(p.shape, dtype=float)
    for row in range(3):
        r = rotation[row]
        out[..., row] = r[0] * p[..., 0] + r[1] * p[..., 1] + r[2] * p[..., 2] + translation[row]
    return out


def _rx(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _ry(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


#: Height (world z, m) of the centre of the L3 body above the bed.
L3_HEIGHT = 0.12


def build_spine(p: SubjectParams) -> list[Vertebra]:
    """The vertebra chain T11..S1 of subject ``p`` in the patient frame.

    Sagittal angles: L3 at the pelvic tilt, each segment adds its share of the lordosis so
    that the lumbar spine is concave towards the back (prone: the apex L3 lies lowest).
    Coronal: a sinusoidal scoliotic deviation of a few mm, the vertebrae tilted along it and
    axially rotated towards the convexity, plus per-level jitter of about a degree.
    """
    total = sum(w for w in _LORDOSIS_WEIGHTS.values() if w > 0)
    seg = {lvl: p.lordosis * w / total for lvl, w in _LORDOSIS_WEIGHTS.items()}
    idx3 = LEVELS.index("L3")
    phi = {"L3": p.pelvic_tilt}
    for i in range(idx3 + 1, len(LEVELS)):  # caudal: each segment turns the cranial axis down
        phi[LEVELS[i]] = phi[LEVELS[i - 1]] - seg[LEVELS[i - 1]]
    for i in range(idx3 - 1, -1, -1):
        phi[LEVELS[i]] = phi[LEVELS[i + 1]] + seg[LEVELS[i]]
    spacing = {lvl: s * MM * p.spacing_scale for lvl, s in _SPACING.items()}
    # centres along the sagittal curve: step along the mean direction of neighbours
    v = {"L3": 0.0}
    w = {"L3": L3_HEIGHT}
    for i in range(idx3 + 1, len(LEVELS)):
        up, lo = LEVELS[i - 1], LEVELS[i]
        ang = 0.5 * (phi[up] + phi[lo])
        v[lo] = v[up] - spacing[up] * np.cos(ang)
        w[lo] = w[up] - spacing[up] * np.sin(ang)
    for i in range(idx3 - 1, -1, -1):
        up, lo = LEVELS[i], LEVELS[i + 1]
        ang = 0.5 * (phi[up] + phi[lo])
        v[up] = v[lo] + spacing[up] * np.cos(ang)
        w[up] = w[lo] + spacing[up] * np.sin(ang)
    out: list[Vertebra] = []
    k = p.scale
    for i, lvl in enumerate(LEVELS):
        u = p.scoliosis_amplitude * np.sin(2 * np.pi * v[lvl] / p.scoliosis_wavelength + p.scoliosis_phase)
        du = (
            p.scoliosis_amplitude
            * 2
            * np.pi
            / p.scoliosis_wavelength
            * np.cos(2 * np.pi * v[lvl] / p.scoliosis_wavelength + p.scoliosis_phase)
        )
        jit = p.per_level_jitter[lvl]
        coronal = -np.arctan(du) + 0.8 * DEG * jit[0]
        axial = p.rotation_per_m * u + 1.2 * DEG * jit[1]
        sagittal = phi[lvl] + 1.5 * DEG * jit[2]
        rot = _rx(sagittal) @ _rz(coronal) @ _ry(axial)
        body_hd = 17.5 * MM * k
        canal = (14.0 if lvl.startswith("L") else 13.0) * MM * k
        lam_thick = 4.0 * MM * k
        lvl_above = LEVELS[i - 1] if i > 0 else None
        out.append(
            Vertebra(
                level=lvl,
                centre=np.array([u, v[lvl], w[lvl]]),
                rotation=rot,
                scale=k,
                spacing_below=spacing.get(lvl, 0.0),
                spacing_above=spacing[lvl_above] if lvl_above else spacing[lvl],
                lamina_c=body_hd + canal + lam_thick,
                lamina_b=-5.0 * MM * k,
                lamina_half_length=p.lamina_half_length * (1.1 if lvl.startswith("T") else 1.0),
                lamina_slope=p.lamina_slope,
                canal_c=body_hd + canal,
            )
        )
    return out


# -- part height fields in local coordinates -------------------------------------------------
def _edge_drop(e: np.ndarray, r: float) -> np.ndarray:
    """Drop of a quarter-circle rounded edge of radius ``r`` at inside distance ``e`` from it."""
    t = np.clip(r - e, 0.0, r)
    return r - np.sqrt(np.maximum(r * r - t * t, 0.0))


def _rounded_plate(a: np.ndarray, b: np.ndarray, a0: float, a1: float, b0: float, b1: float, r: float) -> tuple[np.ndarray, np.ndarray]:
    """(inside mask, edge drop) of the rectangle [a0, a1] x [b0, b1] with rounded rims."""
    inside = (a >= a0) & (a <= a1) & (b >= b0) & (b <= b1)
    e = np.minimum(np.minimum(a - a0, a1 - a), np.minimum(b - b0, b1 - b))
    return inside, _edge_drop(e, r)


def _cap(a: np.ndarray, b: np.ndarray, a0: float, b0: float, ra: float, rb: float, top: float, height: float) -> np.ndarray:
    """Ellipsoidal cap: ``top - height * (1 - sqrt(1 - rho^2))``; NaN outside the ellipse."""
    rho2 = ((a - a0) / ra) ** 2 + ((b - b0) / rb) ** 2
    c = top - height * (1.0 - np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0)))
    return np.where(rho2 <= 1.0, c, np.nan)


@dataclass
class PartSamples:
    """Sampled dorsal surface points of parts, in the patient frame."""

    points: list[np.ndarray] = field(default_factory=list)  # (n, 3)
    kinds: list[np.ndarray] = field(default_factory=list)  # (n,) int index into PART_KINDS

    def add(self, vert: Vertebra, a: np.ndarray, b: np.ndarray, c: np.ndarray, kind: str) -> None:
        ok = np.isfinite(c)
        if not ok.any():
            return
        local = np.stack([a[ok], b[ok], c[ok]], axis=-1)
        self.points.append(vert.to_patient(local))
        self.kinds.append(np.full(int(ok.sum()), PART_KINDS.index(kind), dtype=np.int8))

    def concatenate(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.points:
            return np.zeros((0, 3)), np.zeros(0, dtype=np.int8)
        return np.concatenate(self.points), np.concatenate(self.kinds)


def _grid(a0: float, a1: float, b0: float, b1: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    na = max(2, int(np.ceil((a1 - a0) / h)) + 1)
    nb = max(2, int(np.ceil((b1 - b0) / h)) + 1)
    return np.meshgrid(np.linspace(a0, a1, na), np.linspace(b0, b1, nb), indexing="ij")


def vertebra_surfaces(vert: Vertebra, h: float, samples: PartSamples) -> None:
    """Sample the dorsal surfaces of one vertebra's parts at spacing ``h`` into ``samples``."""
    if vert.level == "S1":
        _sacrum_surfaces(vert, h, samples)
        return
    k = vert.scale
    lvl = vert.level
    # vertebral body (posterior surface: anterior complex) and the disc below it
    hw, hh, hd = _BODY_HALF_WIDTH[lvl] * MM * k, _BODY_HALF_HEIGHT[lvl] * MM * k, 17.5 * MM * k
    a, b = _grid(-hw, hw, -hh, hh, h)
    inside, drop = _rounded_plate(a, b, -hw, hw, -hh, hh, 2.0 * MM)
    c = hd * np.sqrt(np.clip(1.0 - (a / hw) ** 2, 0.0, 1.0)) - drop
    samples.add(vert, a, b, np.where(inside, c, np.nan), "body")
    if vert.spacing_below > 0:
        disc_h = vert.spacing_below - 2 * hh
        a, b = _grid(-hw, hw, -hh - disc_h, -hh, h)
        c = (hd + 0.8 * MM) * np.sqrt(np.clip(1.0 - (a / hw) ** 2, 0.0, 1.0))
        samples.add(vert, a, b, c, "disc")

    # laminae: plates from the spinolaminar junction to the articular pillars, sloping so
    # that the caudal edge is more posterior ("shingles"); rounded rims.
    lc, lb, lh, sl = vert.lamina_c, vert.lamina_b, vert.lamina_half_length, vert.lamina_slope
    a_in, a_out = 2.0 * MM * k, 16.0 * MM * k
    for side in (-1.0, 1.0):
        a, b = _grid(a_in, a_out, lb - lh, lb + lh, h)
        inside, drop = _rounded_plate(a, b, a_in, a_out, lb - lh, lb + lh, 2.5 * MM)
        # the cranial rim curls down further (the "horse head" of the PSL view)
        drop = np.maximum(drop, _edge_drop(lb + lh - b, 4.5 * MM * k))
        c = lc + (lb - b) * np.tan(sl) - LAMINA_LATERAL_SLOPE * (a - a_in) - drop
        samples.add(vert, side * a, b, np.where(inside, c, np.nan), "bone")

    # spinous process: a blade in the midline; its dorsal border is the tip
    sp_top = lc + _SP_HEIGHT[lvl] * MM * k
    sp_b0, sp_b1 = lb - lh - 5.0 * MM * k, lb + lh - 3.0 * MM * k
    if lvl.startswith("T"):
        sp_b0 -= 6.0 * MM * k  # thoracic spines point caudally
    half = 3.5 * MM * k
    a, b = _grid(-half, half, sp_b0, sp_b1, h)
    inside, drop = _rounded_plate(a, b, -half, half, sp_b0, sp_b1, 3.0 * MM * k)
    c = sp_top - 0.06 * (sp_b1 - b) - drop
    samples.add(vert, a, b, np.where(inside, c, np.nan), "bone")

    # articular processes: superior (cranial, lateral) and inferior (caudal, medial) caps
    for side in (-1.0, 1.0):
        sap_a, iap_a = 19.5 * MM * k, 15.5 * MM * k
        a, b = _grid(sap_a - 5.0 * MM * k, sap_a + 5.0 * MM * k, 0.0, 17.0 * MM * k, h)
        c = _cap(a, b, sap_a, 8.5 * MM * k, 5.0 * MM * k, 8.5 * MM * k, lc + 4.0 * MM * k, 6.0 * MM * k)
        samples.add(vert, side * a, b, c, "bone")
        a, b = _grid(iap_a - 4.5 * MM * k, iap_a + 4.5 * MM * k, lb - lh - 10.0 * MM * k, lb - lh + 6.0 * MM * k, h)
        c = _cap(a, b, iap_a, lb - lh - 2.0 * MM * k, 4.5 * MM * k, 8.0 * MM * k, lc + 3.0 * MM * k, 5.0 * MM * k)
        samples.add(vert, side * a, b, c, "bone")
        # pars interarticularis: the bony bridge between the two processes, over the pedicle
        p0, p1 = 12.0 * MM * k, 21.0 * MM * k
        pb0, pb1 = lb - lh + 1.0 * MM * k, 4.0 * MM * k
        a, b = _grid(p0, p1, pb0, pb1, h)
        inside, drop = _rounded_plate(a, b, p0, p1, pb0, pb1, 2.5 * MM * k)
        c = lc + 1.0 * MM * k - 0.1 * np.abs(a - 16.5 * MM * k) - drop
        samples.add(vert, side * a, b, np.where(inside, c, np.nan), "bone")

    # transverse processes: cylinders from the pillar to the tip, 10-12 mm wide
    tip = _TP_TIP[lvl] * MM * k
    r_tp = (6.0 if lvl == "L5" else 5.0) * MM * k
    tp_top = lc - 10.0 * MM * k
    tp_b = 3.0 * MM * k
    for side in (-1.0, 1.0):
        a, b = _grid(15.0 * MM * k, tip, tp_b - r_tp, tp_b + r_tp, h)
        t = np.clip((b - tp_b) / r_tp, -1.0, 1.0)
        c = tp_top - r_tp * (1.0 - np.sqrt(1.0 - t * t)) - 0.08 * (a - 15.0 * MM * k)
        c -= _edge_drop(tip - a, r_tp)
        samples.add(vert, side * a, b, c, "tp")
        if lvl in ("T11", "T12"):  # the rib: laterally and caudally from the TP region
            length = (95.0 if lvl == "T11" else 75.0) * MM
            s = np.linspace(0.0, 1.0, max(2, int(length / h)))
            off = np.linspace(-r_tp, r_tp, max(2, int(2 * r_tp / h)))
            S, O = np.meshgrid(s, off, indexing="ij")
            ra = 22.0 * MM * k + S * length * np.cos(35 * DEG)
            rb = tp_b - S * length * np.sin(35 * DEG) + O
            c = tp_top - 2.0 * MM - S * 12.0 * MM - r_tp * (1.0 - np.sqrt(np.clip(1.0 - (O / r_tp) ** 2, 0, 1)))
            samples.add(vert, side * ra, rb, c, "tp")


def _sacrum_surfaces(vert: Vertebra, h: float, samples: PartSamples) -> None:
    """The sacrum as one piece (dorsal plate, median crest, S1 facets, foramina) and the ilia."""
    k = vert.scale
    lc = vert.lamina_c
    half_w = 45.0 * MM * k
    b_top, b_bot = 2.0 * MM * k, -95.0 * MM * k
    a, b = _grid(-half_w, half_w, b_bot, b_top, h)
    inside, drop = _rounded_plate(a, b, -half_w, half_w, b_bot, b_top, 3.0 * MM)
    narrowing = half_w * (1.0 - 0.45 * np.clip(-b / (95.0 * MM * k), 0, 1))  # tapers caudally
    inside &= np.abs(a) <= narrowing
    c = lc - 2.0 * MM - 7.0 * MM * (a / half_w) ** 2 - drop
    for fb in (-12.0, -36.0, -58.0):  # dorsal sacral foramina: small gaps in the plate
        for side in (-1.0, 1.0):
            hole = ((a - side * 24.0 * MM * k) ** 2 + (b - fb * MM * k) ** 2) < (4.5 * MM * k) ** 2
            inside &= ~hole
    samples.add(vert, a, b, np.where(inside, c, np.nan), "bone")
    # median sacral crest with spinous tubercles
    a, b = _grid(-4.0 * MM * k, 4.0 * MM * k, -75.0 * MM * k, -4.0 * MM * k, h)
    tubercle = 3.0 * MM * np.cos(2 * np.pi * b / (20.0 * MM * k)) ** 2
    c = lc + 6.0 * MM * k + tubercle - 6.0 * MM * (a / (4.0 * MM * k)) ** 2
    samples.add(vert, a, b, c, "bone")
    # S1 superior articular processes
    for side in (-1.0, 1.0):
        a, b = _grid(14.0 * MM * k, 25.0 * MM * k, -2.0 * MM * k, 16.0 * MM * k, h)
        c = _cap(a, b, 19.5 * MM * k, 7.0 * MM * k, 5.5 * MM * k, 9.0 * MM * k, lc + 4.0 * MM * k, 6.0 * MM * k)
        samples.add(vert, side * a, b, c, "bone")
    # ilia: posterior iliac crest rising to the PSIS, lateral of the sacrum up to the L4-5 level
    for side in (-1.0, 1.0):
        a, b = _grid(48.0 * MM * k, 95.0 * MM * k, -80.0 * MM * k, 30.0 * MM * k, h)
        crest_b = 30.0 * MM * k - 0.5 * (a - 48.0 * MM * k)  # crest runs caudally-medially
        inside = b <= crest_b
        c = lc + 10.0 * MM - 0.25 * (a - 55.0 * MM * k) ** 2 / (40.0 * MM) - 0.25 * np.abs(b + 30.0 * MM * k)
        c -= _edge_drop(crest_b - b, 4.0 * MM)
        samples.add(vert, side * a, b, np.where(inside, c, np.nan), "bone")


def canal_sheets(vert: Vertebra, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (patient frame) of the ligamentum flavum and the posterior dura over this level.

    Both are sheets along the canal, continuous from this vertebra to the next caudal one
    (under the laminae they are shadowed, so only the interlaminar windows show them).
    """
    k = vert.scale
    if vert.level == "S1":
        return np.zeros((0, 3)), np.zeros((0, 3))
    b0, b1 = -vert.spacing_below if vert.spacing_below > 0 else -20 * MM, 0.5 * vert.spacing_above
    lf_half, dura_half = 14.0 * MM * k, 11.0 * MM * k
    a, b = _grid(-lf_half, lf_half, b0, b1, h)
    c = vert.canal_c - 1.0 * MM * (a / lf_half) ** 2
    lf = vert.to_patient(np.stack([a.ravel(), b.ravel(), c.ravel()], axis=-1))
    a, b = _grid(-dura_half, dura_half, b0, b1, h)
    c = vert.canal_c - 3.5 * MM * k - 4.0 * MM * k * (a / dura_half) ** 2
    dura = vert.to_patient(np.stack([a.ravel(), b.ravel(), c.ravel()], axis=-1))
    return lf, dura


# -- skin ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Skin:
    """Prone back surface ``w = height(u, v)`` in the patient frame.

    The midline height follows the spinous tips plus the published tip depths (scaled with
    BMI: +0.65 mm per BMI unit, docs/cohort.md); across the back, the paraspinal muscles bulge on
    both sides of a midline groove and the flanks fall away.
    """

    mid_v: np.ndarray  # knots along v
    mid_w: np.ndarray  # midline skin height at the knots
    mid_u: np.ndarray  # lateral position of the midline groove at the knots
    bulge: float  # m, crest height of the paraspinal bulge above the groove
    bulge_offset: float  # m
    bulge_width: float  # m
    flank_drop: float  # m at u = 100 mm

    def _interp(self, v: np.ndarray, values: np.ndarray) -> np.ndarray:
        f = PchipInterpolator(self.mid_v, values, extrapolate=True)
        vv = np.clip(v, self.mid_v[0] - 0.05, self.mid_v[-1] + 0.05)
        return f(vv)

    def midline(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u, w) of the midline groove at v."""
        return self._interp(v, self.mid_u), self._interp(v, self.mid_w)

    def height(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        mu, mw = self.midline(v)
        x = np.abs(u - mu)
        x = np.sqrt(x * x + (4.0 * MM) ** 2)
        crest = np.exp(-(((x - self.bulge_offset) / self.bulge_width) ** 2))
        at_mid = np.exp(-(((4.0 * MM - self.bulge_offset) / self.bulge_width) ** 2))
        lateral = self.bulge * (crest - at_mid) / (1.0 - at_mid)
        flank = self.flank_drop * (np.abs(u - mu) / 0.1) ** 4
        return mw + lateral - flank


def tip_positions(spine: list[Vertebra]) -> dict[str, np.ndarray]:
    """Patient-frame position of each level's spinous tip (sacrum: the median crest)."""
    out = {}
    for vert in spine:
        k = vert.scale
        if vert.level == "S1":
            local = np.array([0.0, -20.0 * MM * k, vert.lamina_c + 8.0 * MM * k])
        else:
            b = vert.lamina_b - 2.0 * MM * k
            local = np.array([0.0, b, vert.lamina_c + _SP_HEIGHT[vert.level] * MM * k])
        out[vert.level] = vert.to_patient(local)
    return out


def build_skin(p: SubjectParams, spine: list[Vertebra]) -> Skin:
    """The skin of subject ``p`` over its spine."""
    tips = tip_positions(spine)
    depth_scale = (1.0 + 0.65 * (p.bmi - 27.0) / 30.0) * p.depth_factor  # +0.65 mm per BMI unit at ~30 mm
    v = np.array([tips[lvl][1] for lvl in LEVELS])
    w = np.array([tips[lvl][2] + TIP_DEPTH[lvl] * MM * depth_scale for lvl in LEVELS])
    u = np.array([tips[lvl][0] for lvl in LEVELS])
    order = np.argsort(v)
    v, w, u = v[order], w[order], u[order]
    # smooth the knots a little: skin does not follow every tip
    w_s = w.copy()
    w_s[1:-1] = 0.25 * w[:-2] + 0.5 * w[1:-1] + 0.25 * w[2:]
    return Skin(
        mid_v=v,
        mid_w=w_s,
        mid_u=u,
        bulge=(7.0 + 6.0 * (p.muscle_bulk - 1.0) / 0.3) * MM * (1.0 - 0.02 * (p.bmi - 27.0)),
        bulge_offset=p.bulge_offset * p.muscle_bulk ** 0.3,
        bulge_width=24.0 * MM * p.muscle_bulk ** 0.5,
        flank_drop=(24.0 - 0.4 * (p.bmi - 27.0)) * MM,
    )


# -- rasterisation ---------------------------------------------------------------------------
def splat_max(
    points: np.ndarray,
    values: np.ndarray,
    x0: float,
    y0: float,
    dx: float,
    dy: float,
    shape: tuple[int, int],
    fill: float = -np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Max of ``values`` over the points falling into each grid cell (nearest node).

    Returns (max map with ``fill`` where empty, index of the winning point or -1).
    """
    nx, ny = shape
    i = np.rint((points[:, 0] - x0) / dx).astype(np.int64)
    j = np.rint((points[:, 1] - y0) / dy).astype(np.int64)
    ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    i, j, vals = i[ok], j[ok], values[ok]
    flat = i * ny + j
    out = np.full(nx * ny, -np.inf)
    np.maximum.at(out, flat, vals)
    winner = np.full(nx * ny, -1, dtype=np.int64)
    if flat.size:
        # the point whose value is the cell's maximum (ties: any)
        is_max = vals >= out[flat]
        winner[flat[is_max]] = np.flatnonzero(ok)[is_max]
    out[winner < 0] = fill
    return out.reshape(nx, ny), winner.reshape(nx, ny)
