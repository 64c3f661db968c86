"""The two-arm robot's control laws (Wei et al. 2007), once: the resolved rates of eq. (32) that the
environments' ``task`` / ``tip`` action modes and the analytic expert use, the leg-limit avoidance, the
speed and stroke limits, and the joint orderings.

Eq. (32) stacks, for both arms, the desired tip twists relative to the retina and the eye's angular
velocity on the right-hand side, with the incision constraints (eqs. 30-31) keeping each cannula at its
incision — plus the offset whose scleral force holds the eye's rotation against the orbit
(:func:`vitreo.robots.two_arm.kinematics.trocar_offsets_for_torque`) — and resolves them by weighted least
squares (:func:`vitreo.robots.two_arm.kinematics.resolved_rates`).
"""

from __future__ import annotations

import math

import numpy as np

from vitreo import eye as eyemod
from vitreo.robots.two_arm import kinematics as kin
from vitreo.robots.limits import scale_to_limits
from vitreo.robots.two_arm import model as tm

# Full-scale speeds of the joint action mode (chosen; the paper gives no actuator speeds): legs 12 mm/s,
# cannula roll 90 deg/s, tube bending 45 deg/s.
LEG_SPEED_MAX_M_S = 12e-3
ROLL_SPEED_MAX_RAD_S = math.radians(90.0)
BEND_SPEED_MAX_RAD_S = math.radians(45.0)
# Feedback gains of the environment's resolved-rate layer (chosen: a 50-100 ms time constant at 50 Hz)
RCM_GAIN = 20.0  # 1/s, cannula axis back onto (or to its force offset from) the incision
# The holding torque's split between the two incisions (chosen): the one with the smaller larger force
# (``kinematics.trocar_offsets_for_torque``), so the larger of the two RCM errors it costs is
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


def compose_rates(setup: kin.TwoArmSetup, eye: eyemod.EyeParams, poses, eye_rot: np.ndarray,
                  tip_vel: tuple[np.ndarray, np.ndarray], w_e: np.ndarray, primary_free_orientation: bool,
                  prescribed: dict[int, float] | None = None, tip_row_weight: float = W_ROW_TIP) -> np.ndarray:
    """Eq. (32) resolved rates (16, eq. 32 order) for desired tip velocities (world frame, relative to the
    retina under each tip) and eye angular velocity ``w_e``, with the incision feedback: each cannula axis is
    driven towards the incision plus the offset whose scleral force holds the eye's current rotation
    against the orbit (:func:`~vitreo.robots.two_arm.kinematics.trocar_offsets_for_torque`).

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
    return scale_to_limits(qd_h, _SPEED_MAX_EQ32)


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


def hold_velocity(eye_rot: np.ndarray, goal_eye: np.ndarray, tip_eye: np.ndarray) -> np.ndarray:
    """World velocity that brings a tool tip back to its hold point in the eye (``HOLD_GAIN``)."""
    return eye_rot @ (HOLD_GAIN * (np.asarray(goal_eye) - np.asarray(tip_eye)))


def platform_twist(geom: kin.ArmGeometry, p: np.ndarray, r: np.ndarray, qd_legs: np.ndarray) -> np.ndarray:
    """The platform twist of leg rates: eq. (1) inverted."""
    return np.linalg.solve(kin.stewart_jacobian(geom, p, r), qd_legs)


_SPEED_MAX_EQ32 = joint_action_to_rates(JOINT_SPEED_MAX)  # the speed limits in eq. (32) order
