"""Analytic RCM experts for the TUM micromanipulator: the software virtual fixture of Nasseri et al.

Two controllers, selected by ``method``:

``"extended"`` (default) — the paper's *alternative kinematics* / extended-Jacobian controller (section
III, eqs. 1-11). The RCM point is the point of the tool axis ``p_rcm = p5 + lambda (p_tool - p5)``
(eq. 1) whose velocity is ``J_rcm (q_dot, lambda_dot)`` (eq. 4); the task is ``x_t = (x, phi, psi)``, the
tip's ``x_B`` and the two axis angles (eq. 7), stacked with the RCM into ``J_ext`` (eq. 9) and solved::

    (q_dot, lambda_dot) = J_ext^-1 diag(K_t, K_rcm) e_ext,   e_ext = (x_d - x_t, p_trocar - p_rcm)   (10-11)

(``J_ext`` is square, 6 x 6, so ``J_ext^+ = J_ext^-1``). ``lambda`` is re-measured every step as the
axis point closest to the trocar (the integrated ``lambda_dot`` would drift from it by the servo lag).

``"task_priority"`` — the other method the paper names (Nakamura et al., as implemented by Azimian et
al.): the RCM first, the tip's Cartesian position in its null space::

    z1 = J_rcm^+ K_rcm e_rcm,   z = z1 + (J_tip N)^+ (K_t e_tip - J_tip z1),   N = I - J_rcm^+ J_rcm

Plan (both): the straight segment from the tip to the goal lies inside the retina's ball (convexity), so
each control step aims at the next waypoint on it — a fixed fraction of the remaining distance, capped —
with the tool axis through the trocar; the command is scaled uniformly (the motion stays RCM-consistent)
so that no actuator exceeds its speed nor runs past its ±15 mm travel (less a margin): at a travel end
the robot stops rather than breaking the RCM.

Algorithmic singularities (section III): ``J_ext`` loses rank where the task rows become dependent on
the RCM rows — for this task when the axis is perpendicular to ``x_B`` (never inside the travel, as the
paper states for its choice of ``phi, psi``); task-priority's ``J_tip N`` where the tip reaches the RCM.
The smallest singular value of the unit-scaled matrix is watched: below ``control.SINGULAR_TOL`` the controller
raises :class:`~vitreo.robots.tum.kinematics.AlgorithmicSingularityError` (``on_singularity="raise"``) or
stops the robot, a zero command, and records it in ``last_singular`` (``"stop"``, the default).

Observation sets: on the privileged state the trocar is where the eye's measured rotation has carried
it; on ``obs_set="sensors"`` no eye rotation is measured, and the expert holds the RCM at the trocar as
registered at set-up (the eye at rest), with goal − tip read in the microscope's axes.
"""

from __future__ import annotations

import math

import numpy as np

from vitreo.envs.retinal_reach import SS_TIP_TO_GOAL, TUM_S_ACTUATORS, TUM_S_EYE_ROT, TUM_S_TIP_TO_GOAL
from vitreo.robots.tum import control as ctl
from vitreo.robots.tum import kinematics as kin

APPROACH_FRACTION = 0.2  # fraction of the remaining distance per control step (as for iORBIS, chosen)
MAX_STEP_M = 0.1e-3  # largest tip waypoint step per control step (5 mm/s at 50 Hz, chosen)
# Gains of eq. (11), per second (chosen): K_t = 1/dt reaches each waypoint in one control period;
# K_rcm = 25/s removes an RCM error with a 40 ms time constant.
K_T_PER_S = 50.0
K_RCM_PER_S = 25.0
TRAVEL_MARGIN_M = 0.2e-3  # stop 0.2 mm before a travel end (chosen: 2 control steps at full speed)
METHODS = ("extended", "task_priority")


class TUMReachExpert:
    """Software-RCM expert for ``vitreo/RetinalReach-TUM-v0`` (state or pixels observations)."""

    name = "analytic"

    def __init__(self, env, method: str = "extended", k_t: float = K_T_PER_S, k_rcm: float = K_RCM_PER_S,
                 on_singularity: str = "stop") -> None:
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if on_singularity not in ("stop", "raise"):
            raise ValueError(f"on_singularity must be 'stop' or 'raise', got {on_singularity!r}")
        if not (k_t > 0 and k_rcm > 0):
            raise ValueError("the gains K_t and K_rcm must be positive")
        base = env.unwrapped
        self.method, self.k_t, self.k_rcm, self.on_singularity = method, float(k_t), float(k_rcm), on_singularity
        self.action_mode = base.action_mode
        self.control_dt = base.control_dt
        self.vmax = base.vmax.copy()
        self.geom = base.geom
        pl = base.placement
        self.r_wb, self.base_pos, self.r_rest = pl.r_wb.copy(), pl.base_pos_w.copy(), pl.r_eye_w.copy()
        self.trocar_eye = base.eye.trocar_positions()[0].copy()
        self.tip_speed_max = base.tip_speed_max
        self.last_singular = False
        # constants of act() as plain floats: eye frame at rest -> base axes, the base origin in base axes
        self._rest_to_b = (self.r_wb.T @ self.r_rest).ravel().tolist()
        self._base_b = (self.r_wb.T @ self.base_pos).tolist()
        self._trocar_eye = self.trocar_eye.tolist()
        self._vmax = self.vmax.tolist()
        self._sensors = getattr(base, "obs_set", "privileged") == "sensors"
        self._trocar_b_rest = pl.trocar_b.tolist()  # the incision as registered (eye at rest), base frame

    # a function of the observation alone (last_singular only reports the last call): DAgger may query it at
    # any state
    stateless = True

    def reset(self, seed: int | None = None) -> None:
        """Deterministic; ``seed`` is accepted for the policy interface."""
        self.last_singular = False

    # ------------------------------------------------------------------ the two control laws
    def command(self, q: np.ndarray, trocar_b: np.ndarray, waypoint_b: np.ndarray) -> np.ndarray:
        """Actuator velocities [m/s] that move the tip towards ``waypoint_b`` with the RCM at ``trocar_b``
        (base frame), before speed and travel scaling (``vitreo.robots.tum.control``). Raises
        ``AlgorithmicSingularityError``."""
        g = self.geom
        lam, p_rcm = ctl.rcm_state(q, trocar_b, g)
        rcm_rates = self.k_rcm * (trocar_b - p_rcm)
        if self.method == "extended":
            task_rates, rho = ctl.waypoint_task_rates(q, trocar_b, waypoint_b, self.k_t, g)
            return ctl.extended_rates(q, lam, task_rates, rcm_rates, rho, g)
        return ctl.task_priority_rates(q, lam, rcm_rates, waypoint_b, self.k_t, g)

    def limit(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Scale ``qd`` uniformly to the piezo speed and so that no actuator passes its travel (less margin)."""
        return ctl.travel_limited(q, qd, self.vmax, self.control_dt, TRAVEL_MARGIN_M)

    # ------------------------------------------------------------------ policy interface
    def act(self, observation) -> np.ndarray:
        """The command for one observation: ``command`` and ``limit`` in plain floats (the extended method
        in closed form, :func:`~vitreo.robots.tum.control.extended_waypoint_rates`): a control step's
        work in ~0.05 ms rather than ~1.5 ms of small numpy operations, the same action to round-off
        (``tests/policies/test_tum_expert.py`` compares it with the numpy formulation)."""
        s = observation["state"] if isinstance(observation, dict) else observation
        s = np.asarray(s, dtype=float).tolist()
        q = [x * 1e-3 for x in s[TUM_S_ACTUATORS]]
        if self._sensors:  # the eye taken at rest: world -> eye frame at rest by R_rest^T, then to the base
            g_eye = (self.r_rest.T @ (np.array(s[SS_TIP_TO_GOAL]) * 1e-3)).tolist()
            a = self._rest_to_b
            return self._act_on(q, self._trocar_b_rest, (a[0:3], a[3:6], a[6:9]), g_eye)
        # the eye's orientation now (Rodrigues), then eye frame -> base axes: to_b = R_WB^T R_rest R(v)
        vx, vy, vz = s[TUM_S_EYE_ROT]
        th = math.sqrt(vx * vx + vy * vy + vz * vz)
        if th < 1e-15:
            r = (1.0, -vz, vy, vz, 1.0, -vx, -vy, vx, 1.0)
        else:
            kx, ky, kz = vx / th, vy / th, vz / th
            sn, c1 = math.sin(th), 1.0 - math.cos(th)
            r = (1.0 + c1 * (kx * kx - 1.0), -sn * kz + c1 * kx * ky, sn * ky + c1 * kx * kz,
                 sn * kz + c1 * kx * ky, 1.0 + c1 * (ky * ky - 1.0), -sn * kx + c1 * ky * kz,
                 -sn * ky + c1 * kx * kz, sn * kx + c1 * ky * kz, 1.0 + c1 * (kz * kz - 1.0))
        a00, a01, a02, a10, a11, a12, a20, a21, a22 = self._rest_to_b
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
        m = ((a00 * r00 + a01 * r10 + a02 * r20, a00 * r01 + a01 * r11 + a02 * r21, a00 * r02 + a01 * r12 + a02 * r22),
             (a10 * r00 + a11 * r10 + a12 * r20, a10 * r01 + a11 * r11 + a12 * r21, a10 * r02 + a11 * r12 + a12 * r22),
             (a20 * r00 + a21 * r10 + a22 * r20, a20 * r01 + a21 * r11 + a22 * r21, a20 * r02 + a21 * r12 + a22 * r22))
        ex, ey, ez = self._trocar_eye
        base_b = self._base_b
        trocar_b = [row[0] * ex + row[1] * ey + row[2] * ez - b for row, b in zip(m, base_b)]
        return self._act_on(q, trocar_b, m, [x * 1e-3 for x in s[TUM_S_TIP_TO_GOAL]])  # goal - tip, eye frame

    def _act_on(self, q: list[float], trocar_b, m, g) -> np.ndarray:
        """The command for actuators ``q`` [m], the trocar ``trocar_b`` (base frame, m) and goal − tip ``g``
        [m] in the axes that the rows ``m`` turn into the base's."""
        gx, gy, gz = g
        d_b = [row[0] * gx + row[1] * gy + row[2] * gz for row in m]
        dist = math.sqrt(d_b[0] * d_b[0] + d_b[1] * d_b[1] + d_b[2] * d_b[2])
        f = min(APPROACH_FRACTION, MAX_STEP_M / dist) if dist > 0 else 0.0
        self.last_singular = False
        if self.action_mode == "tip":
            a = (f * np.array([gx, gy, gz])) / self.control_dt / self.tip_speed_max
            n = float(np.max(np.abs(a)))
            return (a / n if n > 1.0 else a).astype(np.float32)
        tip_b = kin.tip(np.array(q), self.geom).tolist() if self.method != "extended" else _tip(q, self.geom)
        waypoint = [tip_b[i] + f * d_b[i] for i in range(3)]
        try:
            if self.method == "extended":
                qd = ctl.extended_waypoint_rates(q, trocar_b, waypoint, self.k_t, self.k_rcm, self.geom)
            else:
                qd = self.command(np.array(q), np.array(trocar_b), np.array(waypoint)).tolist()
        except kin.AlgorithmicSingularityError:
            if self.on_singularity == "raise":
                raise
            self.last_singular = True
            return np.zeros(5, dtype=np.float32)
        scale = _travel_scale(q, qd, self._vmax, self.control_dt, TRAVEL_MARGIN_M)
        return np.array([min(1.0, max(-1.0, v * scale / vm)) for v, vm in zip(qd, self._vmax)], dtype=np.float32)


def _tip(q: list[float], g) -> list[float]:
    """:func:`~vitreo.robots.tum.kinematics.tip` on plain floats."""
    a, b = (q[0] - q[1]) / g.b_a, (q[2] - q[3]) / g.b_b
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    d = g.l_b5 + q[4] + g.l_tool
    return [-g.l_ab * ca - d * ca * cb, 0.5 * (q[0] + q[1]) - g.l_ab * sa - d * sa * cb, 0.5 * (q[2] + q[3]) + d * sb]


def _travel_scale(q, qd, vmax, dt: float, margin_m: float) -> float:
    """The factor of :func:`~vitreo.robots.tum.control.travel_limited` on plain floats."""
    scale = 1.0
    for qi, v, vm in zip(q, qd, vmax):
        if abs(v) > vm:
            scale = min(scale, vm / abs(v))
        room = (kin.TRAVEL_M - margin_m) - math.copysign(qi, v)
        if v != 0.0 and abs(v) * dt > room:
            scale = min(scale, max(room, 0.0) / (abs(v) * dt))
    return scale
