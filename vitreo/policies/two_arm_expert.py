"""Analytic expert of the two-arm Stewart + IODR tasks: a resolved-rate controller on eq. (32) of Wei et al.

At every control step the expert reads the arms' configuration from the state (platform poses, IODR
joints), the eye's rotation and the task's goals, and decides

- the desired motion of each tool tip relative to the retina: arm 1 towards its goal along the straight
  line (inside the eye by convexity), at 10/s of the remaining distance capped at 3 mm/s; arm 2 (and
  arm 1 in the eye task) held at its hold point;
- the desired eye angular velocity: towards the goal orientation at 3/s of the remaining rotation,
  capped at 8 deg/s (eye task), or back to rest (reach task: the arms steady the eye);

and turns them into joint speeds of both arms with eq. (32) (``control.compose_rates``): the
relative tip twists and the eye's angular velocity on the right-hand side, the incision constraints
(eqs. 30-31) keeping each cannula at its incision — plus the offset whose scleral force holds the eye's
rotation against the orbit (``vitreo.robots.two_arm.control``, the same law the environment's ``task``
and ``tip`` modes resolve). In the ``joint`` action mode it outputs those joint speeds; in the ``task``
and ``tip`` modes it outputs the desired tip / eye velocities and the environment resolves them. A policy
with ``reset(seed)`` and ``act(observation)``, like any learned one.
"""

from __future__ import annotations

import math


import numpy as np

from vitreo.envs import two_arm as ta
from vitreo.envs.eye_rotation import EyeRotationTwoArmEnv
from vitreo.robots.two_arm import control as ctl
from vitreo.robots.two_arm import kinematics as kin
from vitreo.spatial import matrix_to_rotvec_floats, rotvec_to_matrix_floats

APPROACH_GAIN = 10.0  # 1/s: tip speed per metre of remaining distance (chosen: 100 ms time constant)
EYE_GAIN = 3.0  # 1/s: eye angular speed per radian of remaining rotation (chosen: settles in ~1.5 s)


class TwoArmExpert:
    """Eq. (32) resolved-rate expert for ``vitreo/RetinalReach-TwoArm-v0`` and ``vitreo/EyeRotation-TwoArm-v0``."""

    name = "analytic"

    def __init__(self, env) -> None:
        base = env.unwrapped
        if not isinstance(base, ta.TwoArmEnv):
            raise ValueError(f"the two-arm expert drives the two-arm environments, not {type(base).__name__}")
        self.task = "eye" if isinstance(base, EyeRotationTwoArmEnv) else "reach"
        self.tip_speed_max = base.tip_speed_max
        self.eye_speed_max = getattr(base, "eye_speed_max", None)
        self.action_mode = base.action_mode
        self.setup = base.setup
        self.eye = base.eye
        self.home_rot = [g.home_platform()[1] for g in self.setup.arms]

    stateless = True  # a function of the observation alone: DAgger may query it at any state

    def reset(self, seed: int | None = None) -> None:
        """The expert is deterministic and stateless; ``seed`` is accepted for the policy interface."""

    def _poses(self, s: np.ndarray):
        poses = []
        for i in range(2):
            plat = s[ta.I_PLAT][6 * i:6 * i + 6]
            r = kin.rotvec_to_matrix(plat[3:]) @ self.home_rot[i]
            poses.append((plat[:3] * 1e-3, r, s[ta.I_QS][2 * i:2 * i + 2].copy()))
        return poses

    def act(self, observation) -> np.ndarray:
        s = observation["state"] if isinstance(observation, dict) else observation
        if self.task == "reach" and self.action_mode == "task":
            # the env resolves eq. (32): the tip velocity is all there is to compute, in plain floats
            # (the numpy formulation below to round-off; ~3x cheaper per control step)
            st = s.tolist() if isinstance(s, np.ndarray) else list(s)
            ex, ey, ez = (float(x) * 1e-3 for x in st[ta.I_TIP_GOAL])
            dist = math.sqrt(ex * ex + ey * ey + ez * ez)
            vmax = self.tip_speed_max
            k = min(APPROACH_GAIN, vmax / dist) if dist > 0 else 0.0
            return np.array([ex * k / vmax, ey * k / vmax, ez * k / vmax, 0.0], dtype=np.float32)
        if self.task == "eye" and self.action_mode == "task":
            # likewise the eye's angular velocity towards its goal rotation: R_goal R_eye^T in plain floats
            st = s.tolist() if isinstance(s, np.ndarray) else list(s)
            g = rotvec_to_matrix_floats(st[ta.I_EYEGOAL])
            e = rotvec_to_matrix_floats(st[ta.I_EYEROT])
            prod = tuple(g[3 * i] * e[3 * j] + g[3 * i + 1] * e[3 * j + 1] + g[3 * i + 2] * e[3 * j + 2]
                         for i in range(3) for j in range(3))
            wx, wy, wz = matrix_to_rotvec_floats(prod)  # world frame
            ang = math.sqrt(wx * wx + wy * wy + wz * wz)
            wmax = self.eye_speed_max
            k = min(EYE_GAIN, wmax / ang) if ang > 0 else 0.0
            return np.array([wx * k / wmax, wy * k / wmax, wz * k / wmax, 0.0], dtype=np.float32)
        s = np.asarray(s, dtype=float)
        if self.task == "reach":
            err = s[ta.I_TIP_GOAL] * 1e-3  # goal - tip, eye frame
            dist = float(np.linalg.norm(err))
            vmax = self.tip_speed_max
            v_eye = err * min(APPROACH_GAIN, vmax / dist) if dist > 0 else np.zeros(3)
            if self.action_mode == "task":  # (the plain-float path above)
                return np.append(v_eye / vmax, 0.0).astype(np.float32)
            if self.action_mode == "tip":
                return (v_eye / vmax).astype(np.float32)
        eye_rot = kin.rotvec_to_matrix(s[ta.I_EYEROT])
        if self.task == "reach":
            v1, w_e = eye_rot @ v_eye, -ctl.STEADY_GAIN * s[ta.I_EYEROT]
        else:
            err_rot = kin.matrix_to_rotvec(kin.rotvec_to_matrix(s[ta.I_EYEGOAL]) @ eye_rot.T)  # world frame
            ang = float(np.linalg.norm(err_rot))
            wmax = self.eye_speed_max
            w_e = err_rot * min(EYE_GAIN, wmax / ang) if ang > 0 else np.zeros(3)
            if self.action_mode == "task":
                return np.append(w_e / wmax, 0.0).astype(np.float32)
            hold1 = eye_rot @ (ctl.HOLD_GAIN * s[ta.I_TIP_GOAL] * 1e-3)
            if self.action_mode == "tip":  # the tip mode cannot turn the eye: hold the tool
                return np.clip(eye_rot.T @ hold1 / (self.tip_speed_max), -1, 1).astype(np.float32)
            v1 = hold1
        hold2 = eye_rot @ (ctl.HOLD_GAIN * s[ta.I_TIP2_GOAL] * 1e-3)
        poses = self._poses(s)
        qd = ctl.compose_rates(self.setup, self.eye, poses, eye_rot, (v1, hold2), w_e, self.task == "reach",
                              tip_row_weight=ctl.W_ROW_TIP if self.task == "reach" else ctl.W_ROW_TIP_EYE_TASK)
        a = ctl.rates_to_joint_action(qd) / ctl.JOINT_SPEED_MAX
        return np.clip(a, -1.0, 1.0).astype(np.float32)
