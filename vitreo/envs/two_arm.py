"""The two-arm robot of Wei et al. (2007) as the environments see it: the scene, the state vector, the
action modes and the measurements both two-arm tasks share (:class:`TwoArmEnv`). The tasks are
``vitreo.envs.retinal_reach.RetinalReachTwoArmEnv`` and ``vitreo.envs.eye_rotation.EyeRotationTwoArmEnv``.

The scene (``vitreo.robots.two_arm.model``): two Stewart-platform arms, each with a 60 mm cannula through
its own scleral incision and a pre-bent NiTi tube (the IODR), operating on a physically rotating eye (ball
joint with orbital stiffness and damping, trocar couplings). Arm 1 (index 0) carries the *primary* tool:
the last 12 state entries (the vitreo protocol) are its goal, goal - tip, RCM error and the eye's
rotation; arm 2 is the *secondary* tool. Every velocity of the ``task`` and ``tip`` modes is resolved by
the robot's eq. (32) control law (``vitreo.robots.two_arm.control``).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from vitreo import eye as eyemod
from vitreo.envs import base
from vitreo.robots.two_arm import control as ctl
from vitreo.robots.two_arm import kinematics as kin
from vitreo.robots.two_arm import model as tm

TIP_SPEED_MAX_MM_S = 3.0  # full-scale tool-tip speed of the Cartesian modes (chosen)
START_TILT_NOISE_RAD = math.radians(2.0)  # start randomization: each cannula tilted about its incision
START_ROLL_NOISE_RAD = math.radians(10.0)  # ... rolled
START_BEND_NOISE_RAD = math.radians(5.0)  # ... and its tube bent, all uniform in ±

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




class TwoArmEnv(base.VitreoEnv):
    """The two-arm robot's part of its tasks (see the tasks for their documentation): scene, randomized
    start, action modes (``task`` through the task's ``_task_velocities``, ``tip``, ``joint``), the
    measurements of both tools and the 61-entry state vector."""

    STATE_LABELS = STATE_LABELS
    robot = "two_arm"
    DEFAULT_ACTION_MODE = "task"
    TIP_ROW_WEIGHT = ctl.W_ROW_TIP
    tip_speed_max = TIP_SPEED_MAX_MM_S * 1e-3  # m/s at full scale of the tip modes

    def __init__(self, eye: eyemod.EyeParams | None = None, **common) -> None:
        self._init_common(**common)
        if eye is not None and len(eye.trocar_azimuths_rad) != 2:
            raise ValueError("the two-arm robot needs an eye with exactly two trocars")
        self.config = tm.TwoArmConfig(offscreen_size=self.offscreen_size, **({"eye": eye} if eye else {}))
        self.eye = self.config.eye
        self.setup = self.config.setup
        self._init_model(tm.build_model(self.config))
        m = self.model
        self._tool_bodies = [m.body(f"arm{i}_tool").id for i in range(2)]
        self._tool_body = self._tool_bodies[0]
        self._platform_bodies = [m.body(f"arm{i}_platform").id for i in range(2)]
        self._tip_sites = [m.site(f"arm{i}_tip").id for i in range(2)]
        self._probes = [base.TrocarProbe(m, self.eye, i, self._tool_bodies[i], self._tip_sites[i], self._eye_body)
                        for i in range(2)]
        self._chain_qpos = [[m.joint(f"arm{i}_{n}").qposadr[0] for n in tm.PLATFORM_JOINTS] for i in range(2)]
        self._act_ids = [[m.actuator(f"arm{i}_{n}").id for n in (*tm.PLATFORM_JOINTS, "roll", "bend")]
                         for i in range(2)]
        self._roll_qpos = [m.joint(f"arm{i}_roll").qposadr[0] for i in range(2)]
        self._bend_qpos = [m.joint(f"arm{i}_bend").qposadr[0] for i in range(2)]
        self._home_rot = [g.home_platform()[1] for g in self.setup.arms]
        self.eye_center = np.zeros(3)
        self.rcm_world = self.eye.trocar_positions()[0].copy()
        self.goal2_eye = np.zeros(3)
        self.eye_goal_rot = np.eye(3)

    # ------------------------------------------------------------------ task hooks of the two-arm tasks
    def _sample_task(self, options: dict) -> None:
        """Set ``target_eye``, ``goal_eye``, ``goal2_eye`` and ``eye_goal_rot`` for the episode."""
        raise NotImplementedError

    def _task_velocities(self, a: np.ndarray):
        """``task`` mode: (primary tip velocity [m/s, world], secondary tip velocity, w_e, prescribed
        joint rates)."""
        raise NotImplementedError

    def _task_metrics(self) -> None:
        """Task-specific entries of ``_metrics`` (none by default)."""

    # ------------------------------------------------------------------ VitreoEnv hooks
    def _reset_episode(self, options: dict) -> None:
        m, d = self.model, self.data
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

    def _apply_action(self, a: np.ndarray) -> None:
        d = self.data
        qd_h = self._rates_from_action(a)
        for i in range(2):
            p, r, _ = self.poses[i]
            twist = ctl.platform_twist(self.setup.arms[i], p, r, qd_h[8 * i:8 * i + 6])
            rates = tm.platform_chain_rates(self.setup.arms[i], d.qpos[self._chain_qpos[i]], twist)
            ids = self._act_ids[i]
            d.ctrl[ids[:6]] = rates
            d.ctrl[ids[6]] = qd_h[8 * i + 6]
            d.ctrl[ids[7]] = qd_h[8 * i + 7] / (2 * tm.N_TUBE_LINKS)

    def _rates_from_action(self, a: np.ndarray) -> np.ndarray:
        if self.action_mode == "joint":
            qd = ctl.joint_action_to_rates(a * ctl.JOINT_SPEED_MAX)
            return ctl.limit_joint_rates(qd, self._legs, self._q_s)
        if self.action_mode == "tip":
            v1 = self._eye_rot @ (a * self.tip_speed_max)
            v2 = self._hold_velocity(1)
            w_e = -ctl.STEADY_GAIN * self._eye_rotvec
            return ctl.compose_rates(self.setup, self.eye, self.poses, self._eye_rot, (v1, v2), w_e, True)
        v1, v2, w_e, prescribed = self._task_velocities(a)
        return ctl.compose_rates(self.setup, self.eye, self.poses, self._eye_rot, (v1, v2), w_e, True, prescribed,
                                 self.TIP_ROW_WEIGHT)

    def _hold_velocity(self, i: int) -> np.ndarray:
        """World velocity that brings tool ``i``'s tip back to its hold point in the eye."""
        return ctl.hold_velocity(self._eye_rot, self.goal_eye if i == 0 else self.goal2_eye, self._tips_eye[i])

    def _read_kinematics(self) -> None:
        """Arm poses (platform pose from MuJoCo, IODR joints), eye rotation, tips in the eye frame."""
        d = self.data
        rot = self._read_eye()
        self.poses = []
        for i in range(2):
            p = d.xpos[self._platform_bodies[i]].copy()
            r = d.xmat[self._platform_bodies[i]].reshape(3, 3).copy()
            q_s = np.array([d.qpos[self._roll_qpos[i]], d.qpos[self._bend_qpos[i]] * 2 * tm.N_TUBE_LINKS])
            self.poses.append((p, r, q_s))
        measured = [pr.tip_and_rcm(d, rot) for pr in self._probes]
        self._tips_eye = [np.array(tip) for tip, _, _ in measured]
        self._rcm_vecs_eye = [np.array(rcm) for _, rcm, _ in measured]
        self._rcm_mm = [mm for _, _, mm in measured]
        self._tip_eye = self._tips_eye[0]
        self._legs = np.concatenate([kin.stewart_inverse_kinematics(g, p, r)
                                     for g, (p, r, _) in zip(self.setup.arms, self.poses)])
        self._q_s = np.concatenate([q for _, _, q in self.poses])

    def _update_metrics(self) -> None:
        d = self.data
        self._read_kinematics()
        forces = [pr.force_mN(d) for pr in self._probes]
        depths = [pr.depth_mm(d) for pr in self._probes]
        rcm = self._rcm_mm
        self._eye_angvel = d.qvel[self._eye_dof:self._eye_dof + 3].copy()
        self._metrics = {
            "tip_error_mm": float(np.linalg.norm(self.goal_eye - self._tips_eye[0])) * 1e3,
            "tip2_error_mm": float(np.linalg.norm(self.goal2_eye - self._tips_eye[1])) * 1e3,
            "rcm_error_mm": max(rcm),
            "rcm_error_arm1_mm": rcm[0],
            "rcm_error_arm2_mm": rcm[1],
            "scleral_force_mN": max(forces),
            "scleral_force_arm1_mN": forces[0],
            "scleral_force_arm2_mN": forces[1],
            "tip_speed_mm_s": base.site_speed_mm_s(self.model, d, self._tip_sites[0], self._tip_vel),
            "eye_rotation_deg": math.degrees(float(np.linalg.norm(self._eye_rotvec))),
            "eye_speed_deg_s": math.degrees(float(np.linalg.norm(self._eye_angvel))),
            "tip_radius_mm": max(float(np.linalg.norm(t)) for t in self._tips_eye) * 1e3,
            "trocar_depth_mm": min(depths),
            "leg_limit_margin_mm": float(np.min(np.minimum(self._legs - np.tile(kin.LEG_MIN_M, 2),
                                                           np.tile(kin.LEG_MAX_M, 2) - self._legs))) * 1e3,
        }
        self._task_metrics()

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
        s[I_TIP.start:] = self._protocol_entries(self._tips_eye[0].tolist(), self._rcm_vecs_eye[0].tolist())
        return s.astype(np.float32)
