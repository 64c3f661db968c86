"""The eye shared by every vitreo robot: geometry as plain functions, and its MuJoCo model.

Frames and conventions
----------------------
*Eye frame*: origin at the centre of the eyeball, ``+z`` along the optical axis towards the cornea
(up, towards the surgical microscope), ``x`` to the patient's side of the first trocar's opposite,
``y`` completing a right-handed frame.  All plain functions in this module take and return metres
and radians in the eye frame unless a name says otherwise (``*_mm``, ``*_deg``).

*Retinal angles* ``(theta, phi)``: ``theta`` is the polar angle of a retinal point measured from the
posterior pole (the point of the retina on the optical axis, opposite the cornea), ``phi`` the
azimuth about the optical axis measured from ``+x``.  ``theta = 0`` is the posterior pole (fovea
region), ``theta = 90 deg`` the equator.

Facts (see ``../shared/DESIGN.md``, "Facts from the literature to build the eye with"):

- eyeball radius 11.5 mm (Wei et al. 2007) to 12.1 mm (Nasseri et al., Ø 24.2 mm); a parameter;
- sclera 0.4-0.5 mm thick near the pars plana: the retina is the inner surface of the shell;
- the retina is seen through a circular hole of the cornea's radius, straight lines, no refraction
  (Nasseri et al., section II-B);
- trocars 3.5-4 mm behind the limbus (Nasseri et al. place the cannula 3.5 mm from the cornea);
- orbit: rotational stiffness 2-3.4e-3 N m/rad, damping ~5e-5 N m s/rad, inertia 3-5e-7 kg m^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

# --- literature values (DESIGN.md, "Facts from the literature to build the eye with") -------------
EYE_RADIUS_TUM_M = 24.2e-3 / 2  # Nasseri et al., section II-B: eyeball diameter 24.2 mm
EYE_RADIUS_WEI_M = 11.5e-3  # Wei et al. 2007: eye radius 11.5 mm
SCLERA_THICKNESS_M = 0.45e-3  # 0.4-0.5 mm near the pars plana (DESIGN.md); mid value
# Horizontal visible iris diameter of the adult eye is ~11.7 mm; Nasseri et al. set the pupil hole
# to "the average radius of the cornea" without printing the number, so we use half of 11.7 mm.
CORNEA_RADIUS_M = 11.7e-3 / 2
TROCAR_BEHIND_LIMBUS_M = 3.5e-3  # Nasseri et al.: cannula "about 3.5 mm away from the cornea"
ORBIT_STIFFNESS_NM_PER_RAD = 2.7e-3  # within 2-3.4e-3 N m/rad (DESIGN.md)
ORBIT_DAMPING_NMS_PER_RAD = 5e-5  # ~5e-5 N m s/rad (DESIGN.md)
EYE_MASS_KG = 7.5e-3  # a 12 mm water sphere: 7.5 g, giving I = 2/5 m r^2 ~ 4.4e-7 kg m^2 (DESIGN.md)
EYE_ROTATION_LIMIT_RAD = math.radians(35.0)  # surgeons rotate the eye by 10-30 deg; 35 deg is the stop
# Scleral stiffness at the trocar: 130-150 mN is measured ex vivo at RCM errors of the order of a
# millimetre (DESIGN.md); we choose 130 N/m so that a 1 mm offset gives 130 mN.
SCLERA_STIFFNESS_N_PER_M = 130.0
# Viscous part of the scleral reaction. Chosen (not from a paper) to damp the tool/trocar/eye
# oscillation close to critically: the eye's effective mass at the trocar is I/r^2 ~ 3e-3 kg, so
# critical damping is 2*sqrt(k m) ~ 1.2 N s/m; we take 1.0 N s/m.
SCLERA_DAMPING_NS_PER_M = 1.0
# Numerical design of the trocar coupling (chosen): the follower's joints carry 1 g of armature so that
# the pin constraint sees enough mass to be stiff, and the pin's impedance is close to hard (0.99-0.999):
# under a 15 mN load the pin then stretches by < 1 um, against the 125 um offset the sclera's spring
# takes — the offset of the lateral slides stays the RCM error to within 1 %.
FOLLOWER_ARMATURE_KG = 1e-3
PIN_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)


@dataclass(frozen=True)
class EyeParams:
    """Geometry and orbital mechanics of the eyeball (SI units).

    ``trocar_azimuths_rad`` places one trocar per entry, on the limbus-parallel circle
    ``trocar_behind_limbus_m`` (arc length) behind the limbus, at that azimuth about the optical axis.
    """

    radius_m: float = EYE_RADIUS_TUM_M
    sclera_thickness_m: float = SCLERA_THICKNESS_M
    cornea_radius_m: float = CORNEA_RADIUS_M
    trocar_behind_limbus_m: float = TROCAR_BEHIND_LIMBUS_M
    trocar_azimuths_rad: tuple[float, ...] = (math.pi / 2,)
    stiffness_nm_per_rad: float = ORBIT_STIFFNESS_NM_PER_RAD
    damping_nms_per_rad: float = ORBIT_DAMPING_NMS_PER_RAD
    mass_kg: float = EYE_MASS_KG
    rotation_limit_rad: float = EYE_ROTATION_LIMIT_RAD
    sclera_stiffness_n_per_m: float = SCLERA_STIFFNESS_N_PER_M
    sclera_damping_ns_per_m: float = SCLERA_DAMPING_NS_PER_M

    def __post_init__(self) -> None:
        if not 0 < self.cornea_radius_m < self.radius_m:
            raise ValueError("cornea_radius_m must lie between 0 and radius_m")
        if not 0 < self.sclera_thickness_m < self.radius_m / 4:
            raise ValueError("sclera_thickness_m must be positive and well below the radius")

    @property
    def retina_radius_m(self) -> float:
        """Radius of the retina, the inner surface of the scleral shell."""
        return self.radius_m - self.sclera_thickness_m

    @property
    def inertia_kg_m2(self) -> float:
        """Moment of inertia of a homogeneous sphere, 2/5 m r^2."""
        return 0.4 * self.mass_kg * self.radius_m**2

    @property
    def limbus_polar_rad(self) -> float:
        """Polar angle of the limbus measured from the corneal apex (+z)."""
        return math.asin(self.cornea_radius_m / self.radius_m)

    @property
    def limbus_height_m(self) -> float:
        """Height of the limbus (and pupil) plane above the eye centre."""
        return math.sqrt(self.radius_m**2 - self.cornea_radius_m**2)

    @property
    def trocar_polar_rad(self) -> float:
        """Polar angle (from the corneal apex) of the trocars: limbus plus the arc behind it."""
        return self.limbus_polar_rad + self.trocar_behind_limbus_m / self.radius_m

    def trocar_positions(self) -> np.ndarray:
        """Trocar (incision) points on the outer scleral surface, eye frame, shape (n, 3)."""
        a = self.trocar_polar_rad
        return np.array(
            [
                [self.radius_m * math.sin(a) * math.cos(az), self.radius_m * math.sin(a) * math.sin(az),
                 self.radius_m * math.cos(a)]
                for az in self.trocar_azimuths_rad
            ]
        )


# --- retinal geometry -------------------------------------------------------------------------------


def retina_point(eye: EyeParams, theta: np.ndarray | float, phi: np.ndarray | float,
                 radius_m: float | None = None) -> np.ndarray:
    """Point(s) on the retina at retinal angles (theta from the posterior pole, phi azimuth).

    Returns shape ``(..., 3)`` in the eye frame. ``radius_m`` defaults to the retina radius.
    """
    r = eye.retina_radius_m if radius_m is None else radius_m
    theta = np.asarray(theta, dtype=float)
    phi = np.asarray(phi, dtype=float)
    st = np.sin(theta)
    return np.stack([r * st * np.cos(phi), r * st * np.sin(phi), -r * np.cos(theta)], axis=-1)


def retina_angles(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`retina_point`: (theta, phi) of points given in the eye frame."""
    p = np.asarray(points, dtype=float)
    r = np.linalg.norm(p, axis=-1)
    theta = np.arccos(np.clip(-p[..., 2] / r, -1.0, 1.0))
    phi = np.arctan2(p[..., 1], p[..., 0])
    return theta, phi


def is_visible(eye: EyeParams, points: np.ndarray, microscope_distance_m: float | None = None) -> np.ndarray:
    """Which retinal points the microscope sees through the pupil (straight lines, no refraction).

    A point is visible when its line of sight to the microscope passes through the circular hole of
    the cornea's radius in the limbus plane (Nasseri et al., section II-B). ``microscope_distance_m``
    is the height of the microscope's centre of projection above the eye centre; ``None`` (default)
    means a telecentric view along the optical axis (parallel lines of sight).
    """
    p = np.asarray(points, dtype=float)
    z_l = eye.limbus_height_m
    rho = np.hypot(p[..., 0], p[..., 1])
    below = p[..., 2] < z_l
    if microscope_distance_m is None:
        rho_at_pupil = rho
    else:
        if microscope_distance_m <= z_l:
            raise ValueError("the microscope must be above the limbus plane")
        t = (z_l - p[..., 2]) / (microscope_distance_m - p[..., 2])
        rho_at_pupil = rho * (1.0 - t)
    return below & (rho_at_pupil <= eye.cornea_radius_m)


def visible_target_grid(eye: EyeParams, spacing_deg: float = 3.0) -> np.ndarray:
    """A fixed, roughly equal-area grid of visible retinal points (eye frame, shape (n, 3)).

    Rings of constant ``theta`` every ``spacing_deg`` from the posterior pole, each ring holding as
    many points as fit at that arc spacing; only points visible through the pupil are kept. The grid
    is deterministic, so coverage numbers are comparable across runs.
    """
    if spacing_deg <= 0:
        raise ValueError("spacing_deg must be positive")
    step = math.radians(spacing_deg)
    pts = [retina_point(eye, 0.0, 0.0)]
    k = 1
    while k * step < math.pi / 2:
        theta = k * step
        n = max(1, int(round(2 * math.pi * math.sin(theta) / step)))
        phi = np.arange(n) * (2 * math.pi / n) + (0.5 * k) * (2 * math.pi / n)
        ring = retina_point(eye, np.full(n, theta), phi)
        vis = is_visible(eye, ring)
        if not vis.any():
            break
        pts.append(ring[vis])
        k += 1
    return np.vstack([np.atleast_2d(p) for p in pts])


def sample_retinal_targets(eye: EyeParams, rng: np.random.Generator, n: int = 1,
                           patch_half_angle_rad: float = math.radians(20.0),
                           center: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Sample ``n`` visible retinal points uniformly (by area) in a patch of the given half angle.

    The patch is the spherical cap of ``patch_half_angle_rad`` around the retinal angles ``center``
    (default: the posterior pole, ±20°). Points not visible through the pupil are re-drawn.
    """
    ct, cp = center
    axis = retina_point(eye, ct, cp, radius_m=1.0)
    # orthonormal frame (u, v, axis) about the patch centre
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    out: list[np.ndarray] = []
    cos_max = math.cos(patch_half_angle_rad)
    for _ in range(1000):
        m = max(4, 2 * (n - len(out)))
        c = rng.uniform(cos_max, 1.0, size=m)  # uniform in cos -> uniform in area
        s = np.sqrt(1.0 - c**2)
        az = rng.uniform(0.0, 2 * math.pi, size=m)
        d = c[:, None] * axis + s[:, None] * (np.cos(az)[:, None] * u + np.sin(az)[:, None] * v)
        p = d * eye.retina_radius_m
        out.extend(p[is_visible(eye, p)])
        if len(out) >= n:
            return np.array(out[:n])
    raise ValueError("the requested patch holds no visible retinal points")


def standoff_point(eye: EyeParams, target: np.ndarray, standoff_m: float) -> np.ndarray:
    """The point ``standoff_m`` above a retinal target, along the retina's inward normal."""
    t = np.asarray(target, dtype=float)
    return t * (1.0 - standoff_m / np.linalg.norm(t))


def point_line_distance(point: np.ndarray, line_point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Vector from the closest point of a line to ``point`` (perpendicular to the line)."""
    d = direction / np.linalg.norm(direction)
    w = point - line_point
    return w - np.dot(w, d) * d


def view_angle(target_eye: np.ndarray, eye_rot: np.ndarray) -> float:
    """Angle [rad] between the retinal point's direction (from the eye centre, world) and the microscope's
    line of sight (-z_W): 0 is the centre of the view."""
    d = eye_rot @ np.asarray(target_eye, float)
    return math.acos(max(-1.0, min(1.0, -float(d[2]) / float(np.linalg.norm(d)))))


def is_visible_rotated(eye: EyeParams, target_eye: np.ndarray, eye_rot: np.ndarray) -> bool:
    """Whether the microscope (telecentric, looking down -z_W) sees the retinal point through the pupil of
    the *rotated* eye: the line of sight through the point, in the eye frame, crosses the limbus plane
    inside the corneal hole (Nasseri et al.'s visibility, with the eye turned)."""
    u = eye_rot.T @ np.array([0.0, 0.0, 1.0])  # towards the microscope, eye frame
    p = np.asarray(target_eye, float)
    if u[2] <= 1e-9:
        return False
    t = (eye.limbus_height_m - p[2]) / u[2]
    x = p + t * u
    return bool(t > 0 and math.hypot(x[0], x[1]) <= eye.cornea_radius_m)


def visible_under_microscope(eye: EyeParams, points: np.ndarray, eye_rot: np.ndarray) -> np.ndarray:
    """Vectorized :func:`is_visible_rotated`: which retinal points (eye frame, shape (..., 3)) a fixed,
    telecentric microscope looking down ``-z_W`` sees through the pupil of the eye turned by ``eye_rot``
    (its world rotation). With ``eye_rot`` the identity it is :func:`is_visible` (telecentric)."""
    p = np.asarray(points, dtype=float)
    u = np.asarray(eye_rot, dtype=float).T @ np.array([0.0, 0.0, 1.0])  # towards the microscope, eye frame
    if u[2] <= 1e-9:
        return np.zeros(p.shape[:-1], dtype=bool)
    t = (eye.limbus_height_m - p[..., 2]) / u[2]
    x = p[..., 0] + t * u[0]
    y = p[..., 1] + t * u[1]
    return (t > 0) & (np.hypot(x, y) <= eye.cornea_radius_m)


# --- MuJoCo model -----------------------------------------------------------------------------------

_SCLERA_RGBA = (0.95, 0.93, 0.88, 1.0)
_RETINA_RGBA = (0.85, 0.35, 0.22, 1.0)
_TROCAR_RGBA = (0.2, 0.45, 0.85, 1.0)


def _shell_mesh(radius: float, polar_max: float, n_polar: int, n_az: int, inward: bool,
                ) -> tuple[list[float], list[int]]:
    """Vertices/faces of a sphere cap from the -z pole up to ``polar_max`` (measured from -z)."""
    verts = [0.0, 0.0, -radius]
    for i in range(1, n_polar + 1):
        th = polar_max * i / n_polar
        for j in range(n_az):
            az = 2 * math.pi * j / n_az
            verts += [radius * math.sin(th) * math.cos(az), radius * math.sin(th) * math.sin(az),
                      -radius * math.cos(th)]
    faces: list[int] = []

    def tri(a: int, b: int, c: int) -> None:
        faces.extend((a, c, b) if inward else (a, b, c))

    for j in range(n_az):
        tri(0, 1 + (j + 1) % n_az, 1 + j)
    for i in range(n_polar - 1):
        r0, r1 = 1 + i * n_az, 1 + (i + 1) * n_az
        for j in range(n_az):
            jn = (j + 1) % n_az
            tri(r0 + j, r0 + jn, r1 + jn)
            tri(r0 + j, r1 + jn, r1 + j)
    return verts, faces


def scene_spec(modelname: str, timestep_s: float, offscreen_size: int, center, extent: float) -> mujoco.MjSpec:
    """An empty ``MjSpec`` with the settings every vitreo scene shares: radians, the implicit-fast
    integrator at ``timestep_s``, no automatic reset after a numerical blow-up (the tasks report it as a
    fault) and no contacts (retina contact and the scleral reaction are modelled explicitly), the
    off-screen buffer for the microscope image, a soft headlight and the free camera's framing."""
    spec = mujoco.MjSpec()
    spec.modelname = modelname
    spec.compiler.degree = False  # all angles in radians
    spec.option.timestep = timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET | mujoco.mjtDisableBit.mjDSBL_CONTACT
    spec.visual.global_.offwidth = offscreen_size
    spec.visual.global_.offheight = offscreen_size
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    spec.stat.center = list(center)
    spec.stat.extent = extent
    return spec


def add_eye(spec: mujoco.MjSpec, eye: EyeParams, pos: tuple[float, float, float] = (0.0, 0.0, 0.0),
            ) -> mujoco.MjsBody:
    """Add the eyeball to ``spec``: a body ``eye`` on a ball joint ``eye_ball`` at its centre.

    The body carries the orbital stiffness, damping, inertia and rotation limit of ``eye``; visual
    meshes for the sclera (open at the cornea, so the microscope sees in) and the retina (its inner
    surface); one site ``trocar{i}`` per trocar, oriented with ``z`` along the outward normal, and a
    site ``target`` whose position tasks set at reset. No geom collides: tool-eye interaction goes
    through the trocar coupling (:func:`add_trocar_coupling`) and geometric fault checks.
    """
    spec.compiler.degree = False  # every angle here is in radians
    body = spec.worldbody.add_body(name="eye", pos=list(pos))
    body.explicitinertial = True
    body.mass = eye.mass_kg
    body.inertia = [eye.inertia_kg_m2] * 3
    j = body.add_joint(name="eye_ball", type=mujoco.mjtJoint.mjJNT_BALL)
    j.stiffness = [eye.stiffness_nm_per_rad, 0, 0]
    j.damping = [eye.damping_nms_per_rad, 0, 0]
    j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    j.range = [0.0, eye.rotation_limit_rad]

    # sclera: open over the cornea (polar angle from -z up to pi - limbus angle)
    open_to = math.pi - eye.limbus_polar_rad
    v, f = _shell_mesh(eye.radius_m, open_to, 24, 48, inward=False)
    spec.add_mesh(name="sclera", uservert=v, userface=f, inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
    v, f = _shell_mesh(eye.retina_radius_m, open_to, 24, 48, inward=True)
    spec.add_mesh(name="retina", uservert=v, userface=f, inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
    for name, rgba in (("sclera", _SCLERA_RGBA), ("retina", _RETINA_RGBA)):
        body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, rgba=list(rgba),
                      contype=0, conaffinity=0, group=1)
    for i, p in enumerate(eye.trocar_positions()):
        n = p / np.linalg.norm(p)
        quat = np.zeros(4)
        mujoco.mju_quatZ2Vec(quat, n)
        body.add_site(name=f"trocar{i}", pos=p.tolist(), quat=quat.tolist(), size=[0.3e-3] * 3,
                      rgba=list(_TROCAR_RGBA), group=2)
        body.add_geom(name=f"cannula{i}", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      pos=(p + n * 1.0e-3).tolist(), quat=quat.tolist(), size=[0.45e-3, 1.0e-3, 0],
                      rgba=list(_TROCAR_RGBA), contype=0, conaffinity=0, group=1)
    body.add_site(name="target", pos=[0.0, 0.0, -eye.retina_radius_m], size=[0.25e-3] * 3,
                  rgba=[0.1, 0.9, 0.2, 1.0], group=1)
    for name, rgba in (("target_arm_x", CROSSHAIR_RGBA[0]), ("target_arm_y", CROSSHAIR_RGBA[1])):
        body.add_site(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.0, 0.0, -eye.retina_radius_m],
                      size=[CROSSHAIR_HALF_LENGTH_M, CROSSHAIR_HALF_WIDTH_M, CROSSHAIR_HALF_WIDTH_M],
                      rgba=list(rgba), group=CROSSHAIR_GROUP)
    return body


# The cross-hair target marker (a reach env's target_marker="crosshair"; chosen): two lines through the target on
# the retina, along the eye's x and y axes, each 2 mm long and 0.06 mm wide, in two colours of their own, beside
# the green dot. The instrument tip comes to rest 0.5 mm above the target and hides most of the dot (measured:
# 80 % of it, median over 30 expert reaches, in the zoom view; the visible part's centroid 0.15 mm from the
# target's image, README, issue #14), but it crosses each line only over a segment: the line along x still
# gives the target's y in the image, the line along y its x. Drawn in site group CROSSHAIR_GROUP, which only the
# microscope renderers of an env with the cross-hair show.
CROSSHAIR_HALF_LENGTH_M = 1.0e-3
CROSSHAIR_HALF_WIDTH_M = 0.03e-3
CROSSHAIR_RGBA = ((0.15, 0.25, 1.0, 1.0), (1.0, 0.1, 1.0, 1.0))  # blue (along x), magenta (along y)
CROSSHAIR_GROUP = 4


def crosshair_poses(eye: EyeParams, target: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(position, quaternion) in the eye frame of the two cross-hair lines through the retinal ``target``
    (eye frame, m): each along the projection of the eye's x (then y) axis onto the retina's tangent plane
    there, raised towards the eye centre by the sagitta of its half length so that its ends touch the
    retina rather than lying behind it."""
    t = np.asarray(target, dtype=float)
    r = np.linalg.norm(t)
    n = -t / r  # inward normal
    lift = CROSSHAIR_HALF_LENGTH_M ** 2 / (2.0 * r)
    out = []
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        d = axis - np.dot(axis, n) * n
        d /= np.linalg.norm(d)
        mat = np.column_stack([d, np.cross(n, d), n])  # local x along the line, local z the normal
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, mat.flatten())
        out.append((t + lift * n, quat))
    return out


def add_trocar_coupling(spec: mujoco.MjSpec, tool: mujoco.MjsBody, eye: EyeParams, trocar_index: int) -> None:
    """Couple a tool shaft to a trocar through the sclera's elastic reaction.

    ``tool`` is a body whose origin is the tool tip and whose ``-z`` axis runs up the shaft. A light
    follower body slides freely along the shaft (joint ``trocar{i}_axial``: distance from the tip to the
    trocar) and, through two perpendicular slides with the scleral stiffness and damping
    (``trocar{i}_lat_x``, ``trocar{i}_lat_y``), carries a site that an equality constraint pins to the
    eye's trocar site. The lateral slides' deflection *is* the offset of the tool axis from the incision
    point, and their spring force acts on the tool and, equal and opposite, on the eye — so a broken RCM
    rotates the eye and shows up as scleral force.
    """
    i = trocar_index
    f = tool.add_body(name=f"trocar{i}_follower")
    f.explicitinertial = True
    f.mass = 1e-5
    f.inertia = [1e-12] * 3
    f.gravcomp = 1.0
    ax = f.add_joint(name=f"trocar{i}_axial", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, -1])
    ax.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    ax.armature = FOLLOWER_ARMATURE_KG
    for name, axis in (("lat_x", [1, 0, 0]), ("lat_y", [0, 1, 0])):
        jj = f.add_joint(name=f"trocar{i}_{name}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis)
        jj.stiffness = [eye.sclera_stiffness_n_per_m, 0, 0]
        jj.damping = [eye.sclera_damping_ns_per_m, 0, 0]
        jj.armature = FOLLOWER_ARMATURE_KG
    f.add_site(name=f"trocar{i}_on_tool", size=[0.2e-3] * 3, group=3)
    eq = spec.add_equality(name=f"trocar{i}_pin", type=mujoco.mjtEq.mjEQ_CONNECT,
                           objtype=mujoco.mjtObj.mjOBJ_SITE, name1=f"trocar{i}_on_tool", name2=f"trocar{i}")
    eq.solref = [0.002, 1.0]
    eq.solimp = list(PIN_SOLIMP)
