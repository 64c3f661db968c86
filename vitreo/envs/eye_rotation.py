"""The eye-rotation task, ``vitreo/EyeRotation-TwoArm-v0``: turn the eye with both tools of the two-arm
robot (Wei et al. 2007) in their incisions to bring a peripheral retinal target into view."""

from __future__ import annotations

import math

import numpy as np

from vitreo import eye as eyemod
from vitreo.envs import base
from vitreo.envs import two_arm as ta
from vitreo.robots.two_arm import control as ctl
from vitreo.robots.two_arm import kinematics as kin

EYE_SPEED_MAX_RAD_S = math.radians(8.0)  # full-scale eye angular speed (chosen: the cannula hubs then move < 10 mm/s)
DEPTH_SPEED_MAX_MM_S = 2.0  # full-scale common insertion speed of both tools in the task mode (chosen)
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


class EyeRotationTwoArmEnv(ta.TwoArmEnv):
    """Turn the eye with both tools in their incisions to bring a peripheral retinal target into view.

    **Task.** The two-armed robot of Wei et al. (2007) (see :class:`RetinalReachTwoArmEnv`) has both
    cannulas inserted through their incisions. A target is drawn in the peripheral retina, 45-55° from the
    posterior pole in the inferior half (azimuth 180-360°): at rest the microscope cannot see it through the
    pupil. The robot must rotate the eye in its orbit — 20-30°, about a horizontal axis — until the target
    lies 25° from the line of sight (well inside the view), and hold it there, with both tools kept at
    their incisions and their tips inside the vitreous (they are held towards their start points in the
    eye only weakly: the analytic expert ends 1.2 mm from them on average). The eye turns only physically: the
    cannulas push the incisions, against the orbit's stiffness (2.7e-3 N·m/rad), through the scleral
    coupling, near-rigid for this robot's eye (3000 N/m, ``vitreo.robots.two_arm.model.WEI_SCLERA_STIFFNESS_N_PER_M``:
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
    ACTION_NAMES = {"task": TASK_ACTION_NAMES, "tip": ta.TIP_ACTION_NAMES, "joint": ta.JOINT_ACTION_NAMES}
    TIP_ROW_WEIGHT = ctl.W_ROW_TIP_EYE_TASK
    eye_speed_max = EYE_SPEED_MAX_RAD_S  # rad/s at full scale of the task mode

    def _sample_task(self, options: dict) -> None:
        if "target" in options or "target_angles" in options:
            t = base.choose_target(self.eye, self.np_random, options, 0.0)
        else:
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
        mt["view_angle_deg"] = math.degrees(eyemod.view_angle(self.target_eye, self._eye_rot))
        mt["target_visible"] = float(eyemod.is_visible_rotated(self.eye, self.target_eye, self._eye_rot))

    def _progress_value(self) -> float:
        return self._metrics["eye_rotation_error_deg"]

    def _task_success(self) -> bool:
        mt = self._metrics
        return (mt["eye_rotation_error_deg"] <= SUCCESS_ROTATION_ERROR_DEG
                and mt["eye_speed_deg_s"] <= SUCCESS_EYE_SPEED_DEG_S and mt["target_visible"] > 0.5)

    def _task_velocities(self, a: np.ndarray):
        w_e = a[:3] * self.eye_speed_max
        depth = float(a[3]) * DEPTH_SPEED_MAX_MM_S * 1e-3
        vs = []
        for i in range(2):
            g, (p, r, _) = self.setup.arms[i], self.poses[i]
            vs.append(self._hold_velocity(i) + depth * kin.arm_frames(g, p, r, None).r_q[:, 2])
            if depth != 0.0:  # inserting moves the hold point with the tip
                goal = self.goal_eye if i == 0 else self.goal2_eye
                goal += self._eye_rot.T @ (depth * self.control_dt * kin.arm_frames(g, p, r, None).r_q[:, 2])
        return vs[0], vs[1], w_e, None
