"""Kinematics of the TUM hybrid parallel-serial micromanipulator, as plain numpy functions.

Source: M. A. Nasseri et al., "Virtual Fixture Control of a Hybrid Parallel-Serial Robot for Assisting
Ophthalmic Surgery: an Experimental Study" (``../shared/seeds/nasseri_tum_virtual_fixture_rcm.txt``).

What the paper says (section II-A, IV): five sub-micron piezo linear actuators with ±15 mm travel drive
"a novel serial configuration of parallel coupled joint mechanisms"; five DoF; the robot has no
mechanical RCM (the RCM is a virtual fixture of the controller, eqs. 1-11); parallel motion of the first
four positioners translates the tool, the translational workspace being a 30 x 30 x 30 mm cube; the
robot has no singularity in its workspace (section III, citing their ref. [2]). In the paper's frame
the eye "points upwards along the x-axis" (section VI-1) and the base is tilted about ``z``.

What is INFERRED here (the paper does not give the link geometry):

- Two parallel coupled-joint stages in series. Stage A: actuators 1 and 2 move along ``y_B``, their
  carriages ``b_A`` apart along ``x_B``; the link they carry translates along ``y_B`` by the mean
  ``(q1 + q2)/2`` and turns about ``z_B`` by ``alpha = (q1 - q2)/b_A``. Stage B, mounted ``L_AB`` below
  stage A's pivot on its link: actuators 3 and 4 move along the link's ``z``, ``b_B`` apart; its link
  translates by ``(q3 + q4)/2`` and turns about the link's ``y`` by ``beta = (q3 - q4)/b_B``.
  The coupling is modelled as a linear differential (rotation = differential travel / baseline): a
  rod-and-slider linkage would give ``atan`` of the same ratio, within 3 % over the ±15° used here.
- Actuator 5 moves the tool holder (point ``p5``, the frame of the fifth joint, eq. 1) along the tool
  axis, ``L_B5 + q5`` from stage B's pivot; the tip ``p_tool`` is ``L_TOOL`` further along the axis.
- The common mode of the two stages translates the tool by ±15 mm along ``y_B`` and ``z_B``; the axial
  actuator adds ±15 mm along the tool (``-x_B`` when untilted): the paper's 30 mm cube. (The paper
  credits the cube to the first four actuators; with two rotations and only four actuators in two
  pairs, a third translation edge has to come from the fifth.)
- Dimensions (``b_A = b_B = 30 mm``, ``L_AB = 15 mm``, ``L_B5 = 10 mm``, ``L_TOOL = 35 mm``) are chosen
  for a compact ("tiny", Fig. 2) robot whose tool reaches ~24 mm past the trocar with its holder still
  > 10 mm outside the eye, and whose ±15 mm travel covers the ±20° patch around the posterior pole
  under the RCM constraint with ~3 mm to spare (the pivot about a remote point costs common-mode travel
  in proportion to its distance from the stages, so the stages sit close to the tool).

Base frame ``B`` (paper's convention): ``x_B`` up (away from the eye when untilted), tool axis
``u = R_z(alpha) R_y(beta) (-1, 0, 0)``, pointing from ``p5`` towards the tip. Stage B's pivot::

    O_B = (-L_AB cos(alpha), (q1+q2)/2 - L_AB sin(alpha), (q3+q4)/2)
    p5  = O_B + (L_B5 + q5) u,        p_tool = p5 + L_TOOL u

Task coordinates of the controller (section III): ``x_t = (x, phi, psi)``, the tip's ``x_B`` and two
angles of the tool axis; here ``phi = alpha`` and ``psi = beta`` (``u = (-cos phi cos psi,
-sin phi cos psi, sin psi)``), so the angular rows of ``J_t`` are constant. Lengths in metres, angles in
radians; functions broadcast over leading dimensions of ``q`` (actuator positions, shape ``(..., 5)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Nasseri et al., section IV: "travel ranges of ±15 mm" of the five piezo positioners.
TRAVEL_M = 15e-3
ACTUATOR_NAMES = ("q1", "q2", "q3", "q4", "q5")
N_ACT = 5
# Maximum piezo speed (chosen): 5 mm/s, well within what stick-slip piezo stages reach (> 10 mm/s) and slow
# enough that the tip (levered ~0.5-1x) stays below a few mm/s near the retina.
VMAX_M_S = 5e-3


@dataclass(frozen=True)
class TumGeometry:
    """Inferred link geometry (see the module docstring), metres."""

    b_a: float = 0.030  # stage A carriage separation (chosen)
    b_b: float = 0.030  # stage B carriage separation (chosen)
    l_ab: float = 0.015  # stage A pivot to stage B pivot (chosen)
    l_b5: float = 0.010  # stage B pivot to the tool holder p5 at q5 = 0 (chosen)
    l_tool: float = 0.035  # tool holder p5 to the tip: the instrument's free length (chosen)


GEOM = TumGeometry()


class AlgorithmicSingularityError(ValueError):
    """The extended Jacobian (eq. 9) is (nearly) rank deficient: an algorithmic singularity."""


def _q(q):
    q = np.asarray(q, dtype=float)
    if q.shape[-1] != N_ACT:
        raise ValueError(f"actuator positions must have {N_ACT} entries in the last axis, got shape {q.shape}")
    return q


def angles(q, g: TumGeometry = GEOM) -> tuple[np.ndarray, np.ndarray]:
    """``(phi, psi) = (alpha, beta)``: the rotations of stages A and B."""
    q = _q(q)
    return (q[..., 0] - q[..., 1]) / g.b_a, (q[..., 2] - q[..., 3]) / g.b_b


def axis_from_angles(phi, psi) -> np.ndarray:
    """Tool axis ``u(phi, psi)`` (unit, from ``p5`` towards the tip), base frame."""
    phi, psi = np.asarray(phi, dtype=float), np.asarray(psi, dtype=float)
    cp, sp, cs, ss = np.cos(phi), np.sin(phi), np.cos(psi), np.sin(psi)
    return np.stack([-cp * cs, -sp * cs, ss], axis=-1)


def angles_from_axis(u) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`axis_from_angles` on the branch ``|psi| < 90°`` (the robot's)."""
    u = np.asarray(u, dtype=float)
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    return np.arctan2(-u[..., 1], -u[..., 0]), np.arcsin(np.clip(u[..., 2], -1.0, 1.0))


def tool_axis(q, g: TumGeometry = GEOM) -> np.ndarray:
    return axis_from_angles(*angles(q, g))


def stage_b_origin(q, g: TumGeometry = GEOM) -> np.ndarray:
    q = _q(q)
    a, _ = angles(q, g)
    return np.stack([-g.l_ab * np.cos(a), 0.5 * (q[..., 0] + q[..., 1]) - g.l_ab * np.sin(a),
                     0.5 * (q[..., 2] + q[..., 3])], axis=-1)


def p5(q, g: TumGeometry = GEOM) -> np.ndarray:
    """The tool holder ``p5`` (frame of the fifth joint, eq. 1), base frame."""
    q = _q(q)
    return stage_b_origin(q, g) + (g.l_b5 + q[..., 4])[..., None] * tool_axis(q, g)


def tip(q, g: TumGeometry = GEOM) -> np.ndarray:
    """The tool tip ``p_tool``, base frame."""
    q = _q(q)
    return stage_b_origin(q, g) + (g.l_b5 + q[..., 4] + g.l_tool)[..., None] * tool_axis(q, g)


def _axis_derivatives(q, g):
    a, b = angles(q, g)
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    du_da = np.stack([sa * cb, -ca * cb, np.zeros_like(a)], axis=-1)
    du_db = np.stack([ca * sb, sa * sb, cb], axis=-1)
    do_da = np.stack([g.l_ab * sa, -g.l_ab * ca, np.zeros_like(a)], axis=-1)
    return du_da, du_db, do_da


def _point_jacobian(q, g: TumGeometry, dist) -> np.ndarray:
    """Jacobian of ``O_B + dist(q5) u`` where ``dist = offset + q5``; shape (..., 3, 5)."""
    q = _q(q)
    du_da, du_db, do_da = _axis_derivatives(q, g)
    u = tool_axis(q, g)
    d = dist[..., None]
    dp_da = do_da + d * du_da
    dp_db = d * du_db
    ey = np.zeros(q.shape[:-1] + (3,))
    ey[..., 1] = 0.5
    ez = np.zeros(q.shape[:-1] + (3,))
    ez[..., 2] = 0.5
    cols = [ey + dp_da / g.b_a, ey - dp_da / g.b_a, ez + dp_db / g.b_b, ez - dp_db / g.b_b, u]
    return np.stack(cols, axis=-1)


def jacobian_p5(q, g: TumGeometry = GEOM) -> np.ndarray:
    """``J_5 = d p5 / d q``, shape (..., 3, 5)."""
    q = _q(q)
    return _point_jacobian(q, g, g.l_b5 + q[..., 4])


def jacobian_tip(q, g: TumGeometry = GEOM) -> np.ndarray:
    """``J_tool = d p_tool / d q``, shape (..., 3, 5)."""
    q = _q(q)
    return _point_jacobian(q, g, g.l_b5 + q[..., 4] + g.l_tool)


def task(q, g: TumGeometry = GEOM) -> np.ndarray:
    """Task coordinates ``x_t = (x, phi, psi)`` (section III): tip ``x_B`` and the two axis angles."""
    phi, psi = angles(q, g)
    return np.stack([tip(q, g)[..., 0], phi, psi], axis=-1)


def task_jacobian(q, g: TumGeometry = GEOM) -> np.ndarray:
    """``J_t = d x_t / d q`` of eq. (7), shape (..., 3, 5)."""
    q = _q(q)
    jt = np.zeros(q.shape[:-1] + (3, 5))
    jt[..., 0, :] = jacobian_tip(q, g)[..., 0, :]
    jt[..., 1, 0], jt[..., 1, 1] = 1.0 / g.b_a, -1.0 / g.b_a
    jt[..., 2, 2], jt[..., 2, 3] = 1.0 / g.b_b, -1.0 / g.b_b
    return jt


def rcm_point(q, lam, g: TumGeometry = GEOM) -> np.ndarray:
    """Eq. (1): ``p_rcm = p5 + lambda (p_tool - p5)``."""
    lam = np.asarray(lam, dtype=float)[..., None]
    a, b = p5(q, g), tip(q, g)
    return a + lam * (b - a)


def rcm_jacobian(q, lam, g: TumGeometry = GEOM) -> np.ndarray:
    """Eq. (4): ``J_rcm = [J_5 + lambda (J_tool - J_5), p_tool - p5]``, shape (..., 3, 6)."""
    lam = np.asarray(lam, dtype=float)[..., None, None]
    j5, jt = jacobian_p5(q, g), jacobian_tip(q, g)
    col = (tip(q, g) - p5(q, g))[..., None]
    return np.concatenate([j5 + lam * (jt - j5), col], axis=-1)


def extended_jacobian(q, lam, g: TumGeometry = GEOM) -> np.ndarray:
    """Eq. (9): ``J_ext = [[J_t, 0], [J_rcm]]``, shape (..., 6, 6), acting on ``(q_dot, lambda_dot)``."""
    jt = task_jacobian(q, g)
    top = np.concatenate([jt, np.zeros(jt.shape[:-1] + (1,))], axis=-1)
    return np.concatenate([top, rcm_jacobian(q, lam, g)], axis=-2)


def lambda_of_point(q, point, g: TumGeometry = GEOM) -> np.ndarray:
    """``lambda`` of the point of the tool axis closest to ``point`` (eq. 1's parameter)."""
    a, b = p5(q, g), tip(q, g)
    d = b - a
    return np.sum((np.asarray(point, dtype=float) - a) * d, axis=-1) / np.sum(d * d, axis=-1)


def rcm_inverse_kinematics(p_rcm, p_tip, g: TumGeometry = GEOM) -> np.ndarray:
    """Closed-form actuator positions that put the tool axis through ``p_rcm`` and the tip at ``p_tip``.

    The axis direction fixes ``(phi, psi)`` and so ``q1 - q2``, ``q3 - q4``; stage B's pivot must lie on
    the line, at ``x_B = -L_AB cos(phi)``, which fixes the common modes; the tip's distance along the axis
    fixes ``q5``. Broadcasts; no limit check (see :func:`within_travel`). Raises ``ValueError`` where the
    tip coincides with the RCM (no axis) or the axis is horizontal in ``x_B`` (never within travel).
    """
    p_rcm, p_tip = np.asarray(p_rcm, dtype=float), np.asarray(p_tip, dtype=float)
    d = p_tip - p_rcm
    n = np.linalg.norm(d, axis=-1)
    if np.any(n < 1e-12):
        raise ValueError("the tip coincides with the RCM: the tool axis is undefined")
    u = d / n[..., None]
    if np.any(np.abs(u[..., 0]) < 1e-9):
        raise ValueError("the tool axis would be perpendicular to x_B: not reachable by this robot")
    phi, psi = angles_from_axis(u)
    t = (-g.l_ab * np.cos(phi) - p_rcm[..., 0]) / u[..., 0]
    ob = p_rcm + t[..., None] * u
    y_a = ob[..., 1] + g.l_ab * np.sin(phi)
    z_b = ob[..., 2]
    q5 = np.sum((p_tip - ob) * u, axis=-1) - g.l_b5 - g.l_tool
    return np.stack([y_a + 0.5 * g.b_a * phi, y_a - 0.5 * g.b_a * phi, z_b + 0.5 * g.b_b * psi,
                     z_b - 0.5 * g.b_b * psi, q5], axis=-1)


def within_travel(q, margin_m: float = 0.0) -> np.ndarray:
    """True where every actuator is within ±(15 mm - margin)."""
    return np.all(np.abs(np.asarray(q)) <= TRAVEL_M - margin_m, axis=-1)


def rcm_distance(q, point, g: TumGeometry = GEOM) -> np.ndarray:
    """Distance from ``point`` to the tool axis line (the RCM error when ``point`` is the trocar)."""
    a = tip(q, g)
    u = tool_axis(q, g)
    w = np.asarray(point, dtype=float) - a
    perp = w - np.sum(w * u, axis=-1, keepdims=True) * u
    return np.linalg.norm(perp, axis=-1)


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# The paper's upright frame P (x up, y towards the trocar side, z = -x of the eye frame) from the eye /
# world frame of vitreo (z up towards the microscope, trocar on +y): v_P = M_PW v_W.
M_PW = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def base_rotation_world(tilt_rad: float) -> np.ndarray:
    """``R_WB``: base axes in the world frame for a base tilted by ``tilt`` about the paper's ``z``.

    A positive tilt turns the untilted tool direction ``-x_B`` towards ``-y`` (away from the trocar
    side), i.e. towards the direction from the trocar to the posterior pole."""
    return M_PW.T @ rot_z(tilt_rad)


def eye_rotation_world(rot_z_rad: float = 0.0, rot_y_rad: float = 0.0) -> np.ndarray:
    """World rotation of the eye by the paper's rotations about its ``z`` then ``y`` axes (section II-B).

    Sign (inferred; the paper gives none): a positive rotation about ``z`` lifts the trocar towards the
    microscope, turning the optical axis away from the trocar side. The paper's asymmetric range
    (-10° to +30°) suggests it: the opposite turn takes the trocar towards the equator, where a tool
    coming from above cannot pass. ``y`` points from the eye centre towards the trocar side."""
    return M_PW.T @ rot_z(-rot_z_rad) @ rot_y(rot_y_rad) @ M_PW
