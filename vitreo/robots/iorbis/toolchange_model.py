"""MuJoCo model of the iORBIS with its automatic instrument changer (Chen et al. 2021, sections 3.2-3.3).

Built on :func:`vitreo.robots.iorbis.model.build_spec` (the eye, the 3-axis stage, the RCM mechanism and the
trocar coupling), to which this module adds:

- three **instruments**, each a free body carrying its adapter: shaft, handle, the V-edged coupler and
  the θ4 gear. The adapter is the uniform interface of section 3.2: the tip is 100 mm from the coupler
  for every instrument. Each instrument has site ``instrument{k}_tip`` (its body origin, ``z`` along the
  shaft towards the tip, as the robot's ``tool`` frame) and ``instrument{k}_coupler`` 100 mm up the shaft;
- the **instrument shelf**: three world-fixed holders ``holder{k}`` whose seat sites ``holder{k}_seat``
  are where a clamped coupler sits, at the stated stage positions :data:`SHELF_STAGE_POSITIONS_M`;
- the **end-effector holder**: the robot's ``tool`` body (the θ4 rotor, origin where a seated
  instrument's tip is) loses the instrument geometry ``vitreo.robots.iorbis.model`` gives it and gets an empty holder
  with its seat site ``ee_seat`` 100 mm up its ``-z`` axis;
- the **clamps**: one weld equality per (holder, instrument) pair — ``clamp_ee_i{k}`` and
  ``clamp_h{h}_i{k}`` — between the holder's seat site and the instrument's coupler site. A weld
  between two sites makes their frames coincide, so a switched-on clamp pulls the coupler into the
  seat: the simulation's version of the V-groove that self-centres the adapter (section 3.2). The task
  switches clamps on and off (``MjData.eq_active``) only when the clips are engaged, and only as a
  transfer between two holders, so an instrument is never released into free space.

Instruments feel gravity (100 g each, section 3.2) and hang from their clamp; the robot's servos carry
the instrument the end effector holds (the task applies its weight to the ``tool`` body as the payload
feed-forward a real servo provides, so the stiff but finite joint servos do not sag under it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from vitreo.robots.iorbis import kinematics as kin
from vitreo.robots.iorbis import model as im

N_INSTRUMENTS = 3  # three holders on the shelf (Chen et al. 2021, section 4.4 / Fig. 18)
ADAPTER_TIP_TO_COUPLER_M = 0.100  # tip-to-coupler distance of the adapter (Chen et al., section 3.2)
INSTRUMENT_MASS_KG = 0.100  # instrument + adapter "around 100 g" (Chen et al., section 3.2)
EE_HOLDER_MASS_KG = 0.030  # the empty end-effector holder and rotor (chosen; gravity-compensated anyway)

# Docking configuration of the manipulator (chosen): theta1 = theta2 = 0 (the initial pose of section 3.3),
# theta4 = 0 and the insertion joint retracted so the tip is 2.5 mm beyond the RCM, outside the eye.
DOCK_TIP_OUT_M = 2.5e-3
DOCK_JOINTS = (0.0, 0.0, kin.L_P_M + DOCK_TIP_OUT_M, 0.0)

# Stated shelf layout (chosen, inside Table 4's 200 x 200 x 75 mm stage workspace): the stage position at
# which the end-effector holder meets holder k. The shelf lies 50 mm beyond the eye on the +Y_o side (the
# trocar's side, so the instrument leaves the eye away from it), holders 30 mm apart along X_o, at the
# stage's home height so that no move of the slow lift (9.62 mm/s, Table 4) is needed.
SHELF_STAGE_POSITIONS_M = ((0.070, 0.150, 0.0375), (0.100, 0.150, 0.0375), (0.130, 0.150, 0.0375))
# The holders are connected face to face by a straight 20 mm stage move (the clamp-force analysis of
# section 3.2 runs over holder distances 45 -> 25 mm); the approach starts this far before the seat.
DOCK_APPROACH_M = (0.0, -0.020, 0.0)

# Clamp welds (chosen): the 2 ms time constant is the stiffest MuJoCo allows at 1 ms physics (2 steps)
# and the impedance close to hard, so a 100 g instrument hangs in its clamp with a deflection of microns.
CLAMP_SOLREF = (0.002, 1.0)
CLAMP_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)
# Weight of the clamp's rotational residual against its translational one (MuJoCo's weld ``torquescale``,
# units of length). At MuJoCo's default of 1 the 100 g instrument, hanging 23° off vertical, tilts in the
# clamp by 8e-5 rad (8 um at the tip, measured); at 10 by 8e-7 rad: the V-groove holds the adapter's
# orientation as firmly as its position (chosen).
CLAMP_TORQUESCALE = 10.0

_INSTRUMENT_RGBA = ((0.85, 0.25, 0.25, 1.0), (0.25, 0.7, 0.3, 1.0), (0.25, 0.4, 0.9, 1.0))
_HOLDER_RGBA = (0.45, 0.45, 0.5, 1.0)


@dataclass(frozen=True)
class ToolChangeConfig:
    """Everything that changes the compiled tool-change scene: the iORBIS scene and the start instrument."""

    iorbis: im.IorbisConfig = field(default_factory=im.IorbisConfig)
    start_instrument: int = 0  # instrument on the end effector in the ``home`` keyframe


def _seat_pose(cfg: im.IorbisConfig, stage_q, joints) -> tuple[np.ndarray, np.ndarray]:
    """World position and quaternion of the end-effector seat for a stage position and joint vector,
    from the compiled model's own forward kinematics."""
    spec = im.build_spec(cfg)
    spec.body("tool").add_site(name="ee_seat", pos=[0, 0, -ADAPTER_TIP_TO_COUPLER_M])
    m = spec.compile()
    d = mujoco.MjData(m)
    for name, v in zip(kin.STAGE_NAMES, stage_q):
        d.qpos[m.joint(name).qposadr[0]] = v
    for name, v in zip(kin.JOINT_NAMES, joints):
        d.qpos[m.joint(name).qposadr[0]] = v
    mujoco.mj_kinematics(m, d)
    sid = m.site("ee_seat").id
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, d.site_xmat[sid])
    return d.site_xpos[sid].copy(), quat


def instrument_pose_from_seat(seat_pos: np.ndarray, seat_mat: np.ndarray) -> np.ndarray:
    """Free-joint ``qpos`` (pos, quat) of an instrument whose coupler sits exactly in a seat."""
    seat_mat = np.asarray(seat_mat).reshape(3, 3)
    pos = np.asarray(seat_pos) + seat_mat[:, 2] * ADAPTER_TIP_TO_COUPLER_M
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, seat_mat.reshape(9))
    return np.concatenate([pos, quat])


def build_spec(cfg: ToolChangeConfig | None = None) -> mujoco.MjSpec:
    """The iORBIS scene with the instrument shelf, three instruments and an empty end-effector holder."""
    cfg = cfg or ToolChangeConfig()
    if getattr(cfg.iorbis, "stage_locked", False):
        raise ValueError("the tool change needs the 3-axis stage: stage_locked must be False")
    if not 0 <= cfg.start_instrument < N_INSTRUMENTS:
        raise ValueError(f"start_instrument must be in 0..{N_INSTRUMENTS - 1}, got {cfg.start_instrument}")
    seats = [_seat_pose(cfg.iorbis, p, DOCK_JOINTS) for p in SHELF_STAGE_POSITIONS_M]

    spec = im.build_spec(cfg.iorbis)
    spec.modelname = "iorbis_toolchange"
    spec.stat.extent = 0.25

    # --- the end effector: an empty holder instead of the built-in instrument ---
    tool = spec.body("tool")
    for name in ("shaft", "handle", "coupler"):
        spec.delete(spec.geom(name))
    tool.mass = EE_HOLDER_MASS_KG
    tool.ipos = [0, 0, -ADAPTER_TIP_TO_COUPLER_M]
    tool.inertia = [1e-5, 1e-5, 1e-5]
    tool.add_site(name="ee_seat", pos=[0, 0, -ADAPTER_TIP_TO_COUPLER_M], size=[1e-3] * 3, group=3)
    _holder_geoms(tool, "ee_holder", [0, 0, -ADAPTER_TIP_TO_COUPLER_M], side=-1.0)

    # --- the instrument shelf: three holders at the stated positions ---
    shelf = spec.worldbody.add_body(name="shelf")
    ys = seats[0][0][1] + 0.012
    xs = [s[0][0] for s in seats]
    shelf.add_geom(name="shelf_bar", type=mujoco.mjtGeom.mjGEOM_BOX,
                   pos=[(xs[0] + xs[-1]) / 2, ys, seats[0][0][2]],
                   size=[(xs[-1] - xs[0]) / 2 + 0.015, 0.004, 0.004], rgba=list(_HOLDER_RGBA),
                   contype=0, conaffinity=0, group=2)
    for h, (pos, quat) in enumerate(seats):
        hb = spec.worldbody.add_body(name=f"holder{h}", pos=pos.tolist(), quat=quat.tolist())
        hb.add_site(name=f"holder{h}_seat", size=[1e-3] * 3, group=3)
        _holder_geoms(hb, f"holder{h}", [0, 0, 0], side=1.0)

    # --- the instruments (free bodies with gravity), clamped as in the home keyframe ---
    ee_home_pos, ee_home_quat = _seat_pose(cfg.iorbis, cfg.iorbis.stage_home_m, im.home_joints(cfg.iorbis))
    ee_home_mat = np.empty(9)
    mujoco.mju_quat2Mat(ee_home_mat, ee_home_quat)
    inst_qpos = []
    for k in range(N_INSTRUMENTS):
        b = spec.worldbody.add_body(name=f"instrument{k}")
        b.add_freejoint(name=f"instrument{k}_free")
        b.explicitinertial = True
        b.mass = INSTRUMENT_MASS_KG
        b.ipos = [0, 0, -0.07]
        b.inertia = [1e-4, 1e-4, 1e-5]
        rgba = list(_INSTRUMENT_RGBA[k])
        b.add_site(name=f"instrument{k}_tip", size=[0.15e-3] * 3, rgba=[1, 1, 0, 1], group=2)
        b.add_site(name=f"instrument{k}_coupler", pos=[0, 0, -ADAPTER_TIP_TO_COUPLER_M], size=[1e-3] * 3,
                   group=3)
        b.add_geom(name=f"instrument{k}_shaft", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                   fromto=[0, 0, 0, 0, 0, -im.SHAFT_LENGTH_M], size=[im.SHAFT_RADIUS_M, 0, 0],
                   rgba=[0.75, 0.75, 0.8, 1], contype=0, conaffinity=0, group=1)
        b.add_geom(name=f"instrument{k}_handle", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                   fromto=[0, 0, -im.SHAFT_LENGTH_M, 0, 0, -ADAPTER_TIP_TO_COUPLER_M], size=[2.5e-3, 0, 0],
                   rgba=rgba, contype=0, conaffinity=0, group=1)
        b.add_geom(name=f"instrument{k}_coupler", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                   fromto=[0, 0, -ADAPTER_TIP_TO_COUPLER_M, 0, 0, -ADAPTER_TIP_TO_COUPLER_M - 4e-3],
                   size=[8e-3, 0, 0], rgba=[0.8, 0.6, 0.2, 1], contype=0, conaffinity=0, group=2)
        b.add_geom(name=f"instrument{k}_gear", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                   fromto=[0, 0, -ADAPTER_TIP_TO_COUPLER_M - 4e-3, 0, 0, -ADAPTER_TIP_TO_COUPLER_M - 9e-3],
                   size=[6e-3, 0, 0], rgba=[0.6, 0.6, 0.6, 1], contype=0, conaffinity=0, group=2)
        if k == cfg.start_instrument:
            inst_qpos.append(instrument_pose_from_seat(ee_home_pos, ee_home_mat))
        else:
            mat = np.empty(9)
            mujoco.mju_quat2Mat(mat, seats[k][1])
            inst_qpos.append(instrument_pose_from_seat(seats[k][0], mat))

    # --- clamps: a weld per (holder, instrument) pair, on as in the keyframe ---
    for k in range(N_INSTRUMENTS):
        for holder, seat in [("ee", "ee_seat")] + [(f"h{h}", f"holder{h}_seat") for h in range(N_INSTRUMENTS)]:
            eq = spec.add_equality(name=f"clamp_{holder}_i{k}", type=mujoco.mjtEq.mjEQ_WELD,
                                   objtype=mujoco.mjtObj.mjOBJ_SITE, name1=seat, name2=f"instrument{k}_coupler")
            eq.solref = list(CLAMP_SOLREF)
            eq.solimp = list(CLAMP_SOLIMP)
            data = list(eq.data)
            data[10] = CLAMP_TORQUESCALE
            eq.data = data
            eq.active = (holder == "ee" and k == cfg.start_instrument) or \
                (holder == f"h{k}" and k != cfg.start_instrument)

    key = spec.key("home")
    key.qpos = list(key.qpos) + [float(x) for q in inst_qpos for x in q]
    return spec


def _holder_geoms(body: mujoco.MjsBody, prefix: str, seat: list[float], side: float) -> None:
    """Visual geometry of a holder: a base block behind the seat and two clips around it (group 2)."""
    y0 = seat[1] + side * 0.012
    body.add_geom(name=f"{prefix}_base", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[seat[0], y0, seat[2]],
                  size=[0.012, 0.004, 0.004], rgba=list(_HOLDER_RGBA), contype=0, conaffinity=0, group=2)
    for j, sx in enumerate((-1.0, 1.0)):
        body.add_geom(name=f"{prefix}_clip{j}", type=mujoco.mjtGeom.mjGEOM_BOX,
                      pos=[seat[0] + sx * 0.0095, seat[1] + side * 0.004, seat[2]], size=[0.0015, 0.006, 0.003],
                      rgba=list(_HOLDER_RGBA), contype=0, conaffinity=0, group=2)


def build_model(cfg: ToolChangeConfig | None = None) -> mujoco.MjModel:
    """Compile the tool-change scene."""
    return build_spec(cfg).compile()
