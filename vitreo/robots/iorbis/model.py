"""MuJoCo model of the iORBIS manipulator on its 3-axis stage, operating on the eye.

The parallelogram RCM mechanism is modelled by its equivalent joint chain (Chen et al. 2021, section
2.2 and eqs. 1-4): roll ``theta1`` about ``X_o`` at the RCM, pitch ``theta2`` about the rolled ``Y``
axis, the prismatic joint ``d3`` along the instrument axis, and the instrument roll ``theta4``. The
assembly errors ``phi, delta, epsilon`` enter as the body offsets that reproduce eqs. (2)-(4) exactly
(see the structure note in ``vitreo.robots.iorbis.kinematics``), so the compiled model's forward kinematics *is* the
paper's, with or without errors. The robot sits on the 3-axis stage of Table 4 (X_o, Y_o, Z_o), which
places the RCM at the trocar.

Actuators are integrated-velocity servos (MuJoCo ``intvelocity``): the control is a joint velocity,
limited to Table 4's maximum speed by ``ctrlrange``, integrated into a position set-point limited to
Table 4's joint range by ``actrange``, which a stiff PD servo tracks. Robot bodies are gravity-
compensated (the real servos hold them); the eye and the scleral coupling feel real dynamics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from vitreo import eye as eyemod
from vitreo.robots.iorbis import kinematics as kin

# Default eye for iORBIS: Chen et al. 2021 do not model the eye; we use the Ø 24.2 mm eyeball of
# Nasseri et al. (section II-B) with the trocar on the +y side (azimuth 90 deg), so the approach to the
# posterior pole uses the roll joint theta1, whose range (Table 4) is the widest.
IORBIS_EYE = eyemod.EyeParams()

# Instrument geometry. 23G shaft: 0.6 mm outer diameter (DESIGN.md); shaft length 32 mm, the common
# length of vitrectomy instruments (chosen); tip-to-coupler distance 100 mm (Chen et al., section 3.2).
SHAFT_RADIUS_M = 0.3e-3
SHAFT_LENGTH_M = 32e-3
TIP_TO_COUPLER_M = 0.100
TOOL_MASS_KG = 0.100  # instrument + adapter "around 100 g" (Chen et al., section 3.2)

# Servo design (chosen): reflected motor inertia ("armature") of each joint and a servo natural
# frequency of 100 rad/s, critically damped. At 1 kHz physics that is 0.1 rad per step, well inside the
# implicit integrator's stable range, and the tracking lag at full speed is 2/omega * v (e.g. 0.17 mm at
# d3's 8.62 mm/s).
SERVO_OMEGA_RAD_S = 100.0
ARMATURE = {"theta1": 0.05, "theta2": 0.02, "d3": 1.0, "theta4": 1e-3,
            "stage_x": 2.0, "stage_y": 2.0, "stage_z": 2.0}

PHYSICS_TIMESTEP_S = 1e-3  # 1 kHz physics, the servo rate of the real system (Chen et al., section 3.3)
MICROSCOPE_HEIGHT_M = 0.100  # microscope camera 100 mm above the eye centre (chosen)
MICROSCOPE_FOVY_DEG = 11.5  # about 18 mm across at the pupil plane: the cornea and a margin

# Stage position at home: the middle of Table 4's X/Y travel and of the lift.
STAGE_HOME_M = (0.100, 0.100, 0.0375)
HOME_DEPTH_M = 6e-3  # insertion depth of the tip below the trocar at the home keyframe (chosen)


@dataclass(frozen=True)
class IorbisConfig:
    """Everything that changes the compiled iORBIS scene."""

    eye: eyemod.EyeParams = field(default_factory=lambda: IORBIS_EYE)
    errors: kin.AssemblyErrors = kin.NO_ERRORS
    home_depth_m: float = HOME_DEPTH_M
    stage_home_m: tuple[float, float, float] = STAGE_HOME_M
    eye_pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offscreen_size: int = 256
    # Lock the 3-axis stage (no stage joints or actuators). Chen et al. (section 3.3) move the stage only
    # while the tool is outside the eye; a task that keeps the tool in the eye (reaching) has no use for
    # the three extra degrees of freedom, and leaving them out makes every physics step ~13 % cheaper.
    stage_locked: bool = False
    # Gravity. Every robot body and the trocar follower are gravity-compensated (gravcomp 1, as the real
    # robot's counterweighted parallelogram) and the eye's centre of mass is its centre of rotation, so
    # gravity changes nothing in the reaching scene (tested); leaving it out saves ~0.9 us per physics step.
    gravity: bool = True


def home_direction(eye: eyemod.EyeParams, trocar_index: int = 0) -> np.ndarray:
    """Unit direction from a trocar to the posterior pole of the retina (eye frame)."""
    tro = eye.trocar_positions()[trocar_index]
    pole = np.array([0.0, 0.0, -eye.retina_radius_m])
    d = pole - tro
    return d / np.linalg.norm(d)


def home_joints(cfg: IorbisConfig) -> np.ndarray:
    """``(theta1, theta2, d3, theta4)`` of the home keyframe: the tool through the trocar, aimed at the
    posterior pole, the tip ``home_depth_m`` inside."""
    p = home_direction(cfg.eye) * cfg.home_depth_m  # tip relative to the RCM (= trocar), world axes
    t1, t2, d3 = kin.inverse_kinematics(p)
    return np.array([t1, t2, d3, 0.0])


def _quat_y_pi() -> list[float]:
    return [0.0, 0.0, 1.0, 0.0]


def build_spec(cfg: IorbisConfig) -> mujoco.MjSpec:
    """The iORBIS scene as an ``MjSpec`` (eye, stage, RCM mechanism, instrument, microscope)."""
    spec = eyemod.scene_spec("iorbis_eye", PHYSICS_TIMESTEP_S, cfg.offscreen_size, [0.0, 0.0, 0.0], 0.06)
    # The only constraints are the trocar pin's three equality rows; MuJoCo's PGS solver settles them in
    # one or two sweeps and costs ~1.5 us less per physics step than Newton on this model (measured).
    spec.option.solver = mujoco.mjtSolver.mjSOL_PGS
    if not cfg.gravity:
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY

    eye = cfg.eye
    eyemod.add_eye(spec, eye, pos=cfg.eye_pos_m)
    trocar_world = np.asarray(cfg.eye_pos_m) + eye.trocar_positions()[0]

    spec.worldbody.add_light(name="microscope_light", pos=[0, 0, MICROSCOPE_HEIGHT_M], dir=[0, 0, -1],
                             diffuse=[0.8, 0.8, 0.8], castshadow=False)
    spec.worldbody.add_camera(name="microscope", pos=[cfg.eye_pos_m[0], cfg.eye_pos_m[1],
                                                      cfg.eye_pos_m[2] + MICROSCOPE_HEIGHT_M],
                              fovy=MICROSCOPE_FOVY_DEG)

    # --- 3-axis stage (Table 4: X_o, Y_o, Z_o) carrying the RCM frame ---
    base = spec.worldbody.add_body(name="stage_base", pos=(trocar_world - np.asarray(cfg.stage_home_m)).tolist())
    carriage = base.add_body(name="stage", pos=list(cfg.stage_home_m) if cfg.stage_locked else [0, 0, 0])
    _inertial(carriage, 2.0, [0.01, 0.01, 0.01])
    stage_names = () if cfg.stage_locked else kin.STAGE_NAMES
    for name, axis in zip(stage_names, ([1, 0, 0], [0, 1, 0], [0, 0, 1])):
        _joint(carriage, name, mujoco.mjtJoint.mjJNT_SLIDE, axis, kin.STAGE_LIMITS[name])
    carriage.add_site(name="rcm", size=[0.4e-3] * 3, rgba=[1, 0.8, 0, 1], group=3)

    # --- RCM mechanism as its equivalent chain, eqs. (2)-(4) ---
    err = cfg.errors
    roll = carriage.add_body(name="roll_link")
    _inertial(roll, 0.8, [5e-3, 5e-3, 5e-3])
    _joint(roll, "theta1", mujoco.mjtJoint.mjJNT_HINGE, [1, 0, 0], kin.JOINT_LIMITS["theta1"])
    roll.add_geom(name="roll_motor", type=mujoco.mjtGeom.mjGEOM_CYLINDER, fromto=[kin.L_X_M, 0, 0, kin.L_X_M + 0.04, 0, 0],
                  size=[0.02, 0, 0], rgba=[0.3, 0.3, 0.35, 1], contype=0, conaffinity=0, group=2)
    roll.add_geom(name="c_base", type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[kin.L_X_M, 0, 0, kin.L_X_M, 0, 0.15],
                  size=[0.008, 0, 0], rgba=[0.55, 0.57, 0.6, 1], contype=0, conaffinity=0, group=2)
    pitch_pos = [kin.L_X_M * (math.cos(err.phi) - 1.0), -err.epsilon, -kin.L_X_M * math.sin(err.phi)]
    pitch = roll.add_body(name="pitch_link", pos=pitch_pos)
    _inertial(pitch, 0.4, [2e-3, 2e-3, 2e-3])
    _joint(pitch, "theta2", mujoco.mjtJoint.mjJNT_HINGE, [0, 1, 0], kin.JOINT_LIMITS["theta2"])
    for k, z in enumerate((0.12, 0.16)):
        pitch.add_geom(name=f"parallelogram{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                       fromto=[0.0, 0, z, kin.L_X_M, 0, z], size=[0.005, 0, 0], rgba=[0.55, 0.57, 0.6, 1],
                       contype=0, conaffinity=0, group=2)
    ins = pitch.add_body(name="insertion", pos=[err.delta, 0.0, -kin.L_P_M])
    _inertial(ins, 0.15, [1e-4, 1e-4, 1e-4], ipos=[0, 0, 0.12])
    _joint(ins, "d3", mujoco.mjtJoint.mjJNT_SLIDE, [0, 0, 1], kin.JOINT_LIMITS["d3"])
    tool = ins.add_body(name="tool", quat=_quat_y_pi())  # tool frame of eq. (1): z_t points to the tip
    _inertial(tool, TOOL_MASS_KG, [1e-4, 1e-4, 1e-5], ipos=[0, 0, -0.07])
    _joint(tool, "theta4", mujoco.mjtJoint.mjJNT_HINGE, [0, 0, 1], kin.JOINT_LIMITS["theta4"])
    tool.add_site(name="tool_tip", size=[0.15e-3] * 3, rgba=[1, 1, 0, 1], group=2)
    tool.add_geom(name="shaft", type=mujoco.mjtGeom.mjGEOM_CYLINDER, fromto=[0, 0, 0, 0, 0, -SHAFT_LENGTH_M],
                  size=[SHAFT_RADIUS_M, 0, 0], rgba=[0.75, 0.75, 0.8, 1], contype=0, conaffinity=0, group=1)
    tool.add_geom(name="handle", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  fromto=[0, 0, -SHAFT_LENGTH_M, 0, 0, -TIP_TO_COUPLER_M], size=[2.5e-3, 0, 0],
                  rgba=[0.35, 0.4, 0.5, 1], contype=0, conaffinity=0, group=1)
    tool.add_geom(name="coupler", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  fromto=[0, 0, -TIP_TO_COUPLER_M, 0, 0, -TIP_TO_COUPLER_M - 4e-3], size=[8e-3, 0, 0],
                  rgba=[0.8, 0.6, 0.2, 1], contype=0, conaffinity=0, group=2)
    eyemod.add_trocar_coupling(spec, tool, eye, 0)
    for b in (carriage, roll, pitch, ins, tool):
        b.gravcomp = 1.0

    # --- actuators: Table 4 speeds and ranges ---
    for name in kin.JOINT_NAMES + stage_names:
        lim = kin.JOINT_LIMITS.get(name) or kin.STAGE_LIMITS[name]
        vmax = kin.MAX_SPEED.get(name) or kin.STAGE_MAX_SPEED[name]
        a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        kp = ARMATURE[name] * SERVO_OMEGA_RAD_S**2
        a.set_to_intvelocity(kp=kp, dampratio=1.0)  # MuJoCo sets kv from the joint's effective inertia
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.ctrlrange = [-vmax, vmax]
        if math.isfinite(lim[0]):
            a.actlimited = mujoco.mjtLimited.mjLIMITED_TRUE
            a.actrange = list(lim)
        else:
            a.actlimited = mujoco.mjtLimited.mjLIMITED_FALSE

    # --- home keyframe: RCM at the trocar, tool inserted HOME_DEPTH_M ---
    q = home_joints(cfg)
    stage_q = [] if cfg.stage_locked else list(cfg.stage_home_m)
    qpos = [1.0, 0.0, 0.0, 0.0, *stage_q, *q, cfg.home_depth_m, 0.0, 0.0]
    act = [*q, *stage_q]
    spec.add_key(name="home", qpos=qpos, act=act)
    return spec


def _inertial(body: mujoco.MjsBody, mass: float, inertia: list[float], ipos: list[float] | None = None) -> None:
    body.explicitinertial = True
    body.mass = mass
    body.inertia = inertia
    if ipos is not None:
        body.ipos = ipos


def _joint(body: mujoco.MjsBody, name: str, jtype: mujoco.mjtJoint, axis: list[float],
           lim: tuple[float, float]) -> mujoco.MjsJoint:
    j = body.add_joint(name=name, type=jtype, axis=axis)
    j.armature = ARMATURE[name]
    if math.isfinite(lim[0]):
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.range = list(lim)
    else:
        j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    return j


def build_model(cfg: IorbisConfig | None = None) -> mujoco.MjModel:
    """Compile the iORBIS scene."""
    return build_spec(cfg or IorbisConfig()).compile()
