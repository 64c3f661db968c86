"""Two-arm Stewart-Gough + IODR tasks (Wei et al. 2007): ``vitreo/EyeRotation-TwoArm-v0`` and
``vitreo/RetinalReach-TwoArm-v0``.

Both run the scene of ``two_arm_model``: two Stewart-platform arms, each with a 60 mm cannula through its
own scleral incision and a pre-bent NiTi tube (the IODR), operating on a physically rotating eye (ball
joint with orbital stiffness and damping, trocar couplings). Arm 1 (index 0) carries the *primary* tool:
the last 12 state entries (the vitreo protocol) are its goal, goal - tip, RCM error and the eye's
rotation; arm 2 is the *secondary* tool.
"""

from __future__ import annotations

import hashlib
import math

import gymnasium as gym
import mujoco
import numpy as np

from vitreo.envs import common
from vitreo.envs import eye as eyemod
from vitreo.envs import two_arm_kinematics as kin
from vitreo.envs import two_arm_model as tm

CONTROL_HZ = 50  # policy rate over the 2 kHz physics (40 substeps; ``two_arm_model.PHYSICS_TIMESTEP_S``)
MAX_EPISODE_STEPS = 400  # 8 s of simulated time
# Full-scale speeds of the joint action mode (chosen; the paper gives no actuator speeds): legs 12 mm/s,
# cannula roll 90 deg/s, tube bending 45 deg/s.
LEG_SPEED_MAX_M_S = 12e-3
ROLL_SPEED_MAX_RAD_S = math.radians(90.0)
BEND_SPEED_MAX_RAD_S = math.radians(45.0)
TIP_SPEED_MAX_MM_S = 3.0  # full-scale tool-tip speed of the Cartesian modes (chosen)
EYE_SPEED_MAX_RAD_S = math.radians(8.0)  # full-scale eye angular speed (chosen: the cannula hubs then move < 10 mm/s)
DEPTH_SPEED_MAX_MM_S = 2.0  # full-scale common insertion speed of both tools in the eye task mode (chosen)
# Feedback gains of the environment's resolved-rate layer (chosen: a 50-100 ms time constant at 50 Hz)
RCM_GAIN = 20.0  # 1/s, cannula axis back onto (or to its force offset from) the incision
# The holding torque's split between the two incisions (chosen): the one with the smaller larger force
# (``two_arm_kinematics.trocar_offsets_for_torque``), so the larger of the two RCM errors it costs is
# smallest; the least-force split loads arm 1's incision up to 2.3 times arm 2's.
BALANCED_HOLDING_SPLIT = True
HOLD_GAIN = 10.0  # 1/s, a held tool tip back to its hold point in the eye
STEADY_GAIN = 10.0  # 1/s, eye rotation back to its rest orientation when the eye is steadied
# Row weights of eq. (32) in the weighted least squares (chosen): tip velocities [m/s] weight 1, Euler
# rates [rad/s] 5 mm (so 0.1 rad/s counts like 0.5 mm/s; the primary's orientation is left freer,
# 0.5 mm), the incision constraints 10 (they must hold first).
W_ROW_TIP, W_ROW_EULER, W_ROW_EULER_PRIMARY, W_ROW_RCM = 1.0, 5e-3, 5e-4, 10.0
# Eye task: the tips are not held rigidly to the retina (turning the tools with the eye about its centre
# would swing the cannula hubs by ~26 mm, far beyond Table I's strokes); their rows get a small weight, so
# the cannulas mostly translate with their incisions (chosen).
W_ROW_TIP_EYE_TASK = 2e-2
# Joint weights of the least-norm resolution (chosen): 1 rad/s of an IODR joint costs like 5 mm/s of a leg.
JOINT_WEIGHTS = np.array(([1.0] * 6 + [200.0, 200.0]) * 2)
# Leg-limit avoidance (chosen): a leg closer than LEG_LIMIT_MARGIN_M to a Table I limit gets a secondary row
# asking it to move back at LEG_LIMIT_GAIN times its intrusion into the margin, weighted W_ROW_LEG_LIMIT
# (between the eye task's tip rows and the incision rows), so the redundancy of the two arms keeps the legs
# off their end stops instead of stopping them there: a leg held at a limit leaves its platform 5 DoF and
# the eye task poorly conditioned (the eye then stalls or slips).
LEG_LIMIT_MARGIN_M = 3e-3
LEG_LIMIT_GAIN = 2.0  # 1/s
W_ROW_LEG_LIMIT = 0.2
START_TILT_NOISE_RAD = math.radians(2.0)  # start randomization: each cannula tilted about its incision
START_ROLL_NOISE_RAD = math.radians(10.0)  # ... rolled
START_BEND_NOISE_RAD = math.radians(5.0)  # ... and its tube bent, all uniform in ±

# Reward weights (chosen, as in the reference environment): potential-based progress, small per-step
# distance term, RCM error and scleral force at their cost, a success bonus and a fault penalty larger
# than any progress a reckless policy could collect.
W_PROGRESS, W_TIP, W_RCM, W_FORCE, W_ACTION = 1.0, 0.01, 1.0, 0.005, 0.01
SUCCESS_BONUS, FAULT_PENALTY = 10.0, 20.0

_ARM_LABELS = []
for _i in (1, 2):
    _ARM_LABELS += [f"arm{_i}_leg{j}_mm" for j in range(1, 7)]
for _i in (1, 2):
    _ARM_LABELS += [f"arm{_i}_roll_rad", f"arm{_i}_bend_rad"]
for _i in (1, 2):
    _ARM_LABELS += [f"arm{_i}_platform_{c}_mm" for c in "xyz"] + [f"arm{_i}_platform_rotvec_{c}_rad" for c in "xyz"]
STATE_LABELS = tuple(
    _ARM_LABELS
    + [f"eye_angvel_{c}_rad_s" for c in "xyz"]
    + [f"tip2_{c}_mm" for c in "xyz"] + [f"tip2_to_goal2_{c}_mm" for c in "xyz"] + [f"rcm2_err_{c}_mm" for c in "xyz"]
    + [f"view_target_{c}_mm" for c in "xyz"] + [f"eye_goal_rotvec_{c}_rad" for c in "xyz"]
    + [f"tip_{c}_mm" for c in "xyz"]
    + [f"goal_{c}_mm" for c in "xyz"] + [f"tip_to_goal_{c}_mm" for c in "xyz"] + [f"rcm_err_{c}_mm" for c in "xyz"]
    + [f"eye_rotvec_{c}_rad" for c in "xyz"]
)
I_LEGS, I_QS, I_PLAT, I_EYEVEL = slice(0, 12), slice(12, 16), slice(16, 28), slice(28, 31)
I_TIP2, I_TIP2_GOAL, I_RCM2, I_VIEW, I_EYEGOAL, I_TIP = (slice(31, 34), slice(34, 37), slice(37, 40),
                                                        slice(40, 43), slice(43, 46), slice(46, 49))
I_GOAL, I_TIP_GOAL, I_RCM, I_EYEROT = slice(49, 52), slice(52, 55), slice(55, 58), slice(58, 61)

TIP_ACTION_NAMES = ("tip_vx_norm", "tip_vy_norm", "tip_vz_norm")
JOINT_ACTION_NAMES = tuple([f"arm{i}_leg{j}_vel_norm" for i in (1, 2) for j in range(1, 7)]
                           + [f"arm{i}_{n}_vel_norm" for i in (1, 2) for n in ("roll", "bend")])
# joint action order: legs of arm 1, legs of arm 2, (roll, bend) of arm 1, (roll, bend) of arm 2
JOINT_SPEED_MAX = np.array([LEG_SPEED_MAX_M_S] * 12 + [ROLL_SPEED_MAX_RAD_S, BEND_SPEED_MAX_RAD_S] * 2)


def joint_action_to_rates(qd_action_order: np.ndarray) -> np.ndarray:
    """Joint-action order (legs 1, legs 2, IODR 1, IODR 2) -> eq. (32) order (legs 1, IODR 1, legs 2, IODR 2)."""
    a = np.asarray(qd_action_order, float)
    return np.concatenate([a[0:6], a[12:14], a[6:12], a[14:16]])


def rates_to_joint_action(qd_h: np.ndarray) -> np.ndarray:
    """Inverse of :func:`joint_action_to_rates`."""
    q = np.asarray(qd_h, float)
    return np.concatenate([q[0:6], q[8:14], q[6:8], q[14:16]])


def view_angle(target_eye: np.ndarray, eye_rot: np.ndarray) -> float:
    """Angle [rad] between the retinal point's direction (from the eye centre, world) and the microscope's
    line of sight (-z_W): 0 is the centre of the view."""
    d = eye_rot @ np.asarray(target_eye, float)
    return math.acos(max(-1.0, min(1.0, -float(d[2]) / float(np.linalg.norm(d)))))


def is_visible_rotated(eye: eyemod.EyeParams, target_eye: np.ndarray, eye_rot: np.ndarray) -> bool:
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


def compose_rates(setup: kin.TwoArmSetup, eye: eyemod.EyeParams, poses, eye_rot: np.ndarray,
                  tip_vel: tuple[np.ndarray, np.ndarray], w_e: np.ndarray, primary_free_orientation: bool,
                  prescribed: dict[int, float] | None = None, tip_row_weight: float = W_ROW_TIP) -> np.ndarray:
    """Eq. (32) resolved rates (16, eq. 32 order) for desired tip velocities (world frame, relative to the
    retina under each tip) and eye angular velocity ``w_e``, with the incision feedback: each cannula axis is
    driven towards the incision plus the offset whose scleral force holds the eye's current rotation
    against the orbit (:func:`two_arm_kinematics.trocar_offsets_for_torque`).

    Joint speeds are then scaled uniformly into their limits; a leg that would pass a Table I limit (or a
    tube its bending range) is held and the system solved again without it, so the incision constraints
    keep priority over the tip motions."""
    incisions = setup.incisions @ eye_rot.T
    arms = [(g, p, r, q) for g, (p, r, q) in zip(setup.arms, poses)]
    r_q = [kin.arm_frames(g, p, r, None).r_q for g, p, r, _ in arms]
    torque = eye.stiffness_nm_per_rad * kin.matrix_to_rotvec(eye_rot)
    offs = kin.trocar_offsets_for_torque(r_q, incisions, torque, eye.sclera_stiffness_n_per_m,
                                         balanced=BALANCED_HOLDING_SPLIT)
    rcm_v = np.zeros((2, 3))
    for i, (g, p, r, _) in enumerate(arms):
        f = kin.arm_frames(g, p, r, None)
        z = f.r_q[:, 2]
        w = incisions[i] + offs[i] - f.q
        rcm_v[i] = RCM_GAIN * (w - z * float(w @ z))
    tw = np.zeros((2, 6))
    tw[0, :3], tw[1, :3] = tip_vel
    rw = np.array([tip_row_weight] * 3 + [W_ROW_EULER_PRIMARY if primary_free_orientation else W_ROW_EULER] * 2
                  + [tip_row_weight] * 3 + [W_ROW_EULER] * 2 + [W_ROW_RCM] * 4)
    legs = np.concatenate([kin.stewart_inverse_kinematics(g, p, r) for g, p, r, _ in arms])
    q_s = np.concatenate([q for _, _, _, q in arms])
    extra = leg_limit_rows(legs)
    fixed = dict(prescribed or {})
    for _ in range(4):
        qd = kin.resolved_rates(arms, incisions, tw, w_e, rcm_v, rw, fixed, joint_weights=JOINT_WEIGHTS,
                                extra_rows=extra)
        qd = scale_to_speed_limits(qd)
        blocked = limit_violations(qd, legs, q_s)
        if not blocked:
            return qd
        fixed.update(dict.fromkeys(blocked, 0.0))
    qd[blocked] = 0.0
    return qd


def leg_limit_rows(legs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Secondary rows (eq. 32 order) pushing every leg within ``LEG_LIMIT_MARGIN_M`` of a Table I limit
    back into its range; ``None`` when all legs are clear."""
    lo, hi = np.tile(kin.LEG_MIN_M, 2), np.tile(kin.LEG_MAX_M, 2)
    rows, rates = [], []
    for n in range(12):
        push = max(0.0, lo[n] + LEG_LIMIT_MARGIN_M - legs[n]) - max(0.0, legs[n] - (hi[n] - LEG_LIMIT_MARGIN_M))
        if push != 0.0:
            row = np.zeros(16)
            row[8 * (n // 6) + n % 6] = 1.0
            rows.append(row)
            rates.append(LEG_LIMIT_GAIN * push)
    if not rows:
        return None
    return np.array(rows), np.array(rates), np.full(len(rows), W_ROW_LEG_LIMIT)


def scale_to_speed_limits(qd_h: np.ndarray) -> np.ndarray:
    """Scale eq. (32) rates uniformly into the joint speed limits, so the motion keeps its direction."""
    s = float(np.max(np.abs(qd_h) / joint_action_to_rates(JOINT_SPEED_MAX)))
    return qd_h / s if s > 1.0 else qd_h


def limit_violations(qd_h: np.ndarray, legs: np.ndarray, q_s: np.ndarray) -> list[int]:
    """Indices (eq. 32 order) of joints at a limit commanded further: a leg at Table I's minimum or maximum,
    a tube at the end of its bending range."""
    out = []
    for i in range(2):
        for j in range(6):
            k, lj = 8 * i + j, legs[6 * i + j]
            if (lj >= kin.LEG_MAX_M[j] and qd_h[k] > 0) or (lj <= kin.LEG_MIN_M[j] and qd_h[k] < 0):
                out.append(k)
        k, b = 8 * i + 7, q_s[2 * i + 1]
        if (b >= tm.BEND_RANGE_RAD[1] and qd_h[k] > 0) or (b <= tm.BEND_RANGE_RAD[0] and qd_h[k] < 0):
            out.append(k)
    return out


def limit_joint_rates(qd_h: np.ndarray, legs: np.ndarray, q_s: np.ndarray) -> np.ndarray:
    """Stop every joint at a limit that is commanded further (the raw joint mode)."""
    qd = np.array(qd_h, float)
    qd[limit_violations(qd, legs, q_s)] = 0.0
    return qd


class _TwoArmEnv(common.MicroscopeEnvMixin, gym.Env):
    """Shared machinery of the two-arm tasks (see the subclasses for the task documentation)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}
    STATE_LABELS = STATE_LABELS
    robot = "two_arm"
    DEFAULT_ACTION_MODE = "task"
    TASK_ACTION_NAMES: tuple[str, ...] = ()
    TIP_ROW_WEIGHT = W_ROW_TIP
    ACTION_NAMES: dict[str, tuple[str, ...]] = {}

    def __init__(self, obs_mode: str = "state", action_mode: str | None = None, render_mode: str | None = None,
                 image_size: int = 128, max_episode_steps: int = MAX_EPISODE_STEPS,
                 eye: eyemod.EyeParams | None = None, randomize_start: bool = True) -> None:
        action_mode = action_mode or self.DEFAULT_ACTION_MODE
        if obs_mode not in ("state", "pixels"):
            raise ValueError(f"obs_mode must be 'state' or 'pixels', got {obs_mode!r}")
        if action_mode not in ("task", "tip", "joint"):
            raise ValueError(f"action_mode must be 'task', 'tip' or 'joint', got {action_mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if max_episode_steps < 1:
            raise ValueError("max_episode_steps must be at least 1")
        if eye is not None and len(eye.trocar_azimuths_rad) != 2:
            raise ValueError("the two-arm robot needs an eye with exactly two trocars")
        self.obs_mode, self.action_mode, self.render_mode = obs_mode, action_mode, render_mode
        self.image_size, self.max_episode_steps = int(image_size), int(max_episode_steps)
        self.randomize_start = randomize_start
        self.config = tm.TwoArmConfig(offscreen_size=max(256, self.image_size), **({"eye": eye} if eye else {}))
        self.eye = self.config.eye
        self.setup = self.config.setup
        self.model = tm.build_model(self.config)
        self.data = mujoco.MjData(self.model)
        buf = np.empty(mujoco.mj_sizeModel(self.model), dtype=np.uint8)
        mujoco.mj_saveModel(self.model, None, buf)
        self._model_hash = hashlib.sha256(buf.tobytes()).hexdigest()[:16]
        self.control_dt = 1.0 / CONTROL_HZ
        self.n_substeps = int(round(self.control_dt / self.model.opt.timestep))

        m = self.model
        self._eye_qpos = m.joint("eye_ball").qposadr[0]
        self._eye_dof = m.joint("eye_ball").dofadr[0]
        self._eye_body = m.body("eye").id
        self._key_home = m.key("home").id
        self._target_site = m.site("target").id
        self._tool_bodies = [m.body(f"arm{i}_tool").id for i in range(2)]
        self._tool_body = self._tool_bodies[0]
        self._platform_bodies = [m.body(f"arm{i}_platform").id for i in range(2)]
        self._tip_sites = [m.site(f"arm{i}_tip").id for i in range(2)]
        self._trocar_sites = [m.site(f"trocar{i}").id for i in range(2)]
        self._chain_qpos = [[m.joint(f"arm{i}_{n}").qposadr[0] for n in tm.PLATFORM_JOINTS] for i in range(2)]
        self._act_ids = [[m.actuator(f"arm{i}_{n}").id for n in (*tm.PLATFORM_JOINTS, "roll", "bend")] for i in range(2)]
        self._roll_qpos = [m.joint(f"arm{i}_roll").qposadr[0] for i in range(2)]
        self._bend_qpos = [m.joint(f"arm{i}_bend").qposadr[0] for i in range(2)]
        self._axial_qpos = [m.joint(f"trocar{i}_axial").qposadr[0] for i in range(2)]
        self._lat = [(m.joint(f"trocar{i}_lat_x").qposadr[0], m.joint(f"trocar{i}_lat_x").dofadr[0]) for i in range(2)]
        self._home_rot = [g.home_platform()[1] for g in self.setup.arms]
        self.eye_center = np.zeros(3)
        self.rcm_world = self.eye.trocar_positions()[0].copy()

        n_act = {"task": 4, "tip": 3, "joint": 16}[action_mode]
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        state_space = gym.spaces.Box(-np.inf, np.inf, shape=(len(STATE_LABELS),), dtype=np.float32)
        if obs_mode == "state":
            self.observation_space = state_space
        else:
            self.observation_space = gym.spaces.Dict({
                "state": state_space,
                "pixels": gym.spaces.Box(0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8)})
        self._renderer: common.MicroscopeRenderer | None = None
        self.target_eye = np.zeros(3)
        self.goal_eye = np.zeros(3)
        self.goal2_eye = np.zeros(3)
        self.eye_goal_rot = np.eye(3)
        self._steps = 0
        self._warn0 = 0
        self._metrics: dict[str, float] = {}
        self._eye_rot = np.eye(3)
        self._tip_eye = np.zeros(3)
        self._prev_progress = 0.0

    # ------------------------------------------------------------------ task hooks
    def _sample_task(self, options: dict) -> None:
        raise NotImplementedError

    def _progress_value(self) -> float:
        raise NotImplementedError

    def _task_success(self) -> bool:
        raise NotImplementedError

    def _task_velocities(self, a: np.ndarray):
        """(primary tip velocity [m/s, world], secondary tip velocity, w_e, prescribed joint rates)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        m, d = self.model, self.data
        mujoco.mj_resetDataKeyframe(m, d, self._key_home)
        if self.randomize_start:
            for i, (p, r, q_s) in enumerate(tm.start_pose(self.config)):
                g, inc = self.setup.arms[i], self.setup.incisions[i]
                f = kin.arm_frames(g, p, r, None)
                tilt = kin.rotvec_to_matrix(self.np_random.uniform(-1, 1, 3) * START_TILT_NOISE_RAD)
                n_new = inc + tilt @ (f.n - inc)
                p2, r2 = kin.platform_pose_for_cannula(g, n_new, tilt @ f.r_q[:, 2])
                q_s = q_s + np.array([self.np_random.uniform(-1, 1) * START_ROLL_NOISE_RAD,
                                      self.np_random.uniform(-1, 1) * START_BEND_NOISE_RAD])
                tm.set_arm_state(m, d, self.config, i, p2, r2, q_s)
        mujoco.mj_forward(m, d)
        self._read_kinematics()
        self._sample_task(options)
        m.site_pos[self._target_site] = self.target_eye
        mujoco.mj_forward(m, d)
        self._steps = 0
        self._warn0 = common.warning_count(d)
        self._update_metrics()
        self._prev_progress = self._progress_value()
        return self._observation(), self._info({}, None)

    def step(self, action):
        a = common.check_action(action, self.action_space.shape)
        d = self.data
        qd_h = self._rates_from_action(a)
        for i in range(2):
            rates = tm.platform_chain_rates(self.setup.arms[i], d.qpos[self._chain_qpos[i]],
                                            self._platform_twist(i, qd_h[8 * i:8 * i + 6]))
            ids = self._act_ids[i]
            d.ctrl[ids[:6]] = rates
            d.ctrl[ids[6]] = qd_h[8 * i + 6]
            d.ctrl[ids[7]] = qd_h[8 * i + 7] / (2 * tm.N_TUBE_LINKS)
        mujoco.mj_step(self.model, d, nstep=self.n_substeps)
        self._steps += 1

        warn = common.warning_count(d)
        if warn != self._warn0:
            self._warn0 = warn
            fault = common.FAULT_INSTABILITY if common.state_is_finite(d) else common.FAULT_NON_FINITE
        elif not common.state_is_finite(d):
            fault = common.FAULT_NON_FINITE
        else:
            self._read_kinematics()
            self._update_metrics()
            fault = None if math.isfinite(sum(self._metrics.values())) else common.FAULT_NON_FINITE
            fault = fault or self._safety_fault()
        if fault in (common.FAULT_INSTABILITY, common.FAULT_NON_FINITE):
            self._metrics = dict.fromkeys(self._metrics, float("nan"))
        success = fault is None and self._task_success()
        terms = self._reward_terms(a, success, fault)
        reward = float(sum(terms.values()))
        terminated = success or fault is not None
        truncated = (not terminated) and self._steps >= self.max_episode_steps
        obs = self._observation() if fault is None else self._safe_observation()
        return obs, reward, terminated, truncated, self._info(terms, fault, success)

    def model_hash(self) -> str:
        return self._model_hash

    # ------------------------------------------------------------------ internals
    def _read_kinematics(self) -> None:
        """Arm poses (platform pose from MuJoCo, IODR joints), eye rotation, tips in the eye frame."""
        d = self.data
        eye_quat = d.qpos[self._eye_qpos:self._eye_qpos + 4]
        self._eye_rot = common.quat_to_mat(eye_quat)
        self._eye_rotvec = common.quat_to_rotvec(eye_quat)
        self.poses = []
        for i in range(2):
            p = d.xpos[self._platform_bodies[i]].copy()
            r = d.xmat[self._platform_bodies[i]].reshape(3, 3).copy()
            q_s = np.array([d.qpos[self._roll_qpos[i]], d.qpos[self._bend_qpos[i]] * 2 * tm.N_TUBE_LINKS])
            self.poses.append((p, r, q_s))
        self._tips_eye = [(d.site_xpos[s] - d.xpos[self._eye_body]) @ self._eye_rot for s in self._tip_sites]
        self._tip_eye = self._tips_eye[0]
        self._legs = np.concatenate([kin.stewart_inverse_kinematics(g, p, r)
                                     for g, (p, r, _) in zip(self.setup.arms, self.poses)])
        self._q_s = np.concatenate([q for _, _, q in self.poses])

    def _platform_twist(self, i: int, qd_legs: np.ndarray) -> np.ndarray:
        p, r, _ = self.poses[i]
        return np.linalg.solve(kin.stewart_jacobian(self.setup.arms[i], p, r), qd_legs)  # eq. (1) inverted

    def _rates_from_action(self, a: np.ndarray) -> np.ndarray:
        if self.action_mode == "joint":
            qd = joint_action_to_rates(a * JOINT_SPEED_MAX)
            return limit_joint_rates(qd, self._legs, self._q_s)
        if self.action_mode == "tip":
            v1 = self._eye_rot @ (a * TIP_SPEED_MAX_MM_S * 1e-3)
            v2 = self._hold_velocity(1)
            w_e = -STEADY_GAIN * self._eye_rotvec
            qd = compose_rates(self.setup, self.eye, self.poses, self._eye_rot, (v1, v2), w_e, True)
        else:
            v1, v2, w_e, prescribed = self._task_velocities(a)
            qd = compose_rates(self.setup, self.eye, self.poses, self._eye_rot, (v1, v2), w_e, True, prescribed,
                               self.TIP_ROW_WEIGHT)
        return qd

    def _hold_velocity(self, i: int) -> np.ndarray:
        """World velocity that brings tool ``i``'s tip back to its hold point in the eye."""
        goal = self.goal_eye if i == 0 else self.goal2_eye
        return self._eye_rot @ (HOLD_GAIN * (goal - self._tips_eye[i]))

    def _update_metrics(self) -> None:
        d = self.data
        rcm_vecs, forces, depths = [], [], []
        k, c = self.eye.sclera_stiffness_n_per_m, self.eye.sclera_damping_ns_per_m
        for i in range(2):
            axis = d.xmat[self._tool_bodies[i]].reshape(3, 3)[:, 2]
            w = d.site_xpos[self._trocar_sites[i]] - d.xpos[self._tool_bodies[i]]
            rcm_vecs.append((w - (w @ axis) * axis) @ self._eye_rot)
            (lq, lv) = self._lat[i]
            forces.append(math.hypot(k * d.qpos[lq] + c * d.qvel[lv], k * d.qpos[lq + 1] + c * d.qvel[lv + 1]) * 1e3)
            depths.append(float(d.qpos[self._axial_qpos[i]]) * 1e3)
        self._rcm_vecs_eye = rcm_vecs
        self._rcm_vec_eye = rcm_vecs[0]
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_SITE, self._tip_sites[0], vel, 0)
        self._eye_angvel = d.qvel[self._eye_dof:self._eye_dof + 3].copy()
        rcm = [float(np.linalg.norm(v)) * 1e3 for v in rcm_vecs]
        self._metrics = {
            "tip_error_mm": float(np.linalg.norm(self.goal_eye - self._tips_eye[0])) * 1e3,
            "tip2_error_mm": float(np.linalg.norm(self.goal2_eye - self._tips_eye[1])) * 1e3,
            "rcm_error_mm": max(rcm),
            "rcm_error_arm1_mm": rcm[0],
            "rcm_error_arm2_mm": rcm[1],
            "scleral_force_mN": max(forces),
            "scleral_force_arm1_mN": forces[0],
            "scleral_force_arm2_mN": forces[1],
            "tip_speed_mm_s": float(np.linalg.norm(vel[3:])) * 1e3,
            "eye_rotation_deg": math.degrees(float(np.linalg.norm(self._eye_rotvec))),
            "eye_speed_deg_s": math.degrees(float(np.linalg.norm(self._eye_angvel))),
            "tip_radius_mm": max(float(np.linalg.norm(t)) for t in self._tips_eye) * 1e3,
            "trocar_depth_mm": min(depths),
            "leg_limit_margin_mm": float(np.min(np.minimum(self._legs - np.tile(kin.LEG_MIN_M, 2),
                                                           np.tile(kin.LEG_MAX_M, 2) - self._legs))) * 1e3,
        }
        self._task_metrics()

    def _task_metrics(self) -> None:
        pass

    def _reward_terms(self, a: np.ndarray, success: bool, fault: str | None) -> dict[str, float]:
        mt = self._metrics
        if not math.isfinite(mt["tip_error_mm"]):
            base = {"reward_progress": 0.0, "reward_tip": 0.0, "reward_rcm": 0.0, "reward_force": 0.0}
        else:
            prog = self._progress_value()
            base = {"reward_progress": W_PROGRESS * (self._prev_progress - prog),
                    "reward_tip": -W_TIP * prog, "reward_rcm": -W_RCM * mt["rcm_error_mm"],
                    "reward_force": -W_FORCE * mt["scleral_force_mN"]}
            self._prev_progress = prog
        base["reward_action"] = -W_ACTION * float(np.dot(a, a))
        base["reward_success"] = SUCCESS_BONUS if success else 0.0
        base["reward_fault"] = -FAULT_PENALTY if fault is not None else 0.0
        return base

    def _state_vector(self) -> np.ndarray:
        s = np.zeros(len(STATE_LABELS))
        s[I_LEGS] = self._legs * 1e3
        s[I_QS] = self._q_s
        for i, (p, r, _) in enumerate(self.poses):
            s[16 + 6 * i:19 + 6 * i] = p * 1e3
            s[19 + 6 * i:22 + 6 * i] = kin.matrix_to_rotvec(r @ self._home_rot[i].T)
        s[I_EYEVEL] = self._eye_angvel
        s[I_TIP2] = self._tips_eye[1] * 1e3
        s[I_TIP2_GOAL] = (self.goal2_eye - self._tips_eye[1]) * 1e3
        s[I_RCM2] = self._rcm_vecs_eye[1] * 1e3
        s[I_VIEW] = self.target_eye * 1e3
        s[I_EYEGOAL] = kin.matrix_to_rotvec(self.eye_goal_rot)
        s[I_TIP] = self._tips_eye[0] * 1e3
        s[I_GOAL] = self.goal_eye * 1e3
        s[I_TIP_GOAL] = (self.goal_eye - self._tips_eye[0]) * 1e3
        s[I_RCM] = self._rcm_vecs_eye[0] * 1e3
        s[I_EYEROT] = self._eye_rotvec
        return s.astype(np.float32)

    def _fixed_target(self, options: dict) -> np.ndarray | None:
        if "target" in options:
            t = np.asarray(options["target"], dtype=float)
            if t.shape != (3,) or not np.isfinite(t).all() or np.linalg.norm(t) == 0:
                raise ValueError(f"options['target'] must be a finite non-zero eye-frame point (3,), got {t!r}")
            return t / np.linalg.norm(t) * self.eye.retina_radius_m
        if "target_angles" in options:
            th, ph = options["target_angles"]
            return eyemod.retina_point(self.eye, th, ph)
        return None


# ====================================================================================================


RETINAL_STANDOFF_MM = 0.5  # the tip stops 0.5 mm above the target (as in the iORBIS task)
SUCCESS_TIP_ERROR_MM = 0.05
SUCCESS_SPEED_MM_S = 0.2  # "at rest" (as in the iORBIS task)
TARGET_PATCH_DEG = 20.0  # section II-C 4): a ±20 deg working area around a retinal point
# The patch is centred on the scan centre of section IV ([5 pi/6, 7 pi/4]: 30 deg from the posterior pole
# at azimuth 315 deg, eye-frame retinal angles (pi/6, 7 pi/4)); only points the microscope sees are drawn.
TARGET_PATCH_CENTER = (math.pi - kin.SCAN_CENTER_RAD[0], kin.SCAN_CENTER_RAD[1])


class RetinalReachTwoArmEnv(_TwoArmEnv):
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
    (128), ``max_episode_steps`` (400), ``eye`` (:class:`~vitreo.envs.eye.EyeParams` with two trocars; the
    Wei eye by default), ``randomize_start`` (True).
    """

    TASK_ACTION_NAMES = ("tip_vx_norm", "tip_vy_norm", "tip_vz_norm", "bend_vel_norm")
    ACTION_NAMES = {"task": TASK_ACTION_NAMES, "tip": TIP_ACTION_NAMES, "joint": JOINT_ACTION_NAMES}

    def _sample_task(self, options: dict) -> None:
        t = self._fixed_target(options)
        if t is None:
            t = eyemod.sample_retinal_targets(self.eye, self.np_random, 1, math.radians(TARGET_PATCH_DEG),
                                              center=TARGET_PATCH_CENTER)[0]
        self.target_eye = t
        self.goal_eye = eyemod.standoff_point(self.eye, t, RETINAL_STANDOFF_MM * 1e-3)
        self.goal2_eye = self._tips_eye[1].copy()
        self.eye_goal_rot = np.eye(3)

    def _progress_value(self) -> float:
        return self._metrics["tip_error_mm"]

    def _task_success(self) -> bool:
        mt = self._metrics
        return mt["tip_error_mm"] <= SUCCESS_TIP_ERROR_MM and mt["tip_speed_mm_s"] <= SUCCESS_SPEED_MM_S

    def _task_velocities(self, a: np.ndarray):
        v1 = self._eye_rot @ (a[:3] * TIP_SPEED_MAX_MM_S * 1e-3)
        return v1, self._hold_velocity(1), -STEADY_GAIN * self._eye_rotvec, {7: float(a[3]) * BEND_SPEED_MAX_RAD_S}


# ====================================================================================================

VIEW_TARGET_POLAR_DEG = (45.0, 55.0)  # peripheral targets, out of view at rest (visible up to ~32 deg)
VIEW_AIM_DEG = 25.0  # the eye turns the target to 25 deg from the line of sight: 20-30 deg of rotation
SUCCESS_ROTATION_ERROR_DEG = 1.0  # eye within 1 deg of the goal orientation (chosen)
SUCCESS_EYE_SPEED_DEG_S = 1.0  # ... and at rest (chosen)
# The target's azimuth: the inferior half of the retina (azimuth 180-360 deg, y_W superior), the far side
# from the two superior incisions (chosen: there the cannulas push the eye without crossing the cornea).
VIEW_TARGET_AZIMUTH_RAD = (math.pi, 2 * math.pi)


def eye_goal_rotation(target_eye: np.ndarray, aim_rad: float) -> np.ndarray:
    """The rotation (about a horizontal axis) that turns the retinal point to ``aim_rad`` from the line of
    sight, in the plane of the point and the optical axis."""
    p = np.asarray(target_eye, float) / np.linalg.norm(target_eye)
    polar = math.acos(max(-1.0, min(1.0, -p[2])))
    axis = np.cross(p, [0.0, 0.0, -1.0])
    n = np.linalg.norm(axis)
    if n < 1e-12:
        return np.eye(3)
    return kin.rotvec_to_matrix(axis / n * (polar - aim_rad))


class EyeRotationTwoArmEnv(_TwoArmEnv):
    """Turn the eye with both tools in their incisions to bring a peripheral retinal target into view.

    **Task.** The two-armed robot of Wei et al. (2007) (see :class:`RetinalReachTwoArmEnv`) has both
    cannulas inserted through their incisions. A target is drawn in the peripheral retina, 45-55° from the
    posterior pole in the inferior half (azimuth 180-360°): at rest the microscope cannot see it through the
    pupil. The robot must rotate the eye in its orbit — 20-30°, about a horizontal axis — until the target
    lies 25° from the line of sight (well inside the view), and hold it there, with both tools kept at
    their incisions and their tips inside the vitreous (they are held towards their start points in the
    eye only weakly: the analytic expert ends 1.2 mm from them on average). The eye turns only physically: the
    cannulas push the incisions, against the orbit's stiffness (2.7e-3 N·m/rad), through the scleral
    coupling, near-rigid for this robot's eye (3000 N/m, ``two_arm_model.WEI_SCLERA_STIFFNESS_N_PER_M``:
    Wei et al.'s incision constraint is kinematic). Holding a 20-30° rotation takes 50-100 mN per
    incision, i.e. an offset of the cannula axis from the incision of up to about 0.04 mm (with the
    trocar pin's own give) — the price of turning an eye through its incisions.

    **Action space** (``action_mode``), ``Box(-1, 1)``:

    ==========  ===  ============================================================================
    mode        dim  meaning (×full scale)
    ==========  ===  ============================================================================
    ``task``    4    eye angular velocity, world frame (×8 °/s), and a common insertion speed of both
                     tools along their cannulas (×2 mm/s); resolved on eq. (32) with both tips held
                     relative to the retina and both cannulas at their incisions (the offset that
                     holds the eye against its orbit included) — the default
    ``tip``     3    arm-1 tip velocity relative to the retina (×3 mm/s), the eye steadied
    ``joint``   16   raw joint speeds as in :class:`RetinalReachTwoArmEnv`
    ==========  ===  ============================================================================

    **Observation**: as in :class:`RetinalReachTwoArmEnv` (61 entries); ``view_target_*`` is the retinal
    target and ``eye_goal_rotvec_*`` the rotation that brings it to 25° from the line of sight; arm 1's
    goal is its tip's start position in the eye (hold it).

    **Reward**: as in :class:`RetinalReachTwoArmEnv` but the progress term counts degrees of eye rotation
    error removed (+1/deg) and ``reward_tip`` is −0.01/deg remaining.

    **Starting state**: as in :class:`RetinalReachTwoArmEnv`; the target drawn uniformly by area in the
    peripheral band (``options={"target": xyz_eye_m}`` or ``{"target_angles": (theta, phi)}`` fixes it).

    **Episode end**: *terminated* on success (the eye within 1° of its goal orientation, slower than 1°/s,
    and the target visible through the rotated pupil) or on a fault (as in
    :class:`RetinalReachTwoArmEnv`). *Truncated* after ``max_episode_steps`` (400).

    **Info**: as in :class:`RetinalReachTwoArmEnv`, plus ``eye_rotation_error_deg``, ``view_angle_deg``
    (target from the line of sight) and ``target_visible`` (1.0 / 0.0).

    **Arguments**: as in :class:`RetinalReachTwoArmEnv`.
    """

    TASK_ACTION_NAMES = ("eye_wx_norm", "eye_wy_norm", "eye_wz_norm", "depth_vel_norm")
    GRID_TARGETS = False  # its targets are peripheral, out of view: the visible grid is no task for it
    ACTION_NAMES = {"task": TASK_ACTION_NAMES, "tip": TIP_ACTION_NAMES, "joint": JOINT_ACTION_NAMES}
    TIP_ROW_WEIGHT = W_ROW_TIP_EYE_TASK

    def _sample_task(self, options: dict) -> None:
        t = self._fixed_target(options)
        if t is None:
            lo, hi = (math.cos(math.radians(x)) for x in VIEW_TARGET_POLAR_DEG)
            th = math.acos(self.np_random.uniform(hi, lo))  # uniform by area in the band
            ph = self.np_random.uniform(*VIEW_TARGET_AZIMUTH_RAD)
            t = eyemod.retina_point(self.eye, th, ph)
        self.target_eye = t
        self.eye_goal_rot = eye_goal_rotation(t, math.radians(VIEW_AIM_DEG))
        self.goal_eye = self._tips_eye[0].copy()
        self.goal2_eye = self._tips_eye[1].copy()

    def _task_metrics(self) -> None:
        mt = self._metrics
        mt["eye_rotation_error_deg"] = math.degrees(float(np.linalg.norm(
            kin.matrix_to_rotvec(self.eye_goal_rot @ self._eye_rot.T))))
        mt["view_angle_deg"] = math.degrees(view_angle(self.target_eye, self._eye_rot))
        mt["target_visible"] = float(is_visible_rotated(self.eye, self.target_eye, self._eye_rot))

    def _progress_value(self) -> float:
        return self._metrics["eye_rotation_error_deg"]

    def _task_success(self) -> bool:
        mt = self._metrics
        return (mt["eye_rotation_error_deg"] <= SUCCESS_ROTATION_ERROR_DEG
                and mt["eye_speed_deg_s"] <= SUCCESS_EYE_SPEED_DEG_S and mt["target_visible"] > 0.5)

    def _task_velocities(self, a: np.ndarray):
        w_e = a[:3] * EYE_SPEED_MAX_RAD_S
        depth = float(a[3]) * DEPTH_SPEED_MAX_MM_S * 1e-3
        vs = []
        for i in range(2):
            g, (p, r, _) = self.setup.arms[i], self.poses[i]
            vs.append(self._hold_velocity(i) + depth * kin.arm_frames(g, p, r, None).r_q[:, 2])
            if depth != 0.0:  # inserting moves the hold point with the tip
                goal = self.goal_eye if i == 0 else self.goal2_eye
                goal += self._eye_rot.T @ (depth * self.control_dt * kin.arm_frames(g, p, r, None).r_q[:, 2])
        return vs[0], vs[1], w_e, None
