"""Run-time composition of the scanning scene with ``mujoco.MjSpec``.

The scene for one volume is::

    world
    |-- bed (box) under the scanned patch
    |-- body: a prone torso (ellipsoids: trunk, pelvis, head; capsules: legs) on the bed,
    |         the skin patch set into its back (:func:`add_body`)
    |-- patient: height field of ``surface.heightmap(resolution)``, placed so that its
    |            elevation at world (x, y) is the volume's skin height there
    |-- base (pose from :func:`default_base_pose`) -- iiwa link1..link7 -- flange site
    |                                                  `-- mount frame (Rz(PROBE_MOUNT_YAW))
    |                                                      `-- probe (assets/c5_1b_probe.xml)
    |                                                        `-- site probe_face = frame P
    |-- mocap "surface_target": commanded skin point, axes (t1, t2, n) of the surface
    `-- mocap "probe_target":   commanded probe orientation

and six Cartesian impedance actuators with site transmission on ``probe_face``
(MuJoCo's ``refsite``: the actuator length is the site's displacement, or rotation
vector, in the reference site's frame along the gear axis), see
:mod:`sono_mj.robot.control`.

Why MjSpec and not dm_control.mjcf: the height field data, the base pose and the
actuators referencing sites of two attached models are set directly on the spec and
compiled in one call (a few ms), without writing PNG height maps or XML to disk, and
with MuJoCo's own attach semantics (``MjSpec.attach`` at the flange site).

Height field geometry (MuJoCo): a field of ``nrow x ncol`` samples over
``[-sx, sx] x [-sy, sy]`` (column index along x, row index along y) with elevation
``geom_z + data * sz`` (``data`` normalised to [0, 1]) and a solid base of thickness
``sb`` below ``geom_z``. With ``(xs, ys, z) = surface.heightmap(r)`` we set
``sx = (xs[-1] - xs[0]) / 2``, geom x at the centre, ``geom_z = min z``,
``sz = max z - min z`` and ``data[row j, col i] = (z[i, j] - min z) / sz``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from sono_mj.exceptions import ConfigurationError
from sono_mj.surface import SurfaceMap

#: Repository ``assets/`` folder with the MJCF models.
ASSETS = Path(__file__).resolve().parents[2] / "assets"
IIWA_XML = ASSETS / "iiwa7.xml"
PROBE_XML = ASSETS / "c5_1b_probe.xml"

#: Collision bits: probe tip (1), arm links (2); the patient and bed collide with both.
PATIENT_CONTYPE, PATIENT_CONAFFINITY = 1, 3
_PROBE_PREFIX = "c5/"
#: The probe is mounted turned by this angle (rad) about the flange axis: joint 7 then sits
#: mid-range (about -+90 deg) when the array lies along the spine (yaw 0 or 180 deg, the
#: sagittal views the task aims at), and its 10 deg gap (the range is 350 deg) falls on a
#: transverse orientation.
PROBE_MOUNT_YAW = np.pi / 2

#: Contact models of the probe on the skin (``SceneOptions.probe_contact``): ``"tip"``, the 2 mm
#: sphere at the face centre (the acoustic coupling point); ``"face"``, the curved array face
#: as spheres along its arc (:func:`face_contact_spheres`, docs/robot.md "Probe contact models").
PROBE_CONTACTS = ("tip", "face")
#: Face centre in the probe body frame (m along the beam; the site ``probe_face``).
FACE_CENTRE_Z = 0.160
#: The face's arc: radius (m, sono_mj.imaging.ConvexProbe's 50 mm) and the half angle (deg) the
#: contact spheres cover (the arc spans +-35 deg).
FACE_ARC_RADIUS, FACE_ARC_HALF_DEG = 0.050, 35.0
#: Contact spheres: radius (m), count along the arc, positions across it (x_P, m: the face is
#: 22 mm thick, the outer rows' spheres reach its edges at +-11 mm).
FACE_SPHERE_RADIUS, FACE_ARC_SPHERES, FACE_ROWS_X = 0.002, 7, (-0.009, 0.0, 0.009)


def face_contact_spheres() -> np.ndarray:
    """Centres (k, 3) of the face model's contact spheres in the probe frame P (origin at the face
    centre, z_P along the beam), all of radius ``FACE_SPHERE_RADIUS``.

    The arc of radius ``R`` has its centre at ``z = -R``; a sphere of radius ``r`` whose centre is
    at ``(x, (R - r) sin phi, (R - r) cos phi - R)`` touches the arc from inside at angle ``phi``
    (its surface reaches the arc there and nowhere outside it). ``FACE_ARC_SPHERES`` angles evenly
    over ``+-FACE_ARC_HALF_DEG``, one row at each ``FACE_ROWS_X``: between two angles
    ``dphi`` apart the envelope lies at most ``(R - r)(1 - cos(dphi / 2))`` inside the arc
    (0.25 mm for 7 spheres over 70 deg), so rolling the face on the skin lifts its centre
    up to that much less than the exact arc would (exact at the spheres' angles).
    """
    big, r = FACE_ARC_RADIUS, FACE_SPHERE_RADIUS
    phi = np.deg2rad(np.linspace(-FACE_ARC_HALF_DEG, FACE_ARC_HALF_DEG, FACE_ARC_SPHERES))
    arc = np.column_stack([(big - r) * np.sin(phi), (big - r) * np.cos(phi) - big])
    return np.array([[x, y, z] for x in FACE_ROWS_X for y, z in arc])


@dataclass(frozen=True)
class SceneOptions:
    """Parameters of the composed scene (SI units).

    Attributes:
        timestep: physics step (s).
        hfield_resolution: grid spacing of the patient height field (m).
        hfield_base: thickness of the height field's solid base (m).
        hfield_padding: the height field extends this far (m) beyond the volume on every
            side, continuing the surface as ``SurfaceMap.height`` does (edge values), so the
            probe finds skin wherever the task can take it before it leaves the patient.
        contact_solref: (time constant s, damping ratio) of the tip-skin contact.
        contact_solimp: MuJoCo solimp of the tip-skin contact.
        contact_friction: sliding friction coefficient of the probe on the gel-covered skin
            (Coulomb, elliptic cone; 0: frictionless). Coupling gel is a lubricant: probe-on-
            gel-on-skin friction is about 0.05-0.2; 0.1 means sliding or tilting the probe
            against 5 N of press needs up to 0.5 N of tangential force.
        k_tangential: Cartesian stiffness along the skin tangents (N/m).
        k_normal: Cartesian stiffness along the skin normal (N/m).
        press_force: pressing force along the inward normal at rest (N).
        k_rotation: rotational stiffness (N m/rad).
        damping_ratio: damping of the Cartesian axes relative to critical for
            ``effective_mass`` / ``effective_inertia``.
        effective_mass, effective_inertia: apparent mass (kg) and rotational inertia
            (kg m^2) at the probe face used to set the Cartesian damping.
        k_joint: stiffness of the joint trajectory servo (N m/rad).
        d_joint: gain of the joint velocity servo (N m s/rad).
        offscreen: size of the offscreen framebuffer (px).
        obstacles: further boxes in the room, ``((centre xyz, half sizes xyz), ...)`` in world
            metres (equipment beside the bed); they collide with the arm as the bed does.
        body: add the patient's body around the skin patch (:func:`add_body`); it collides
            with the arm (and the probe) as the bed does.
        probe_contact: what of the probe touches the skin (:data:`PROBE_CONTACTS`): ``"tip"``
            the 2 mm sphere at the face centre with the stiff contact ``contact_solref`` /
            ``contact_solimp``; ``"face"`` the curved face (:func:`face_contact_spheres`) with
            the soft, tissue-like contact ``face_solref`` / ``face_solimp`` (docs/robot.md).
        face_solref, face_solimp: MuJoCo solref / solimp of the face-skin contact
            (``probe_contact="face"``).
        face_sink_per_newton: penetration (m/N) of one face sphere into the skin per newton it
            carries under ``face_solref`` / ``face_solimp`` (measured: 0.6 mm at 5 N on one sphere,
            0.2 mm with three sharing it upright; docs/robot.md); the backend aims the face centre
            that far below first touch so servo and contact agree.
    """

    timestep: float = 0.002
    hfield_resolution: float = 0.002
    hfield_base: float = 0.03
    contact_solref: tuple[float, float] = (0.004, 1.0)
    contact_solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    contact_friction: float = 0.1
    k_tangential: float = 4000.0
    k_normal: float = 50.0
    press_force: float = 5.0
    k_rotation: float = 300.0
    damping_ratio: float = 0.5
    k_joint: float = 60.0
    d_joint: float = 8.0
    hfield_padding: float = 0.06
    effective_mass: float = 3.0
    effective_inertia: float = 0.02
    offscreen: tuple[int, int] = (1280, 960)
    obstacles: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = ()
    body: bool = True
    probe_contact: str = "tip"
    face_solref: tuple[float, float] = (0.03, 1.0)
    face_solimp: tuple[float, float, float, float, float] = (0.5, 0.7, 0.002, 0.5, 2.0)
    face_sink_per_newton: float = 1.2e-4

    def __post_init__(self) -> None:
        if self.probe_contact not in PROBE_CONTACTS:
            raise ConfigurationError(f"probe_contact must be one of {PROBE_CONTACTS}, got {self.probe_contact!r}")


#: Clearance (m) of the body's highest point below the skin patch's lowest sample: the body never
#: reaches above the height field, so the probe touches the volume's skin only.
BODY_CLEARANCE = 0.004
#: Body parts: (name, type, centre (dx, dy) from the patch centre in m, half sizes (x, y) in m,
#: height of the top above the bed as a fraction of the trunk's). The patient lies prone along
#: +y (head at -y, the scanned lumbar patch at the lower back).
BODY_PARTS = (
    ("trunk", "ellipsoid", (0.0, -0.12), (0.19, 0.32), 1.0),
    ("pelvis", "ellipsoid", (0.0, 0.24), (0.17, 0.15), 0.85),
    ("head", "ellipsoid", (0.0, -0.56), (0.08, 0.11), 0.62),
    ("leg_left", "capsule", (-0.085, 0.78), (0.065, 0.38), 0.45),
    ("leg_right", "capsule", (0.085, 0.78), (0.065, 0.38), 0.45),
)


def add_body(world: mujoco.MjsBody, centre: tuple[float, float], skin_min: float, bed_top: float) -> None:
    """A simple prone body on the bed around the skin patch (static geoms, contype as the bed).

    Each part of :data:`BODY_PARTS` stands on the bed (``bed_top``) and reaches up to a fraction of
    the trunk height ``h = skin_min - BODY_CLEARANCE - bed_top``: ellipsoids centred on the bed top
    with vertical half axis ``f h`` (their lower halves are inside the bed), legs as capsules along
    y of radius ``f h / 2`` lying on it. The trunk's top is ``BODY_CLEARANCE`` below the lowest
    height-field sample, so the height field (the volume's skin, with its 30 mm solid base) sits in
    the trunk's back and is the only part the probe can reach inside the patch.
    """
    h = skin_min - BODY_CLEARANCE - bed_top
    for name, kind, (dx, dy), (ax, ay), frac in BODY_PARTS:
        top = frac * h
        pos = [centre[0] + dx, centre[1] + dy, bed_top]
        if kind == "ellipsoid":
            geom = world.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=[ax, ay, top], pos=pos)
        else:
            r = top / 2
            pos[2] = bed_top + r
            geom = world.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[r, ay - r, 0],
                                  pos=pos, quat=[np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0])
        geom.rgba = [0.80, 0.62, 0.52, 1.0]
        geom.contype, geom.conaffinity, geom.condim = PATIENT_CONTYPE, PATIENT_CONAFFINITY, 1


def _strip(name: str) -> str:
    return name[len(_PROBE_PREFIX) :] if name.startswith(_PROBE_PREFIX) else name


def default_base_pose(surface: SurfaceMap, offset: float = 0.55, height: float = 0.27) -> tuple[np.ndarray, float]:
    """Base position and yaw: beside the patient, facing the centre of the start region.

    The start region is x in [0.3, 0.7] W, y in [0.2, 0.8] L (the paper, Sec. IV-B). The base sits
    ``offset`` metres on the -x side (the patient's left) of the region's centre and
    ``height`` below its skin; the ``home`` keyframe puts the probe face 0.55 m in front
    of the base and 0.29 m above it, pointing down (2 cm above the skin with the defaults).
    The defaults (0.55 m, 0.27 m) pass the reachability check on all 41 volumes of the
    synthetic cohort, the PLUS phantom and the test volumes.
    """
    xs, ys = surface.xs, surface.ys
    cx = xs[0] + 0.5 * (xs[-1] - xs[0])
    cy = ys[0] + 0.5 * (ys[-1] - ys[0])
    cz = float(surface.height(cx, cy))
    return np.array([cx - offset, cy, cz - height]), 0.0


def build_scene(
    surface: SurfaceMap,
    base_pos: np.ndarray,
    base_yaw: float = 0.0,
    options: SceneOptions | None = None,
) -> mujoco.MjModel:
    """Compose and compile the scene for one volume's skin surface (see module docstring)."""
    opt = options or SceneOptions()
    if opt.hfield_resolution <= 0:
        raise ConfigurationError(f"hfield_resolution must be positive (m), got {opt.hfield_resolution}")
    if not opt.contact_friction >= 0:
        raise ConfigurationError(f"contact_friction must be >= 0, got {opt.contact_friction}")
    spec = mujoco.MjSpec.from_file(str(IIWA_XML))
    spec.modelname = "sono_mj_scan"
    spec.option.timestep = opt.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.visual.global_.offwidth, spec.visual.global_.offheight = opt.offscreen
    spec.visual.quality.shadowsize = 2048
    sky = spec.add_texture()
    sky.name, sky.type = "sky", mujoco.mjtTexture.mjTEXTURE_SKYBOX
    sky.builtin, sky.width, sky.height = mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, 256, 256
    sky.rgb1, sky.rgb2 = [0.85, 0.88, 0.92], [0.35, 0.40, 0.48]

    # -- robot base pose and pedestal
    base = spec.body("base")
    base.pos = np.asarray(base_pos, dtype=float)
    base.quat = np.array([np.cos(base_yaw / 2), 0.0, 0.0, np.sin(base_yaw / 2)])
    world = spec.worldbody
    pedestal_h = max(0.05, float(base_pos[2]) - 0.0)
    world.add_geom(
        name="pedestal", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.14, 0.14, pedestal_h / 2],
        pos=[base_pos[0], base_pos[1], base_pos[2] - pedestal_h / 2], rgba=[0.3, 0.3, 0.32, 1],
        contype=0, conaffinity=0,
    )

    # -- probe at the flange
    probe = mujoco.MjSpec.from_file(str(PROBE_XML))
    flange = spec.site("flange")
    mount = spec.body("link7").add_frame(pos=flange.pos, quat=[np.cos(PROBE_MOUNT_YAW / 2), 0.0, 0.0, np.sin(PROBE_MOUNT_YAW / 2)])
    spec.attach(probe, frame=mount, prefix=_PROBE_PREFIX)
    # keep the probe's own names (probe_face ...): strip the attach prefix again
    for group in (spec.bodies, spec.geoms, spec.sites, spec.sensors, spec.meshes, spec.materials):
        for element in group:
            element.name = _strip(element.name)
    for geom in spec.geoms:
        geom.material, geom.meshname = _strip(geom.material), _strip(geom.meshname)
    for sensor in spec.sensors:
        sensor.objname = _strip(sensor.objname)

    # -- the probe's contact with the skin: the tip sphere (in the XML) or the face's spheres
    face = opt.probe_contact == "face"
    if face:
        tip = spec.geom("probe_tip")
        tip.contype = tip.conaffinity = 0
        centre = np.array([0.0, 0.0, FACE_CENTRE_Z])
        probe_body = spec.body("probe")
        for k, c in enumerate(face_contact_spheres()):
            probe_body.add_geom(
                name=f"probe_face_contact{k}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[FACE_SPHERE_RADIUS, 0, 0],
                pos=centre + c, mass=1e-5, contype=1, conaffinity=1, condim=1, group=3, rgba=[0.1, 0.6, 1, 1],
            )

    # -- joint trajectory servo gains
    for i in range(1, 8):
        spec.actuator(f"posture{i}").set_to_position(kp=opt.k_joint)
        spec.actuator(f"velocity{i}").set_to_velocity(kv=opt.d_joint)

    # -- gravity compensation of the arm and probe, produced by the joint motors as on the
    #    iiwa: routed through the actuators (actgravcomp), so the joints' actuatorfrcrange
    #    clamps servo + impedance + gravity torque together at the published limits
    for body in spec.bodies:
        if body.name.startswith("link") or body.name == "probe":
            body.gravcomp = 1.0
    for joint in spec.joints:
        joint.actgravcomp = True

    # -- contact counters for the along-the-motion checks: contacts of the whole arm
    #    (subtree of the base, probe included) and of the probe's own geoms (only its contact
    #    geoms collide: the tip, or the face's spheres); more of the first than of the second
    #    means an arm geom touches something
    found = [1, 0, 1]  # data="found" (number of matching contacts), no reduction, num=1
    spec.add_sensor(name="arm_contacts", type=mujoco.mjtSensor.mjSENS_CONTACT,
                    objtype=mujoco.mjtObj.mjOBJ_XBODY, objname="base", intprm=found)
    spec.add_sensor(name="tip_contacts", type=mujoco.mjtSensor.mjSENS_CONTACT,
                    objtype=mujoco.mjtObj.mjOBJ_BODY, objname="probe", intprm=found)

    # -- patient height field
    xs, ys, _ = surface.heightmap(resolution=opt.hfield_resolution)
    if opt.hfield_padding > 0:
        dx, dy = xs[1] - xs[0], ys[1] - ys[0]
        px, py = int(np.ceil(opt.hfield_padding / dx)), int(np.ceil(opt.hfield_padding / dy))
        xs = xs[0] + dx * np.arange(-px, len(xs) + px)
        ys = ys[0] + dy * np.arange(-py, len(ys) + py)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    z = np.asarray(surface.height(gx, gy))
    zmin, zmax = float(z.min()), float(z.max())
    sz = max(zmax - zmin, 1e-4)
    hf = spec.add_hfield()
    hf.name = "patient"
    hf.nrow, hf.ncol = len(ys), len(xs)
    hf.size = [(xs[-1] - xs[0]) / 2, (ys[-1] - ys[0]) / 2, sz, opt.hfield_base]
    hf.userdata = ((z.T - zmin) / sz).astype(np.float32).reshape(-1).tolist()
    cx, cy = 0.5 * (xs[0] + xs[-1]), 0.5 * (ys[0] + ys[-1])
    world.add_geom(
        name="patient", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="patient", pos=[cx, cy, zmin],
        rgba=[0.86, 0.68, 0.58, 0.4], contype=PATIENT_CONTYPE, conaffinity=PATIENT_CONAFFINITY,
        condim=3 if opt.contact_friction > 0 else 1, friction=[max(opt.contact_friction, 0.0), 0.005, 0.0001],
        solref=list(opt.face_solref if face else opt.contact_solref),
        solimp=list(opt.face_solimp if face else opt.contact_solimp), priority=2,
    )
    # -- the examination bed (the patient lies prone along y)
    bed_top = zmin - opt.hfield_base - 0.12
    world.add_geom(
        name="bed", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.35, 1.0, 0.05], pos=[cx, cy + 0.25, bed_top - 0.05],
        rgba=[0.25, 0.4, 0.55, 1], contype=PATIENT_CONTYPE, conaffinity=PATIENT_CONAFFINITY, condim=1,
    )
    if opt.body:
        add_body(world, (cx, cy), zmin, bed_top)
    for i, (centre, half) in enumerate(opt.obstacles):
        world.add_geom(
            name=f"obstacle{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(centre),
            rgba=[0.8, 0.2, 0.2, 1], contype=PATIENT_CONTYPE, conaffinity=PATIENT_CONAFFINITY, condim=1,
        )
    world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1],
        pos=[cx, cy, min(bed_top - 0.6, float(base_pos[2]) - 0.01)], rgba=[0.55, 0.55, 0.55, 1],
        contype=0, conaffinity=0,
    )
    world.add_light(pos=[cx, cy, zmax + 2.0], dir=[0, 0, -1], diffuse=[0.7, 0.7, 0.7], castshadow=True)
    world.add_light(pos=[cx - 1.0, cy - 1.0, zmax + 1.5], dir=[1, 1, -1], diffuse=[0.4, 0.4, 0.4], castshadow=False)
    world.add_camera(
        name="overview", pos=[cx + 0.75, cy - 0.95, zmax + 0.65],
        xyaxes=[0.78, 0.62, 0.0, -0.27, 0.34, 0.90],
    )

    # -- mocap targets and the Cartesian impedance actuators
    for name in ("surface_target", "probe_target"):
        body = world.add_body(name=name, mocap=True, pos=[cx, cy, zmax])
        body.add_site(name=name, size=[0.004, 0, 0], rgba=[1, 0, 1, 0.5], group=5)
    m_eff, i_eff, zeta = opt.effective_mass, opt.effective_inertia, opt.damping_ratio
    axes = (
        ("cart_t1", "surface_target", [1, 0, 0, 0, 0, 0], opt.k_tangential, m_eff),
        ("cart_t2", "surface_target", [0, 1, 0, 0, 0, 0], opt.k_tangential, m_eff),
        ("cart_n", "surface_target", [0, 0, 1, 0, 0, 0], opt.k_normal, m_eff),
        ("cart_rx", "probe_target", [0, 0, 0, 1, 0, 0], opt.k_rotation, i_eff),
        ("cart_ry", "probe_target", [0, 0, 0, 0, 1, 0], opt.k_rotation, i_eff),
        ("cart_rz", "probe_target", [0, 0, 0, 0, 0, 1], opt.k_rotation, i_eff),
    )
    for name, ref, gear, k, inertia in axes:
        act = spec.add_actuator(name=name, target="probe_face", refsite=ref)
        act.trntype = mujoco.mjtTrn.mjTRN_SITE
        act.gear = gear
        kv = 2.0 * zeta * np.sqrt(k * inertia)
        if name == "cart_n":
            kv = 2.0 * zeta * np.sqrt(opt.k_tangential * inertia)  # normal axis: damped as the tangents
        act.set_to_position(kp=k, kv=kv)
        act.ctrllimited = False
    return spec.compile()
