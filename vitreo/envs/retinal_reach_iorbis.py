"""``vitreo/RetinalReach-iORBIS-v0``: reach a retinal target with the iORBIS through a scleral trocar."""

from __future__ import annotations

import hashlib
import math

import gymnasium as gym
import mujoco
import numpy as np

from vitreo.envs import common
from vitreo.envs import eye as eyemod
from vitreo.envs import iorbis_kinematics as kin
from vitreo.envs import iorbis_model as im

CONTROL_HZ = 50  # policy rate over the 1 kHz physics (20 substeps)
MAX_EPISODE_STEPS = 400  # 8 s of simulated time
STANDOFF_MM = 0.5  # the tip stops 0.5 mm above the retinal target (issue #2)
SUCCESS_TIP_ERROR_MM = 0.05
# "Slows down": the tip counts as arrived when it is within SUCCESS_TIP_ERROR_MM and moving slower than
# this. 0.2 mm/s is essentially at rest for a tool whose insertion joint runs at up to 8.62 mm/s.
SUCCESS_SPEED_MM_S = 0.2
TARGET_PATCH_DEG = 20.0  # targets are drawn in a ±20° patch around the posterior pole (issue #2)
TIP_SPEED_MAX_MM_S = 5.0  # full-scale tip speed of the Cartesian action mode (chosen, below d3's 8.62 mm/s)
# Start-state randomization about the home keyframe (chosen): roll/pitch ±3°, insertion ±1 mm.
START_ANGLE_NOISE_RAD = math.radians(3.0)
START_DEPTH_NOISE_M = 1e-3

# Reward weights (chosen). The progress term is potential-based: over an episode it sums to the distance
# covered (about 15 mm from the start to a goal), whatever the path. The fault penalty (20) is larger
# than the progress plus bonus a reckless policy could collect before hitting the retina, so crashing never
# pays; the small per-step distance term rewards getting there sooner; RCM error and scleral force cost
# what they cost (1 per mm, 1 per 200 mN), per step.
W_PROGRESS = 1.0  # per mm of distance to the goal removed in the step
W_TIP = 0.01  # per mm of remaining distance, per step
W_RCM = 1.0  # per mm of RCM error, per step
W_FORCE = 0.005  # per mN of scleral force, per step
W_ACTION = 0.01  # per unit of squared action norm, per step
SUCCESS_BONUS = 10.0
FAULT_PENALTY = 20.0

STATE_LABELS = (
    "theta1_rad", "theta2_rad", "d3_mm", "theta4_rad",
    "theta1_vel_rad_s", "theta2_vel_rad_s", "d3_vel_mm_s", "theta4_vel_rad_s",
    "tip_x_mm", "tip_y_mm", "tip_z_mm",
    "goal_x_mm", "goal_y_mm", "goal_z_mm",
    "tip_to_goal_x_mm", "tip_to_goal_y_mm", "tip_to_goal_z_mm",
    "rcm_err_x_mm", "rcm_err_y_mm", "rcm_err_z_mm",
    "eye_rotvec_x_rad", "eye_rotvec_y_rad", "eye_rotvec_z_rad",
)


ACTION_NAMES = {
    "joint": tuple(f"{j}_vel_norm" for j in ("theta1", "theta2", "d3", "theta4")),
    "tip": ("tip_vx_norm", "tip_vy_norm", "tip_vz_norm"),
    "joint_stage": tuple(f"{j}_vel_norm" for j in ("theta1", "theta2", "d3", "theta4", *kin.STAGE_NAMES)),
}


class RetinalReachIORBISEnv(common.MicroscopeEnvMixin, gym.Env):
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

    With ``obs_mode="pixels"`` the observation is a dict ``{"state": <the vector>, "pixels": uint8
    (H, W, 3)}`` holding the microscope image (``image_size`` square, 128 by default, rendered
    off-screen on the CPU).

    Eye frame: origin at the eye centre, ``+z`` towards the cornea / microscope (see ``vitreo.envs.eye``).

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
    (None | "rgb_array"), ``image_size`` (128), ``max_episode_steps`` (400), ``assembly_errors``
    (:class:`~vitreo.envs.iorbis_kinematics.AssemblyErrors`, none by default), ``eye``
    (:class:`~vitreo.envs.eye.EyeParams`), ``randomize_start`` (True).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}
    STATE_LABELS = STATE_LABELS
    ACTION_NAMES = ACTION_NAMES
    robot = "iorbis"

    def __init__(self, obs_mode: str = "state", action_mode: str = "joint", render_mode: str | None = None,
                 image_size: int = 128, max_episode_steps: int = MAX_EPISODE_STEPS,
                 assembly_errors: kin.AssemblyErrors = kin.NO_ERRORS, eye: eyemod.EyeParams | None = None,
                 randomize_start: bool = True) -> None:
        if obs_mode not in ("state", "pixels"):
            raise ValueError(f"obs_mode must be 'state' or 'pixels', got {obs_mode!r}")
        if action_mode not in ACTION_NAMES:
            raise ValueError(f"action_mode must be 'joint', 'tip' or 'joint_stage', got {action_mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if max_episode_steps < 1:
            raise ValueError("max_episode_steps must be at least 1")
        self.obs_mode, self.action_mode, self.render_mode = obs_mode, action_mode, render_mode
        self.image_size, self.max_episode_steps = int(image_size), int(max_episode_steps)
        self.randomize_start = randomize_start
        # reaching keeps the tool in the eye: the stage is locked (Chen et al., section 3.3) and gravity,
        # which changes nothing in this scene, is left out (see IorbisConfig)
        self.config = im.IorbisConfig(errors=assembly_errors, offscreen_size=max(256, self.image_size),
                                      stage_locked=action_mode != "joint_stage", gravity=False,
                                      **({"eye": eye} if eye is not None else {}))
        self.eye = self.config.eye
        self.model = im.build_model(self.config)
        self.data = mujoco.MjData(self.model)
        buf = np.empty(mujoco.mj_sizeModel(self.model), dtype=np.uint8)
        mujoco.mj_saveModel(self.model, None, buf)
        self._model_hash = hashlib.sha256(buf.tobytes()).hexdigest()[:16]
        self.control_dt = 1.0 / CONTROL_HZ
        self.n_substeps = int(round(self.control_dt / self.model.opt.timestep))

        m = self.model
        q0, v0 = m.joint(kin.JOINT_NAMES[0]).qposadr[0], m.joint(kin.JOINT_NAMES[0]).dofadr[0]
        if [m.joint(n).qposadr[0] for n in kin.JOINT_NAMES] != list(range(q0, q0 + 4)):
            raise RuntimeError("the iORBIS joints must be consecutive in the compiled model")
        self._jnt_qpos, self._jnt_dof = slice(q0, q0 + 4), slice(v0, v0 + 4)  # contiguous: views, no copies
        self._eye_qpos = m.joint("eye_ball").qposadr[0]
        self._axial_qpos = m.joint("trocar0_axial").qposadr[0]
        lq, lv = m.joint("trocar0_lat_x").qposadr[0], m.joint("trocar0_lat_x").dofadr[0]
        self._lat_qpos, self._lat_dof = slice(lq, lq + 2), slice(lv, lv + 2)
        self._tip_site = m.site("tool_tip").id
        self._trocar_site = m.site("trocar0").id
        self._target_site = m.site("target").id
        self._tool_body = m.body("tool").id
        self._eye_body = m.body("eye").id
        self._key_home = m.key("home").id
        self.eye_center = np.asarray(self.config.eye_pos_m, dtype=float)
        self.rcm_world = self.eye_center + self.eye.trocar_positions()[0]
        self.vmax = np.array([kin.MAX_SPEED[n] for n in kin.JOINT_NAMES])
        self.stage_vmax = np.array([kin.STAGE_MAX_SPEED[n] for n in kin.STAGE_NAMES])
        self.home_joints = im.home_joints(self.config)  # (theta1, theta2, d3, theta4) of the home keyframe
        if action_mode == "joint_stage":
            self._stage_ctrl = [m.actuator(n).id for n in kin.STAGE_NAMES]
            self._stage_qpos = [m.joint(n).qposadr[0] for n in kin.STAGE_NAMES]

        n_act = len(ACTION_NAMES[action_mode])
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        state_space = gym.spaces.Box(-np.inf, np.inf, shape=(len(STATE_LABELS),), dtype=np.float32)
        if obs_mode == "state":
            self.observation_space = state_space
        else:
            self.observation_space = gym.spaces.Dict({
                "state": state_space,
                "pixels": gym.spaces.Box(0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8),
            })
        self._renderer: common.MicroscopeRenderer | None = None
        self.goal_eye = np.zeros(3)
        self.target_eye = np.zeros(3)
        self._steps = 0
        self._warn0 = 0
        self._metrics: dict[str, float] = {}
        self._eye_rot_flat = np.zeros(9)
        self._eye_rot = self._eye_rot_flat.reshape(3, 3)  # a view: filled in place
        self._eye_rotvec = np.zeros(3)
        self._tip_vel = np.zeros(6)
        self._goal_t = (0.0, 0.0, 0.0)
        self._tip_eye_t = self._rcm_eye_t = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        m, d = self.model, self.data
        mujoco.mj_resetDataKeyframe(m, d, self._key_home)
        if "target" in options:
            target = np.asarray(options["target"], dtype=float)
            if target.shape != (3,) or not np.isfinite(target).all():
                raise ValueError(f"options['target'] must be a finite eye-frame point (3,), got {target!r}")
            target = target / np.linalg.norm(target) * self.eye.retina_radius_m
        elif "target_angles" in options:
            th, ph = options["target_angles"]
            target = eyemod.retina_point(self.eye, th, ph)
        else:
            target = eyemod.sample_retinal_targets(self.eye, self.np_random, 1,
                                                   math.radians(TARGET_PATCH_DEG))[0]
        self.target_eye = target
        self.goal_eye = eyemod.standoff_point(self.eye, target, STANDOFF_MM * 1e-3)
        self._goal_t = tuple(self.goal_eye.tolist())
        m.site_pos[self._target_site] = target

        q = d.qpos[self._jnt_qpos].copy()
        if self.randomize_start:
            q[0] += self.np_random.uniform(-START_ANGLE_NOISE_RAD, START_ANGLE_NOISE_RAD)
            q[1] += self.np_random.uniform(-START_ANGLE_NOISE_RAD, START_ANGLE_NOISE_RAD)
            q[2] += self.np_random.uniform(-START_DEPTH_NOISE_M, START_DEPTH_NOISE_M)
        d.qpos[self._jnt_qpos] = q
        d.act[:4] = q
        tip = kin.tip_position(q, self.config.errors)
        if "stage_offset_m" in options:
            off = np.asarray(options["stage_offset_m"], dtype=float)
            if self.action_mode != "joint_stage":
                raise ValueError("options['stage_offset_m'] needs action_mode='joint_stage' (the stage is locked)")
            if off.shape != (3,) or not np.isfinite(off).all():
                raise ValueError(f"options['stage_offset_m'] must be a finite (3,) offset in m, got {off!r}")
            home = np.asarray(self.config.stage_home_m)
            for name, v in zip(kin.STAGE_NAMES, home + off):
                lo, hi = kin.STAGE_LIMITS[name]
                if not lo <= v <= hi:
                    raise ValueError(f"options['stage_offset_m'] puts {name} at {v:.4f} m, outside [{lo}, {hi}]")
            d.qpos[self._stage_qpos] = home + off
            d.act[self._stage_ctrl] = home + off
            tip = tip + off
        # the trocar sits on the tool axis at the RCM: its distance from the tip is the insertion depth
        d.qpos[self._axial_qpos] = float(np.linalg.norm(tip))
        mujoco.mj_forward(m, d)
        self._steps = 0
        self._warn0 = common.warning_count(d)
        self._update_metrics()
        self._prev_tip_error_mm = self._metrics["tip_error_mm"]
        return self._observation(), self._info({}, None)

    def step(self, action):
        a = common.check_action(action, self.action_space.shape)
        d = self.data
        d.ctrl[:4] = self._joint_velocity(a)
        if self.action_mode == "joint_stage":
            d.ctrl[self._stage_ctrl] = a[4:] * self.stage_vmax
        mujoco.mj_step(self.model, d, nstep=self.n_substeps)
        self._steps += 1

        fault = None
        warn = common.warning_count(d)
        if warn != self._warn0:
            self._warn0 = warn
            fault = common.FAULT_INSTABILITY if common.state_is_finite(d) else common.FAULT_NON_FINITE
        else:
            self._update_metrics()
            if not math.isfinite(self._metrics["tip_error_mm"] + self._metrics["scleral_force_mN"]):
                fault = common.FAULT_NON_FINITE
            else:
                fault = self._safety_fault()
        if fault in (common.FAULT_INSTABILITY, common.FAULT_NON_FINITE):
            # the state can no longer be trusted: report the metrics as unknown
            self._metrics = dict.fromkeys(self._metrics, float("nan"))

        mt = self._metrics
        success = fault is None and mt["tip_error_mm"] <= SUCCESS_TIP_ERROR_MM and \
            mt["tip_speed_mm_s"] <= SUCCESS_SPEED_MM_S
        terms = self._reward_terms(a, success, fault)
        reward = float(sum(terms.values()))
        terminated = success or fault is not None
        truncated = (not terminated) and self._steps >= self.max_episode_steps
        obs = self._observation() if fault is None else self._safe_observation()
        return obs, reward, terminated, truncated, self._info(terms, fault, success)

    # ------------------------------------------------------------------ internals
    def _joint_velocity(self, a: np.ndarray) -> np.ndarray:
        if self.action_mode == "joint":
            return a * self.vmax
        if self.action_mode == "joint_stage":
            return a[:4] * self.vmax
        # Cartesian tip velocity in the eye frame -> RCM (world-aligned) frame -> joints, eq. (9)
        v_eye = a * (TIP_SPEED_MAX_MM_S * 1e-3)
        v_world = self._eye_rot @ v_eye
        q = self.data.qpos[self._jnt_qpos]
        jac = kin.jacobian(q, kin.NO_ERRORS)
        try:
            qd3 = np.linalg.solve(jac, v_world)
        except np.linalg.LinAlgError:
            qd3 = np.linalg.lstsq(jac, v_world, rcond=1e-9)[0]
        qd = np.array([qd3[0], qd3[1], qd3[2], 0.0])
        scale = np.max(np.abs(qd) / self.vmax)
        return qd / scale if scale > 1.0 else qd

    def _update_metrics(self) -> None:
        # Runs after every control step: plain floats instead of 3-vector numpy operations, which cost
        # ~1 us each (this keeps env.step's Python share small next to the physics; see `vitreo bench env`).
        d = self.data
        eye_quat = d.qpos[self._eye_qpos:self._eye_qpos + 4]
        mujoco.mju_quat2Mat(self._eye_rot_flat, eye_quat)
        mujoco.mju_quat2Vel(self._eye_rotvec, eye_quat, 1.0)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = self._eye_rot_flat.tolist()
        tx, ty, tz = d.site_xpos[self._tip_site].tolist()
        ax, ay, az = d.xmat[self._tool_body][2::3].tolist()  # z_t: along the shaft towards the tip
        ox, oy, oz = d.site_xpos[self._trocar_site].tolist()
        cx, cy, cz = d.xpos[self._eye_body].tolist()
        wx, wy, wz = ox - tx, oy - ty, oz - tz
        p = wx * ax + wy * ay + wz * az
        rx, ry, rz = wx - p * ax, wy - p * ay, wz - p * az  # tool axis -> trocar, world frame
        px, py, pz = tx - cx, ty - cy, tz - cz
        # R^T v: world -> eye frame
        te = (px * r00 + py * r10 + pz * r20, px * r01 + py * r11 + pz * r21, px * r02 + py * r12 + pz * r22)
        re = (rx * r00 + ry * r10 + rz * r20, rx * r01 + ry * r11 + rz * r21, rx * r02 + ry * r12 + rz * r22)
        self._tip_eye = np.array(te)
        self._tip_eye_t, self._rcm_eye_t = te, re
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_SITE, self._tip_site, self._tip_vel, 0)
        lx, ly = d.qpos[self._lat_qpos].tolist()
        vx, vy = d.qvel[self._lat_dof].tolist()
        k, c = self.eye.sclera_stiffness_n_per_m, self.eye.sclera_damping_ns_per_m
        gx, gy, gz = self._goal_t
        v = self._tip_vel[3:].tolist()
        self._metrics = {
            "tip_error_mm": math.hypot(gx - te[0], gy - te[1], gz - te[2]) * 1e3,
            "rcm_error_mm": math.hypot(rx, ry, rz) * 1e3,
            "scleral_force_mN": math.hypot(k * lx + c * vx, k * ly + c * vy) * 1e3,
            "tip_speed_mm_s": math.hypot(*v) * 1e3,
            "eye_rotation_deg": math.degrees(math.hypot(*self._eye_rotvec.tolist())),
            "tip_radius_mm": math.hypot(*te) * 1e3,
            "trocar_depth_mm": float(d.qpos[self._axial_qpos]) * 1e3,
        }

    def _reward_terms(self, a: np.ndarray, success: bool, fault: str | None) -> dict[str, float]:
        mt = self._metrics
        if not math.isfinite(mt["tip_error_mm"]):  # after a numerical fault
            base = {"reward_progress": 0.0, "reward_tip": 0.0, "reward_rcm": 0.0, "reward_force": 0.0}
        else:
            base = {"reward_progress": W_PROGRESS * (self._prev_tip_error_mm - mt["tip_error_mm"]),
                    "reward_tip": -W_TIP * mt["tip_error_mm"], "reward_rcm": -W_RCM * mt["rcm_error_mm"],
                    "reward_force": -W_FORCE * mt["scleral_force_mN"]}
            self._prev_tip_error_mm = mt["tip_error_mm"]
        base["reward_action"] = -W_ACTION * float(np.dot(a, a))
        base["reward_success"] = SUCCESS_BONUS if success else 0.0
        base["reward_fault"] = -FAULT_PENALTY if fault is not None else 0.0
        return base

    def _state_vector(self) -> np.ndarray:
        d = self.data
        q = d.qpos[self._jnt_qpos].tolist()
        qd = d.qvel[self._jnt_dof].tolist()
        t = [x * 1e3 for x in self._tip_eye_t]
        g = [x * 1e3 for x in self._goal_t]
        return np.array([q[0], q[1], q[2] * 1e3, q[3], qd[0], qd[1], qd[2] * 1e3, qd[3], *t, *g,
                         g[0] - t[0], g[1] - t[1], g[2] - t[2], *[x * 1e3 for x in self._rcm_eye_t],
                         *self._eye_rotvec.tolist()], dtype=np.float32)

    # ------------------------------------------------------------------ helpers for experts and tools
    def with_errors(self, errors: kin.AssemblyErrors) -> "RetinalReachIORBISEnv":
        """A new environment identical to this one but with other assembly errors."""
        return RetinalReachIORBISEnv(self.obs_mode, self.action_mode, self.render_mode, self.image_size,
                                     self.max_episode_steps, errors, self.eye, self.randomize_start)

    def model_hash(self) -> str:
        """A hash of the compiled model as built (before any reset moved the target site)."""
        return self._model_hash

