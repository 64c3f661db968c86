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
The smallest singular value of the unit-scaled matrix is watched: below ``SINGULAR_TOL`` the controller
raises :class:`~vitreo.envs.tum_kinematics.AlgorithmicSingularityError` (``on_singularity="raise"``) or
stops the robot, a zero command, and records it in ``last_singular`` (``"stop"``, the default).
"""

from __future__ import annotations

import math

import numpy as np

from vitreo.envs import tum_kinematics as kin
from vitreo.envs.common import rotvec_to_mat
from vitreo.envs.retinal_reach_tum import TIP_SPEED_MAX_MM_S

APPROACH_FRACTION = 0.2  # fraction of the remaining distance per control step (as for iORBIS, chosen)
MAX_STEP_M = 0.1e-3  # largest tip waypoint step per control step (5 mm/s at 50 Hz, chosen)
# Gains of eq. (11), per second (chosen): K_t = 1/dt reaches each waypoint in one control period;
# K_rcm = 25/s removes an RCM error with a 40 ms time constant.
K_T_PER_S = 50.0
K_RCM_PER_S = 25.0
TRAVEL_MARGIN_M = 0.2e-3  # stop 0.2 mm before a travel end (chosen: 2 control steps at full speed)
# Smallest/largest singular value of the unit-scaled J_ext (or J_tip N) below which we call it singular
# (chosen): J_ext's ratio is 0.083 with the axis along -x_B, 0.027 at the travel's largest tilt (57°) and
# falls to 0.005 about 7° before the axis is perpendicular to x_B, where it reaches 0.
SINGULAR_TOL = 5e-3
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
        self.tip_speed_max = TIP_SPEED_MAX_MM_S * 1e-3
        self.last_singular = False

    def reset(self, seed: int | None = None) -> None:
        """Deterministic; ``seed`` is accepted for the policy interface."""
        self.last_singular = False

    # ------------------------------------------------------------------ the two control laws
    def command(self, q: np.ndarray, trocar_b: np.ndarray, waypoint_b: np.ndarray) -> np.ndarray:
        """Actuator velocities [m/s] that move the tip towards ``waypoint_b`` with the RCM at ``trocar_b``
        (base frame), before speed and travel scaling. Raises ``AlgorithmicSingularityError``."""
        g = self.geom
        lam = float(kin.lambda_of_point(q, trocar_b, g))
        e_rcm = trocar_b - kin.rcm_point(q, lam, g)
        lever = float(np.linalg.norm(kin.tip(q, g) - kin.p5(q, g)))
        col_scale = np.array([1, 1, 1, 1, 1, lever])  # lambda_dot * |p_tool - p5| is a velocity
        if self.method == "extended":
            u_d = waypoint_b - trocar_b
            phi_d, psi_d = kin.angles_from_axis(u_d)
            e_t = np.array([waypoint_b[0], phi_d, psi_d]) - kin.task(q, g)
            jext = kin.extended_jacobian(q, lam, g)
            rho = float(np.linalg.norm(waypoint_b - trocar_b))
            row_scale = np.array([1.0, rho, rho, 1.0, 1.0, 1.0])  # angles times the lever to the tip: metres
            js = row_scale[:, None] * jext / col_scale[None, :]
            self._check(js, "the extended Jacobian J_ext (eq. 9)")
            rhs = np.concatenate([self.k_t * e_t, self.k_rcm * e_rcm])
            return np.linalg.solve(jext, rhs)[:5]
        jr = kin.rcm_jacobian(q, lam, g)
        jtip = np.concatenate([kin.jacobian_tip(q, g), np.zeros((3, 1))], axis=1)
        jr_pinv = np.linalg.pinv(jr)
        z1 = jr_pinv @ (self.k_rcm * e_rcm)
        n = np.eye(6) - jr_pinv @ jr
        jn = jtip @ n
        self._check(jn / col_scale[None, :], "the task-priority matrix J_tip N")
        z = z1 + np.linalg.pinv(jn, rcond=1e-10) @ (self.k_t * (waypoint_b - kin.tip(q, g)) - jtip @ z1)
        return z[:5]

    def _check(self, m: np.ndarray, what: str) -> None:
        s = np.linalg.svd(m, compute_uv=False)
        if s[-1] < SINGULAR_TOL * max(s[0], 1e-12):
            raise kin.AlgorithmicSingularityError(
                f"algorithmic singularity: {what} is nearly rank deficient (singular values "
                f"{np.array2string(s, precision=3)}; smallest/largest {s[-1] / s[0]:.2e} < {SINGULAR_TOL:g})")

    def limit(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Scale ``qd`` uniformly to the piezo speed and so that no actuator passes its travel (less margin)."""
        scale = 1.0
        for i in range(5):
            v = float(qd[i])
            if abs(v) > self.vmax[i]:
                scale = min(scale, self.vmax[i] / abs(v))
            room = (kin.TRAVEL_M - TRAVEL_MARGIN_M) - math.copysign(float(q[i]), v)  # travel left ahead
            if v != 0.0 and abs(v) * self.control_dt > room:
                scale = min(scale, max(room, 0.0) / (abs(v) * self.control_dt))
        return qd * scale

    # ------------------------------------------------------------------ policy interface
    def act(self, observation) -> np.ndarray:
        s = observation["state"] if isinstance(observation, dict) else observation
        s = np.asarray(s, dtype=float)
        q = s[0:5] * 1e-3
        r_eye = self.r_rest @ rotvec_to_mat(s[22:25])  # world orientation of the eye now
        to_b = self.r_wb.T @ r_eye  # eye frame -> base axes
        trocar_b = self.r_wb.T @ (r_eye @ self.trocar_eye - self.base_pos)
        d_b = to_b @ (s[16:19] * 1e-3)  # goal - tip
        tip_b = kin.tip(q, self.geom)
        dist = float(np.linalg.norm(d_b))
        f = min(APPROACH_FRACTION, MAX_STEP_M / dist) if dist > 0 else 0.0
        waypoint = tip_b + f * d_b
        self.last_singular = False
        if self.action_mode == "tip":
            v_eye = (f * (s[16:19] * 1e-3)) / self.control_dt
            a = v_eye / self.tip_speed_max
            n = float(np.max(np.abs(a)))
            return (a / n if n > 1.0 else a).astype(np.float32)
        try:
            qd = self.command(q, trocar_b, waypoint)
        except kin.AlgorithmicSingularityError:
            if self.on_singularity == "raise":
                raise
            self.last_singular = True
            return np.zeros(5, dtype=np.float32)
        qd = self.limit(q, qd)
        return np.clip(qd / self.vmax, -1.0, 1.0).astype(np.float32)
