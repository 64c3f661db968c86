"""MuJoCo model of the two-armed Stewart-Gough + IODR robot operating on the eye (Wei et al. 2007).

What is modelled how (our calls, see ``two_arm_kinematics`` for the paper's numbers):

- **Stewart platforms.** Each moving platform is driven through a kinematically equivalent serial chain:
  three slides along the base axes and three hinges (``R_P = R_B Rx(a) Ry(b) Rz(c)``) — joints
  ``arm{i}_px, _py, _pz, _rx, _ry, _rz``, each an integrated-velocity servo. The tasks command the six
  *leg* speeds (Table I's legs); the environment maps them to platform twists through the inverse of
  ``J_P`` (eq. 1) and to the chain's joint rates. The legs' joint centres are sites
  (``arm{i}_base_joint{j}`` on the fixed base, ``arm{i}_plat_joint{j}`` on the platform), so each leg
  length is a distance MuJoCo computes, checked against the closed-form inverse kinematics. We chose
  this over six closed loops of universal-prismatic-spherical legs: the loops add 18 stiff equality
  constraints per arm and passive leg spins for no change in the platform's motion.
- **Adjustable link and IODR.** The locked 40 mm link and set-up joint are a fixed offset to ``{Q}``; the
  60 mm cannula spins about its axis (hinge ``arm{i}_roll``, ``q_s1``). The pre-bent tube is a chain of
  ``N_TUBE_LINKS`` segments whose joints lie exactly on the constant-curvature arc: segment ``k`` turns by
  ``beta`` (first) or ``2 beta`` (others) about ``y`` and extends along its new ``z`` by the chord
  ``2 r sin(beta)``, with ``beta = q_s2 / (2 N)``; a last hinge of ``beta`` turns the tip frame to the arc's
  tangent. ``arm{i}_bend`` (= ``beta`` of the first segment) is the actuated joint; every other tube joint
  follows it through a joint equality (polynomial; the chord's cubic Taylor series, error < 1 nm).
- **Eye.** ``vitreo.eye.add_eye`` with the Wei eye (radius 11.5 mm) and two trocars 4 mm behind the
  limbus at the superotemporal / superonasal ports; each cannula is coupled to its trocar by
  ``eye.add_trocar_coupling`` on the body ``arm{i}_tool`` (origin at the cannula end ``N``, ``z`` along the
  cannula), so the eye turns physically when the cannulas push it through the incisions.

Robot bodies are gravity-compensated; the servos are stiff enough that the mN-level scleral loads
deflect them by micrometres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from vitreo import eye as eyemod
from vitreo.robots.two_arm import kinematics as kin

N_TUBE_LINKS = 8  # segments of the bent tube (chosen: chord sag at a 90 deg bend = r(1-cos(pi/32)) = 2.4 um)
PLATFORM_JOINTS = ("px", "py", "pz", "rx", "ry", "rz")
# 2 kHz physics (chosen). The near-rigid incision of this robot's eye (``WEI_SCLERA_STIFFNESS_N_PER_M``) is
# a stiff spring that MuJoCo integrates explicitly: the eye on its two couplings rings at
# sqrt(2 k r^2 / I) ~ 1.3e3 rad/s and each 1 g trocar follower at sqrt(k / m) ~ 1.7e3 rad/s, i.e. 1.3-1.7
# rad per 1 ms step, at the edge of the semi-implicit Euler's stability; measured at 1 ms, every eye-rotation
# episode of seeds 0-19 blew up into a growing 100 deg/s eye vibration and a scleral_force fault within
# 0.6 s. At 0.5 ms (0.65-0.87 rad per step) seeds 0-199 run clean.
PHYSICS_TIMESTEP_S = 5e-4
# Servo design (chosen): armature and a 200 rad/s critically damped servo; at 2 kHz that is 0.1 rad per
# step, inside the implicit integrator's stable range; the lag, 2/omega = 10 ms, is the same on every joint.
SERVO_OMEGA_RAD_S = 200.0
ARMATURE = {"slide": 1.0, "hinge": 0.01, "roll": 1e-3, "bend": 1e-3, "tube": 1e-4}
MICROSCOPE_HEIGHT_M = 0.100  # microscope camera 100 mm above the eye centre (chosen, as for the iORBIS)
MICROSCOPE_FOVY_DEG = 11.5  # about 18 mm across at the pupil plane: the cornea and a margin
# Start pose (chosen): each arm's cannula withdrawn along its axis by 6 mm from the set-up pose, so that
# the IODR tip starts 6 mm from the retina, inside the vitreous.
START_RETRACTION_M = 6e-3
BEND_RANGE_RAD = (0.0, math.pi / 2)  # the tube bends up to 90 deg (chosen; r = 5 mm, arc 7.9 mm)
# Range of the equivalent chain's slides: beyond Table I's reach, so that only Table I's legs (which the
# resolution knows, ``control.limit_violations``) limit the platform. Computed numerically (max of each
# slide over poses with every leg within Table I and the tilts within their range): up to 78 / 75 mm along
# x_B, 75 / 80 mm along y_B. A 30 mm stop used to lie inside that reach: the eye task drives arm 1's x slide
# to 31 mm, and the suddenly halted platform jerked the eye (internal offset 0.1 mm, 213 mN; a
# scleral_force fault at 2000 N/m, seed 129).
PLATFORM_TRAVEL_M = 0.08
PLATFORM_TILT_RAD = 0.6  # range of its x and y hinges (keeps R_P = Rx Ry Rz away from its gimbal lock at 90 deg)
# Range of its z hinge (the platform's twist about its normal): no gimbal lock there, and Table I's legs are
# the real limit; a 0.6 rad stop (joint range and servo target range) was reached inside Table I's range
# while the arms turned the eye, and the suddenly halted platform jerked the eye.
PLATFORM_TWIST_RAD = math.pi / 2


# Scleral stiffness at this robot's incisions (chosen): near-rigid. Wei et al.'s incision constraint
# (eqs. 23-31) is kinematic — the needle passes exactly through the incision point — and their arms rotate
# the eye through the incisions, which the foundation eye's 130 N/m (DESIGN.md: 130-150 mN at ~1 mm) would
# turn into ~0.4 mm between cannula axis and incision just to hold the eye 25 deg against its orbit. The
# holding force is set by the orbit, not by the coupling: up to ~106 mN per incision at a 30 deg rotation
# (2.7e-3 N m/rad x 0.52 rad over ~11 mm moment arms, split between two incisions). 3000 N/m makes that
# 0.035 mm in the spring plus ~4 um of give in the trocar pin (measured over seeds 0-199 with the balanced
# split of ``control.compose_rates``: RCM error max 0.037 mm, force max 100 mN), inside the 0.05 mm
# RCM target of the reach tasks with room for the arms' tracking errors, while the forces stay the orbit's
# (< the 200 mN limit). 4000 / 5000 N/m measured 0.029 / 0.024 mm on the 20 worst seeds, but each step up
# brings the coupling's oscillation closer to the explicit integration limit (see ``PHYSICS_TIMESTEP_S``)
# and makes every micrometre of arm tracking error cost more force.
WEI_SCLERA_STIFFNESS_N_PER_M = 3000.0


def wei_eye() -> eyemod.EyeParams:
    """The eye of Wei et al.: radius 11.5 mm, incisions 4 mm behind the limbus at the two ports, and a
    near-rigid incision (``WEI_SCLERA_STIFFNESS_N_PER_M``)."""
    return eyemod.EyeParams(radius_m=eyemod.EYE_RADIUS_WEI_M, trocar_behind_limbus_m=kin.INCISION_BEHIND_LIMBUS_M,
                            trocar_azimuths_rad=kin.INCISION_AZIMUTHS_RAD,
                            sclera_stiffness_n_per_m=WEI_SCLERA_STIFFNESS_N_PER_M)


@dataclass(frozen=True)
class TwoArmConfig:
    """Everything that changes the compiled two-arm scene."""

    eye: eyemod.EyeParams = field(default_factory=wei_eye)
    offscreen_size: int = 256

    @property
    def setup(self) -> kin.TwoArmSetup:
        return kin.two_arm_setup(self.eye.trocar_positions(), self.eye.retina_radius_m)


def _mat_to_quat(r: np.ndarray) -> list[float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(r, float).reshape(9))
    return q.tolist()


def _inertial(body: mujoco.MjsBody, mass: float, inertia: float) -> None:
    body.explicitinertial = True
    body.mass = mass
    body.inertia = [inertia] * 3
    body.gravcomp = 1.0


def platform_chain_pose(geom: kin.ArmGeometry, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Platform pose ``(p, R_P)`` in the world for the equivalent chain's joints ``s`` (6,)."""
    p0, r0 = geom.home_platform()
    r = r0 @ kin.rot("x", s[3]) @ kin.rot("y", s[4]) @ kin.rot("z", s[5])
    return p0 + r0 @ np.asarray(s[:3], float), r


def platform_chain_rates(geom: kin.ArmGeometry, s: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Chain joint rates that realise the platform twist ``[v; w]`` (world frame) at joints ``s``."""
    r0 = geom.base_rot
    rx, ry = kin.rot("x", s[3]), kin.rot("y", s[4])
    axes = r0 @ np.column_stack([[1.0, 0, 0], rx @ [0, 1.0, 0], rx @ ry @ [0, 0, 1.0]])
    return np.concatenate([r0.T @ twist[:3], np.linalg.solve(axes, twist[3:])])


def platform_chain_joints(geom: kin.ArmGeometry, p: np.ndarray, r_p: np.ndarray) -> np.ndarray:
    """Inverse of :func:`platform_chain_pose` (hinge angles within ±90 deg)."""
    p0, r0 = geom.home_platform()
    m = r0.T @ r_p  # = Rx(a) Ry(b) Rz(c)
    b = math.asin(max(-1.0, min(1.0, m[0, 2])))
    a = math.atan2(-m[1, 2], m[2, 2])
    c = math.atan2(-m[0, 1], m[0, 0])
    return np.concatenate([r0.T @ (np.asarray(p, float) - p0), [a, b, c]])


def build_spec(cfg: TwoArmConfig | None = None) -> mujoco.MjSpec:
    """The two-arm scene as an ``MjSpec``: eye with two trocars, two Stewart arms with IODRs, microscope."""
    cfg = cfg or TwoArmConfig()
    setup = cfg.setup
    spec = eyemod.scene_spec("two_arm_stewart_iodr_eye", PHYSICS_TIMESTEP_S, cfg.offscreen_size, [0.0, 0.0, 0.02], 0.3)

    eye = cfg.eye
    eyemod.add_eye(spec, eye)
    spec.worldbody.add_light(name="microscope_light", pos=[0, 0, MICROSCOPE_HEIGHT_M], dir=[0, 0, -1],
                             diffuse=[0.8, 0.8, 0.8], castshadow=False)
    spec.worldbody.add_camera(name="microscope", pos=[0, 0, MICROSCOPE_HEIGHT_M], fovy=MICROSCOPE_FOVY_DEG)

    grey, steel = [0.45, 0.47, 0.52, 1], [0.85, 0.85, 0.9, 1]
    nitinol = [0.9, 0.75, 0.35, 1]
    r_tube = kin.BEND_RADIUS_M
    for i, geom in enumerate(setup.arms):
        a = f"arm{i}"
        base = spec.worldbody.add_body(name=f"{a}_base", pos=geom.base_pos.tolist(), quat=_mat_to_quat(geom.base_rot))
        base.add_geom(name=f"{a}_base_plate", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[kin.BASE_RADIUS_M + 4e-3, 2e-3, 0],
                      pos=[0, 0, -2e-3], rgba=grey, contype=0, conaffinity=0, group=2)
        for j, pt in enumerate(kin.BASE_POINTS_B):
            base.add_site(name=f"{a}_base_joint{j}", pos=pt.tolist(), size=[1.5e-3] * 3, group=2)
        plat = base.add_body(name=f"{a}_platform", pos=[0, 0, kin.home_height()])
        _inertial(plat, 0.2, 1e-4)
        for name, axis in zip(PLATFORM_JOINTS, ([1, 0, 0], [0, 1, 0], [0, 0, 1]) * 2):
            kind = "slide" if name.startswith("p") else "hinge"
            jt = plat.add_joint(name=f"{a}_{name}", axis=axis,
                                type=mujoco.mjtJoint.mjJNT_SLIDE if kind == "slide" else mujoco.mjtJoint.mjJNT_HINGE)
            jt.armature = ARMATURE[kind]
            lim = _platform_range(name)
            jt.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            jt.range = [-lim, lim]
        plat.add_geom(name=f"{a}_platform_plate", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      size=[kin.PLATFORM_RADIUS_M + 3e-3, 1.5e-3, 0], rgba=grey, contype=0, conaffinity=0, group=2)
        for j, pt in enumerate(kin.PLATFORM_POINTS_P):
            plat.add_site(name=f"{a}_plat_joint{j}", pos=pt.tolist(), size=[1.5e-3] * 3, group=2)
        plat.add_geom(name=f"{a}_link", type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, *geom.link_p.tolist()],
                      size=[3e-3, 0, 0], rgba=grey, contype=0, conaffinity=0, group=2)
        cannula = plat.add_body(name=f"{a}_cannula", pos=geom.link_p.tolist(), quat=_mat_to_quat(geom.q_rot_p))
        _inertial(cannula, 0.01, 1e-7)
        jr = cannula.add_joint(name=f"{a}_roll", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
        jr.armature = ARMATURE["roll"]
        cannula.add_site(name=f"{a}_q", size=[1e-3] * 3, group=3)
        cannula.add_geom(name=f"{a}_cannula", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                         fromto=[0, 0, 0, 0, 0, geom.cannula_length], size=[kin.CANNULA_DIAMETER_M / 2, 0, 0],
                         rgba=steel, contype=0, conaffinity=0, group=1)
        tool = cannula.add_body(name=f"{a}_tool", pos=[0, 0, geom.cannula_length])
        _inertial(tool, 1e-4, 1e-10)
        tool.add_site(name=f"{a}_n", size=[0.2e-3] * 3, rgba=[1, 0.5, 0, 1], group=2)
        eyemod.add_trocar_coupling(spec, tool, eye, i)
        # the bent NiTi tube: segments on the constant-curvature arc
        parent = tool
        for k in range(N_TUBE_LINKS):
            seg = parent.add_body(name=f"{a}_tube{k}")
            _inertial(seg, 1e-5, 1e-12)
            h = seg.add_joint(name=f"{a}_bend" if k == 0 else f"{a}_tube{k}_hinge", type=mujoco.mjtJoint.mjJNT_HINGE,
                              axis=[0, 1, 0])
            h.armature = ARMATURE["bend" if k == 0 else "tube"]
            if k == 0:
                h.limited = mujoco.mjtLimited.mjLIMITED_TRUE
                h.range = [BEND_RANGE_RAD[0] / (2 * N_TUBE_LINKS), BEND_RANGE_RAD[1] / (2 * N_TUBE_LINKS)]
            s = seg.add_joint(name=f"{a}_tube{k}_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1])
            s.armature = ARMATURE["tube"]
            chord_home = 2 * r_tube * math.sin(kin.SETUP_BEND_RAD / (2 * N_TUBE_LINKS))
            seg.add_geom(name=f"{a}_tube{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, -chord_home, 0, 0, 0],
                         size=[kin.TUBE_DIAMETER_M / 2, 0, 0], rgba=nitinol, contype=0, conaffinity=0, group=1)
            parent = seg
        tip = parent.add_body(name=f"{a}_tip_frame")
        _inertial(tip, 1e-6, 1e-13)
        th = tip.add_joint(name=f"{a}_tip_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0])
        th.armature = ARMATURE["tube"]
        tip.add_site(name=f"{a}_tip", size=[0.15e-3] * 3, rgba=[1, 1, 0, 1], group=2)
        # tube joints follow the bend joint beta: hinges 2 beta (the tip hinge beta), chords 2 r sin(beta)
        for k in range(N_TUBE_LINKS):
            if k > 0:
                _follow(spec, f"{a}_tube{k}_hinge", f"{a}_bend", [0.0, 2.0, 0.0, 0.0, 0.0])
            _follow(spec, f"{a}_tube{k}_slide", f"{a}_bend", [0.0, 2 * r_tube, 0.0, -r_tube / 3.0, 0.0])
        _follow(spec, f"{a}_tip_hinge", f"{a}_bend", [0.0, 1.0, 0.0, 0.0, 0.0])
        for b in (plat, cannula, tool):
            b.gravcomp = 1.0

        # actuators: integrated-velocity servos
        for name in PLATFORM_JOINTS:
            kind = "slide" if name.startswith("p") else "hinge"
            _servo(spec, f"{a}_{name}", ARMATURE[kind], _platform_range(name), 1.0 if kind == "slide" else 10.0)
        _servo(spec, f"{a}_roll", ARMATURE["roll"], None, 20.0)
        _servo(spec, f"{a}_bend", ARMATURE["bend"], BEND_RANGE_RAD, 5.0)
    return spec


def _platform_range(name: str) -> float:
    """Half range of joint ``name`` of the platform's equivalent chain — of the joint and of its servo's
    integrated target alike (a stop of either halts the platform)."""
    if name.startswith("p"):
        return PLATFORM_TRAVEL_M
    return PLATFORM_TWIST_RAD if name == "rz" else PLATFORM_TILT_RAD


def _follow(spec: mujoco.MjSpec, joint: str, master: str, poly: list[float]) -> None:
    eq = spec.add_equality(name=f"{joint}_follows", type=mujoco.mjtEq.mjEQ_JOINT, objtype=mujoco.mjtObj.mjOBJ_JOINT,
                           name1=joint, name2=master)
    eq.data[:5] = poly
    eq.solref = [0.002, 1.0]
    eq.solimp = [0.99, 0.999, 0.001, 0.5, 2.0]


def _servo(spec: mujoco.MjSpec, joint: str, armature: float, rng, vmax: float) -> None:
    act = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
    act.set_to_intvelocity(kp=armature * SERVO_OMEGA_RAD_S**2, dampratio=1.0)
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.ctrlrange = [-vmax, vmax]
    if rng is None:
        act.actlimited = mujoco.mjtLimited.mjLIMITED_FALSE
    else:
        lo, hi = (-rng, rng) if np.isscalar(rng) else rng
        if joint.endswith("_bend"):
            lo, hi = lo / (2 * N_TUBE_LINKS), hi / (2 * N_TUBE_LINKS)
        act.actlimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.actrange = [lo, hi]


def start_pose(cfg: TwoArmConfig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(p, R_P, q_s)`` of each arm at the start: the set-up pose withdrawn by ``START_RETRACTION_M``."""
    out = []
    for geom, q_s in zip(cfg.setup.arms, cfg.setup.home_q_s):
        p, r = geom.home_platform()
        out.append((p - r @ geom.q_rot_p[:, 2] * START_RETRACTION_M, r, q_s.copy()))
    return out


def set_arm_state(model: mujoco.MjModel, data: mujoco.MjData, cfg: TwoArmConfig, i: int, p: np.ndarray,
                  r_p: np.ndarray, q_s: np.ndarray) -> None:
    """Write an arm pose into ``qpos`` (and the servos' set-points into ``act``), including the tube joints
    and the trocar follower (placed on the cannula axis at the incision's distance from ``N``)."""
    geom = cfg.setup.arms[i]
    a = f"arm{i}"
    s = platform_chain_joints(geom, p, r_p)
    beta = float(q_s[1]) / (2 * N_TUBE_LINKS)
    vals = {f"{a}_{n}": v for n, v in zip(PLATFORM_JOINTS, s)}
    vals[f"{a}_roll"] = float(q_s[0])
    vals[f"{a}_bend"] = beta
    vals[f"{a}_tip_hinge"] = beta
    for k in range(N_TUBE_LINKS):
        if k > 0:
            vals[f"{a}_tube{k}_hinge"] = 2 * beta
        vals[f"{a}_tube{k}_slide"] = 2 * kin.BEND_RADIUS_M * math.sin(beta)
    f = kin.arm_frames(geom, p, r_p, q_s)
    m = cfg.eye.trocar_positions()[i]
    vals[f"trocar{i}_axial"] = float((f.n - m) @ f.r_q[:, 2])
    vals[f"trocar{i}_lat_x"] = 0.0
    vals[f"trocar{i}_lat_y"] = 0.0
    for name, v in vals.items():
        data.qpos[model.joint(name).qposadr[0]] = v
        aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        if aid >= 0:
            data.act[model.actuator_actadr[aid]] = v


def build_model(cfg: TwoArmConfig | None = None) -> mujoco.MjModel:
    """Compile the two-arm scene, with a ``home`` keyframe at the start pose."""
    cfg = cfg or TwoArmConfig()
    spec = build_spec(cfg)
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    data.qpos[model.joint("eye_ball").qposadr[0]:model.joint("eye_ball").qposadr[0] + 4] = [1, 0, 0, 0]
    for i, (p, r, q_s) in enumerate(start_pose(cfg)):
        set_arm_state(model, data, cfg, i, p, r, q_s)
    spec.add_key(name="home", qpos=data.qpos.tolist(), act=data.act.tolist())
    return spec.compile()
