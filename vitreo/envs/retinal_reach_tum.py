"""``vitreo/RetinalReach-TUM-v0``: reach a retinal target with the TUM micromanipulator, whose RCM exists
only in software — a joint-space policy must keep it itself."""

from __future__ import annotations

import hashlib
import math

import gymnasium as gym
import mujoco
import numpy as np

from vitreo.envs import common
from vitreo.envs import eye as eyemod
from vitreo.envs import tum_kinematics as kin
from vitreo.envs import tum_model as tm

CONTROL_HZ = 50  # policy rate over the 1 kHz physics (20 substeps), as for iORBIS
MAX_EPISODE_STEPS = 400  # 8 s of simulated time
STANDOFF_MM = 0.5  # the tip stops 0.5 mm above the retinal target (as for iORBIS, issue #2)
SUCCESS_TIP_ERROR_MM = 0.05
SUCCESS_SPEED_MM_S = 0.2  # "at rest" (as for iORBIS)
TARGET_PATCH_DEG = 20.0  # targets in a ±20° patch around the posterior pole (as for iORBIS, issue #2)
TIP_SPEED_MAX_MM_S = 3.0  # full-scale tip speed of the "tip" action mode (chosen: below the 5 mm/s piezos)
# RCM gain of the "tip" mode's software fixture [1/s] (chosen): removes an RCM error with a 40 ms time
# constant, 2 control periods.
TIP_MODE_K_RCM = 25.0
# Start-state randomization (chosen): the tool axis turned about the trocar by up to ±3° in each of the
# paper's angles, the insertion ±1 mm — keeping the RCM exactly (closed-form IK).
START_ANGLE_NOISE_RAD = math.radians(3.0)
START_DEPTH_NOISE_M = 1e-3

# Reward weights: those of the iORBIS task (see retinal_reach_iorbis), so returns are comparable.
W_PROGRESS = 1.0
W_TIP = 0.01
W_RCM = 1.0
W_FORCE = 0.005
W_ACTION = 0.01
SUCCESS_BONUS = 10.0
FAULT_PENALTY = 20.0

STATE_LABELS = (
    "q1_mm", "q2_mm", "q3_mm", "q4_mm", "q5_mm",
    "q1_vel_mm_s", "q2_vel_mm_s", "q3_vel_mm_s", "q4_vel_mm_s", "q5_vel_mm_s",
    "tip_x_mm", "tip_y_mm", "tip_z_mm",
    "goal_x_mm", "goal_y_mm", "goal_z_mm",
    "tip_to_goal_x_mm", "tip_to_goal_y_mm", "tip_to_goal_z_mm",
    "rcm_err_x_mm", "rcm_err_y_mm", "rcm_err_z_mm",
    "eye_rotvec_x_rad", "eye_rotvec_y_rad", "eye_rotvec_z_rad",
)

ACTION_NAMES = {
    "joint": tuple(f"{n}_vel_norm" for n in kin.ACTUATOR_NAMES),
    "tip": ("tip_vx_norm", "tip_vy_norm", "tip_vz_norm"),
}


def resolve_tip_velocity(q: np.ndarray, trocar_b: np.ndarray, v_tip_b: np.ndarray, k_rcm: float,
                         g: kin.TumGeometry = kin.GEOM) -> np.ndarray:
    """Actuator velocities for a tip velocity (base frame) through the extended Jacobian (eq. 9).

    The tip velocity becomes task rates: ``x_dot = v_x``; the axis, pivoting about the RCM point
    ``p_rcm`` (the axis point closest to the trocar), turns at ``u_dot = (v - (v.u) u) / |tip - p_rcm|``,
    whence ``phi_dot, psi_dot``; the RCM rows ask for ``K_rcm (p_trocar - p_rcm)`` (eq. 10-11). Raises
    :class:`~vitreo.envs.tum_kinematics.AlgorithmicSingularityError` where ``J_ext`` is singular.
    """
    lam = float(kin.lambda_of_point(q, trocar_b, g))
    p_rcm = kin.rcm_point(q, lam, g)
    tip = kin.tip(q, g)
    u = kin.tool_axis(q, g)
    rho = max(float(np.linalg.norm(tip - p_rcm)), 1e-4)
    u_dot = (v_tip_b - (v_tip_b @ u) * u) / rho
    phi, psi = kin.angles(q, g)
    cs = math.cos(float(psi))
    du_dphi = np.array([math.sin(phi) * cs, -math.cos(phi) * cs, 0.0])
    rates = np.array([v_tip_b[0], (u_dot @ du_dphi) / (cs * cs), u_dot[2] / cs])
    rhs = np.concatenate([rates, k_rcm * (trocar_b - p_rcm)])
    jext = kin.extended_jacobian(q, lam, g)
    try:
        sol = np.linalg.solve(jext, rhs)
    except np.linalg.LinAlgError as exc:
        raise kin.AlgorithmicSingularityError("the extended Jacobian is singular") from exc
    return sol[:5]


class RetinalReachTUMEnv(common.MicroscopeEnvMixin, gym.Env):
    """Reach a retinal target with the TUM micromanipulator, keeping the RCM at the trocar in software.

    **Task.** The TUM hybrid parallel-serial micromanipulator (Nasseri et al.; five ±15 mm piezo linear
    actuators, inferred geometry in ``vitreo.envs.tum_kinematics``) holds a 23G instrument inserted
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

    With ``obs_mode="pixels"`` the observation is ``{"state": <the vector>, "pixels": uint8 (H, W, 3)}``,
    the microscope image (``image_size`` square, 128 by default, rendered off-screen on the CPU).

    Eye frame: origin at the eye centre, ``+z`` towards the cornea (see ``vitreo.envs.eye``); the world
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
    (None | "rgb_array"), ``image_size`` (128), ``max_episode_steps`` (400), ``eye``
    (:class:`~vitreo.envs.eye.EyeParams`), ``tilt_deg`` (base tilt about the paper's z, 20),
    ``eye_rotation_deg`` ((z, y) rest rotation of the eye, (0, 0)), ``eye_center_base_m`` (eye centre
    in the base frame; None: the default placement), ``home_target_angles`` (retinal (θ, φ) the home
    axis aims at; None: the posterior pole), ``home_depth_m`` (tip depth past the trocar at home, 6 mm),
    ``randomize_start`` (True). A placement whose home pose is
    beyond the actuators' travel is a ``ValueError``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}
    STATE_LABELS = STATE_LABELS
    ACTION_NAMES = ACTION_NAMES
    robot = "tum"

    def __init__(self, obs_mode: str = "state", action_mode: str = "joint", render_mode: str | None = None,
                 image_size: int = 128, max_episode_steps: int = MAX_EPISODE_STEPS,
                 eye: eyemod.EyeParams | None = None, tilt_deg: float = tm.DEFAULT_TILT_DEG,
                 eye_rotation_deg: tuple[float, float] = (0.0, 0.0),
                 eye_center_base_m: tuple[float, float, float] | None = None,
                 home_target_angles: tuple[float, float] | None = None,
                 home_depth_m: float = tm.HOME_DEPTH_M, randomize_start: bool = True) -> None:
        if obs_mode not in ("state", "pixels"):
            raise ValueError(f"obs_mode must be 'state' or 'pixels', got {obs_mode!r}")
        if action_mode not in ("joint", "tip"):
            raise ValueError(f"action_mode must be 'joint' or 'tip', got {action_mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if max_episode_steps < 1:
            raise ValueError("max_episode_steps must be at least 1")
        self.obs_mode, self.action_mode, self.render_mode = obs_mode, action_mode, render_mode
        self.image_size, self.max_episode_steps = int(image_size), int(max_episode_steps)
        self.randomize_start = randomize_start
        self.config = tm.TumConfig(tilt_deg=float(tilt_deg), eye_rotation_deg=tuple(eye_rotation_deg),
                                   eye_center_base_m=None if eye_center_base_m is None else tuple(eye_center_base_m),
                                   home_target_angles=None if home_target_angles is None else tuple(home_target_angles),
                                   home_depth_m=float(home_depth_m),
                                   offscreen_size=max(256, self.image_size), **({"eye": eye} if eye else {}))
        self.eye = self.config.eye
        self.geom = self.config.geom
        self.placement = tm.placement(self.config)
        self.model = tm.build_model(self.config)
        self.data = mujoco.MjData(self.model)
        buf = np.empty(mujoco.mj_sizeModel(self.model), dtype=np.uint8)
        mujoco.mj_saveModel(self.model, None, buf)
        self._model_hash = hashlib.sha256(buf.tobytes()).hexdigest()[:16]
        self.control_dt = 1.0 / CONTROL_HZ
        self.n_substeps = int(round(self.control_dt / self.model.opt.timestep))

        m = self.model
        adr = [m.joint(n).qposadr[0] for n in tm.JOINT_NAMES]
        if adr != list(range(adr[0], adr[0] + 5)):
            raise RuntimeError("the TUM joints must be consecutive in the compiled model")
        dof0 = m.joint(tm.JOINT_NAMES[0]).dofadr[0]
        self._jnt_qpos, self._jnt_dof = slice(adr[0], adr[0] + 5), slice(dof0, dof0 + 5)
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
        self.eye_center = np.zeros(3)
        self.rcm_world = self.placement.r_eye_w @ self.eye.trocar_positions()[0]
        self.vmax = np.full(5, kin.VMAX_M_S)
        g = self.geom
        # joints (y_A, alpha, z_B, beta, q5) -> actuators q1..q5 (the tendons)
        self._j2q = np.array([[1, g.b_a / 2, 0, 0, 0], [1, -g.b_a / 2, 0, 0, 0], [0, 0, 1, g.b_b / 2, 0],
                              [0, 0, 1, -g.b_b / 2, 0], [0, 0, 0, 0, 1.0]])

        n_act = 5 if action_mode == "joint" else 3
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
        self._eye_rot = np.eye(3)
        self._eye_rotvec = np.zeros(3)
        self._tip_vel = np.zeros(6)
        self._tip_eye = np.zeros(3)
        self._rcm_vec_eye = np.zeros(3)
        self._singular = False

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        m, d = self.model, self.data
        mujoco.mj_resetDataKeyframe(m, d, self._key_home)
        if "target" in options:
            target = np.asarray(options["target"], dtype=float)
            if target.shape != (3,) or not np.isfinite(target).all() or np.linalg.norm(target) == 0:
                raise ValueError(f"options['target'] must be a finite, non-zero eye-frame point (3,), got {target!r}")
            target = target / np.linalg.norm(target) * self.eye.retina_radius_m
        elif "target_angles" in options:
            th, ph = options["target_angles"]
            target = eyemod.retina_point(self.eye, th, ph)
        else:
            target = eyemod.sample_retinal_targets(self.eye, self.np_random, 1, math.radians(TARGET_PATCH_DEG))[0]
        self.target_eye = target
        self.goal_eye = eyemod.standoff_point(self.eye, target, STANDOFF_MM * 1e-3)
        m.site_pos[self._target_site] = target

        pl, g = self.placement, self.geom
        q = pl.q_home.copy()
        depth = self.config.home_depth_m
        if self.randomize_start:
            phi, psi = kin.angles(q, g)
            phi = phi + self.np_random.uniform(-START_ANGLE_NOISE_RAD, START_ANGLE_NOISE_RAD)
            psi = psi + self.np_random.uniform(-START_ANGLE_NOISE_RAD, START_ANGLE_NOISE_RAD)
            depth += self.np_random.uniform(-START_DEPTH_NOISE_M, START_DEPTH_NOISE_M)
            u = kin.axis_from_angles(phi, psi)
            q = kin.rcm_inverse_kinematics(pl.trocar_b, pl.trocar_b + depth * u, g)
        d.qpos[self._jnt_qpos] = tm.joints_from_actuators(q, g)
        d.act[:5] = q
        d.qpos[self._axial_qpos] = depth  # the trocar is on the axis, `depth` from the tip
        mujoco.mj_forward(m, d)
        self._steps = 0
        self._singular = False
        self._warn0 = common.warning_count(d)
        self._update_metrics()
        self._prev_tip_error_mm = self._metrics["tip_error_mm"]
        return self._observation(), self._info({}, None)

    def step(self, action):
        a = common.check_action(action, self.action_space.shape)
        m, d = self.model, self.data
        d.ctrl[:5] = self._actuator_velocity(a)
        mujoco.mj_step(m, d, nstep=self.n_substeps)
        self._steps += 1

        warn = common.warning_count(d)
        if warn != self._warn0:
            self._warn0 = warn
            fault = common.FAULT_INSTABILITY if common.state_is_finite(d) else common.FAULT_NON_FINITE
        else:
            mujoco.mj_forward(m, d)  # positions and velocities of the state after the step, not one substep before
            self._update_metrics()
            if not math.isfinite(self._metrics["tip_error_mm"] + self._metrics["scleral_force_mN"]):
                fault = common.FAULT_NON_FINITE
            else:
                fault = self._safety_fault()
        if fault in (common.FAULT_INSTABILITY, common.FAULT_NON_FINITE):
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
    def actuator_positions(self) -> np.ndarray:
        """``q1..q5`` [m] from the equivalent joints (the tendons' lengths, exact)."""
        return self._j2q @ self.data.qpos[self._jnt_qpos]

    def trocar_base(self) -> np.ndarray:
        """The trocar (incision) now, in the base frame [m] (it moves when the eye rotates)."""
        return self.placement.to_base(self.data.site_xpos[self._trocar_site])

    def _actuator_velocity(self, a: np.ndarray) -> np.ndarray:
        self._singular = False
        if self.action_mode == "joint":
            return a * self.vmax
        v_eye = a * (TIP_SPEED_MAX_MM_S * 1e-3)
        v_b = self.placement.r_wb.T @ (self._eye_rot @ v_eye)
        q = self.actuator_positions()
        try:
            qd = resolve_tip_velocity(q, self.trocar_base(), v_b, TIP_MODE_K_RCM, self.geom)
        except kin.AlgorithmicSingularityError:
            self._singular = True
            return np.zeros(5)
        scale = float(np.max(np.abs(qd) / self.vmax))
        return qd / scale if scale > 1.0 else qd

    def _update_metrics(self) -> None:
        d = self.data
        rot = d.xmat[self._eye_body].reshape(3, 3)
        self._eye_rot = rot.copy()
        mujoco.mju_quat2Vel(self._eye_rotvec, d.qpos[self._eye_qpos:self._eye_qpos + 4], 1.0)
        tip_w = d.site_xpos[self._tip_site]
        axis = d.xmat[self._tool_body][2::3]
        w = d.site_xpos[self._trocar_site] - tip_w
        rcm_vec_w = w - (w @ axis) * axis
        self._tip_eye = (tip_w - d.xpos[self._eye_body]) @ rot
        self._rcm_vec_eye = rcm_vec_w @ rot
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_SITE, self._tip_site, self._tip_vel, 0)
        lx, ly = d.qpos[self._lat_qpos].tolist()
        vx, vy = d.qvel[self._lat_dof].tolist()
        k, c = self.eye.sclera_stiffness_n_per_m, self.eye.sclera_damping_ns_per_m
        e = (self.goal_eye - self._tip_eye).tolist()
        q = self.actuator_positions()
        self._metrics = {
            "tip_error_mm": math.hypot(*e) * 1e3,
            "rcm_error_mm": math.hypot(*rcm_vec_w.tolist()) * 1e3,
            "scleral_force_mN": math.hypot(k * lx + c * vx, k * ly + c * vy) * 1e3,
            "tip_speed_mm_s": math.hypot(*self._tip_vel[3:].tolist()) * 1e3,
            "eye_rotation_deg": math.degrees(math.hypot(*self._eye_rotvec.tolist())),
            "tip_radius_mm": math.hypot(*self._tip_eye.tolist()) * 1e3,
            "trocar_depth_mm": float(d.qpos[self._axial_qpos]) * 1e3,
            "travel_margin_mm": float(kin.TRAVEL_M - np.max(np.abs(q))) * 1e3,
        }

    def _reward_terms(self, a: np.ndarray, success: bool, fault: str | None) -> dict[str, float]:
        mt = self._metrics
        if not math.isfinite(mt["tip_error_mm"]):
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

    def _info_extra(self, info: dict) -> None:
        if self._singular:
            info["singular"] = True

    def _state_vector(self) -> np.ndarray:
        d = self.data
        s = np.empty(len(STATE_LABELS))
        s[0:5] = self._j2q @ d.qpos[self._jnt_qpos] * 1e3
        s[5:10] = self._j2q @ d.qvel[self._jnt_dof] * 1e3
        s[10:13] = self._tip_eye * 1e3
        s[13:16] = self.goal_eye * 1e3
        s[16:19] = s[13:16] - s[10:13]
        s[19:22] = self._rcm_vec_eye * 1e3
        s[22:25] = self._eye_rotvec
        return s.astype(np.float32)

    def model_hash(self) -> str:
        """A hash of the compiled model as built (before any reset moved the target site)."""
        return self._model_hash
