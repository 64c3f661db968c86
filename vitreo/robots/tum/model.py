"""MuJoCo model of the TUM micromanipulator (inferred geometry, see ``vitreo.robots.tum.kinematics``) at the eye.

The two parallel coupled-joint stages are modelled by their equivalent joints — per stage a slide (the
common mode) and a hinge (the differential) — and the five piezo actuators act on *fixed tendons* that
are exactly the actuator coordinates of the kinematics module::

    q1 = y_A + (b_A/2) alpha,   q2 = y_A - (b_A/2) alpha,   q3 = z_B + (b_B/2) beta,
    q4 = z_B - (b_B/2) beta,    q5 = insertion

so MuJoCo's ``actuator_length`` *is* ``q``, and the compiled model's forward kinematics is checked against
``vitreo.robots.tum.kinematics`` (tests). Actuators are integrated-velocity servos (``intvelocity``): the control is a
piezo velocity (limited by ``ctrlrange`` to ``VMAX_M_S``), integrated into a set-point limited to the
±15 mm travel by ``actrange`` (Nasseri et al., section IV), tracked by a stiff critically damped servo.
The joint armatures are chosen so that the coupled actuators see a diagonal inertia (each 0.5 kg):
the hinge armature is the slide's times ``(b/2)^2``; the robot's bodies are light and gravity-
compensated (piezo stages hold their load).

The eye is the TUM eye of ``vitreo.eye`` (Ø 24.2 mm, trocar 3.5 mm behind the limbus, pupil of the
cornea's radius; Nasseri et al., section II-B) at the world origin, optionally rotated at rest by the
paper's eye rotations; the tool is coupled to the trocar by ``eye.add_trocar_coupling``, so a tool that
leaves the RCM drags the sclera (real scleral force) and rotates the eye.

Placement: by default the base is tilted by ``DEFAULT_TILT_DEG`` about the paper's ``z`` and placed so
that at the home keyframe — the tool through the trocar towards the posterior pole (or towards
``home_target_angles``), the tip
``HOME_DEPTH_M`` inside — both stages are at their common-mode centre and ``q5 = Q5_HOME_M`` (the
insertion still has the travel to reach the far retina). ``eye_center_base_m`` places the eye instead
at a given point of the base frame (the coverage analysis' locations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from vitreo import eye as eyemod
from vitreo.robots.tum import kinematics as kin

TUM_EYE = eyemod.EyeParams()  # the eye.py defaults are the TUM eye (Ø 24.2 mm, 3.5 mm, cornea radius)

DEFAULT_TILT_DEG = 20.0  # one of the paper's base tilts (0-30° in 10° steps, section IV); near the home axis
HOME_DEPTH_M = 6e-3  # tip 6 mm inside the trocar at home (as for iORBIS, chosen)
# q5 at home (chosen): the pole's stand-off point lies ~17 mm deeper along the axis; -8 mm leaves the
# insertion the travel for it (+9 mm) and margin on both sides.
Q5_HOME_M = -8e-3

PHYSICS_TIMESTEP_S = 1e-3  # 1 kHz physics (chosen, as for iORBIS)
SERVO_OMEGA_RAD_S = 100.0  # servo natural frequency (chosen, as for iORBIS: 0.1 rad per physics step)
SLIDE_ARMATURE_KG = 1.0  # reflected inertia of each stage's common-mode slide (chosen; see docstring)
INSERT_ARMATURE_KG = 0.5  # the axial actuator's, equal to the coupled ones' 0.5 kg (chosen)
ACTUATOR_MASS_KG = 0.5  # effective inertia each actuator sees (from the two armatures above)
SHAFT_RADIUS_M = 0.3e-3  # 23G instrument, 0.6 mm (DESIGN.md)
MICROSCOPE_HEIGHT_M = 0.100  # microscope camera 100 mm above the eye centre (chosen, as for iORBIS)
MICROSCOPE_FOVY_DEG = 11.5  # about 18 mm across at the pupil plane (chosen, as for iORBIS)
JOINT_NAMES = ("a_slide", "a_tilt", "b_slide", "b_tilt", "insert")


@dataclass(frozen=True)
class TumConfig:
    """Everything that changes the compiled TUM scene."""

    eye: eyemod.EyeParams = field(default_factory=lambda: TUM_EYE)
    geom: kin.TumGeometry = kin.GEOM
    tilt_deg: float = DEFAULT_TILT_DEG
    eye_rotation_deg: tuple[float, float] = (0.0, 0.0)  # paper's rotations about z, then y (section II-B)
    eye_center_base_m: tuple[float, float, float] | None = None  # None: the default placement
    home_depth_m: float = HOME_DEPTH_M
    home_target_angles: tuple[float, float] | None = None  # retinal (theta, phi) the home axis aims at; None: pole
    offscreen_size: int = 256

    def __post_init__(self) -> None:
        if not 0.0 < self.home_depth_m < 2 * self.eye.radius_m:
            raise ValueError(f"home_depth_m must lie inside the eye, got {self.home_depth_m}")
        if not 0.0 <= self.tilt_deg <= 90.0:
            raise ValueError(f"tilt_deg must lie in [0, 90], got {self.tilt_deg}")
        if len(self.eye_rotation_deg) != 2 or not all(math.isfinite(x) for x in self.eye_rotation_deg):
            raise ValueError(f"eye_rotation_deg must be two finite angles, got {self.eye_rotation_deg!r}")


@dataclass(frozen=True)
class Placement:
    """Where the robot base sits relative to the eye (world = eye frame at rest, eye centre at 0)."""

    r_wb: np.ndarray  # base axes in the world
    base_pos_w: np.ndarray  # base origin in the world [m]
    r_eye_w: np.ndarray  # the eye's rest orientation in the world
    trocar_b: np.ndarray  # the trocar in the base frame [m]
    eye_center_b: np.ndarray  # the eye centre in the base frame [m]
    q_home: np.ndarray  # actuator positions of the home keyframe [m]

    def to_base(self, p_w: np.ndarray) -> np.ndarray:
        return (np.asarray(p_w) - self.base_pos_w) @ self.r_wb

    def to_world(self, p_b: np.ndarray) -> np.ndarray:
        return np.asarray(p_b) @ self.r_wb.T + self.base_pos_w


def placement(cfg: TumConfig) -> Placement:
    """Base pose and home configuration of ``cfg`` (see the module docstring)."""
    g, eye = cfg.geom, cfg.eye
    r_wb = kin.base_rotation_world(math.radians(cfg.tilt_deg))
    r_eye = kin.eye_rotation_world(*(math.radians(a) for a in cfg.eye_rotation_deg))
    trocar_w = r_eye @ eye.trocar_positions()[0]
    if cfg.home_target_angles is None:
        aim_eye = np.array([0.0, 0.0, -eye.retina_radius_m])  # the posterior pole
    else:
        aim_eye = eyemod.retina_point(eye, *cfg.home_target_angles)
    pole_w = r_eye @ aim_eye
    u_w = (pole_w - trocar_w) / np.linalg.norm(pole_w - trocar_w)
    u_b = r_wb.T @ u_w
    if cfg.eye_center_base_m is None:
        phi, _ = kin.angles_from_axis(u_b)
        o_b = np.array([-g.l_ab * math.cos(phi), -g.l_ab * math.sin(phi), 0.0])
        trocar_b = o_b + (g.l_b5 + Q5_HOME_M + g.l_tool - cfg.home_depth_m) * u_b
        base_pos = trocar_w - r_wb @ trocar_b
    else:
        base_pos = -(r_wb @ np.asarray(cfg.eye_center_base_m, dtype=float))
        trocar_b = r_wb.T @ (trocar_w - base_pos)
    q_home = kin.rcm_inverse_kinematics(trocar_b, trocar_b + cfg.home_depth_m * u_b, g)
    if not kin.within_travel(q_home):
        raise ValueError(f"this placement cannot hold the tool through the trocar at home: actuators at "
                         f"{np.round(q_home * 1e3, 2).tolist()} mm, beyond the ±15 mm travel")
    return Placement(r_wb, base_pos, r_eye, trocar_b, r_wb.T @ (-base_pos), q_home)


def joints_from_actuators(q: np.ndarray, g: kin.TumGeometry = kin.GEOM) -> np.ndarray:
    """Equivalent joints ``(y_A, alpha, z_B, beta, q5)`` of actuator positions ``q`` (the tendons' inverse)."""
    q = np.asarray(q, dtype=float)
    a, b = kin.angles(q, g)
    return np.stack([0.5 * (q[..., 0] + q[..., 1]), a, 0.5 * (q[..., 2] + q[..., 3]), b, q[..., 4]], axis=-1)


def actuators_from_joints_matrix(g: kin.TumGeometry = kin.GEOM) -> np.ndarray:
    """The linear map from the equivalent joints ``(y_A, alpha, z_B, beta, q5)`` to the actuators
    ``q1..q5`` (the tendons of the model; exact: each actuator is a slide plus a tilt times its lever)."""
    return np.array([[1, g.b_a / 2, 0, 0, 0], [1, -g.b_a / 2, 0, 0, 0], [0, 0, 1, g.b_b / 2, 0],
                     [0, 0, 1, -g.b_b / 2, 0], [0, 0, 0, 0, 1.0]])


def _mat_quat(r: np.ndarray) -> list[float]:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(r, dtype=float).reshape(9))
    return quat.tolist()


def _body(parent, name, pos=(0, 0, 0), mass=0.02, quat=None):
    b = parent.add_body(name=name, pos=list(pos), **({"quat": quat} if quat is not None else {}))
    b.explicitinertial = True
    b.mass = mass
    b.inertia = [1e-6, 1e-6, 1e-6]
    b.gravcomp = 1.0
    return b


def _geom(body, name, gtype, size, rgba=(0.55, 0.57, 0.6, 1.0), group=2, **kw):
    body.add_geom(name=name, type=gtype, size=list(size), rgba=list(rgba), contype=0, conaffinity=0,
                  group=group, **kw)


def build_spec(cfg: TumConfig) -> mujoco.MjSpec:
    """The TUM scene as an ``MjSpec``: eye, tilted base, two coupled stages, axial stage, tool, microscope."""
    g, eye = cfg.geom, cfg.eye
    pl = placement(cfg)
    spec = eyemod.scene_spec("tum_eye", PHYSICS_TIMESTEP_S, cfg.offscreen_size, [0.0, 0.0, 0.0], 0.08)

    eye_body = eyemod.add_eye(spec, eye)
    eye_body.quat = _mat_quat(pl.r_eye_w)
    spec.worldbody.add_light(name="microscope_light", pos=[0, 0, MICROSCOPE_HEIGHT_M], dir=[0, 0, -1],
                             diffuse=[0.8, 0.8, 0.8], castshadow=False)
    spec.worldbody.add_camera(name="microscope", pos=[0, 0, MICROSCOPE_HEIGHT_M], fovy=MICROSCOPE_FOVY_DEG)

    base = spec.worldbody.add_body(name="tum_base", pos=pl.base_pos_w.tolist(), quat=_mat_quat(pl.r_wb))
    _geom(base, "base_plate", mujoco.mjtGeom.mjGEOM_BOX, [0.006, 0.03, 0.03], pos=[0.012, 0, 0])
    base.add_site(name="base_origin", size=[0.5e-3] * 3, group=3)
    slide = mujoco.mjtJoint.mjJNT_SLIDE
    hinge = mujoco.mjtJoint.mjJNT_HINGE
    sa = _body(base, "stage_a")
    sa.add_joint(name="a_slide", type=slide, axis=[0, 1, 0], armature=SLIDE_ARMATURE_KG)
    la = _body(sa, "link_a")
    la.add_joint(name="a_tilt", type=hinge, axis=[0, 0, 1], armature=SLIDE_ARMATURE_KG * (g.b_a / 2) ** 2)
    _geom(la, "link_a_bar", mujoco.mjtGeom.mjGEOM_CAPSULE, [0.003], fromto=[0, 0, 0, -g.l_ab, 0, 0])
    _geom(la, "link_a_cross", mujoco.mjtGeom.mjGEOM_CAPSULE, [0.002],
          fromto=[g.b_a / 2, 0, 0, -g.b_a / 2, 0, 0], rgba=(0.3, 0.3, 0.35, 1))
    sb = _body(la, "stage_b", pos=[-g.l_ab, 0, 0])
    sb.add_joint(name="b_slide", type=slide, axis=[0, 0, 1], armature=SLIDE_ARMATURE_KG)
    lb = _body(sb, "link_b")
    lb.add_joint(name="b_tilt", type=hinge, axis=[0, 1, 0], armature=SLIDE_ARMATURE_KG * (g.b_b / 2) ** 2)
    lb.add_site(name="stage_b_pivot", size=[0.4e-3] * 3, group=3)
    _geom(lb, "link_b_bar", mujoco.mjtGeom.mjGEOM_CAPSULE, [0.0025], fromto=[0, 0, 0, -g.l_b5, 0, 0])
    holder = _body(lb, "holder", pos=[-g.l_b5, 0, 0])
    holder.add_joint(name="insert", type=slide, axis=[-1, 0, 0], armature=INSERT_ARMATURE_KG)
    holder.add_site(name="p5", size=[0.4e-3] * 3, rgba=[1, 0.5, 0, 1], group=3)
    _geom(holder, "holder_block", mujoco.mjtGeom.mjGEOM_BOX, [0.004, 0.004, 0.004], rgba=(0.8, 0.6, 0.2, 1))
    # tool frame: origin at the tip, z along the shaft towards the tip (= the holder's -x)
    tool = _body(holder, "tool", pos=[-g.l_tool, 0, 0], mass=0.01,
                 quat=[math.cos(-math.pi / 4), 0.0, math.sin(-math.pi / 4), 0.0])
    tool.add_site(name="tool_tip", size=[0.15e-3] * 3, rgba=[1, 1, 0, 1], group=2)
    _geom(tool, "shaft", mujoco.mjtGeom.mjGEOM_CYLINDER, [SHAFT_RADIUS_M, 0, 0],
          fromto=[0, 0, 0, 0, 0, -g.l_tool], rgba=(0.75, 0.75, 0.8, 1), group=1)
    eyemod.add_trocar_coupling(spec, tool, eye, 0)

    # --- the five piezo actuators, on tendons equal to q1..q5 ---
    coupling = {"q1": (("a_slide", 1.0), ("a_tilt", g.b_a / 2)), "q2": (("a_slide", 1.0), ("a_tilt", -g.b_a / 2)),
                "q3": (("b_slide", 1.0), ("b_tilt", g.b_b / 2)), "q4": (("b_slide", 1.0), ("b_tilt", -g.b_b / 2)),
                "q5": (("insert", 1.0),)}
    kp = ACTUATOR_MASS_KG * SERVO_OMEGA_RAD_S**2
    for i, name in enumerate(kin.ACTUATOR_NAMES):
        t = spec.add_tendon(name=name)
        for jn, coef in coupling[name]:
            t.wrap_joint(jn, coef)
        a = spec.add_actuator(name=f"piezo{i + 1}", target=name, trntype=mujoco.mjtTrn.mjTRN_TENDON)
        a.set_to_intvelocity(kp=kp, dampratio=1.0)
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.ctrlrange = [-kin.VMAX_M_S, kin.VMAX_M_S]
        a.actlimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.actrange = [-kin.TRAVEL_M, kin.TRAVEL_M]

    # --- home keyframe: the tool through the trocar towards the pole, the tip home_depth_m inside ---
    jq = joints_from_actuators(pl.q_home, g)
    qpos = [1.0, 0.0, 0.0, 0.0, *jq.tolist(), cfg.home_depth_m, 0.0, 0.0]
    spec.add_key(name="home", qpos=qpos, act=pl.q_home.tolist())
    return spec


def build_model(cfg: TumConfig | None = None) -> mujoco.MjModel:
    """Compile the TUM scene."""
    return build_spec(cfg or TumConfig()).compile()
