"""Analytic RCM expert for the iORBIS, built on the closed-form inverse kinematics (eqs. 5-7).

Plan. The retina is (the inner surface of) a sphere and the goal — the stand-off point 0.5 mm above the
target — lies inside it, as does the tip after insertion. The straight segment between two points inside
a ball stays inside it (convexity), so the expert drives the tip along the straight line from where it
is to the goal: that path can never sweep the tip through the retina. At each control step it picks the
next waypoint on that line — a fixed fraction of the remaining distance, capped at a maximum Cartesian
step — solves the closed-form IK for it, and commands the joint velocity that gets there in one control
period, scaled down uniformly (so the path stays straight) until every joint respects Table 4's speed.
The mechanism keeps the RCM by construction; the expert only has to avoid singularities (eq. 10), which
the IK reports.

The expert acts in the environment's own action space (joint or tip mode), so datasets, evaluation and
dashboards treat it like any learned policy.
"""

from __future__ import annotations

import math

import numpy as np

from vitreo.envs import iorbis_kinematics as kin
from vitreo.envs.common import rotvec_to_mat
from vitreo.envs.retinal_reach_iorbis import TIP_SPEED_MAX_MM_S

# Fraction of the remaining distance covered per control step near the goal (chosen: a 100 ms time
# constant at 50 Hz, fast yet far from the servo's 10 ms lag).
APPROACH_FRACTION = 0.2
# Largest Cartesian step per control step (10 mm/s at 50 Hz; d3's 8.62 mm/s usually binds first).
MAX_STEP_M = 0.2e-3


class IORBISReachExpert:
    """Closed-form-IK expert for ``vitreo/RetinalReach-iORBIS-v0`` (state or pixels observations)."""

    name = "analytic"

    def __init__(self, env) -> None:
        base = env.unwrapped
        self.action_mode = base.action_mode
        self.control_dt = base.control_dt
        self.vmax = base.vmax.copy()
        self.rcm_world = base.rcm_world.copy()
        self.eye_center = base.eye_center.copy()
        self.tip_speed_max = TIP_SPEED_MAX_MM_S * 1e-3

    def reset(self, seed: int | None = None) -> None:
        """The expert is deterministic and stateless; ``seed`` is accepted for the policy interface."""

    def act(self, observation) -> np.ndarray:
        s = observation["state"] if isinstance(observation, dict) else observation
        s = np.asarray(s, dtype=np.float64)
        delta_eye = s[14:17] * 1e-3  # goal - tip, eye frame [m]
        rot = rotvec_to_mat(s[20:23])
        delta = rot @ delta_eye  # world (= RCM frame) axes
        dist = math.sqrt(float(delta @ delta))
        step = min(APPROACH_FRACTION * dist, MAX_STEP_M)
        move = delta * (step / dist) if dist > 0 else delta
        if self.action_mode == "tip":
            v_eye = rot.T @ move / self.control_dt
            a = v_eye / self.tip_speed_max
            n = float(np.max(np.abs(a)))
            return (a / n if n > 1.0 else a).astype(np.float32)

        q = np.array([s[0], s[1], s[2] * 1e-3, s[3]])
        tip = kin.tip_position(q)  # nominal model of the mechanism, RCM frame
        q_next = kin.inverse_kinematics(tip + move)
        qd = np.zeros(4)
        qd[:3] = (q_next - q[:3]) / self.control_dt
        scale = float(np.max(np.abs(qd) / self.vmax))
        if scale > 1.0:
            qd /= scale
        return (qd / self.vmax).astype(np.float32)
