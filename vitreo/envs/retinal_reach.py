"""The retinal reach task, ``vitreo/RetinalReach-<robot>-v0``, on each of the three robots.

The task (:class:`RetinalReachTask`): a target is drawn on the retina, in a ±20° patch that the microscope
sees through the pupil; the tool tip must reach the stand-off point 0.5 mm above it (along the retina's
normal) and come to rest there, with the tool kept in its incision. The robots differ in how the RCM is
held — mechanically by the iORBIS's parallelogram, in software on the TUM micromanipulator, by the
coordinated Stewart platforms of the two-arm robot — and in their action modes; each env class below
documents its robot's observation and action tables.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from vitreo import eye as eyemod
from vitreo.envs import base
from vitreo.envs import two_arm as ta
from vitreo.robots.iorbis import calibration as calib
from vitreo.robots.iorbis import control as iorbis_control
from vitreo.robots.iorbis import kinematics as ikin
from vitreo.robots.iorbis import model as im
from vitreo.robots.limits import scale_to_limits
from vitreo.robots.tum import control as tum_control
from vitreo.robots.tum import kinematics as tkin
from vitreo.robots.tum import model as tm
from vitreo.robots.two_arm import control as two_arm_control
from vitreo.robots.two_arm import kinematics as two_arm_kin

STANDOFF_MM = 0.5  # the tip stops 0.5 mm above the retinal target (issue #2)
SUCCESS_TIP_ERROR_MM = 0.05
# "Slows down": the tip counts as arrived when it is within SUCCESS_TIP_ERROR_MM and moving slower than
# this. 0.2 mm/s is essentially at rest for a tool whose insertion joint runs at up to 8.62 mm/s.
SUCCESS_SPEED_MM_S = 0.2
TARGET_PATCH_DEG = 20.0  # targets are drawn in a ±20° patch (issue #2; Wei et al. section II-C 4)
# Start-state randomization about the home keyframe (chosen): the tool turned about the trocar by up to ±3°
# in each of two angles, the insertion ±1 mm.
START_ANGLE_NOISE_RAD = math.radians(3.0)
START_DEPTH_NOISE_M = 1e-3


# Where the reach tasks draw their targets (the ``target_region`` argument): "patch" (the default) — the
# ±TARGET_PATCH_DEG cap around the task's patch centre, its visible points only; "visible" — every retinal
# point the microscope sees through the pupil (the region ``vitreo.eye.visible_target_grid`` covers, out to
# about 30° from the posterior pole on the Ø 24.2 mm eye), drawn uniformly by area.
TARGET_REGIONS = ("patch", "visible")
DEFAULT_TARGET_REGION = "patch"


def check_target_region(region: str) -> str:
    if region not in TARGET_REGIONS:
        raise ValueError(f"target_region must be one of {', '.join(map(repr, TARGET_REGIONS))}, got {region!r}")
    return region


def region_spec(region: str, patch_center: tuple[float, float] = (0.0, 0.0)) -> dict:
    """The description of a target region that datasets record (``meta/vitreo.json``) and evaluation reads:
    ``{"name": "patch", "half_angle_deg", "center_angles_rad"}`` or ``{"name": "visible"}``."""
    if check_target_region(region) == "patch":
        return {"name": "patch", "half_angle_deg": TARGET_PATCH_DEG,
                "center_angles_rad": [float(patch_center[0]), float(patch_center[1])]}
    return {"name": "visible"}


def visible_cap_half_angle(eye: eyemod.EyeParams) -> float:
    """Half angle [rad] of the cap around the posterior pole that holds every visible retinal point: a
    line of sight parallel to the axis passes the pupil only where ``r sin(theta) <= cornea radius``."""
    return math.asin(min(1.0, eye.cornea_radius_m / eye.retina_radius_m)) + 1e-6


def in_region(eye: eyemod.EyeParams, spec: dict, points) -> np.ndarray:
    """Which retinal points (eye frame, (..., 3), any unit) lie in the target region ``spec`` (see
    :func:`region_spec`); a small tolerance keeps a grid ring that falls on the patch edge inside."""
    p = np.asarray(points, dtype=float)
    name = spec.get("name")
    if name == "visible":
        return eyemod.is_visible(eye, p / np.linalg.norm(p, axis=-1, keepdims=True) * eye.retina_radius_m)
    if name != "patch":
        raise ValueError(f"unknown target region {spec!r} (expected one of {', '.join(TARGET_REGIONS)})")
    axis = eyemod.retina_point(eye, *spec.get("center_angles_rad", (0.0, 0.0)), radius_m=1.0)
    cos = (p @ axis) / np.linalg.norm(p, axis=-1)
    return cos >= math.cos(math.radians(float(spec["half_angle_deg"])) + 1e-9)


# How the microscope images show the retinal target: "dot" (default: a green sphere of 0.25 mm radius) or
# "crosshair" (the dot and two lines through it, vitreo.eye.CROSSHAIR_*: what the instrument tip cannot hide).
TARGET_MARKERS = ("dot", "crosshair")


class RetinalReachTask:
    """The reach task's part of a reach env (a mixin before the robot's env class): the target region,
    the target, the goal and the success rule. The reward is the base's (progress in mm of tip error).

    ``target_region`` (an argument of every reach env, handled here before the base's common arguments):
    ``"patch"`` (default) or ``"visible"`` (see :data:`TARGET_REGIONS`); ``target_marker``: ``"dot"``
    (default) or ``"crosshair"`` (see :data:`TARGET_MARKERS`)."""

    TARGET_PATCH_CENTER = (0.0, 0.0)  # retinal angles of the patch centre: the posterior pole
    # Where `vitreo train dagger` draws its rollouts by default: the region over which the analytic expert
    # reaches (nearly) every target. Measured on the 338 points of the visible grid: the iORBIS expert reaches
    # all, the TUM expert 322 (it misses 16 at the edge of the actuators' travel).
    EXPERT_TARGET_REGION = "visible"

    def _init_common(self, target_region: str = DEFAULT_TARGET_REGION, target_marker: str = "dot",
                     **common) -> None:
        self.target_region = check_target_region(target_region)
        if target_marker not in TARGET_MARKERS:
            raise ValueError(f"target_marker must be one of {', '.join(map(repr, TARGET_MARKERS))}, got {target_marker!r}")
        self.target_marker = target_marker
        self._marker_sitegroups = (eyemod.CROSSHAIR_GROUP,) if target_marker == "crosshair" else ()
        super()._init_common(**common)

    def target_region_spec(self) -> dict:
        """This env's target region as datasets record it (see :func:`region_spec`)."""
        return region_spec(self.target_region, self.TARGET_PATCH_CENTER)

    def _choose_goal(self, options: dict) -> None:
        if self.target_region == "patch":
            half, center = math.radians(TARGET_PATCH_DEG), self.TARGET_PATCH_CENTER
        else:  # the cap around the pole that holds every visible point, of which only those are kept
            half, center = visible_cap_half_angle(self.eye), (0.0, 0.0)
        self.target_eye = base.choose_target(self.eye, self.np_random, options, half, center)
        self.goal_eye = eyemod.standoff_point(self.eye, self.target_eye, STANDOFF_MM * 1e-3)
        self.model.site_pos[self._target_site] = self.target_eye
        if self.target_marker == "crosshair":
            for name, (pos, quat) in zip(("target_arm_x", "target_arm_y"), eyemod.crosshair_poses(self.eye, self.target_eye)):
                sid = self.model.site(name).id
                # compiled with the eye's orientation, MuJoCo would copy the body's frame and ignore site_quat
                self.model.site_sameframe[sid] = 0
                self.model.site_pos[sid], self.model.site_quat[sid] = pos, quat

    def _task_success(self) -> bool:
        mt = self._metrics
        return mt["tip_error_mm"] <= SUCCESS_TIP_ERROR_MM and mt["tip_speed_mm_s"] <= SUCCESS_SPEED_MM_S


# ==================================================================================================== iORBIS

IORBIS_TIP_SPEED_MAX_MM_S = 5.0  # full-scale tip speed of the Cartesian action mode (chosen, below d3's 8.62 mm/s)

IORBIS_STATE_LABELS = (
    "theta1_rad", "theta2_rad", "d3_mm", "theta4_rad",
    "theta1_vel_rad_s", "theta2_vel_rad_s", "d3_vel_mm_s", "theta4_vel_rad_s",
    "tip_x_mm", "tip_y_mm", "tip_z_mm",
    "goal_x_mm", "goal_y_mm", "goal_z_mm",
    "tip_to_goal_x_mm", "tip_to_goal_y_mm", "tip_to_goal_z_mm",
    "rcm_err_x_mm", "rcm_err_y_mm", "rcm_err_z_mm",
    "eye_rotvec_x_rad", "eye_rotvec_y_rad", "eye_rotvec_z_rad",
)


IORBIS_ACTION_NAMES = {
    "joint": tuple(f"{j}_vel_norm" for j in ("theta1", "theta2", "d3", "theta4")),
    "tip": ("tip_vx_norm", "tip_vy_norm", "tip_vz_norm"),
    "joint_stage": tuple(f"{j}_vel_norm" for j in ("theta1", "theta2", "d3", "theta4", *ikin.STAGE_NAMES)),
}


# named slices of the state (the last 12 are the protocol's)
IORBIS_S_JOINTS, IORBIS_S_JOINT_VEL, IORBIS_S_TIP = slice(0, 4), slice(4, 8), slice(8, 11)
IORBIS_S_GOAL, IORBIS_S_TIP_TO_GOAL = slice(11, 14), slice(14, 17)
IORBIS_S_RCM, IORBIS_S_EYE_ROT = slice(17, 20), slice(20, 23)


# The last 12 entries of every reach task's obs_set="sensors" state (see vitreo.envs.base, "Observation sets"):
# in the microscope (world) axes with the origin at the incision as registered at set-up.
SENSOR_TASK_LABELS = (
    "goal_w_x_mm", "goal_w_y_mm", "goal_w_z_mm",
    "tip_to_goal_w_x_mm", "tip_to_goal_w_y_mm", "tip_to_goal_w_z_mm",
    "force_w_x_mN", "force_w_y_mN", "force_w_z_mN",
    "model_axis_w_x", "model_axis_w_y", "model_axis_w_z",
)
MODEL_TIP_LABELS = ("model_tip_w_x_mm", "model_tip_w_y_mm", "model_tip_w_z_mm")
# Fine inputs of obs_set="sensors" on both reach tasks (VitreoEnv.SENSOR_FINE_INPUTS; `vitreo train ppo|sac
# --fine-inputs task`): goal - the model's tip, scale 0.02 mm, as TUM_FINE_INPUTS's goal - tip and for its reason.
# Measured (README, issue #15): PPO on the iORBIS sensors set missed its episodes by stalling 0.052-0.090 mm from
# the goal (75 of 200 on the default suite's training seed 2), where VecNormalize leaves 0.05 mm of goal - tip
# 0.013-0.125 of a unit (the entries spread 0.4-3.9 mm over a run); as fine inputs it is 0.47-0.65. With them:
# 600 of 600 over the suite's three training seeds.
SENSOR_FINE_INPUTS = tuple((f"tip_to_goal_w_{ax}_mm", 0.0, 0.02) for ax in "xyz")

IORBIS_SENSOR_LABELS = (*IORBIS_STATE_LABELS[:8], "stage_dx_mm", "stage_dy_mm", "stage_dz_mm",
                        *MODEL_TIP_LABELS, *SENSOR_TASK_LABELS)
# named slices of the sensors state (iORBIS)
IORBIS_SS_JOINTS, IORBIS_SS_STAGE, IORBIS_SS_TIP = slice(0, 4), slice(8, 11), slice(11, 14)
SS_GOAL, SS_TIP_TO_GOAL, SS_FORCE, SS_AXIS = slice(-12, -9), slice(-9, -6), slice(-6, -3), slice(-3, None)


def sensor_task_entries(env, tip_rel_m, axis_w) -> list[float]:
    """The last 12 sensor entries of a reach task: goal and goal − ``tip_rel_m`` [mm] (world axes, origin
    ``env.rcm_world``, the incision as registered), the force instrument's reading rotated into world
    axes with the tool's orientation [mN], ``axis_w`` (the model's tool axis). The goal is where the
    microscope sees it: the stand-off point of the target on the eye as it stands now."""
    d = env.data
    r = d.xmat[env._eye_body].tolist()
    gx, gy, gz = env.goal_eye.tolist()
    ex, ey, ez = d.xpos[env._eye_body].tolist()
    ox, oy, oz = env.rcm_world.tolist()
    g = (r[0] * gx + r[1] * gy + r[2] * gz + ex - ox, r[3] * gx + r[4] * gy + r[5] * gz + ey - oy,
         r[6] * gx + r[7] * gy + r[8] * gz + ez - oz)
    fx, fy = env._force_sensor.read(*env._probe.force_vector_tool(d))
    t = d.xmat[env._tool_body].tolist()  # the tool's x / y axes: the instrument's sensing axes
    f = (t[0] * fx + t[1] * fy, t[3] * fx + t[4] * fy, t[6] * fx + t[7] * fy)
    gm = [x * 1e3 for x in g]
    tm_ = [x * 1e3 for x in tip_rel_m]
    return [*gm, gm[0] - tm_[0], gm[1] - tm_[1], gm[2] - tm_[2], *f, *axis_w]


ASSEMBLY_ERROR_ENV_ID = "vitreo/RetinalReach-iORBIS-v0"  # the one task with an assembly-error model


def check_assembly_error_env(env_id: str) -> None:
    """``--assembly-errors`` on another task than the iORBIS reach: a ``ValueError`` naming it."""
    if env_id != ASSEMBLY_ERROR_ENV_ID:
        raise ValueError(f"--assembly-errors: {env_id} has no assembly-error model (the iORBIS reach has)")


def check_assembly_error_range(r) -> tuple[float, float] | None:
    """``(phi_max_deg, offset_max_mm)`` of the iORBIS's per-episode assembly errors (None: none drawn), checked."""
    if r is None:
        return None
    try:
        phi, off = (float(x) for x in r)
    except (TypeError, ValueError):
        raise ValueError(f"assembly_error_range must be (phi_max_deg, offset_max_mm), got {r!r}") from None
    if not (math.isfinite(phi) and math.isfinite(off) and phi >= 0 and off >= 0):
        raise ValueError(f"assembly_error_range must be two finite, non-negative bounds, got {r!r}")
    if phi > calib.PHI_MAX_DEG or off > calib.OFFSET_MAX_MM:
        raise ValueError(f"assembly_error_range {r!r} is beyond the range of Table 2 of Chen et al. 2021 "
                         f"(phi <= {calib.PHI_MAX_DEG} deg, offsets <= {calib.OFFSET_MAX_MM} mm)")
    return None if phi == 0 and off == 0 else (phi, off)


class RetinalReachIORBISEnv(RetinalReachTask, base.VitreoEnv):
    """Reach a retinal target with the iORBIS manipulator while the tool pivots in the scleral trocar.

    **Task.** The iORBIS (Chen et al. 2021) holds a 23G instrument inserted through a trocar on the
    sclera, 3.5 mm behind the limbus. A target is drawn on the retina, in the ±20° patch around the
    posterior pole that the microscope sees through the pupil. The tip must reach the stand-off point
    0.5 mm above the target (along the retina's normal) and come to rest there. The robot's parallelogram
    keeps the remote centre of motion mechanically at the trocar; the eye is free to rotate in its orbit,
    so a tool that leaves the incision line pushes the sclera (scleral force) and rotates the eye.

    **Action space** (``action_mode``), ``Box(-1, 1)``; values outside are clipped, NaN/inf or a wrong
    shape raise ``ValueError``:

    ============  ===  ==========================================================================
    mode          dim  meaning (×full scale)
    ============  ===  ==========================================================================
    ``joint``     4    joint velocities θ1, θ2, d3, θ4 × Table 4's maximum speeds
                       (48 °/s, 100 °/s, 8.62 mm/s, 45 °/s) — the default
    ``tip``       3    tool-tip velocity in the eye frame × 5 mm/s, resolved to joint velocities
                       by the inverse of the Jacobian of eq. (9) (the RCM holds mechanically)
    ``joint_stage`` 7   the 4 joint velocities, then the 3-axis stage's velocities × Table 4's speeds
                       (84.03, 84.03, 9.62 mm/s): the stage carries the mechanism, so moving it
                       moves the RCM — a controller that knows the assembly errors can keep the
                       real tool line through the trocar (``IORBISReachExpert(model_errors=...)``)
    ============  ===  ==========================================================================

    **Observation** (``obs_mode="state"``): ``float32`` vector of 23 (see ``STATE_LABELS``):

    =======  ====================================================  =========
    index    quantity                                              unit
    =======  ====================================================  =========
    0-3      joint positions θ1, θ2, d3, θ4                        rad, mm
    4-7      joint velocities                                      rad/s, mm/s
    8-10     tool tip, eye frame                                   mm
    11-13    goal (stand-off point), eye frame                     mm
    14-16    goal − tip, eye frame                                 mm
    17-19    RCM error vector (tool axis → trocar), eye frame      mm
    20-22    eye orientation in the orbit, rotation vector         rad
    =======  ====================================================  =========

    **Observation** (``obs_set="sensors"``): only what the real robot measures, ``float32`` vector of 26
    (``SENSOR_LABELS``); world (microscope) axes, origin at the RCM as set up (the nominal RCM on the
    trocar):

    =======  ====================================================  =========
    index    quantity                                              unit
    =======  ====================================================  =========
    0-7      joint positions and velocities (encoders), as above   rad, mm, /s
    8-10     stage displacement from its set-up position (0 while  mm
             the stage is locked, outside ``joint_stage`` mode)
    11-13    tool tip by the robot's kinematic model (eqs. 2-4 with mm
             ``model_errors``; nominal by default) plus the stage
    14-16    goal as the microscope sees it                        mm
    17-19    goal − model tip                                      mm
    20-22    scleral force from the force-sensing instrument (its  mN
             x / y reading, bias ±0.5 mN, noise 0.25 mN:
             ``base.ForceSensor``), in world axes
    23-25    tool axis by the model (eq. 1), towards the tip       unit
    =======  ====================================================  =========

    With assembly errors the model's tip is not the true tip: the belief is wrong, and nothing but the
    scleral force tells how far the tool line is from the incision.

    With ``obs_mode="pixels"`` the observation is a dict ``{"state": <the vector>, "pixels": uint8
    (H, W, 3)}`` holding the microscope image (``image_size`` square, 128 by default, rendered
    off-screen on the CPU); ``zoom_view=True`` adds ``"pixels_zoom"``, the microscope at a higher
    magnification kept over the tool tip (4 mm across, :class:`~vitreo.envs.base.ZoomRenderer`).

    Eye frame: origin at the eye centre, ``+z`` towards the cornea / microscope (see ``vitreo.eye``).

    **Reward**: the sum of the terms in ``info``: ``reward_progress`` = +1 per mm of goal distance removed
    in the step (potential-based: it sums to the distance covered), ``reward_tip`` = −0.01/mm of remaining
    distance, ``reward_rcm`` = −1/mm of RCM error, ``reward_force`` = −0.005/mN of scleral force,
    ``reward_action`` = −0.01·|a|², ``reward_success`` = +10 on success, ``reward_fault`` = −20 on a fault.

    **Starting state**: the home keyframe (RCM at the trocar, tool aimed at the posterior pole, tip 6 mm
    inside) with θ1, θ2 perturbed by up to ±3° and the insertion by ±1 mm; a target drawn uniformly by
    area in the patch (``options={"target_angles": (theta, phi)}`` or ``{"target": xyz_eye_m}`` fixes it).
    In ``joint_stage`` mode ``options={"stage_offset_m": (x, y, z)}`` starts the stage displaced from home
    (the setup that aligns a controller's modelled RCM with the trocar; stage frame = world axes).

    **Episode end**: *terminated* on success (tip within 0.05 mm of the goal and slower than 0.2 mm/s;
    ``info["is_success"]``) or on a fault (``info["fault"]``): ``retina_contact`` (tip at or beyond the
    retina), ``rcm_error`` (> 1 mm), ``scleral_force`` (> 200 mN), ``instability`` (MuJoCo reported bad
    accelerations/velocities/positions), ``non_finite_state``, ``tool_left_eye`` (tip pulled out through
    the trocar). *Truncated* after ``max_episode_steps`` (400 = 8 s at 50 Hz).

    **Info** (every step): every reward term, ``is_success``, ``tip_error_mm``, ``rcm_error_mm``,
    ``scleral_force_mN``, ``tip_speed_mm_s``, ``eye_rotation_deg``, ``tip_radius_mm`` (tip from the eye
    centre), ``trocar_depth_mm`` (tip depth below the trocar along the shaft); ``fault`` when a limit
    ended it.

    **Arguments**: ``obs_mode`` ("state" | "pixels"), ``action_mode`` ("joint" | "tip" | "joint_stage"), ``render_mode``
    (None | "rgb_array"), ``image_size`` (128), ``zoom_view`` (False), ``max_episode_steps`` (400), ``assembly_errors``
    (:class:`~vitreo.robots.iorbis.kinematics.AssemblyErrors`, none by default), ``eye``
    (:class:`~vitreo.eye.EyeParams`), ``randomize_start`` (True), ``reward_weights``
    (:class:`~vitreo.envs.base.RewardWeights` or a dict of the weights to change), ``obs_set``
    ("privileged" | "sensors"), ``model_errors`` (the robot's kinematic model of ``obs_set="sensors"``:
    None, the nominal mechanism, or estimated / true :class:`~vitreo.robots.iorbis.kinematics.AssemblyErrors`),
    ``assembly_error_range`` (``(phi_max_deg, offset_max_mm)``: assembly errors drawn anew at every reset,
    uniformly within ±phi and ±offset as ``vitreo analyze assembly-errors`` samples them (Table 2's ranges
    at most), from the episode's seed, so that every policy evaluated on a seed meets the same robot; the
    episode's errors are ``env.unwrapped.config.errors``).
    """

    STATE_LABELS = IORBIS_STATE_LABELS
    SENSOR_LABELS = IORBIS_SENSOR_LABELS
    SENSOR_FINE_INPUTS = SENSOR_FINE_INPUTS
    ZOOM_VIEW = True
    ACTION_NAMES = IORBIS_ACTION_NAMES
    RESET_OPTIONS = ("target", "target_angles", "stage_offset_m")
    robot = "iorbis"
    tip_speed_max = IORBIS_TIP_SPEED_MAX_MM_S * 1e-3  # m/s at full scale of the tip mode

    def __init__(self, assembly_errors: ikin.AssemblyErrors = ikin.NO_ERRORS, eye: eyemod.EyeParams | None = None,
                 model_errors: ikin.AssemblyErrors | None = None,
                 assembly_error_range: tuple[float, float] | None = None, **common) -> None:
        self._init_common(**common)
        self.assembly_error_range = check_assembly_error_range(assembly_error_range)
        if self.assembly_error_range is not None and not assembly_errors.is_zero:
            raise ValueError("give assembly_errors (fixed) or assembly_error_range (drawn per episode), not both")
        if model_errors is not None and self.obs_set != "sensors":
            raise ValueError("model_errors (the robot's kinematic model) is what obs_set='sensors' observes; "
                             "the privileged state holds the true tip")
        self.model_errors = model_errors
        self._kin_model = iorbis_control.ControllerModel(model_errors)  # raises on a bad model
        # reaching keeps the tool in the eye: the stage is locked (Chen et al., section 3.3) and gravity,
        # which changes nothing in this scene, is left out (see IorbisConfig)
        self.config = im.IorbisConfig(errors=assembly_errors, offscreen_size=self.offscreen_size,
                                      stage_locked=self.action_mode != "joint_stage", gravity=False,
                                      **({"eye": eye} if eye is not None else {}))
        self.eye = self.config.eye
        self._init_model(im.build_model(self.config))
        m = self.model
        q0, v0 = m.joint(ikin.JOINT_NAMES[0]).qposadr[0], m.joint(ikin.JOINT_NAMES[0]).dofadr[0]
        if [m.joint(n).qposadr[0] for n in ikin.JOINT_NAMES] != list(range(q0, q0 + 4)):
            raise RuntimeError("the iORBIS joints must be consecutive in the compiled model")
        self._jnt_qpos, self._jnt_dof = slice(q0, q0 + 4), slice(v0, v0 + 4)  # contiguous: views, no copies
        self._tip_site = m.site("tool_tip").id
        self._tool_body = m.body("tool").id
        self._probe = base.TrocarProbe(m, self.eye, 0, self._tool_body, self._tip_site, self._eye_body)
        self._trocar_site = self._probe.trocar_site
        self.eye_center = np.asarray(self.config.eye_pos_m, dtype=float)
        self.rcm_world = self.eye_center + self.eye.trocar_positions()[0]
        self.vmax = np.array([ikin.MAX_SPEED[n] for n in ikin.JOINT_NAMES])
        self.stage_vmax = np.array([ikin.STAGE_MAX_SPEED[n] for n in ikin.STAGE_NAMES])
        self.home_joints = im.home_joints(self.config)  # (theta1, theta2, d3, theta4) of the home keyframe
        if self.action_mode == "joint_stage":
            self._stage_ctrl = [m.actuator(n).id for n in ikin.STAGE_NAMES]
            self._stage_qpos = [m.joint(n).qposadr[0] for n in ikin.STAGE_NAMES]
        self._tip_eye_t = self._rcm_eye_t = (0.0, 0.0, 0.0)
        self._pitch_body, self._insertion_body = m.body("pitch_link").id, m.body("insertion").id

    def set_assembly_errors(self, errors: ikin.AssemblyErrors) -> None:
        """Give the simulated robot other assembly errors (the two body offsets through which eqs. (2)-(4)'s
        errors enter the model, ``vitreo.robots.iorbis.model.build_spec``); takes effect at the next reset."""
        m = self.model
        m.body_pos[self._pitch_body] = [ikin.L_X_M * (math.cos(errors.phi) - 1.0), -errors.epsilon,
                                        -ikin.L_X_M * math.sin(errors.phi)]
        m.body_pos[self._insertion_body] = [errors.delta, 0.0, -ikin.L_P_M]
        self.config = dataclasses.replace(self.config, errors=errors)

    def _reset_episode(self, options: dict) -> None:
        m, d = self.model, self.data
        self._choose_goal(options)
        if self.assembly_error_range is not None:
            # drawn after the target from a generator seeded by the episode: the same seed gives the same
            # target (as without errors) and the same robot, for every policy evaluated on it
            rng = np.random.default_rng(int(self.np_random.integers(2**63)))
            e = calib.random_errors(rng, 1, *self.assembly_error_range)
            self.set_assembly_errors(ikin.AssemblyErrors(phi=math.radians(float(e["phi"][0])),
                                                         delta=float(e["delta"][0]) * 1e-3,
                                                         epsilon=float(e["epsilon"][0]) * 1e-3))
        q = d.qpos[self._jnt_qpos].copy()
        if self.randomize_start:
            q[0] += self.np_random.uniform(-START_ANGLE_NOISE_RAD, START_ANGLE_NOISE_RAD)
            q[1] += self.np_random.uniform(-START_ANGLE_NOISE_RAD, START_ANGLE_NOISE_RAD)
            q[2] += self.np_random.uniform(-START_DEPTH_NOISE_M, START_DEPTH_NOISE_M)
        d.qpos[self._jnt_qpos] = q
        d.act[:4] = q
        tip = ikin.tip_position(q, self.config.errors)
        if "stage_offset_m" in options:
            off = np.asarray(options["stage_offset_m"], dtype=float)
            if self.action_mode != "joint_stage":
                raise ValueError("options['stage_offset_m'] needs action_mode='joint_stage' (the stage is locked)")
            if off.shape != (3,) or not np.isfinite(off).all():
                raise ValueError(f"options['stage_offset_m'] must be a finite (3,) offset in m, got {off!r}")
            home = np.asarray(self.config.stage_home_m)
            for name, v in zip(ikin.STAGE_NAMES, home + off):
                lo, hi = ikin.STAGE_LIMITS[name]
                if not lo <= v <= hi:
                    raise ValueError(f"options['stage_offset_m'] puts {name} at {v:.4f} m, outside [{lo}, {hi}]")
            d.qpos[self._stage_qpos] = home + off
            d.act[self._stage_ctrl] = home + off
            tip = tip + off
        # the trocar sits on the tool axis at the RCM: its distance from the tip is the insertion depth
        d.qpos[self._probe.axial_qpos] = float(np.linalg.norm(tip))
        mujoco.mj_forward(m, d)

    def _apply_action(self, a: np.ndarray) -> None:
        d = self.data
        if self.action_mode == "joint":
            d.ctrl[:4] = a * self.vmax
            return
        if self.action_mode == "joint_stage":
            d.ctrl[:4] = a[:4] * self.vmax
            d.ctrl[self._stage_ctrl] = a[4:] * self.stage_vmax
            return
        # Cartesian tip velocity in the eye frame -> RCM (world-aligned) frame -> joints, eq. (9)
        v_world = self._eye_rot @ (a * self.tip_speed_max)
        qd3 = iorbis_control.tip_joint_rates(d.qpos[self._jnt_qpos], v_world)
        d.ctrl[:4] = scale_to_limits(np.array([qd3[0], qd3[1], qd3[2], 0.0]), self.vmax)

    def _update_metrics(self) -> None:
        # plain floats instead of 3-vector numpy operations, which cost ~1 us each (this keeps env.step's
        # Python share small next to the physics; see `vitreo bench env`)
        d = self.data
        rot = self._read_eye()
        te, re, rcm_mm = self._probe.tip_and_rcm(d, rot)
        self._tip_eye = np.array(te)
        self._tip_eye_t, self._rcm_eye_t = te, re
        self._metrics = self._tool_metrics(self._probe, te, rcm_mm)

    def _state_vector(self) -> np.ndarray:
        d = self.data
        q = d.qpos[self._jnt_qpos].tolist()
        qd = d.qvel[self._jnt_dof].tolist()
        return np.array([q[0], q[1], q[2] * 1e3, q[3], qd[0], qd[1], qd[2] * 1e3, qd[3],
                         *self._protocol_entries(self._tip_eye_t, self._rcm_eye_t)], dtype=np.float32)

    def _sensor_vector(self) -> np.ndarray:
        d = self.data
        q = d.qpos[self._jnt_qpos].tolist()
        qd = d.qvel[self._jnt_dof].tolist()
        if self.action_mode == "joint_stage":
            home = self.config.stage_home_m
            st = [d.qpos[a] - h for a, h in zip(self._stage_qpos, home)]
        else:
            st = [0.0, 0.0, 0.0]
        tip = (self._kin_model.tip(q[0], q[1], q[2]) + np.array(st)).tolist()  # model tip, world axes from the RCM
        s1, c1, s2, c2 = math.sin(q[0]), math.cos(q[0]), math.sin(q[1]), math.cos(q[1])
        axis = (-s2, c2 * s1, -c1 * c2)  # kinematics.tool_axis (eq. 1), in plain floats
        return np.array([q[0], q[1], q[2] * 1e3, q[3], qd[0], qd[1], qd[2] * 1e3, qd[3], *[x * 1e3 for x in st],
                         *[x * 1e3 for x in tip], *sensor_task_entries(self, tip, axis)], dtype=np.float32)

    def with_errors(self, errors: ikin.AssemblyErrors) -> "RetinalReachIORBISEnv":
        """A new environment identical to this one but with other assembly errors."""
        return RetinalReachIORBISEnv(assembly_errors=errors, eye=self.eye, model_errors=self.model_errors,
                                     target_region=self.target_region, target_marker=self.target_marker,
                                     **self._common_kwargs())


# ==================================================================================================== TUM

TUM_TIP_SPEED_MAX_MM_S = 3.0  # full-scale tip speed of the "tip" action mode (chosen: below the 5 mm/s piezos)
# RCM gain of the "tip" mode's software fixture [1/s] (chosen): removes an RCM error with a 40 ms time
# constant, 2 control periods.
TIP_MODE_K_RCM = 25.0

TUM_STATE_LABELS = (
    "q1_mm", "q2_mm", "q3_mm", "q4_mm", "q5_mm",
    "q1_vel_mm_s", "q2_vel_mm_s", "q3_vel_mm_s", "q4_vel_mm_s", "q5_vel_mm_s",
    "tip_x_mm", "tip_y_mm", "tip_z_mm",
    "goal_x_mm", "goal_y_mm", "goal_z_mm",
    "tip_to_goal_x_mm", "tip_to_goal_y_mm", "tip_to_goal_z_mm",
    "rcm_err_x_mm", "rcm_err_y_mm", "rcm_err_z_mm",
    "eye_rotvec_x_rad", "eye_rotvec_y_rad", "eye_rotvec_z_rad",
)

# Fine inputs of a learned policy on the TUM reach (vitreo.envs.base.VitreoEnv.FINE_INPUTS; used with
# `--fine-inputs task`): goal - tip, scale 0.02 mm (chosen, as the tool change's: below the 0.05 mm success
# bound, SUCCESS_TIP_ERROR_MM), and the RCM error vector, which a joint-mode policy must hold at zero itself,
# scale 0.01 mm (chosen: a fifth of the 0.05 mm RCM p95 bound of the benchmark's TUM cell). Normalized by their
# spread over the data (goal - tip spans ~10 mm), 0.05 mm is a few thousandths of an input; the measured
# stall of a DAgger learner 0.1-0.3 mm short of grid targets is the pattern these features were made for on
# the tool change (README, issue #14).
TUM_FINE_INPUTS = (*((f"tip_to_goal_{ax}_mm", 0.0, 0.02) for ax in "xyz"),
                   *((f"rcm_err_{ax}_mm", 0.0, 0.01) for ax in "xyz"))

TUM_ACTION_NAMES = {
    "joint": tuple(f"{n}_vel_norm" for n in tkin.ACTUATOR_NAMES),
    "tip": ("tip_vx_norm", "tip_vy_norm", "tip_vz_norm"),
}


TUM_SENSOR_LABELS = (*TUM_STATE_LABELS[:10], *MODEL_TIP_LABELS, *SENSOR_TASK_LABELS)
TUM_S_ACTUATORS, TUM_S_ACTUATOR_VEL, TUM_S_TIP = slice(0, 5), slice(5, 10), slice(10, 13)
TUM_S_GOAL, TUM_S_TIP_TO_GOAL, TUM_S_RCM, TUM_S_EYE_ROT = slice(13, 16), slice(16, 19), slice(19, 22), slice(22, 25)


class RetinalReachTUMEnv(RetinalReachTask, base.VitreoEnv):
    """Reach a retinal target with the TUM micromanipulator, keeping the RCM at the trocar in software.

    **Task.** The TUM hybrid parallel-serial micromanipulator (Nasseri et al.; five ±15 mm piezo linear
    actuators, inferred geometry in ``vitreo.robots.tum.kinematics``) holds a 23G instrument inserted
    through a trocar on the sclera, 3.5 mm behind the limbus of the TUM eye (Ø 24.2 mm). A target is
    drawn on the retina, in the ±20° patch around the posterior pole that the microscope sees through the
    pupil; the tip must reach the stand-off point 0.5 mm above it (along the retina's normal) and come to
    rest. The robot has **no mechanical RCM**: any actuator motion that is not coordinated moves the
    tool axis off the incision, which drags the sclera (real scleral force through the trocar coupling)
    and rotates the eye in its orbit. In the default joint mode the policy itself must keep the RCM.

    **Action space** (``action_mode``), ``Box(-1, 1)``; values outside are clipped, NaN/inf or a wrong
    shape raise ``ValueError``:

    ============  ===  ==========================================================================
    mode          dim  meaning (×full scale)
    ============  ===  ==========================================================================
    ``joint``     5    piezo actuator velocities q1..q5 × 5 mm/s — the default; nothing keeps
                       the RCM but the policy
    ``tip``       3    tool-tip velocity in the eye frame × 3 mm/s, resolved to actuator velocities
                       through the extended Jacobian of eqs. (9)-(11) with the RCM held at the
                       trocar (``K_rcm`` = 25/s): the software virtual fixture of the paper
    ============  ===  ==========================================================================

    **Observation** (``obs_mode="state"``): ``float32`` vector of 25 (see ``STATE_LABELS``):

    =======  ====================================================  =========
    index    quantity                                              unit
    =======  ====================================================  =========
    0-4      actuator positions q1..q5 (±15 mm travel)             mm
    5-9      actuator velocities                                   mm/s
    10-12    tool tip, eye frame                                   mm
    13-15    goal (stand-off point), eye frame                     mm
    16-18    goal − tip, eye frame                                 mm
    19-21    RCM error vector (tool axis → trocar), eye frame      mm
    22-24    eye rotation in the orbit (from rest), rot. vector    rad
    =======  ====================================================  =========

    **Observation** (``obs_set="sensors"``): only what the real robot measures, ``float32`` vector of 25
    (``SENSOR_LABELS``); world (microscope) axes, origin at the trocar as registered at set-up (the
    incision with the eye at rest; the real incision moves when the eye turns, and nothing measures that):

    =======  ====================================================  =========
    index    quantity                                              unit
    =======  ====================================================  =========
    0-9      actuator positions and velocities, as above           mm, mm/s
    10-12    tool tip by the robot's kinematic model               mm
    13-15    goal as the microscope sees it                        mm
    16-18    goal − model tip                                      mm
    19-21    scleral force from the force-sensing instrument (its  mN
             x / y reading, bias ±0.5 mN, noise 0.25 mN:
             ``base.ForceSensor``), in world axes
    22-24    tool axis by the model, towards the tip               unit
    =======  ====================================================  =========

    The TUM robot's model here is its true geometry; what the sensors set takes away is the incision's
    and the eye's motion, which only the scleral force reveals.

    With ``obs_mode="pixels"`` the observation is ``{"state": <the vector>, "pixels": uint8 (H, W, 3)}``,
    the microscope image (``image_size`` square, 128 by default, rendered off-screen on the CPU);
    ``zoom_view=True`` adds ``"pixels_zoom"``, the zoom view over the tool tip (as for the iORBIS reach).

    Eye frame: origin at the eye centre, ``+z`` towards the cornea (see ``vitreo.eye``); the world
    is the eye frame at rest (``eye_rotation_deg`` rotates the eye at rest about the paper's axes).

    **Reward**: the sum of the terms in ``info`` (weights of the iORBIS task): ``reward_progress`` = +1
    per mm of goal distance removed in the step, ``reward_tip`` = −0.01/mm of remaining distance,
    ``reward_rcm`` = −1/mm of RCM error, ``reward_force`` = −0.005/mN of scleral force,
    ``reward_action`` = −0.01·|a|², ``reward_success`` = +10 on success, ``reward_fault`` = −20 on a fault.

    **Starting state**: the home keyframe (tool through the trocar towards the posterior pole, tip 6 mm
    inside) with the axis turned about the trocar by up to ±3° in φ and ψ and the insertion changed by
    ±1 mm, the RCM kept exactly; a target drawn uniformly by area in the patch (``options=
    {"target_angles": (theta, phi)}`` or ``{"target": xyz_eye_m}`` fixes it).

    **Episode end**: *terminated* on success (tip within 0.05 mm of the goal and slower than 0.2 mm/s;
    ``info["is_success"]``) or on a fault (``info["fault"]``): ``retina_contact``, ``rcm_error``
    (> 1 mm), ``scleral_force`` (> 200 mN), ``instability``, ``non_finite_state``, ``tool_left_eye``.
    *Truncated* after ``max_episode_steps`` (400 = 8 s at 50 Hz).

    **Info** (every step): every reward term, ``is_success``, ``tip_error_mm``, ``rcm_error_mm``,
    ``scleral_force_mN``, ``tip_speed_mm_s``, ``eye_rotation_deg``, ``tip_radius_mm``,
    ``trocar_depth_mm``, ``travel_margin_mm`` (smallest distance of an actuator to its travel end);
    ``fault`` when a limit ended it; ``singular`` in tip mode when the extended Jacobian was singular
    (the command is then dropped: the robot holds).

    **Arguments**: ``obs_mode`` ("state" | "pixels"), ``action_mode`` ("joint" | "tip"), ``render_mode``
    (None | "rgb_array"), ``image_size`` (128), ``zoom_view`` (False), ``max_episode_steps`` (400), ``eye``
    (:class:`~vitreo.eye.EyeParams`), ``tilt_deg`` (base tilt about the paper's z, 20),
    ``eye_rotation_deg`` ((z, y) rest rotation of the eye, (0, 0)), ``eye_center_base_m`` (eye centre
    in the base frame; None: the default placement), ``home_target_angles`` (retinal (θ, φ) the home
    axis aims at; None: the posterior pole), ``home_depth_m`` (tip depth past the trocar at home, 6 mm),
    ``randomize_start`` (True), ``reward_weights``
    (:class:`~vitreo.envs.base.RewardWeights` or a dict of the weights to change), ``obs_set``
    ("privileged" | "sensors"). A placement whose home pose is beyond the actuators' travel is a
    ``ValueError``.
    """

    STATE_LABELS = TUM_STATE_LABELS
    SENSOR_LABELS = TUM_SENSOR_LABELS
    ZOOM_VIEW = True
    ACTION_NAMES = TUM_ACTION_NAMES
    FINE_INPUTS = TUM_FINE_INPUTS
    SENSOR_FINE_INPUTS = SENSOR_FINE_INPUTS
    robot = "tum"
    tip_speed_max = TUM_TIP_SPEED_MAX_MM_S * 1e-3  # m/s at full scale of the tip mode

    def __init__(self, eye: eyemod.EyeParams | None = None, tilt_deg: float = tm.DEFAULT_TILT_DEG,
                 eye_rotation_deg: tuple[float, float] = (0.0, 0.0),
                 eye_center_base_m: tuple[float, float, float] | None = None,
                 home_target_angles: tuple[float, float] | None = None,
                 home_depth_m: float = tm.HOME_DEPTH_M, **common) -> None:
        self._init_common(**common)
        self.config = tm.TumConfig(tilt_deg=float(tilt_deg), eye_rotation_deg=tuple(eye_rotation_deg),
                                   eye_center_base_m=None if eye_center_base_m is None else tuple(eye_center_base_m),
                                   home_target_angles=None if home_target_angles is None else tuple(home_target_angles),
                                   home_depth_m=float(home_depth_m),
                                   offscreen_size=self.offscreen_size, **({"eye": eye} if eye else {}))
        self.eye = self.config.eye
        self.geom = self.config.geom
        self.placement = tm.placement(self.config)
        self._init_model(tm.build_model(self.config))
        m = self.model
        adr = [m.joint(n).qposadr[0] for n in tm.JOINT_NAMES]
        if adr != list(range(adr[0], adr[0] + 5)):
            raise RuntimeError("the TUM joints must be consecutive in the compiled model")
        dof0 = m.joint(tm.JOINT_NAMES[0]).dofadr[0]
        self._jnt_qpos, self._jnt_dof = slice(adr[0], adr[0] + 5), slice(dof0, dof0 + 5)
        self._tip_site = m.site("tool_tip").id
        self._tool_body = m.body("tool").id
        self._probe = base.TrocarProbe(m, self.eye, 0, self._tool_body, self._tip_site, self._eye_body)
        self._trocar_site = self._probe.trocar_site
        self.eye_center = np.zeros(3)
        self.rcm_world = self.placement.r_eye_w @ self.eye.trocar_positions()[0]
        self.vmax = np.full(5, tkin.VMAX_M_S)
        self._j2q = tm.actuators_from_joints_matrix(self.geom)  # joints (y_A, alpha, z_B, beta, q5) -> q1..q5
        self._tip_eye_t = self._rcm_eye_t = (0.0, 0.0, 0.0)
        self._singular = False

    def actuator_positions(self) -> np.ndarray:
        """``q1..q5`` [m] from the equivalent joints (the tendons' lengths, exact)."""
        return self._j2q @ self.data.qpos[self._jnt_qpos]

    def trocar_base(self) -> np.ndarray:
        """The trocar (incision) now, in the base frame [m] (it moves when the eye rotates)."""
        return self.placement.to_base(self.data.site_xpos[self._trocar_site])

    def _reset_episode(self, options: dict) -> None:
        m, d = self.model, self.data
        self._choose_goal(options)
        pl, g = self.placement, self.geom
        q = pl.q_home.copy()
        depth = self.config.home_depth_m
        if self.randomize_start:
            phi, psi = tkin.angles(q, g)
            phi = phi + self.np_random.uniform(-START_ANGLE_NOISE_RAD, START_ANGLE_NOISE_RAD)
            psi = psi + self.np_random.uniform(-START_ANGLE_NOISE_RAD, START_ANGLE_NOISE_RAD)
            depth += self.np_random.uniform(-START_DEPTH_NOISE_M, START_DEPTH_NOISE_M)
            u = tkin.axis_from_angles(phi, psi)
            q = tkin.rcm_inverse_kinematics(pl.trocar_b, pl.trocar_b + depth * u, g)
        d.qpos[self._jnt_qpos] = tm.joints_from_actuators(q, g)
        d.act[:5] = q
        d.qpos[self._probe.axial_qpos] = depth  # the trocar is on the axis, `depth` from the tip
        mujoco.mj_forward(m, d)
        self._singular = False

    def _apply_action(self, a: np.ndarray) -> None:
        self._singular = False
        if self.action_mode == "joint":
            self.data.ctrl[:5] = a * self.vmax
            return
        # the software virtual fixture: tip velocity -> task rates + RCM rows -> eq. (9)
        v_b = self.placement.r_wb.T @ (self._eye_rot @ (a * self.tip_speed_max))
        q, trocar_b = self.actuator_positions(), self.trocar_base()
        lam, p_rcm = tum_control.rcm_state(q, trocar_b, self.geom)
        task_rates, rho = tum_control.tip_task_rates(q, p_rcm, v_b, self.geom)
        try:
            qd = tum_control.extended_rates(q, lam, task_rates, TIP_MODE_K_RCM * (trocar_b - p_rcm), rho, self.geom)
        except tkin.AlgorithmicSingularityError:
            self._singular = True
            qd = np.zeros(5)
        self.data.ctrl[:5] = scale_to_limits(qd, self.vmax)

    def _update_metrics(self) -> None:
        d = self.data
        rot = self._read_eye()
        te, re, rcm_mm = self._probe.tip_and_rcm(d, rot)
        self._tip_eye = np.array(te)
        self._tip_eye_t, self._rcm_eye_t = te, re
        self._metrics = self._tool_metrics(self._probe, te, rcm_mm)
        # plain floats (the same values as numpy's max of abs)
        self._metrics["travel_margin_mm"] = (tkin.TRAVEL_M - max(map(abs, self.actuator_positions().tolist()))) * 1e3

    def _info_extra(self, info: dict) -> None:
        if self._singular:
            info["singular"] = True

    def _state_vector(self) -> np.ndarray:
        d = self.data
        s = [x * 1e3 for x in (self._j2q @ d.qpos[self._jnt_qpos]).tolist()]
        s += [x * 1e3 for x in (self._j2q @ d.qvel[self._jnt_dof]).tolist()]
        s += self._protocol_entries(self._tip_eye_t, self._rcm_eye_t)
        return np.array(s, dtype=np.float32)

    def _sensor_vector(self) -> np.ndarray:
        d = self.data
        q = (self._j2q @ d.qpos[self._jnt_qpos]).tolist()
        s = [x * 1e3 for x in q]
        s += [x * 1e3 for x in (self._j2q @ d.qvel[self._jnt_dof]).tolist()]
        pl = self.placement
        qa = np.array(q)
        tip = (pl.r_wb @ tkin.tip(qa, self.geom) + pl.base_pos_w - self.rcm_world).tolist()  # model tip, world axes
        axis = (pl.r_wb @ tkin.tool_axis(qa, self.geom)).tolist()
        s += [x * 1e3 for x in tip]
        s += sensor_task_entries(self, tip, axis)
        return np.array(s, dtype=np.float32)


# ==================================================================================================== two-arm


class RetinalReachTwoArmEnv(RetinalReachTask, ta.TwoArmEnv):
    """Reach a retinal target with the IODR tip of arm 1 while arm 2 steadies the eye.

    **Task.** The two-armed robot of Wei et al. (2007): each arm a Stewart-Gough platform carrying, through
    a 40 mm locked link, a 60 mm cannula inserted through its own scleral incision (4 mm behind the limbus,
    at the 10 and 2 o'clock ports) and a pre-bent NiTi tube (bending radius 5 mm) extending from it. A
    target is drawn on the retina in the ±20° patch around the paper's scan centre (30° from the posterior
    pole, azimuth 315°), among the points the microscope sees through the pupil. The IODR tip of arm 1 must
    reach the point 0.5 mm above the target (along the retina's normal) and come to rest there, while arm 2
    holds its tool still relative to the retina and, with arm 1, steadies the eye, which is free to rotate
    in its orbit: a cannula that leaves its incision line pushes the sclera and turns the eye.

    **Action space** (``action_mode``), ``Box(-1, 1)``; values outside are clipped, NaN/inf or a wrong shape
    raise ``ValueError``:

    ==========  ===  ============================================================================
    mode        dim  meaning (×full scale)
    ==========  ===  ============================================================================
    ``task``    4    arm-1 tip velocity relative to the retina, eye frame (×3 mm/s), and its tube's
                     bending rate (×45 °/s); resolved on eq. (32) with arm 2 holding, the eye
                     steadied and both cannulas kept at their incisions — the default
    ``tip``     3    arm-1 tip velocity only (×3 mm/s), the bend left to the resolution
    ``joint``   16   leg speeds of arm 1 and arm 2 (×12 mm/s), then (cannula roll ×90 °/s, tube
                     bending ×45 °/s) of arm 1 and of arm 2 — raw joint speeds, no RCM help
    ==========  ===  ============================================================================

    Legs stop at Table I's limits and the tube at 0-90° of bending in every mode.

    **Observation** (``obs_mode="state"``): ``float32`` vector of 61 (``STATE_LABELS``): leg lengths (12, mm),
    IODR joints (4, rad), platform poses (per arm: position mm, rotation from home as a rotation vector rad),
    eye angular velocity (3, rad/s), arm-2 tip, goal − tip and RCM error vector (eye frame, mm), the
    target (mm), the eye's goal rotation (zeros here), the arm-1 tip (mm) and the protocol's last 12:
    arm-1 goal, goal − tip, RCM error vector (eye frame, mm) and the eye's rotation vector (rad). With
    ``obs_mode="pixels"``: ``{"state", "pixels"}`` with the microscope image.

    **Reward**: the sum of the terms in ``info``: ``reward_progress`` (+1/mm of goal distance removed),
    ``reward_tip`` (−0.01/mm remaining), ``reward_rcm`` (−1/mm of the larger RCM error of the two tools),
    ``reward_force`` (−0.005/mN of the larger scleral force), ``reward_action`` (−0.01·|a|²),
    ``reward_success`` (+10), ``reward_fault`` (−20).

    **Starting state**: the ``home`` keyframe (each IODR, bent 45°, 6 mm back from its set-up retinal
    point along its cannula) with each cannula tilted about its incision by up to ±2°, rolled by ±10° and
    its tube bent by ±5°; a target drawn by area in the patch (``options={"target": xyz_eye_m}`` or
    ``{"target_angles": (theta, phi)}`` fixes it).

    **Episode end**: *terminated* on success (arm-1 tip within 0.05 mm of the goal, slower than 0.2 mm/s)
    or on a fault: ``retina_contact`` (either tip at the retina), ``tool_left_eye``, ``rcm_error`` (either
    tool > 1 mm), ``scleral_force`` (either > 200 mN), ``instability``, ``non_finite_state``. *Truncated*
    after ``max_episode_steps`` (400 = 8 s at 50 Hz).

    **Info**: every reward term, ``is_success``, ``tip_error_mm``, ``tip2_error_mm``, ``rcm_error_mm`` (the
    larger of the two tools; per tool ``rcm_error_arm1_mm``/``_arm2_mm``), ``scleral_force_mN`` (likewise),
    ``tip_speed_mm_s``, ``eye_rotation_deg``, ``eye_speed_deg_s``, ``leg_limit_margin_mm``, ``tip_radius_mm``
    (the farther tip from the eye centre), ``trocar_depth_mm`` (the shallower cannula); ``fault``.

    **Arguments**: ``obs_mode``, ``action_mode`` ("task" | "tip" | "joint"), ``render_mode``, ``image_size``
    (128), ``max_episode_steps`` (400), ``eye`` (:class:`~vitreo.eye.EyeParams` with two trocars; the
    Wei eye by default), ``randomize_start`` (True), ``reward_weights``
    (:class:`~vitreo.envs.base.RewardWeights` or a dict of the weights to change).
    """

    TASK_ACTION_NAMES = ("tip_vx_norm", "tip_vy_norm", "tip_vz_norm", "bend_vel_norm")
    ACTION_NAMES = {"task": TASK_ACTION_NAMES, "tip": ta.TIP_ACTION_NAMES, "joint": ta.JOINT_ACTION_NAMES}
    # The patch is centred on the scan centre of Wei et al. section IV ([5 pi/6, 7 pi/4]: 30 deg from the
    # posterior pole at azimuth 315 deg, eye-frame retinal angles (pi/6, 7 pi/4)); only visible points.
    TARGET_PATCH_CENTER = (math.pi - two_arm_kin.SCAN_CENTER_RAD[0], two_arm_kin.SCAN_CENTER_RAD[1])
    # Measured (`vitreo eval --env vitreo/RetinalReach-TwoArm-v0 --targets grid`): the analytic expert reaches
    # 183 of the 338 visible grid points, all 67 inside the patch and 0.428 of the 271 beyond it (the arms'
    # travel ends), so an expert that labels states cannot teach the rest: DAgger's default region is the patch.
    EXPERT_TARGET_REGION = "patch"

    def _sample_task(self, options: dict) -> None:
        self._choose_goal(options)
        self.goal2_eye = self._tips_eye[1].copy()
        self.eye_goal_rot = np.eye(3)

    def _task_velocities(self, a: np.ndarray):
        v1 = self._eye_rot @ (a[:3] * self.tip_speed_max)
        return (v1, self._hold_velocity(1), -two_arm_control.STEADY_GAIN * self._eye_rotvec,
                {7: float(a[3]) * two_arm_control.BEND_SPEED_MAX_RAD_S})
