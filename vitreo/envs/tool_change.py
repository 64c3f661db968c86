"""``vitreo/ToolChange-iORBIS-v0``: change the iORBIS's instrument on its automatic changer and re-insert it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from vitreo import eye as eyemod
from vitreo.envs import base as common
from vitreo.robots.iorbis import control as ctl
from vitreo.robots.iorbis import kinematics as kin
from vitreo.robots.iorbis import model as im
from vitreo.robots.iorbis import toolchange_model as tcm
from vitreo.robots.limits import scale_to_limits

MAX_EPISODE_STEPS = 750  # 15 s of simulated time: 1.5 x the < 10 s the paper's changer needs (section 4.4)
# Success: the requested instrument back at the start tip position, at rest. Same bounds as the reaching
# task (0.05 mm, 0.2 mm/s): the surgical task resumes where it was interrupted.
SUCCESS_TIP_ERROR_MM = 0.05
SUCCESS_SPEED_MM_S = 0.2
# Start-state randomization about the home keyframe (as in the reaching task, chosen): roll/pitch ±3°,
# insertion ±1 mm.
START_ANGLE_NOISE_RAD = math.radians(3.0)
START_DEPTH_NOISE_M = 1e-3
TIP_SPEED_MAX_MM_S = 5.0  # full-scale tip speed of the ``tip`` action mode (as the reaching task)

# The clips of two holders engage when the coupler is this close to the other holder's seat (chosen): the
# paper's V-groove self-alignment still centres the adapter at stage alignment errors up to 1.5 mm
# (section 4.4, Fig. 19); we accept 1 mm and 2° of misalignment.
CAPTURE_RADIUS_M = 1.0e-3
CAPTURE_ANGLE_RAD = math.radians(2.0)
# A clamped coupler farther than this from its seat has slipped out of the clips: the instrument is
# dropped (chosen: 0.2 mm is 100 times the clamp weld's sag under the instrument's weight).
HOLD_TOLERANCE_M = 0.2e-3
HOLD_ANGLE_RAD = math.radians(1.0)
CLAMP_THRESHOLD = 0.5  # clamp command above +0.5 takes an instrument, below -0.5 hands it over (chosen)
# The stage counts as moved with the tool inserted once it is this far from where it was at insertion
# (chosen: the 0.05 mm RCM-error budget of issue #8; the stage's own repeatability is 20 um, section 4.4).
STAGE_MOVE_TOLERANCE_M = 0.05e-3
# The tip enters the eye through the incision when it crosses the scleral surface within this distance
# of the trocar centre (chosen: the bore of a 23G cannula for a 0.6 mm shaft); elsewhere it punctures.
TROCAR_ENTRY_RADIUS_M = 0.3e-3


@dataclass(frozen=True)
class ToolChangeRewardWeights(common.RewardWeights):
    """Reward weights of the tool change (chosen). Progress is potential-based: +``stage`` when the current
    instrument is back on the shelf, +``stage`` when the requested one is on the end effector, and up to
    +``stage`` more as its tip nears the goal (``stage`` exp(-d / ``goal_scale_mm``)); no sequence of
    transfers can farm it. The time term makes a faster change pay; RCM error and scleral force cost as
    in the reaching task; faults cost more than any progress. (``progress`` and ``tip`` are unused.)"""

    stage: float = 5.0
    goal_scale_mm: float = 20.0
    time: float = 0.01  # per step

# Faults of this task besides the others of ``vitreo.envs.base``.
FAULT_STAGE_MOVED = common.FAULT_STAGE_MOVED
FAULT_DROPPED = common.FAULT_DROPPED
FAULT_PUNCTURE = common.FAULT_PUNCTURE

N = tcm.N_INSTRUMENTS
STATE_LABELS = (
    "theta1_rad", "theta2_rad", "d3_mm", "theta4_rad",
    "theta1_vel_rad_s", "theta2_vel_rad_s", "d3_vel_mm_s", "theta4_vel_rad_s",
    "stage_x_mm", "stage_y_mm", "stage_z_mm",
    "stage_x_vel_mm_s", "stage_y_vel_mm_s", "stage_z_vel_mm_s",
    *(f"ee_holds_instrument{k}" for k in range(N)),
    *(f"requested_instrument{k}" for k in range(N)),
    *(f"holder{k}_occupied" for k in range(N)),
    "tool_inserted",
    "tip_x_mm", "tip_y_mm", "tip_z_mm",
    "goal_x_mm", "goal_y_mm", "goal_z_mm",
    "tip_to_goal_x_mm", "tip_to_goal_y_mm", "tip_to_goal_z_mm",
    "rcm_err_x_mm", "rcm_err_y_mm", "rcm_err_z_mm",
    "eye_rotvec_x_rad", "eye_rotvec_y_rad", "eye_rotvec_z_rad",
)
# named slices of the state (the last 12 are the protocol's)
S_JOINTS, S_JOINT_VEL, S_STAGE, S_STAGE_VEL = slice(0, 4), slice(4, 8), slice(8, 11), slice(11, 14)
S_EE_HOLDS, S_REQUESTED, S_HOLDER_OCCUPIED, I_INSERTED = slice(14, 17), slice(17, 20), slice(20, 23), 23
S_TIP, S_GOAL, S_TIP_TO_GOAL = slice(24, 27), slice(27, 30), slice(30, 33)
S_RCM, S_EYE_ROT = slice(33, 36), slice(36, 39)
# Fine inputs of a learned policy (vitreo.envs.base.VitreoEnv.FINE_INPUTS): the stage's offset from each
# holder's docking position and from home, the joints' from the docking pose, and goal - tip. Scales (chosen):
# 0.05 mm on the stage (the feedback law's clamp tolerance and the stage's in-eye bound,
# STAGE_MOVE_TOLERANCE_M), 1e-3 rad on theta1, theta2, theta4 and 0.05 mm on d3 (a tenth of the tolerant
# oracle's 2e-3 rad and a quarter of its 0.2 mm, vitreo.policies.tool_change_expert), 0.02 mm on goal - tip
# (below the 0.05 mm success bound). Measured (README, issue #14): without them a DAgger learner stalls
# 0.2-1.3 mm before a holder's seat, with them 0.02-0.13 mm.
_XYZ = ("x", "y", "z")
FINE_INPUTS = (
    *dict.fromkeys((f"stage_{ax}_mm", round(p * 1e3, 6), 0.05)  # the holders and home share some coordinates
                   for h in (*tcm.SHELF_STAGE_POSITIONS_M, im.STAGE_HOME_M) for ax, p in zip(_XYZ, h)),
    ("theta1_rad", tcm.DOCK_JOINTS[0], 1e-3), ("theta2_rad", tcm.DOCK_JOINTS[1], 1e-3),
    ("d3_mm", tcm.DOCK_JOINTS[2] * 1e3, 0.05), ("theta4_rad", tcm.DOCK_JOINTS[3], 1e-3),
    *((f"tip_to_goal_{ax}_mm", 0.0, 0.02) for ax in _XYZ),
)
_STAGE_ACTIONS = ("stage_x_vel_norm", "stage_y_vel_norm", "stage_z_vel_norm")
ACTION_NAMES = {
    "joint": (*_STAGE_ACTIONS, *(f"{j}_vel_norm" for j in kin.JOINT_NAMES), "clamp_cmd"),
    "tip": (*_STAGE_ACTIONS, "tip_vx_norm", "tip_vy_norm", "tip_vz_norm", "theta4_vel_norm", "clamp_cmd"),
}
EE = -1  # holder index of the end effector in ``holder_of``


def task_string(instrument: int) -> str:
    """The task of an episode that requests ``instrument`` (the LeRobot ``task`` of its frames)."""
    return f"change to instrument {instrument}"


class ToolChangeIORBISEnv(common.VitreoEnv):
    """Change the instrument of the iORBIS on its automatic instrument changer, then re-insert it.

    **Task** (Chen et al. 2021, sections 3.2-3.3). The iORBIS works through a scleral trocar with one of
    three instruments (0, 1, 2), each in an adapter whose coupler sits 100 mm from the tip. An empty
    holder is mounted on the end effector; the instrument shelf holds the other two instruments in
    holders 0-2 (instrument k lives in holder k; the one on the robot has left its holder empty). A
    request "change to instrument k" (``task_string``) asks for the procedure of section 3.3: retract the
    tool out of the eye, go to the initial pose (θ1 = θ2 = 0), let the 3-axis stage carry the robot to
    the shelf, return the current instrument to its empty holder, pick up the requested one, come back
    and re-insert it through the trocar to where the tip was. Holders transfer an instrument only when
    their clips are engaged (seat and coupler within 1 mm and 2°) and the clamp command asks for it, so
    an instrument is always held by exactly one holder; the task checks this, and that the instrument
    sits in its holder, at every step. The stage may move only while the tool is outside the eye.

    **Action space** (``action_mode``), ``Box(-1, 1, (8,))``; values outside are clipped, NaN/inf or a
    wrong shape raise ``ValueError``:

    =====  ===============================================================================================
    index  meaning (×full scale)
    =====  ===============================================================================================
    0-2    stage velocities X_o, Y_o, Z_o × Table 4's maxima (84.03, 84.03, 9.62 mm/s)
    3-6    ``joint`` (default): joint velocities θ1, θ2, d3, θ4 × Table 4's maxima (48 °/s, 100 °/s,
           8.62 mm/s, 45 °/s); ``tip``: 3-5 the tool-tip velocity relative to the RCM, eye frame, × 5 mm/s
           (resolved by the Jacobian of eq. 9), 6 the θ4 velocity
    7      clamp command: > +0.5 the end-effector holder takes the instrument its clips engage; < -0.5 it
           hands its instrument to the engaged empty shelf holder; otherwise nothing changes hands
    =====  ===============================================================================================

    **Observation** (``obs_mode="state"``): ``float32`` vector of 39 (see ``STATE_LABELS``):

    =======  ====================================================  =========
    index    quantity                                              unit
    =======  ====================================================  =========
    0-3      joint positions θ1, θ2, d3, θ4                        rad, mm
    4-7      joint velocities                                      rad/s, mm/s
    8-10     stage position X_o, Y_o, Z_o                          mm
    11-13    stage velocity                                        mm/s
    14-16    instrument on the end effector (one-hot; 0 if none)   1
    17-19    requested instrument (one-hot)                        1
    20-22    shelf holder k occupied                               1
    23       tool inserted through the trocar                      1
    24-26    tool tip (the held instrument's), eye frame           mm
    27-29    goal (the start tip position), eye frame              mm
    30-32    goal − tip, eye frame                                 mm
    33-35    RCM error vector (tool axis → trocar), eye frame      mm
    36-38    eye orientation in the orbit, rotation vector         rad
    =======  ====================================================  =========

    With ``obs_mode="pixels"`` the observation is ``{"state": <the vector>, "pixels": uint8 (H, W, 3)}``,
    the microscope image. The last 12 entries follow the vitreo env protocol (``vitreo.envs.base``).

    **Rewards** (all in ``info``): ``reward_progress`` (potential-based: +5 for the current instrument
    back on the shelf, +5 for the requested one on the robot, up to +5 as its tip nears the goal),
    ``reward_time`` (−0.01 per step), ``reward_rcm`` (−1 per mm of RCM error while inserted),
    ``reward_force`` (−0.005 per mN of scleral force), ``reward_action`` (−0.01 |a|²),
    ``reward_success`` (+10), ``reward_fault`` (−20).

    **Starting state** (seeded): a start instrument drawn from 0-2 on the end effector, a different
    requested instrument, the tool inserted at the home pose (tip 6 mm inside, aimed at the posterior
    pole) with roll/pitch ±3° and depth ±1 mm of noise. ``reset(options={"start_instrument": s,
    "request": r})`` fixes them (``randomize_start=False`` removes the noise).

    **Episode end**: *terminated* on success (the requested instrument on the robot, inserted, its tip
    within 0.05 mm of the goal and slower than 0.2 mm/s; ``info["is_success"]``) or on a fault
    (``info["fault"]``): ``stage_moved_with_tool_inserted`` (the stage moved > 0.05 mm with the tool in
    the eye — the pinned trocar drags the sclera: the scleral force shows it), ``instrument_dropped`` (an
    instrument not held by exactly one holder, or slipped > 0.2 mm out of its seat), ``sclera_puncture``
    (the tip crossed the sclera outside the incision), ``retina_contact``, ``rcm_error`` (> 1 mm while
    inserted), ``scleral_force`` (> 200 mN), ``instability``, ``non_finite_state``. Leaving the eye is part
    of the task, not a fault. *Truncated* after ``max_episode_steps`` (750 = 15 s).

    **Info** (every step): every reward term, ``is_success``, ``tip_error_mm``, ``rcm_error_mm`` (trocar
    to the tool axis, also outside the eye), ``scleral_force_mN`` (0 outside), ``trocar_depth_mm`` (tip
    depth below the trocar while inserted, minus the tip's distance to it outside, so ≤ 0 means outside),
    ``inserted``, ``ee_instrument`` (−1: empty), ``requested_instrument``, ``stage_offset_mm`` (stage
    displacement since insertion, while inserted), ``tip_speed_mm_s``, ``eye_rotation_deg``,
    ``tip_radius_mm`` (tip from the eye centre); ``fault``.

    **Model** (``vitreo.robots.iorbis.toolchange_model``): the clamps are weld equalities switched in
    ``MjData.eq_active``; the trocar pin of ``eye.add_trocar_coupling`` is switched off when the tip
    leaves the incision and on, at the geometry where it enters, when it comes back. The scleral
    reaction acts on the end effector's instrument frame (the held instrument is welded to it).

    **Arguments**: ``obs_mode`` ("state" | "pixels"), ``action_mode`` ("joint" | "tip"), ``render_mode``
    (None | "rgb_array"), ``image_size`` (128), ``max_episode_steps`` (750), ``eye``
    (:class:`~vitreo.eye.EyeParams`), ``randomize_start`` (True), ``reward_weights``
    (:class:`ToolChangeRewardWeights` or a dict of the weights to change).
    """

    STATE_LABELS = STATE_LABELS
    FINE_INPUTS = FINE_INPUTS
    RESET_OPTIONS = ("start_instrument", "request")  # a retinal target is refused by name (_reset_episode)
    SWITCH_ACTIONS = ("clamp_cmd",)  # thresholded at +-CLAMP_THRESHOLD
    GRID_TARGETS = False  # no retinal target: the goal is the start tip position after the change
    ACTION_NAMES = ACTION_NAMES
    MAX_EPISODE_STEPS = MAX_EPISODE_STEPS
    REWARD_WEIGHTS = ToolChangeRewardWeights()
    robot = "iorbis"
    tip_speed_max = TIP_SPEED_MAX_MM_S * 1e-3  # m/s at full scale of the tip mode

    def __init__(self, eye: eyemod.EyeParams | None = None, **kwargs) -> None:
        self._init_common(**kwargs)
        icfg = im.IorbisConfig(offscreen_size=self.offscreen_size, **({"eye": eye} if eye is not None else {}))
        self.config = tcm.ToolChangeConfig(iorbis=icfg)
        self.eye = icfg.eye
        self._init_model(tcm.build_model(self.config))

        m = self.model
        self._jq = [m.joint(n).qposadr[0] for n in kin.JOINT_NAMES]
        self._jv = [m.joint(n).dofadr[0] for n in kin.JOINT_NAMES]
        self._sq = [m.joint(n).qposadr[0] for n in kin.STAGE_NAMES]
        self._sv = [m.joint(n).dofadr[0] for n in kin.STAGE_NAMES]
        self._ja = [m.actuator(n).id for n in kin.JOINT_NAMES]
        self._sa = [m.actuator(n).id for n in kin.STAGE_NAMES]
        self._pin = m.equality("trocar0_pin").id
        self._ee_tip_site = m.site("tool_tip").id
        self._tool_body = m.body("tool").id
        self._probe = common.TrocarProbe(m, self.eye, 0, self._tool_body, self._ee_tip_site, self._eye_body)
        self._trocar_site = self._probe.trocar_site
        self._axial_qpos = self._probe.axial_qpos
        self._axial_dof = m.joint("trocar0_axial").dofadr[0]
        lq, lv = self._probe.lat_qpos, self._probe.lat_dof
        self._lat_qpos, self._lat_dof = slice(lq, lq + 2), slice(lv, lv + 2)
        self._ee_seat = m.site("ee_seat").id
        self._holder_seat = [m.site(f"holder{h}_seat").id for h in range(N)]
        self._inst_body = [m.body(f"instrument{k}").id for k in range(N)]
        self._inst_tip = [m.site(f"instrument{k}_tip").id for k in range(N)]
        self._inst_coupler = [m.site(f"instrument{k}_coupler").id for k in range(N)]
        self._inst_qpos = [m.joint(f"instrument{k}_free").qposadr[0] for k in range(N)]
        self._inst_dof = [m.joint(f"instrument{k}_free").dofadr[0] for k in range(N)]
        # clamp equality ids: _clamp[holder][k], holder EE (-1) or 0..N-1
        self._clamp = {EE: [m.equality(f"clamp_ee_i{k}").id for k in range(N)]}
        for h in range(N):
            self._clamp[h] = [m.equality(f"clamp_h{h}_i{k}").id for k in range(N)]
        self._all_clamps = [e for ids in self._clamp.values() for e in ids]
        self.eye_center = np.asarray(icfg.eye_pos_m, dtype=float)
        self.rcm_world = self.eye_center + self.eye.trocar_positions()[0]
        self.stage_home = np.asarray(icfg.stage_home_m, dtype=float)
        self.shelf_stage_positions = np.asarray(tcm.SHELF_STAGE_POSITIONS_M, dtype=float)
        self.dock_approach = np.asarray(tcm.DOCK_APPROACH_M, dtype=float)
        self.dock_joints = np.asarray(tcm.DOCK_JOINTS, dtype=float)
        self.vmax = np.array([kin.MAX_SPEED[n] for n in kin.JOINT_NAMES])
        self.stage_vmax = np.array([kin.STAGE_MAX_SPEED[n] for n in kin.STAGE_NAMES])
        self._gravity = np.asarray(m.opt.gravity, dtype=float)

        self.start_instrument = 0
        self.requested_instrument = 1
        self.task_string = task_string(1)
        self.holder_of = [EE, 1, 2]  # where each instrument is: EE or a shelf holder
        self.inserted = True
        self._stage_at_insertion = self.stage_home.copy()
        self._rcm_vec_eye = np.zeros(3)
        self._pending_fault: str | None = None

    # ------------------------------------------------------------------ VitreoEnv hooks
    def _reset_episode(self, options: dict) -> None:
        if "target" in options or "target_angles" in options:
            raise ValueError("ToolChange-iORBIS-v0 has no retinal target to choose: its goal is the start tip "
                             "position (use options 'start_instrument' and 'request'; --targets random)")
        rng = self.np_random
        start = options.get("start_instrument")
        start = int(rng.integers(N)) if start is None else int(start)
        req = options.get("request")
        if req is None:
            others = [k for k in range(N) if k != start]
            req = others[int(rng.integers(len(others)))]
        req = int(req)
        if not (0 <= start < N and 0 <= req < N) or start == req:
            raise ValueError(f"start_instrument and request must be different instruments in 0..{N - 1}, "
                             f"got {start} and {req}")
        self.start_instrument, self.requested_instrument = start, req
        self.task_string = task_string(req)

        m, d = self.model, self.data
        q = np.array([d.qpos[i] for i in self._jq])
        if self.randomize_start:
            q[0] += rng.uniform(-START_ANGLE_NOISE_RAD, START_ANGLE_NOISE_RAD)
            q[1] += rng.uniform(-START_ANGLE_NOISE_RAD, START_ANGLE_NOISE_RAD)
            q[2] += rng.uniform(-START_DEPTH_NOISE_M, START_DEPTH_NOISE_M)
        for i, a, v in zip(self._jq, self._ja, q):
            d.qpos[i] = v
            d.act[a] = v
        tip = kin.tip_position(q)
        d.qpos[self._axial_qpos] = float(np.linalg.norm(tip))
        mujoco.mj_kinematics(m, d)
        # seat the instruments: the start one on the end effector, the others in their own holders
        self.holder_of = [EE if k == start else k for k in range(N)]
        d.eq_active[self._all_clamps] = 0
        for k, h in enumerate(self.holder_of):
            seat = self._ee_seat if h == EE else self._holder_seat[h]
            qa = self._inst_qpos[k]
            d.qpos[qa:qa + 7] = tcm.instrument_pose_from_seat(d.site_xpos[seat], d.site_xmat[seat])
            d.eq_active[self._clamp[h][k]] = 1
        d.eq_active[self._pin] = 1
        self.inserted = True
        self._stage_at_insertion = np.array([d.qpos[i] for i in self._sq])
        mujoco.mj_forward(m, d)
        self._apply_payload()
        mujoco.mj_forward(m, d)
        tip_w = d.site_xpos[self._inst_tip[start]]
        self.goal_eye = tip_w - self.eye_center  # the eye is at rest: eye frame = world axes
        self.target_eye = self.goal_eye.copy()
        m.site_pos[self._target_site] = self.goal_eye / np.linalg.norm(self.goal_eye) * self.eye.retina_radius_m
        self._pending_fault = None

    def _apply_action(self, a: np.ndarray) -> None:
        d = self.data
        d.ctrl[self._sa] = a[0:3] * self.stage_vmax
        d.ctrl[self._ja] = self._joint_velocity(a)
        self._apply_clamp_command(float(a[7]))
        self._apply_payload()

    def _simulate(self) -> None:
        """Substep by substep: the trocar pin switches as the tip leaves or enters the incision."""
        m, d = self.model, self.data
        self._pending_fault = None
        for _ in range(self.n_substeps):
            mujoco.mj_step(m, d)
            self._update_trocar()
            if self._pending_fault is not None:
                break

    def _task_success(self) -> bool:
        mt = self._metrics
        return (self.inserted and self.holder_of[self.requested_instrument] == EE
                and mt["tip_error_mm"] <= SUCCESS_TIP_ERROR_MM and mt["tip_speed_mm_s"] <= SUCCESS_SPEED_MM_S)

    # ------------------------------------------------------------------ the changer
    def ee_instrument(self) -> int:
        """The instrument on the end effector, or -1."""
        for k, h in enumerate(self.holder_of):
            if h == EE:
                return k
        return -1

    def _seat_error(self, seat: int, k: int) -> tuple[float, float]:
        """Distance [m] and angle [rad] between a seat site and instrument k's coupler site."""
        d = self.data
        dp = d.site_xpos[seat] - d.site_xpos[self._inst_coupler[k]]
        r1, r2 = d.site_xmat[seat], d.site_xmat[self._inst_coupler[k]]
        cos = (float(np.dot(r1, r2)) - 1.0) / 2.0  # trace(R1^T R2) = sum of element products
        return float(np.linalg.norm(dp)), math.acos(max(-1.0, min(1.0, cos)))

    def _engaged(self, seat: int, k: int, radius: float = CAPTURE_RADIUS_M, angle: float = CAPTURE_ANGLE_RAD) -> bool:
        dist, ang = self._seat_error(seat, k)
        return dist <= radius and ang <= angle

    def _apply_clamp_command(self, c: float) -> None:
        """Hand an instrument between the end-effector holder and an engaged shelf holder."""
        d = self.data
        held = self.ee_instrument()
        if c > CLAMP_THRESHOLD and held < 0:
            for k, h in enumerate(self.holder_of):
                if h != EE and self._engaged(self._ee_seat, k):
                    d.eq_active[self._clamp[h][k]] = 0
                    d.eq_active[self._clamp[EE][k]] = 1
                    self.holder_of[k] = EE
                    return
        elif c < -CLAMP_THRESHOLD and held >= 0:
            occupied = set(self.holder_of)
            for h in range(N):
                if h not in occupied and self._engaged(self._holder_seat[h], held):
                    d.eq_active[self._clamp[EE][held]] = 0
                    d.eq_active[self._clamp[h][held]] = 1
                    self.holder_of[held] = h
                    return

    def _apply_payload(self) -> None:
        """The servos carry the instrument on the end effector: its weight, applied to the ``tool`` body."""
        d = self.data
        d.xfrc_applied[self._tool_body] = 0.0
        k = self.ee_instrument()
        if k < 0:
            return
        f = -self._gravity * self.model.body_mass[self._inst_body[k]]
        arm = d.xipos[self._inst_body[k]] - d.xipos[self._tool_body]
        d.xfrc_applied[self._tool_body, :3] = f
        d.xfrc_applied[self._tool_body, 3:] = np.cross(arm, f)

    def _update_trocar(self) -> None:
        """Switch the trocar pin as the tip leaves or enters the incision (called every physics step)."""
        d = self.data
        if self.inserted:
            if d.qpos[self._axial_qpos] <= 0.0:  # the follower reached the tip: the tip is out
                d.eq_active[self._pin] = 0
                self.inserted = False
            return
        k = self.ee_instrument()
        if k < 0:
            return
        tip = d.site_xpos[self._inst_tip[k]]
        if float(np.linalg.norm(tip - d.xpos[self._eye_body])) > self.eye.radius_m:
            return
        tro = d.site_xpos[self._trocar_site]
        n = d.site_xmat[self._trocar_site][2::3]
        w = tip - tro
        lateral = w - float(np.dot(w, n)) * n
        if float(np.linalg.norm(lateral)) > TROCAR_ENTRY_RADIUS_M:
            self._pending_fault = FAULT_PUNCTURE
            return
        # the tip is in the incision: the shaft now runs through it; pin the follower where it is
        rot = d.xmat[self._tool_body].reshape(3, 3)
        v = tro - d.xpos[self._tool_body]
        d.qpos[self._axial_qpos] = -float(v @ rot[:, 2])
        d.qpos[self._lat_qpos] = [float(v @ rot[:, 0]), float(v @ rot[:, 1])]
        d.qvel[self._axial_dof] = 0.0
        d.qvel[self._lat_dof] = 0.0
        d.eq_active[self._pin] = 1
        self.inserted = True
        self._stage_at_insertion = np.array([d.qpos[i] for i in self._sq])

    # ------------------------------------------------------------------ internals
    def _joint_velocity(self, a: np.ndarray) -> np.ndarray:
        if self.action_mode == "joint":
            return a[3:7] * self.vmax
        v_world = self._eye_rot @ (a[3:6] * self.tip_speed_max)
        qd3 = ctl.tip_joint_rates(np.array([self.data.qpos[i] for i in self._jq]), v_world)
        return scale_to_limits(np.array([qd3[0], qd3[1], qd3[2], a[6] * self.vmax[3]]), self.vmax)

    def _update_metrics(self) -> None:
        d = self.data
        rot = self._read_eye()
        k = self.ee_instrument()
        tip_site = self._inst_tip[k] if k >= 0 else self._ee_tip_site
        # the held instrument's own tip and shaft (it hangs in the clamp weld, not rigidly on the tool)
        te, re, rcm_mm = self._probe.tip_and_rcm(d, rot, tip_site, self._inst_body[k] if k >= 0 else self._tool_body)
        self._tip_eye, self._rcm_vec_eye = np.array(te), np.array(re)
        if self.inserted:
            force, depth = self._probe.force_mN(d), self._probe.depth_mm(d)
            stage = np.array([d.qpos[i] for i in self._sq])
            offset = float(np.linalg.norm(stage - self._stage_at_insertion)) * 1e3
        else:
            force, offset = 0.0, 0.0
            tro = d.site_xpos[self._trocar_site]
            depth = -max(float(np.linalg.norm(tro - d.site_xpos[tip_site])) * 1e3, 1e-9)
        self._metrics = {
            "tip_error_mm": float(np.linalg.norm(self.goal_eye - self._tip_eye)) * 1e3,
            "rcm_error_mm": rcm_mm,
            "scleral_force_mN": force,
            "tip_speed_mm_s": common.site_speed_mm_s(self.model, d, tip_site, self._tip_vel),
            "eye_rotation_deg": math.degrees(float(np.linalg.norm(self._eye_rotvec))),
            "tip_radius_mm": float(np.linalg.norm(self._tip_eye)) * 1e3,
            "trocar_depth_mm": depth,
            "stage_offset_mm": offset,
        }

    def _holding_fault(self) -> str | None:
        """Every instrument held by exactly one holder and sitting in its seat."""
        act = self.data.eq_active
        for k in range(N):
            holders = [h for h, ids in self._clamp.items() if act[ids[k]]]
            if len(holders) != 1 or holders[0] != self.holder_of[k]:
                return FAULT_DROPPED
            seat = self._ee_seat if holders[0] == EE else self._holder_seat[holders[0]]
            if not self._engaged(seat, k, HOLD_TOLERANCE_M, HOLD_ANGLE_RAD):
                return FAULT_DROPPED
        return None

    def _safety_fault(self) -> str | None:
        mt = self._metrics
        f = self._pending_fault or self._holding_fault()
        if f is not None:
            return f
        if self.inserted:
            if mt["stage_offset_mm"] > STAGE_MOVE_TOLERANCE_M * 1e3:
                return FAULT_STAGE_MOVED
            if mt["tip_radius_mm"] >= self.eye.retina_radius_m * 1e3 and \
                    mt["trocar_depth_mm"] > common.INCISION_CHANNEL_MM:
                return common.FAULT_RETINA_CONTACT
            if mt["rcm_error_mm"] > common.RCM_ERROR_LIMIT_MM:
                return common.FAULT_RCM_ERROR
        if mt["scleral_force_mN"] > common.SCLERAL_FORCE_LIMIT_MN:
            return common.FAULT_SCLERAL_FORCE
        return None

    def _potential(self) -> float:
        if not math.isfinite(self._metrics.get("tip_error_mm", float("nan"))):
            return self._prev_progress
        w = self.reward_weights
        returned = self.holder_of[self.start_instrument] != EE
        holds = self.holder_of[self.requested_instrument] == EE
        near = math.exp(-self._metrics["tip_error_mm"] / w.goal_scale_mm) if holds else 0.0
        return w.stage * (float(returned) + float(holds) + near)

    def _progress_value(self) -> float:
        """Progress here is the potential (it grows); the base keeps its last value in ``_prev_progress``."""
        return self._potential()

    def _reward_terms(self, a: np.ndarray, success: bool, fault: str | None) -> dict[str, float]:
        w, mt = self.reward_weights, self._metrics
        phi = self._potential()
        if not math.isfinite(mt["tip_error_mm"]):
            terms = {"reward_progress": 0.0, "reward_rcm": 0.0, "reward_force": 0.0}
        else:
            terms = {"reward_progress": phi - self._prev_progress,
                     "reward_rcm": -w.rcm * mt["rcm_error_mm"] if self.inserted else 0.0,
                     "reward_force": -w.force * mt["scleral_force_mN"]}
        self._prev_progress = phi
        terms["reward_time"] = -w.time
        terms["reward_action"] = -w.action * float(np.dot(a, a))
        terms["reward_success"] = w.success if success else 0.0
        terms["reward_fault"] = -w.fault if fault is not None else 0.0
        return terms

    def _info_extra(self, info: dict) -> None:
        info["inserted"] = bool(self.inserted)
        info["ee_instrument"] = self.ee_instrument()
        info["requested_instrument"] = self.requested_instrument

    def _state_vector(self) -> np.ndarray:
        d = self.data
        s = np.zeros(len(STATE_LABELS))
        s[0:4] = [d.qpos[i] for i in self._jq]
        s[4:8] = [d.qvel[i] for i in self._jv]
        s[2] *= 1e3
        s[6] *= 1e3
        s[8:11] = [d.qpos[i] * 1e3 for i in self._sq]
        s[11:14] = [d.qvel[i] * 1e3 for i in self._sv]
        k = self.ee_instrument()
        if k >= 0:
            s[14 + k] = 1.0
        s[17 + self.requested_instrument] = 1.0
        for h in self.holder_of:
            if h != EE:
                s[20 + h] = 1.0
        s[23] = float(self.inserted)
        s[24:39] = self._protocol_entries(self._tip_eye.tolist(), self._rcm_vec_eye.tolist())
        return s.astype(np.float32)
