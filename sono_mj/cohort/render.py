"""Image formation of the synthetic volumes: echogenicity, speckle, bone, shadows, attenuation.

The model is that of a volume reconstructed from a robotic sweep from above, every beam
looking down along -z (docs/cohort.md):

1. *Echogenicity* ``T`` (scatterer amplitude) per voxel from the tissue layer it lies in,
   by depth below the skin: dermis (bright), subcutaneous fat (dark, with brighter fibrous
   septa), fascia (bright lines), muscle (medium, with striations along the fibres, i.e.
   along the spine), intermuscular septa, ligamentum flavum and posterior dura (bright
   lines), cerebrospinal fluid (anechoic). Thin layers are Gaussian lines rasterised per
   column, so they cost nothing per voxel.
2. *Speckle*: complex circular noise filtered with an anisotropic Gaussian-like PSF
   (binomial kernels: axial sigma ~0.35 mm, lateral ~0.8 mm, elevational ~1.1 mm), i.e.
   fully developed speckle with Rayleigh envelope statistics and spatially correlated
   grains. For speed it is generated on a grid coarser in x and y (1 mm at 0.5 mm voxels,
   where the PSF is wider than a voxel anyway) and linearly interpolated, with the
   variance loss of interpolation compensated.
3. *Bone*: a specular echo at the dorsal bone surface, a coherent (deterministic) term added
   to the in-phase channel plus a diffuse speckled term, scaled by the part's reflectivity
   and by the incidence ``cos^2`` of the surface normal against the beam; beneath it an
   acoustic shadow along -z, falling ~15 dB per mm to 48 dB below (18 dB under a disc).
4. *Attenuation*: two-way net attenuation after time-gain compensation, per tissue
   (``alpha_fat * path_in_fat + alpha_muscle * path_in_muscle`` dB), a per-column gain
   (scan gain, worse contact on steep skin and near the edges of the sweep, a few patches of
   poor coupling), and an electronic noise floor.
5. *Display*: envelope detection and log compression over a dynamic range of ~50 dB to
   uint8, 1..255 inside the scanned tissue and 0 above the skin, below the imaging depth
   and outside the swept footprint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.special import comb

MM = 1e-3

# Echogenicity amplitudes relative to muscle (= 1).
DERMIS_ECHO = 2.6
FASCIA_ECHO = 4.0
SUPERFICIAL_FASCIA_ECHO = 1.3
SEPTUM_ECHO = 1.8
LF_ECHO = 5.5
DURA_ECHO = 4.0
CSF_ECHO = 0.07
EPIDURAL_ECHO = 0.45
BONE_DIFFUSE = 2.5
BONE_COHERENT = 55.0
MUSCLE_STRIATION = 1.6
FAT_SEPTA = 3.5

SHADOW_SLOPE_DB_PER_M = 15.0 / MM


@dataclass
class Lines:
    """Gaussian lines to rasterise per column: centre (continuous k), sigma (voxels), amplitude."""

    centre: np.ndarray  # (nx, ny) float, NaN where absent
    sigma: float | np.ndarray
    amp: np.ndarray | float


@dataclass
class RenderInputs:
    """Everything the renderer needs, on the volume's grid (see generator.make_scan)."""

    shape: tuple[int, int, int]
    voxel: float  # m (isotropic)
    z0: float  # world z of k = 0
    skin_z: np.ndarray  # (nx, ny) world z of the skin
    fat: np.ndarray  # (nx, ny) fat thickness (m)
    muscle_amp: np.ndarray  # (nx, ny)
    fat_amp: np.ndarray  # (nx, ny)
    bone_z: np.ndarray  # (nx, ny) world z of the topmost bone, -inf where none
    bone_amp: np.ndarray  # (nx, ny) coherent echo amplitude (reflectivity x incidence)
    shadow_db: np.ndarray  # (nx, ny) shadow depth under the bone
    dura_z: np.ndarray  # (nx, ny) world z of the posterior dura, NaN where none
    lf_z: np.ndarray  # (nx, ny) world z of the ligamentum flavum, NaN where none
    lines: list[Lines]
    gain_db: np.ndarray  # (nx, ny)
    footprint: np.ndarray  # (nx, ny) bool
    fat_attenuation: float  # dB/m
    muscle_attenuation: float
    max_depth: float  # m below the skin
    dynamic_range: float  # dB
    speckle_seed: np.random.SeedSequence


def _binomial(a: np.ndarray, axis: int, passes: int) -> np.ndarray:
    """``passes`` times the [1, 2, 1] / 4 filter along ``axis`` (edges replicated), in place."""
    if passes <= 0 or a.shape[axis] < 3:
        return a
    v = np.moveaxis(a, axis, 0)
    for _ in range(passes):
        first, last = v[0].copy(), v[-1].copy()
        mid = v[1:-1]
        tmp = v[:-2] + v[2:]  # uses the old values
        mid *= 0.5
        mid += 0.25 * tmp
        v[0], v[-1] = first, last  # edges kept as they are
    return a


def _kernel(passes: int) -> np.ndarray:
    n = 2 * passes
    return np.array([comb(n, i) for i in range(n + 1)], dtype=float) / 4.0**passes


def _lag1(passes: int) -> float:
    k = _kernel(passes)
    return float(np.sum(k[:-1] * k[1:]) / np.sum(k * k)) if k.size > 1 else 0.0


@dataclass(frozen=True)
class SpeckleGrid:
    """Complex speckle field on a grid coarser by ``factor`` in x and y."""

    re: np.ndarray  # (ncx, ncy, nz) float32
    im: np.ndarray
    factor: int
    lag1: tuple[float, float]  # neighbour correlation along x, y of the coarse field


#: Speckle PSF sigmas (m) along x (lateral), y (elevation), z (axial).
PSF_SIGMA = (0.8 * MM, 1.1 * MM, 0.35 * MM)


def make_speckle(shape: tuple[int, int, int], voxel: float, seed: np.random.SeedSequence) -> SpeckleGrid:
    """Filtered complex noise with unit mean power (Rayleigh envelope), see the module doc."""
    nx, ny, nz = shape
    factor = max(1, int(round(1.0 * MM / voxel)))
    cell = factor * voxel
    ncx, ncy = (nx - 1) // factor + 2, (ny - 1) // factor + 2
    # binomial passes per axis: sigma^2 = passes / 2 (in grid cells); interpolation adds ~1/6 cell^2
    interp_var = (1.0 / 6.0) if factor > 1 else 0.0
    px = max(0, int(round(2 * ((PSF_SIGMA[0] / cell) ** 2 - interp_var))))
    py = max(0, int(round(2 * ((PSF_SIGMA[1] / cell) ** 2 - interp_var))))
    pz = max(0, int(round(2 * (PSF_SIGMA[2] / voxel) ** 2)))
    rng = np.random.default_rng(seed)
    comps = []
    for _ in range(2):
        if px + py + pz >= 3:  # sums of many uniform samples are Gaussian: cheap bytes suffice
            a = np.frombuffer(rng.bytes(ncx * ncy * nz), dtype=np.int8).reshape(ncx, ncy, nz).astype(np.float32)
            a += 0.5
            a *= 1.0 / 73.9
        else:
            a = rng.standard_normal((ncx, ncy, nz), dtype=np.float32)
        for axis, passes in ((0, px), (1, py), (2, pz)):
            _binomial(a, axis, passes)
        gain = 1.0 / np.sqrt(np.sum(_kernel(px) ** 2) * np.sum(_kernel(py) ** 2) * np.sum(_kernel(pz) ** 2) * 2.0)
        a *= np.float32(gain)
        comps.append(a)
    return SpeckleGrid(re=comps[0], im=comps[1], factor=factor, lag1=(_lag1(px), _lag1(py)))


def _upsample_axis(c: np.ndarray, axis: int, factor: int, start: int, stop: int, rho: float) -> np.ndarray:
    """Fine samples ``start:stop`` along ``axis`` of a coarse field (linear, variance-corrected)."""
    if factor == 1:
        return np.take(c, np.arange(start, stop), axis=axis)
    idx = np.arange(start, stop)
    q, r = np.divmod(idx, factor)
    w = (r / factor).astype(np.float32)
    norm = 1.0 / np.sqrt((1 - w) ** 2 + w**2 + 2 * w * (1 - w) * rho)
    lo = np.take(c, q, axis=axis)
    hi = np.take(c, q + 1, axis=axis)
    shape = [1] * c.ndim
    shape[axis] = idx.size
    a = ((1 - w) * norm).astype(np.float32).reshape(shape)
    b = (w * norm).astype(np.float32).reshape(shape)
    lo *= a
    hi *= b
    lo += hi
    return lo


def _speckle_slab(sp: SpeckleGrid, nx: int, j0: int, j1: int) -> tuple[np.ndarray, np.ndarray]:
    f = sp.factor
    q0, q1 = j0 // f, (j1 - 1) // f + 2
    out = []
    for comp in (sp.re, sp.im):
        c = comp[:, q0:q1]
        c = _upsample_axis(c, 1, f, j0 - q0 * f, j1 - q0 * f, sp.lag1[1])
        c = _upsample_axis(c, 0, f, 0, nx, sp.lag1[0])
        out.append(c)
    return out[0], out[1]


def random_field_2d(rng: np.random.Generator, shape: tuple[int, int], sigma: tuple[float, float]) -> np.ndarray:
    """Unit-variance smooth Gaussian random field (float32) with Gaussian correlation ``sigma`` (cells)."""
    f = ndimage.gaussian_filter(rng.standard_normal(shape), sigma, mode="wrap")
    f -= f.mean()
    f /= max(float(f.std()), 1e-12)
    return f.astype(np.float32)


def _add_lines(T: np.ndarray, I: np.ndarray, J: np.ndarray, centre: np.ndarray, sigma: np.ndarray | float, amp: np.ndarray | float) -> None:
    """Add ``amp * exp(-((k - centre) / sigma)^2)`` along z of each column, in place."""
    nz = T.shape[2]
    amp = np.broadcast_to(np.asarray(amp, dtype=np.float32), centre.shape)
    sigma = np.broadcast_to(np.asarray(sigma, dtype=np.float32), centre.shape)
    ok = np.isfinite(centre) & (amp > 0) & (centre > -4 * sigma) & (centre < nz - 1 + 4 * sigma)
    if not ok.any():
        return
    c, s, a, ii, jj = centre[ok], sigma[ok], amp[ok], I[ok], J[ok]
    base = np.floor(c).astype(np.int64)
    radius = int(np.ceil(3.0 * float(s.max())))
    for o in range(-radius, radius + 2):
        k = base + o
        valid = (k >= 0) & (k < nz)
        if not valid.any():
            continue
        w = a * np.exp(-(((k - c) / s) ** 2))
        T[ii[valid], jj[valid], k[valid]] += w[valid]


def _fill_depth_band(T: np.ndarray, kk: np.ndarray, lo: np.ndarray, hi: np.ndarray, value: float) -> None:
    """Set ``T[i, j, k] = value`` where ``lo[i, j] < k < hi[i, j]`` (voxel units), in place."""
    kmin = int(max(0, np.floor(np.min(lo))))
    kmax = int(min(T.shape[2], np.ceil(np.max(hi)) + 1))
    if kmax > kmin:
        kz = kk[kmin:kmax]
        mask = (kz[None, None, :] > lo[:, :, None]) & (kz[None, None, :] < hi[:, :, None])
        T[:, :, kmin:kmax][mask] = value


def render(inp: RenderInputs, slab: int = 16) -> np.ndarray:
    """The uint8 volume of ``inp`` (see the module docstring), computed in slabs along y."""
    nx, ny, nz = inp.shape
    dz = inp.voxel
    out = np.zeros(inp.shape, dtype=np.uint8)
    seeds = inp.speckle_seed.spawn(2)
    sp = make_speckle(inp.shape, dz, seeds[0])
    trng = np.random.default_rng(seeds[1])
    zs = (inp.z0 + dz * np.arange(nz)).astype(np.float32)
    kk = np.arange(nz, dtype=np.float32)

    # tissue textures: muscle striations run along the fibres (along the spine, y); fat septa
    # are shorter, more isotropic sheets. Products of an (x, z) and a (y, z) field.
    cz = max(0.35, 0.3 * MM / dz)
    s_m = random_field_2d(trng, (nx, nz), (1.2 * MM / dz, cz))
    g_m = random_field_2d(trng, (ny, nz), (18.0 * MM / dz, cz))
    tex_m_xz = np.exp(-((s_m / 0.45) ** 2)).astype(np.float32)  # thin bright sheets (zero crossings)
    tex_m_yz = np.clip(0.55 + 0.6 * g_m, 0.0, 1.6).astype(np.float32) * np.float32(MUSCLE_STRIATION)
    s_f = random_field_2d(trng, (nx, nz), (2.5 * MM / dz, 0.8 * MM / dz))
    g_f = random_field_2d(trng, (ny, nz), (3.5 * MM / dz, 0.8 * MM / dz))
    tex_f_xz = np.exp(-((s_f / 0.5) ** 2)).astype(np.float32)
    tex_f_yz = np.clip(0.3 + 0.8 * g_f, 0.0, 1.8).astype(np.float32) * np.float32(FAT_SEPTA)
    floor_shift = max(3, int(round(7 * MM / dz)))

    skin_k = np.rint((inp.skin_z - inp.z0) / dz).astype(np.int64)
    depth_k = np.floor(inp.max_depth / dz).astype(np.int64)
    bone_k = (inp.bone_z - inp.z0) / dz  # continuous
    bone_sigma = max(0.45 * MM / dz, 0.6)
    line_sigma_min = 0.6
    a_f, a_m = inp.fat_attenuation, inp.muscle_attenuation
    floor_db = np.float32(-21.0)
    top_db = np.float32(32.0)
    scale = np.float32(255.0 / inp.dynamic_range)
    offset = np.float32(inp.dynamic_range - top_db)

    for j0 in range(0, ny, slab):
        j1 = min(ny, j0 + slab)
        sl = slice(j0, j1)
        nsl = j1 - j0
        I, J = np.meshgrid(np.arange(nx), np.arange(nsl), indexing="ij")
        sr, si = _speckle_slab(sp, nx, j0, j1)

        skin = inp.skin_z[:, sl].astype(np.float32)
        fat = inp.fat[:, sl].astype(np.float32)
        d = skin[:, :, None] - zs[None, None, :]  # depth below the skin (m)
        # base echogenicity: muscle with striations, fat with septa
        T = tex_m_xz[:, None, :] * tex_m_yz[None, sl, :]
        T += 1.0
        T *= inp.muscle_amp[:, sl, None].astype(np.float32)
        in_fat = d < fat[:, :, None]
        Tf = tex_f_xz[:, None, :] * tex_f_yz[None, sl, :]
        Tf += 1.0
        Tf *= inp.fat_amp[:, sl, None].astype(np.float32)
        np.copyto(T, Tf, where=in_fat)
        del Tf

        # layer lines (continuous k of their centres)
        sk = (skin - inp.z0) / dz
        _add_lines(T, I, J, sk - 0.9 * MM / dz, max(0.8 * MM / dz, line_sigma_min), DERMIS_ECHO)
        _add_lines(T, I, J, sk - fat / dz, max(0.35 * MM / dz, line_sigma_min), FASCIA_ECHO)
        _add_lines(T, I, J, sk - 0.45 * fat / dz, max(0.3 * MM / dz, line_sigma_min), SUPERFICIAL_FASCIA_ECHO)
        for line in inp.lines:
            sig = np.maximum(np.asarray(line.sigma, dtype=np.float32), line_sigma_min)
            if np.ndim(sig) == 2:
                sig = sig[:, sl]
            amp = line.amp[:, sl] if np.ndim(line.amp) == 2 else line.amp
            _add_lines(T, I, J, line.centre[:, sl], sig, amp)

        # cerebrospinal fluid between the posterior dura and the anterior complex
        dura = inp.dura_z[:, sl]
        bk = bone_k[:, sl]
        canal = np.isfinite(dura) & np.isfinite(bk)
        if canal.any():
            cols = np.flatnonzero(canal.any(axis=1))
            i0, i1 = cols[0], cols[-1] + 1
            dk = (dura[i0:i1] - inp.z0) / dz
            lo = np.where(canal[i0:i1], bk[i0:i1] + 1.5, np.inf)
            hi = np.where(canal[i0:i1], dk - 1.0, -np.inf)
            _fill_depth_band(T[i0:i1], kk, lo, hi, CSF_ECHO)
            # epidural fat between the flavum and the dura
            lf = inp.lf_z[i0:i1, sl]
            both = canal[i0:i1] & np.isfinite(lf)
            if both.any():
                lo = np.where(both, dk + 1.0, np.inf)
                hi = np.where(both, (lf - inp.z0) / dz - 1.0, -np.inf)
                _fill_depth_band(T[i0:i1], kk, lo, hi, EPIDURAL_ECHO)

        # bone: diffuse echo in T, coherent echo B
        has_bone = np.isfinite(bk)
        bkc = np.where(has_bone, bk - 0.5, np.nan)
        _add_lines(T, I, J, bkc, bone_sigma, BONE_DIFFUSE * np.sqrt(inp.bone_amp[:, sl]))
        B = np.zeros_like(T)
        _add_lines(B, I, J, bkc, bone_sigma, BONE_COHERENT * inp.bone_amp[:, sl])

        # electronic noise floor in dB, textured by the speckle of another place
        fl = np.roll(si, floor_shift, axis=2)
        fl *= np.float32(5.0)
        fl += floor_db
        # envelope power (dB)
        sr *= T
        sr += B
        del B
        np.square(sr, out=sr)
        si *= T
        np.square(si, out=si)
        sr += si
        np.maximum(sr, np.float32(1e-12), out=sr)
        db = np.log10(sr, out=sr)
        db *= np.float32(10.0)
        del T

        # attenuation (two-way, net of TGC), column gain
        att = np.minimum(d, fat[:, :, None])
        att *= np.float32(a_m - a_f)
        db += att
        d *= np.float32(a_m)
        db -= d
        db += inp.gain_db[:, sl, None].astype(np.float32)
        # acoustic shadow beneath bone along -z
        bz = np.where(has_bone, inp.bone_z[:, sl] - 0.9 * MM, -1.0).astype(np.float32)
        sh = bz[:, :, None] - zs[None, None, :]
        np.maximum(sh, 0.0, out=sh)
        sh *= np.float32(SHADOW_SLOPE_DB_PER_M)
        np.minimum(sh, inp.shadow_db[:, sl, None].astype(np.float32), out=sh)
        db -= sh
        np.maximum(db, fl, out=db)
        del fl, sh, si

        # log compression to gray values
        db += offset
        db *= scale
        np.clip(db, 1.0, 255.0, out=db)
        g = db.astype(np.uint8)
        sk_i = skin_k[:, sl]
        keep = (kk[None, None, :] <= sk_i[:, :, None]) & (kk[None, None, :] >= (sk_i - depth_k)[:, :, None])
        keep &= inp.footprint[:, sl, None]
        g[~keep] = 0
        out[:, sl, :] = g
    return out
