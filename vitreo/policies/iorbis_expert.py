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
from vitreo.envs.common import rotate_by_rotvec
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
        s = s.tolist() if isinstance(s, np.ndarray) else list(s)
        rv = s[20:23]
        # goal - tip, from the eye frame to the world (= RCM frame) axes [m]
        dx, dy, dz = rotate_by_rotvec(rv, (s[14] * 1e-3, s[15] * 1e-3, s[16] * 1e-3))
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        f = min(APPROACH_FRACTION, MAX_STEP_M / dist) if dist > 0 else 0.0
        mx, my, mz = dx * f, dy * f, dz * f  # this control step's move of the tip
        if self.action_mode == "tip":
            v = rotate_by_rotvec(rv, (mx, my, mz), inverse=True)
            k = 1.0 / (self.control_dt * self.tip_speed_max)
            a = np.array(v) * k
            n = float(np.max(np.abs(a)))
            return (a / n if n > 1.0 else a).astype(np.float32)

        t1, t2, d3 = s[0], s[1], s[2] * 1e-3
        px, py, pz = kin.tip_position_nominal(t1, t2, d3)  # nominal mechanism, RCM frame
        n1, n2, n3 = kin.inverse_kinematics_scalar(px + mx, py + my, pz + mz)
        inv_dt = 1.0 / self.control_dt
        qd = np.array([(n1 - t1) * inv_dt, (n2 - t2) * inv_dt, (n3 - d3) * inv_dt, 0.0])
        a = qd / self.vmax
        scale = float(np.max(np.abs(a)))
        return (a / scale if scale > 1.0 else a).astype(np.float32)
