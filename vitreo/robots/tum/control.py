"""The TUM micromanipulator's control laws (Nasseri et al.), once: the software RCM of the environment's
tip action mode and of the analytic experts.

- :func:`extended_rates` — the paper's *alternative kinematics* (section III, eqs. 9-11): task rates
  ``x_t_dot = (x_dot, phi_dot, psi_dot)`` stacked with the RCM rows into the square extended Jacobian
  ``J_ext`` and solved, with the algorithmic-singularity test of :func:`check_conditioning`;
- :func:`tip_task_rates` / :func:`waypoint_task_rates` — what the task rows ask for: a tool-tip velocity
  (the environment's tip mode) or ``K_t`` times the error to a waypoint (the expert, eq. 11);
- :func:`task_priority_rates` — the alternative the paper names (Nakamura et al.): the RCM first, the tip
  in its null space;
- :func:`travel_limited` — uniform scaling into the piezo speed and so that no actuator passes its travel.
"""

from __future__ import annotations

import math

import numpy as np

from vitreo.robots.tum import kinematics as kin

# Smallest/largest singular value of the unit-scaled J_ext (or J_tip N) below which we call it singular
# (chosen): J_ext's ratio is 0.083 with the axis along -x_B, 0.027 at the travel's largest tilt (57°) and
# falls to 0.005 about 7° before the axis is perpendicular to x_B, where it reaches 0.
SINGULAR_TOL = 5e-3


def rcm_state(q: np.ndarray, trocar_b: np.ndarray, g: kin.TumGeometry = kin.GEOM) -> tuple[float, np.ndarray]:
    """``lambda`` of the RCM point (eq. 1: the axis point closest to the trocar, re-measured every step:
    an integrated ``lambda_dot`` would drift from it by the servo lag) and that point, base frame."""
    lam = float(kin.lambda_of_point(q, trocar_b, g))
    return lam, kin.rcm_point(q, lam, g)


def check_conditioning(m: np.ndarray, what: str) -> None:
    """Raise :class:`~vitreo.robots.tum.kinematics.AlgorithmicSingularityError` where the unit-scaled
    matrix ``m`` is nearly rank deficient (smallest / largest singular value < :data:`SINGULAR_TOL`)."""
    s = np.linalg.svd(m, compute_uv=False)
    if s[-1] < SINGULAR_TOL * max(s[0], 1e-12):
        raise kin.AlgorithmicSingularityError(
            f"algorithmic singularity: {what} is nearly rank deficient (singular values "
            f"{np.array2string(s, precision=3)}; smallest/largest {s[-1] / s[0]:.2e} < {SINGULAR_TOL:g})")


def _column_scale(q: np.ndarray, g: kin.TumGeometry) -> np.ndarray:
    lever = float(np.linalg.norm(kin.tip(q, g) - kin.p5(q, g)))
    return np.array([1, 1, 1, 1, 1, lever])  # lambda_dot * |p_tool - p5| is a velocity


def extended_rates(q: np.ndarray, lam: float, task_rates: np.ndarray, rcm_rates: np.ndarray, rho: float,
                   g: kin.TumGeometry = kin.GEOM) -> np.ndarray:
    """Actuator velocities (5) solving eq. (9) ``J_ext (q_dot, lambda_dot) = (x_t_dot, p_rcm_dot)``.

    ``rho`` is the lever from the RCM to the tip (the angle rows times it are velocities, for the
    conditioning test). Raises ``AlgorithmicSingularityError`` (``J_ext`` is square, 6 x 6, so
    ``J_ext^+ = J_ext^-1``)."""
    jext = kin.extended_jacobian(q, lam, g)
    row_scale = np.array([1.0, rho, rho, 1.0, 1.0, 1.0])
    check_conditioning(row_scale[:, None] * jext / _column_scale(q, g)[None, :],
                       "the extended Jacobian J_ext (eq. 9)")
    return np.linalg.solve(jext, np.concatenate([task_rates, rcm_rates]))[:5]


def tip_task_rates(q: np.ndarray, p_rcm: np.ndarray, v_tip_b: np.ndarray,
                   g: kin.TumGeometry = kin.GEOM) -> tuple[np.ndarray, float]:
    """Task rates (eq. 7) for a tip velocity ``v_tip_b`` (base frame): ``x_dot = v_x``; the axis, pivoting
    about the RCM point, turns at ``u_dot = (v - (v.u) u) / |tip - p_rcm|``, whence ``phi_dot, psi_dot``.
    Returns them and the lever ``|tip - p_rcm|``."""
    tip = kin.tip(q, g)
    u = kin.tool_axis(q, g)
    rho = max(float(np.linalg.norm(tip - p_rcm)), 1e-4)
    u_dot = (v_tip_b - (v_tip_b @ u) * u) / rho
    phi, psi = kin.angles(q, g)
    cs = math.cos(float(psi))
    du_dphi = np.array([math.sin(phi) * cs, -math.cos(phi) * cs, 0.0])
    return np.array([v_tip_b[0], (u_dot @ du_dphi) / (cs * cs), u_dot[2] / cs]), rho


def waypoint_task_rates(q: np.ndarray, trocar_b: np.ndarray, waypoint_b: np.ndarray, k_t: float,
                        g: kin.TumGeometry = kin.GEOM) -> tuple[np.ndarray, float]:
    """``K_t (x_d - x_t)`` of eq. (11) for a tip waypoint on an axis through the trocar (base frame), and
    the lever ``|waypoint - trocar|``."""
    phi_d, psi_d = kin.angles_from_axis(waypoint_b - trocar_b)
    e_t = np.array([waypoint_b[0], phi_d, psi_d]) - kin.task(q, g)
    return k_t * e_t, float(np.linalg.norm(waypoint_b - trocar_b))


def task_priority_rates(q: np.ndarray, lam: float, rcm_rates: np.ndarray, waypoint_b: np.ndarray, k_t: float,
                        g: kin.TumGeometry = kin.GEOM) -> np.ndarray:
    """The task-priority alternative: ``z1 = J_rcm^+ K_rcm e_rcm``, ``z = z1 + (J_tip N)^+ (K_t e_tip -
    J_tip z1)``, ``N = I - J_rcm^+ J_rcm``; actuator velocities (5). Raises
    ``AlgorithmicSingularityError`` where ``J_tip N`` loses rank (the tip at the RCM)."""
    jr = kin.rcm_jacobian(q, lam, g)
    jtip = np.concatenate([kin.jacobian_tip(q, g), np.zeros((3, 1))], axis=1)
    jr_pinv = np.linalg.pinv(jr)
    z1 = jr_pinv @ rcm_rates
    jn = jtip @ (np.eye(6) - jr_pinv @ jr)
    check_conditioning(jn / _column_scale(q, g)[None, :], "the task-priority matrix J_tip N")
    z = z1 + np.linalg.pinv(jn, rcond=1e-10) @ (k_t * (waypoint_b - kin.tip(q, g)) - jtip @ z1)
    return z[:5]


def travel_limited(q: np.ndarray, qd: np.ndarray, vmax: np.ndarray, dt: float, margin_m: float) -> np.ndarray:
    """Scale ``qd`` uniformly to the piezo speed and so that no actuator passes its travel less
    ``margin_m`` within ``dt``: at a travel end the robot stops rather than breaking the RCM."""
    scale = 1.0
    for i in range(5):
        v = float(qd[i])
        if abs(v) > vmax[i]:
            scale = min(scale, vmax[i] / abs(v))
        room = (kin.TRAVEL_M - margin_m) - math.copysign(float(q[i]), v)  # travel left ahead
        if v != 0.0 and abs(v) * dt > room:
            scale = min(scale, max(room, 0.0) / (abs(v) * dt))
    return qd * scale


# ---------------------------------------------------------------------------------------------------------
# The expert's extended-Jacobian step in closed form (plain floats: ~20x faster than the numpy path above,
# which builds J_ext from broadcasting kinematics and solves it with LAPACK; the same actions to round-off).


def extended_waypoint_rates(q, trocar_b, waypoint_b, k_t: float, k_rcm: float,
                            g: kin.TumGeometry = kin.GEOM) -> list[float]:
    """Actuator velocities (5) of the extended-Jacobian controller (eqs. 9-11) towards a tip waypoint with the
    RCM at the trocar: :func:`rcm_state`, :func:`waypoint_task_rates` and :func:`extended_rates` in one
    closed form, on plain floats (``q``, ``trocar_b``, ``waypoint_b`` as sequences, base frame, m).

    The angle rows of ``J_ext`` fix ``q1 - q2`` and ``q3 - q4``; with them known, the task's ``x`` row
    holds only ``q5_dot`` (common modes move the tip in ``y_B, z_B`` alone), and then the RCM rows are
    triangular in ``lambda_dot`` (its column is along the axis), ``(q1 + q2)/2`` and ``(q3 + q4)/2``. The
    conditioning test is the same as :func:`extended_rates`'s (singular values of the unit-scaled
    ``J_ext``). Raises ``AlgorithmicSingularityError``."""
    q1, q2, q3, q4, q5 = (float(x) for x in q)
    ox, oy, oz = (float(x) for x in trocar_b)
    wx, wy, wz = (float(x) for x in waypoint_b)
    a, b = (q1 - q2) / g.b_a, (q3 - q4) / g.b_b
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    ux, uy, uz = -ca * cb, -sa * cb, sb
    obx, oby, obz = -g.l_ab * ca, 0.5 * (q1 + q2) - g.l_ab * sa, 0.5 * (q3 + q4)
    d5 = g.l_b5 + q5
    dt = d5 + g.l_tool
    p5x, p5y, p5z = obx + d5 * ux, oby + d5 * uy, obz + d5 * uz
    tx, ty, tz = obx + dt * ux, oby + dt * uy, obz + dt * uz
    lx, ly, lz = tx - p5x, ty - p5y, tz - p5z  # p_tool - p5: lambda_dot's column
    lam = ((ox - p5x) * lx + (oy - p5y) * ly + (oz - p5z) * lz) / (lx * lx + ly * ly + lz * lz)
    # eq. (11): K_rcm e_rcm and K_t (x_d - x_t), the waypoint's axis through the trocar
    cx, cy, cz = (k_rcm * (ox - (p5x + lam * lx)), k_rcm * (oy - (p5y + lam * ly)), k_rcm * (oz - (p5z + lam * lz)))
    ex, ey, ez = wx - ox, wy - oy, wz - oz
    rho = math.sqrt(ex * ex + ey * ey + ez * ez)
    phi_d = math.atan2(-ey / rho, -ex / rho)
    psi_d = math.asin(min(1.0, max(-1.0, ez / rho)))
    rx, rphi, rpsi = k_t * (wx - tx), k_t * (phi_d - a), k_t * (psi_d - b)
    # the point Jacobians at distance d along the axis: d p / d alpha = do_da + d du_da, d p / d beta = d du_db
    dua_x, dua_y = sa * cb, -ca * cb
    dub_x, dub_y, dub_z = ca * sb, sa * sb, cb
    doa_x, doa_y = g.l_ab * sa, -g.l_ab * ca
    dr = d5 + lam * g.l_tool  # J_5 + lambda (J_tool - J_5) is the point Jacobian at this distance
    pt_ax, pt_bx = doa_x + dt * dua_x, dt * dub_x  # tip, x row
    pr_ax, pr_ay = doa_x + dr * dua_x, doa_y + dr * dua_y  # RCM point
    pr_bx, pr_by, pr_bz = dr * dub_x, dr * dub_y, dr * dub_z
    lever = math.sqrt(lx * lx + ly * ly + lz * lz)
    ia, ib = 1.0 / g.b_a, 1.0 / g.b_b

    def scaled_jext() -> np.ndarray:
        """J_ext with unit-scaled rows and columns, as extended_rates tests it."""
        return np.array([
            [pt_ax * ia, -pt_ax * ia, pt_bx * ib, -pt_bx * ib, ux, 0.0],
            [rho * ia, -rho * ia, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, rho * ib, -rho * ib, 0.0, 0.0],
            [pr_ax * ia, -pr_ax * ia, pr_bx * ib, -pr_bx * ib, ux, lx / lever],
            [0.5 + pr_ay * ia, 0.5 - pr_ay * ia, pr_by * ib, -pr_by * ib, uy, ly / lever],
            [0.0, 0.0, 0.5 + pr_bz * ib, 0.5 - pr_bz * ib, uz, lz / lever],
        ])

    what = "the extended Jacobian J_ext (eq. 9)"
    if ux == 0.0:
        check_conditioning(scaled_jext(), what)  # raises
    # The solve, J_ext^-1 (task rates, RCM rates): the angle rows fix q1 - q2 and q3 - q4, the x row then
    # holds q5_dot alone, and the RCM rows give lambda_dot and the two common modes.
    da, db = g.b_a * rphi, g.b_b * rpsi
    qd5 = (rx - pt_ax * rphi - pt_bx * rpsi) / ux
    lamd = (cx - pr_ax * rphi - pr_bx * rpsi - ux * qd5) / lx
    sa_ = cy - pr_ay * rphi - pr_by * rpsi - uy * qd5 - ly * lamd
    sb_ = cz - pr_bz * rpsi - uz * qd5 - lz * lamd
    # The conditioning test without an SVD where it is clear: smallest/largest singular value of the
    # unit-scaled J_ext, M, is >= 1 / (|M|_F |M^-1|_F); only where that bound falls below the tolerance are
    # the singular values computed (as extended_rates does). |M^-1|_F^2 sums the columns of
    # M^-1 = C J_ext^-1 R^-1: the solve above for each unit right-hand side, in closed form.
    f2 = (2.0 * ((pt_ax * ia) ** 2 + (pt_bx * ib) ** 2 + (rho * ia) ** 2 + (rho * ib) ** 2 + (pr_ax * ia) ** 2
                 + (pr_bx * ib) ** 2 + (pr_by * ib) ** 2)
          + (0.5 + pr_ay * ia) ** 2 + (0.5 - pr_ay * ia) ** 2 + (0.5 + pr_bz * ib) ** 2 + (0.5 - pr_bz * ib) ** 2
          + 2.0 * ux * ux + uy * uy + uz * uz + 1.0)  # the lambda column, (l / |l|), is a unit vector
    g2 = 4.0  # the cy and cz columns: one common mode each, 2 * 1^2
    q5_k = 1.0 / ux  # rx
    lam_k = -(ux * q5_k) / lx
    sa_k, sb_k = -uy * q5_k - ly * lam_k, -uz * q5_k - lz * lam_k
    g2 += 2.0 * (sa_k * sa_k + sb_k * sb_k) + q5_k * q5_k + (lever * lam_k) ** 2
    q5_k = -pt_ax / ux  # r_phi
    lam_k = (-pr_ax - ux * q5_k) / lx
    sa_k, sb_k = -pr_ay - uy * q5_k - ly * lam_k, -uz * q5_k - lz * lam_k
    g2 += (2.0 * (sa_k * sa_k + sb_k * sb_k) + 0.5 * g.b_a * g.b_a + q5_k * q5_k + (lever * lam_k) ** 2) / (rho * rho)
    q5_k = -pt_bx / ux  # r_psi
    lam_k = (-pr_bx - ux * q5_k) / lx
    sa_k, sb_k = -pr_by - uy * q5_k - ly * lam_k, -pr_bz - uz * q5_k - lz * lam_k
    g2 += (2.0 * (sa_k * sa_k + sb_k * sb_k) + 0.5 * g.b_b * g.b_b + q5_k * q5_k + (lever * lam_k) ** 2) / (rho * rho)
    lam_k = 1.0 / lx  # cx
    g2 += 2.0 * ((ly * lam_k) ** 2 + (lz * lam_k) ** 2) + (lever * lam_k) ** 2
    if SINGULAR_TOL * SINGULAR_TOL * f2 * g2 > 1.0:
        check_conditioning(scaled_jext(), what)  # raises where singular
    return [sa_ + 0.5 * da, sa_ - 0.5 * da, sb_ + 0.5 * db, sb_ - 0.5 * db, qd5]
