"""Kinematics of the two-armed Stewart-Gough + IODR eye-surgery robot, as plain numpy functions.

Source: W. Wei, R. Goldman, N. Simaan, H. Fine, S. Chang, "Design and theoretical evaluation of
micro-surgical manipulators for orbital manipulation and intraocular dexterity", ICRA 2007
(``../shared/seeds/wei2007_two_arm_stewart_iodr.txt``), section III and the appendix.

Conventions of the paper, kept here:

- *twist* ``[v; w]``: the linear velocity comes first (footnote of section III-A);
- every vector is expressed in the world frame ``{W}`` (``z_W`` vertical, up towards the microscope;
  ``y_W`` superior). The eye centre is the world origin and the eye frame ``{E}`` is parallel to ``{W}``
  when the eye is not rotated — the same eye frame as ``vitreo.eye`` (``+z`` towards the cornea);
- lengths in metres, angles in radians (SI); ``twist_transform(a)`` is the paper's ``W(a)``.

Each arm ``i`` is the chain base ``{B_i}`` -> Stewart moving platform ``{P_i}`` (6 legs, eq. 1) ->
the 40 mm locked adjustable link to ``{Q_i}`` (``z_Q`` along the cannula) -> the 60 mm straight cannula
to ``{N_i}`` (rotated by ``q_s1`` about the cannula axis) -> the pre-bent NiTi tube of bending radius
``r`` = 5 mm, extended to the bending angle ``q_s2``, ending at the end effector ``{G_i}``.

The IODR tube is a constant-curvature arc in the ``x_N``-``z_N`` plane: bending by ``q_s2`` about
``y_N`` (eq. 9: ``w_G = w_N + q_s2' y_N``), so its arc length is ``r q_s2`` and
``N->G = r (1 - cos q_s2) x_N + r sin q_s2 z_N``. ``r_G`` of eq. (8) is then ``d(N->G)/d q_s2 =
r (sin q_s2 x_N + cos q_s2 z_N) = r z_G`` — the paper's ``r̂_G`` scaled by ``r`` so that ``q_s2`` is the
"bending angular rate" the paper names (section III-A) and eq. (35)'s ``1/L_s`` makes the column
dimensionless.

Geometry the paper gives (section II-C, Table I): platform radius 30 mm, base radius 42 mm, separation
angles 20° (platform) and 40° (base), leg lengths and strokes of Table I, adjustable link 40 mm, cannula
60 mm, bending radius 5 mm, eye radius 11.5 mm, incisions 4 mm from the pupil. What it does not give and
we chose (named constants below): the pairing of base and platform joints (the usual 6-6 layout), the
home leg length, the direction of the adjustable link (along the platform normal), the arm placement
("sideways": the Stewart base normal horizontal, ``x_B`` parallel to ``z_W``, section III-A).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vitreo.spatial import matrix_to_rotvec, rotvec_to_matrix, skew  # noqa: F401  (part of this API)

# --- section II-C and Table I (Wei et al. 2007) ------------------------------------------------------
PLATFORM_RADIUS_M = 30e-3  # section II-C 1): radius of the moving platform 30 mm
BASE_RADIUS_M = 42e-3  # section II-C 1): radius of the base 42 mm
PLATFORM_SEPARATION_RAD = math.radians(20.0)  # section II-C 2): platform separation angle 20 deg
BASE_SEPARATION_RAD = math.radians(40.0)  # section II-C 2): base separation angle 40 deg
LEG_MIN_M = np.array([66, 74, 65, 61, 68, 63]) * 1e-3  # Table I: minimum leg lengths
LEG_MAX_M = np.array([100, 95, 105, 102, 95, 100]) * 1e-3  # Table I: maximum leg lengths
LEG_STROKE_M = LEG_MAX_M - LEG_MIN_M  # Table I: strokes 34, 21, 40, 41, 27, 37 mm
LINK_LENGTH_M = 40e-3  # section II-C 4): the adjustable link is 40 mm (also L_p of eqs. 33-36)
CANNULA_LENGTH_M = 60e-3  # section II-C: IODR cannula length 60 mm
BEND_RADIUS_M = 5e-3  # section II-C: bending radius of the pre-shaped NiTi tube 5 mm (also L_s)
CANNULA_DIAMETER_M = 0.91e-3  # section II-C: cannula diameter 0.91 mm
TUBE_DIAMETER_M = 0.55e-3  # section II-C: inner tube diameter 0.55 mm

# --- chosen ------------------------------------------------------------------------------------------
# Home leg length: every leg at 84.5 mm, the middle of the range common to all six legs of Table I
# (the largest minimum is 74 mm, the smallest maximum 95 mm).
HOME_LEG_LENGTH_M = 84.5e-3
# Scan centre of section IV: w-v-w Euler angles [5 pi/6, 7 pi/4] of a retinal point. We read the first
# as the polar angle from +z_W (5 pi/6: 30 deg from the posterior pole, in the lower hemisphere the robot
# must reach, section II-C 2)) and the second as the azimuth about z_W from x_W.
SCAN_CENTER_RAD = (5 * math.pi / 6, 7 * math.pi / 4)


# --- small helpers -----------------------------------------------------------------------------------


def cross3(a, b) -> np.ndarray:
    """``a x b`` of two 3-vectors: ``np.cross``'s very operations (each component one product minus
    another, in float64), without its axis handling (several numpy calls per cross product)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _cross_rows(s: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Row-wise ``s_j x u_j`` of two (n, 3) arrays, with ``np.cross``'s operations."""
    return np.column_stack([s[:, 1] * u[:, 2] - s[:, 2] * u[:, 1], s[:, 2] * u[:, 0] - s[:, 0] * u[:, 2],
                            s[:, 0] * u[:, 1] - s[:, 1] * u[:, 0]])


def rot(axis: str, angle: float) -> np.ndarray:
    """``Rot(x|y|z, angle)``."""
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    raise ValueError(f"axis must be 'x', 'y' or 'z', got {axis!r}")


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    ax = np.cross(a, b)
    s = float(np.linalg.norm(ax))
    if s < 1e-15:
        return np.eye(3)
    return rotvec_to_matrix(ax / s * math.atan2(s, float(a @ b)))


def twist_transform(a: np.ndarray) -> np.ndarray:
    """The paper's twist transformation operator ``W(a) = [[I, [-a x]], [0, I]]`` (section III-A):
    the twist of a frame displaced by ``a`` from a frame moving with the twist ``[v; w]``."""
    w = np.eye(6)
    w[:3, 3:] = -skew(a)
    return w


# --- Stewart-Gough platform (eq. 1) ------------------------------------------------------------------


def stewart_joint_points() -> tuple[np.ndarray, np.ndarray]:
    """Base and platform joint centres in their own frames (6 x 3 each), leg ``j`` joining row ``j`` of both.

    Base joints in pairs at 0, 120, 240 deg, 40 deg apart; platform joints in pairs at 60, 180, 300 deg,
    20 deg apart (section II-C 2)); each leg joins a base joint to the nearest platform joint of the
    neighbouring pair (the usual 6-6 layout; the paper does not draw the pairing)."""
    hb, hp = BASE_SEPARATION_RAD / 2, PLATFORM_SEPARATION_RAD / 2
    base_ang = [-hb, hb, 2 * math.pi / 3 - hb, 2 * math.pi / 3 + hb, 4 * math.pi / 3 - hb, 4 * math.pi / 3 + hb]
    plat_ang = [-math.pi / 3 + hp, math.pi / 3 - hp, math.pi / 3 + hp, math.pi - hp, math.pi + hp,
                5 * math.pi / 3 - hp]
    base = np.array([[BASE_RADIUS_M * math.cos(a), BASE_RADIUS_M * math.sin(a), 0.0] for a in base_ang])
    plat = np.array([[PLATFORM_RADIUS_M * math.cos(a), PLATFORM_RADIUS_M * math.sin(a), 0.0] for a in plat_ang])
    return base, plat


BASE_POINTS_B, PLATFORM_POINTS_P = stewart_joint_points()


def home_height() -> float:
    """Height of the platform over the base (along ``z_B``) with all legs at ``HOME_LEG_LENGTH_M``."""
    d = PLATFORM_POINTS_P[0, :2] - BASE_POINTS_B[0, :2]
    return math.sqrt(HOME_LEG_LENGTH_M**2 - float(d @ d))


@dataclass(frozen=True)
class ArmGeometry:
    """Where one arm sits and how its locked set-up joints are set (all in the world frame).

    ``base_pos``/``base_rot``: ``{B_i}`` in ``{W}``; ``link_p``: the vector ``P->Q`` in the platform frame;
    ``q_rot_p``: the orientation of ``{Q_i}`` in the platform frame (``z_Q`` along the cannula)."""

    base_pos: np.ndarray
    base_rot: np.ndarray
    link_p: np.ndarray
    q_rot_p: np.ndarray
    cannula_length: float = CANNULA_LENGTH_M
    bend_radius: float = BEND_RADIUS_M

    def base_points(self) -> np.ndarray:
        """Base joint centres in ``{W}`` (6 x 3)."""
        return self.base_pos + BASE_POINTS_B @ self.base_rot.T

    def home_platform(self) -> tuple[np.ndarray, np.ndarray]:
        """Platform pose ``(p, R)`` in ``{W}`` with every leg at the home length (``R = R_B``)."""
        return self.base_pos + self.base_rot[:, 2] * home_height(), self.base_rot.copy()


def stewart_leg_vectors(geom: ArmGeometry, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Leg vectors ``a_j -> b_j`` (base joint to platform joint) in ``{W}``, shape (6, 3)."""
    return p + PLATFORM_POINTS_P @ r.T - geom.base_points()


def stewart_inverse_kinematics(geom: ArmGeometry, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Leg lengths ``q_P`` (6,) of the platform pose ``(p, R)`` (``{P_i}`` in ``{W}``)."""
    return np.linalg.norm(stewart_leg_vectors(geom, p, r), axis=1)


# Memo of the per-pose quantities that one control step asks for many times (the frames of an arm 18
# times, J_P and its inverse 6-8 times per two-arm step): the same inputs give the very same arrays, so the
# results are bitwise those of the computation. Keyed by the geometry object (kept alive by its entry, so
# its id is not reused) and the exact bytes of the pose; a few entries: the poses of the current step.
_MEMO: dict = {}
_MEMO_SIZE = 32


def _memo_key(kind: str, geom, *arrays) -> tuple:
    return (kind, id(geom), *(None if a is None else np.asarray(a, dtype=float).tobytes() for a in arrays))


def _memo_get(key, geom):
    hit = _MEMO.get(key)
    return hit[1] if hit is not None and hit[0] is geom else None


def _memo_put(key, geom, value):
    if len(_MEMO) >= _MEMO_SIZE:
        _MEMO.clear()
    _MEMO[key] = (geom, value)
    return value


def stewart_jacobian(geom: ArmGeometry, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``J_P`` of eq. (1), ``J_P x_P' = q_P'``: row ``j`` is ``[u_j, (R s_j) x u_j]`` with ``u_j`` the unit
    leg direction and ``s_j`` the platform joint; ``x_P' = [v_P; w_P]`` in ``{W}``. Shape (6, 6); a new
    array each call (the memo keeps its own copy)."""
    key = _memo_key("jp", geom, p, r)
    hit = _memo_get(key, geom)
    if hit is not None:
        return hit.copy()
    return _memo_put(key, geom, _stewart_jacobian(geom, p, r)).copy()


def stewart_jacobian_inverse(geom: ArmGeometry, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``J_P^-1`` (memoized like :func:`stewart_jacobian`; read-only: do not modify it)."""
    key = _memo_key("jp_inv", geom, p, r)
    hit = _memo_get(key, geom)
    if hit is not None:
        return hit
    inv = np.linalg.inv(stewart_jacobian(geom, p, r))
    inv.flags.writeable = False
    return _memo_put(key, geom, inv)


def _stewart_jacobian(geom: ArmGeometry, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    legs = stewart_leg_vectors(geom, p, r)
    u = legs / np.linalg.norm(legs, axis=1, keepdims=True)
    s = PLATFORM_POINTS_P @ r.T
    return np.hstack([u, _cross_rows(s, u)])


def stewart_forward_kinematics(geom: ArmGeometry, lengths: np.ndarray, p0: np.ndarray, r0: np.ndarray,
                               tol: float = 1e-13, max_iter: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Platform pose from leg lengths by Newton's method on eq. (1), starting at ``(p0, R0)``."""
    p, r = np.array(p0, float), np.array(r0, float)
    lengths = np.asarray(lengths, float)
    for _ in range(max_iter):
        err = lengths - stewart_inverse_kinematics(geom, p, r)
        if float(np.max(np.abs(err))) < tol:
            return p, r
        dx = np.linalg.solve(stewart_jacobian(geom, p, r), err)
        p = p + dx[:3]
        r = rotvec_to_matrix(dx[3:]) @ r
    raise ValueError("Stewart forward kinematics did not converge (singular pose or unreachable lengths)")


# --- frames along one arm (eqs. 2-12) ----------------------------------------------------------------


@dataclass(frozen=True)
class ArmFrames:
    """Origins and orientations (in ``{W}``) of ``{P}``, ``{Q}``, ``{N}``, ``{G}`` of one arm."""

    p: np.ndarray
    r_p: np.ndarray
    q: np.ndarray
    r_q: np.ndarray
    n: np.ndarray
    r_n: np.ndarray
    g: np.ndarray
    r_g: np.ndarray


def iodr_tip_offset(q_s2: float, r: float = BEND_RADIUS_M) -> np.ndarray:
    """``N->G`` in ``{N}``: the constant-curvature arc of radius ``r`` bent by ``q_s2`` about ``y_N``."""
    return np.array([r * (1.0 - math.cos(q_s2)), 0.0, r * math.sin(q_s2)])


def arm_frames(geom: ArmGeometry, p: np.ndarray, r_p: np.ndarray, q_s: np.ndarray | None = None) -> ArmFrames:
    """Frames of one arm for the platform pose ``(p, R_P)`` and IODR joints ``q_s = (q_s1, q_s2)``.

    ``q_s=None`` is the 7-DoF tool of section IV (straight rotary cannula, no tube): ``G = N``. Memoized
    per pose (see ``_MEMO``): the frames' arrays are read-only."""
    key = _memo_key("frames", geom, p, r_p, q_s)
    hit = _memo_get(key, geom)
    if hit is not None:
        return hit
    f = _arm_frames(geom, np.array(p, dtype=float), np.array(r_p, dtype=float), q_s)
    for a in (f.p, f.r_p, f.q, f.r_q, f.n, f.r_n, f.g, f.r_g):
        a.flags.writeable = False
    return _memo_put(key, geom, f)


def _arm_frames(geom: ArmGeometry, p: np.ndarray, r_p: np.ndarray, q_s) -> ArmFrames:
    q_s1, q_s2 = (0.0, 0.0) if q_s is None else (float(q_s[0]), float(q_s[1]))
    q = p + r_p @ geom.link_p
    r_q = r_p @ geom.q_rot_p
    n = q + r_q[:, 2] * geom.cannula_length
    r_n = r_q @ rot("z", q_s1)  # eq. (6): the cannula rotates about z_Q
    g = n + r_n @ iodr_tip_offset(q_s2, geom.bend_radius)
    r_g = r_n @ rot("y", q_s2)  # eq. (9): the tube bends about y_N
    return ArmFrames(p, r_p, q, r_q, n, r_n, g, r_g)


def hybrid_jacobian(geom: ArmGeometry, p: np.ndarray, r_p: np.ndarray, q_s: np.ndarray) -> np.ndarray:
    """``J_h = [C B A J_P^-1, J_s]`` of eq. (13): ``x_G' = J_h [q_P'; q_s']``, shape (6, 8)."""
    f = arm_frames(geom, p, r_p, q_s)
    a = twist_transform(f.q - f.p)  # eq. (4)
    b = twist_transform(f.n - f.q)  # eq. (7)
    c = twist_transform(f.g - f.n)  # eq. (10)
    j_p_inv = stewart_jacobian_inverse(geom, p, r_p)
    z_q = f.r_q[:, 2]
    j_s = np.zeros((6, 2))  # eq. (12)
    j_s[:3, 0] = -cross3(f.g - f.n, z_q)
    j_s[3:, 0] = z_q
    j_s[:3, 1] = geom.bend_radius * f.r_g[:, 2]  # r_G = r z_G (module docstring)
    j_s[3:, 1] = f.r_n[:, 1]
    return np.hstack([c @ b @ a @ j_p_inv, j_s])


def straight_cannula_jacobian(geom: ArmGeometry, p: np.ndarray, r_p: np.ndarray) -> np.ndarray:
    """The 7-DoF Jacobian of section IV (eq. 33 before normalization): Stewart platform plus the rotation
    of a straight cannula about its axis, tip at ``N``: ``[B A J_P^-1, [0; z_Q]]``, shape (6, 7)."""
    f = arm_frames(geom, p, r_p, None)
    a = twist_transform(f.q - f.p)
    b = twist_transform(f.n - f.q)
    j_p_inv = stewart_jacobian_inverse(geom, p, r_p)
    col = np.concatenate([np.zeros(3), f.r_q[:, 2]])
    return np.hstack([b @ a @ j_p_inv, col[:, None]])


# --- eye (eqs. 14-20) --------------------------------------------------------------------------------


def eye_rotation_rpy(alpha: float, beta: float, gamma: float) -> np.ndarray:
    """``W_R_e = R_z(gamma) R_y(beta) R_x(alpha)`` (section III-B 2), roll-pitch-yaw about world axes)."""
    return rot("z", gamma) @ rot("y", beta) @ rot("x", alpha)


def eye_rpy_rate_matrix(alpha: float, beta: float, gamma: float) -> np.ndarray:
    """``E`` with ``w_e = E [alpha', beta', gamma']`` for the RPY angles of :func:`eye_rotation_rpy`.

    The paper's eq. (14) writes the eye's angular velocity as ``x_e' = [alpha', beta', gamma']`` and uses
    it as ``w_e`` in (15)-(32); that holds at ``alpha = beta = 0`` (``E = I``). We keep ``w_e`` as the
    unknown of eq. (32) and give ``E`` for converting RPY rates."""
    del alpha
    cb, sb, cg, sg = math.cos(beta), math.sin(beta), math.cos(gamma), math.sin(gamma)
    return np.array([[cg * cb, -sg, 0.0], [sg * cb, cg, 0.0], [-sb, 0.0, 1.0]])


def eye_point_velocity_matrix(e_to_point: np.ndarray) -> np.ndarray:
    """``T_i = [(-e->t_i) x]`` of eq. (15) (and ``M_i`` of eq. 29): ``v_point = T w_e``."""
    return skew(-np.asarray(e_to_point, float))


def eye_twist_matrix(e_to_target: np.ndarray) -> np.ndarray:
    """``D_i = [T_i; I]`` of eq. (20), shape (6, 3)."""
    return np.vstack([eye_point_velocity_matrix(e_to_target), np.eye(3)])


def relative_twist(j_h: np.ndarray, qd_h: np.ndarray, e_to_target: np.ndarray, w_e: np.ndarray) -> np.ndarray:
    """Twist of the end effector relative to the retinal point ``t_i`` (eq. 20): ``J_h q_h' - D_i w_e``."""
    return j_h @ qd_h - eye_twist_matrix(e_to_target) @ w_e


# --- 5-DoF Euler parameterization (eqs. 21-22, appendix eqs. 37-40) ----------------------------------


def zyz_angles_of_axis(z_axis: np.ndarray) -> tuple[float, float]:
    """First two w-v-w Euler angles ``(phi, theta)`` of a frame whose z axis is ``z_axis`` (section III-B 4):
    ``phi`` from ``x_W`` to the projection of ``z`` on the ``x_W y_W`` plane, ``theta`` from ``z_W`` to ``z``."""
    z = np.asarray(z_axis, float) / np.linalg.norm(z_axis)
    return math.atan2(z[1], z[0]), math.acos(max(-1.0, min(1.0, float(z[2]))))


def euler_rate_matrix(phi: float, theta: float) -> np.ndarray:
    """``R_i`` of eq. (37): ``[w_x, w_y, w_z] = R_i [phi', theta', psi']`` (w-v-w Euler angles)."""
    sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
    return np.array([[0.0, -sp, cp * st], [0.0, cp, sp * st], [1.0, 0.0, ct]])


def euler_twist_matrix(phi: float, theta: float) -> np.ndarray:
    """``S_i = diag(I, R_i^-1)`` of eq. (38), shape (6, 6). Singular where ``sin theta = 0``."""
    s = np.eye(6)
    s[3:, 3:] = np.linalg.inv(euler_rate_matrix(phi, theta))
    return s


def five_dof_matrix(z_axis: np.ndarray) -> np.ndarray:
    """``K_i = [I_5, 0] S_i`` of eq. (40) for an end effector whose z axis is ``z_axis``, shape (5, 6):
    ``x~ = K_i x'`` drops the third Euler rate (rotation about ``z_G``, unachievable, section III-B 4))."""
    phi, theta = zyz_angles_of_axis(z_axis)
    return euler_twist_matrix(phi, theta)[:5]


# --- incision constraints (eqs. 23-31) and the unified system (eq. 32) -------------------------------


def needle_point_matrix(geom: ArmGeometry, p: np.ndarray, r_p: np.ndarray, m_prime: np.ndarray) -> np.ndarray:
    """``F_i`` of eq. (28): ``v_m' = F_i q_h'`` for the point ``m'`` of the cannula, shape (3, 8).

    ``F_i = ([I, 0] - E_i [0, I]) A_i J_P^-1 [I_6, 0]`` with ``E_i = [q_i->m'_i x]``; the IODR joints do not
    move points of the straight cannula (``q_s1`` spins it about its own axis)."""
    f = arm_frames(geom, p, r_p, None)
    a = twist_transform(f.q - f.p)
    e = skew(np.asarray(m_prime, float) - f.q)
    sel = np.hstack([np.eye(3), np.zeros((3, 3))]) - e @ np.hstack([np.zeros((3, 3)), np.eye(3)])
    j6 = sel @ a @ stewart_jacobian_inverse(geom, p, r_p)
    return np.hstack([j6, np.zeros((3, 2))])


def incision_constraint(geom: ArmGeometry, p: np.ndarray, r_p: np.ndarray, e_to_m: np.ndarray,
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (30)-(31): ``(G_i F_i, G_i M_i)``, shapes (2, 8) and (2, 3), with ``G_i = [x_Q, y_Q]^t``.

    ``e_to_m`` is the incision point ``m_i`` relative to the eye centre; ``m'_i`` is the point of the cannula
    axis closest to it (the instantaneously coincident point when the RCM holds)."""
    f = arm_frames(geom, p, r_p, None)
    z = f.r_q[:, 2]
    m = np.asarray(e_to_m, float)  # the eye centre is the world origin
    m_prime = f.q + z * float((m - f.q) @ z)
    g = f.r_q[:, :2].T
    return g @ needle_point_matrix(geom, p, r_p, m_prime), g @ eye_point_velocity_matrix(m)


def unified_system(arms: list[tuple[ArmGeometry, np.ndarray, np.ndarray, np.ndarray]],
                   e_to_targets: list[np.ndarray], e_to_incisions: list[np.ndarray],
                   straight: tuple[bool, bool] = (False, False)) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (32): ``L q_h' = Rhs [x~_1; x~_2; w_e]`` for the two arms, returning ``(L, Rhs)`` of shapes
    (14, 16) and (14, 13).

    ``arms[i] = (geom, p, R_P, q_s)``; ``e_to_targets[i]``: the retinal point ``t_i`` (eye centre at the
    origin); ``e_to_incisions[i]``: the incision ``m_i``. Rows: ``K_1 J_h1`` (5), ``K_2 J_h2`` (5),
    ``G_1 F_1`` (2), ``G_2 F_2`` (2). ``K_i`` uses the end effector's ``z_G``."""
    if len(arms) != 2 or len(e_to_targets) != 2 or len(e_to_incisions) != 2:
        raise ValueError("the unified system of eq. (32) needs exactly two arms, targets and incisions")
    lhs = np.zeros((14, 16))
    rhs = np.zeros((14, 13))
    for i, ((geom, p, r_p, q_s), t, m) in enumerate(zip(arms, e_to_targets, e_to_incisions)):
        j_h = hybrid_jacobian(geom, p, r_p, q_s)
        z_g = arm_frames(geom, p, r_p, q_s).r_g[:, 2]
        k = five_dof_matrix(z_g)
        cols = slice(8 * i, 8 * i + 8)
        lhs[5 * i:5 * i + 5, cols] = k @ j_h
        rhs[5 * i:5 * i + 5, 5 * i:5 * i + 5] = np.eye(5)
        rhs[5 * i:5 * i + 5, 10:13] = k @ eye_twist_matrix(t)
        gf, gm = incision_constraint(geom, p, r_p, m)
        lhs[10 + 2 * i:12 + 2 * i, cols] = gf
        rhs[10 + 2 * i:12 + 2 * i, 10:13] = gm
    return lhs, rhs


def solve_rates(lhs: np.ndarray, b: np.ndarray, row_weights: np.ndarray | None = None,
                joint_weights: np.ndarray | None = None, damping: float = 1e-6) -> np.ndarray:
    """Weighted damped least squares of ``lhs q' = b``: minimises ``|W_r (lhs q' - b)|^2 + damping^2
    |W_q^-1 q'|^2`` — the minimum-(weighted-)norm solution of eq. (32) where it is solvable, a balanced
    compromise near singularities. ``joint_weights`` scale how freely each joint moves."""
    wr = np.ones(lhs.shape[0]) if row_weights is None else np.asarray(row_weights, float)
    wq = np.ones(lhs.shape[1]) if joint_weights is None else np.asarray(joint_weights, float)
    a = (lhs * wr[:, None]) * wq[None, :]
    y = np.linalg.solve(a @ a.T + damping**2 * np.eye(a.shape[0]), wr * b)
    return wq * (a.T @ y)


# --- KCI (section IV, eqs. 33-36) --------------------------------------------------------------------


def kci(j: np.ndarray) -> float:
    """Kinematic conditioning index: smallest over largest singular value (section IV, refs. [26, 28])."""
    s = np.linalg.svd(j, compute_uv=False)
    return float(s[-1] / s[0]) if s[0] > 0 else 0.0


def normalized_sub_jacobians_7dof(j7: np.ndarray, l_p: float = LINK_LENGTH_M, l_s: float = BEND_RADIUS_M,
                                  ) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (33)-(34): translational ``[I, 0] J diag(I_6, 1/L_s)`` and rotational ``[0, I] J diag(L_p I_6, 1)``."""
    jt = j7[:3] @ np.diag([1, 1, 1, 1, 1, 1, 1.0 / l_s])
    jr = j7[3:] @ np.diag([l_p] * 6 + [1.0])
    return jt, jr


def normalized_sub_jacobians_8dof(j_h: np.ndarray, l_p: float = LINK_LENGTH_M, l_s: float = BEND_RADIUS_M,
                                  ) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (35)-(36): translational ``[I, 0] J_h diag(I_6, I_2/L_s)`` and rotational
    ``[0, I] J_h diag(L_p I_6, I_2)``."""
    jt = j_h[:3] @ np.diag([1.0] * 6 + [1.0 / l_s] * 2)
    jr = j_h[3:] @ np.diag([l_p] * 6 + [1.0, 1.0])
    return jt, jr


# --- the arms' set-up --------------------------------------------------------------------------------


def setup_arm(incision: np.ndarray, cannula_dir: np.ndarray, insertion_m: float,
              base_azimuth: float, x_q: np.ndarray | None = None) -> ArmGeometry:
    """Place one arm "sideways" (section II-C) so that, with every leg at the home length, its cannula
    passes through ``incision`` along ``cannula_dir`` with ``N`` at ``insertion_m`` beyond the incision.

    The Stewart base normal ``z_B`` is horizontal, pointing towards the eye from the azimuth
    ``base_azimuth``; ``x_B`` is parallel to ``z_W`` (section III-A). The adjustable link runs along the
    platform normal (``P->Q = L_link z_P``, chosen); the locked joint sets ``{Q}`` so that ``z_Q`` is the
    cannula direction and ``x_Q`` is as close to ``x_q`` (default ``x_P``) as that allows."""
    d = np.asarray(cannula_dir, float) / np.linalg.norm(cannula_dir)
    z_b = -np.array([math.cos(base_azimuth), math.sin(base_azimuth), 0.0])
    x_b = np.array([0.0, 0.0, 1.0])
    r_b = np.column_stack([x_b, np.cross(z_b, x_b), z_b])
    n = np.asarray(incision, float) + d * insertion_m
    q = n - d * CANNULA_LENGTH_M
    link_p = np.array([0.0, 0.0, LINK_LENGTH_M])
    p = q - r_b @ link_p
    z_q_p = r_b.T @ d
    x_ref = np.array([1.0, 0.0, 0.0]) if x_q is None else r_b.T @ np.asarray(x_q, float)
    x_q_p = x_ref - z_q_p * float(x_ref @ z_q_p)
    x_q_p /= np.linalg.norm(x_q_p)
    q_rot_p = np.column_stack([x_q_p, np.cross(z_q_p, x_q_p), z_q_p])
    base_pos = p - z_b * home_height()
    return ArmGeometry(base_pos=base_pos, base_rot=r_b, link_p=link_p, q_rot_p=q_rot_p)


def platform_pose_for_cannula(geom: ArmGeometry, n_point: np.ndarray, cannula_dir: np.ndarray,
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Platform pose that puts ``N`` at ``n_point`` with ``z_Q`` along ``cannula_dir``, the platform
    turned from its home orientation by the smallest rotation that does it."""
    d = np.asarray(cannula_dir, float) / np.linalg.norm(cannula_dir)
    _, r_home = geom.home_platform()
    r_p = minimal_rotation(r_home @ geom.q_rot_p[:, 2], d) @ r_home
    q = np.asarray(n_point, float) - d * geom.cannula_length
    return q - r_p @ geom.link_p, r_p


def iodr_cannula_for_target(incision: np.ndarray, target: np.ndarray, bend: float, bend_towards: np.ndarray,
                            bend_radius: float = BEND_RADIUS_M) -> tuple[np.ndarray, np.ndarray, float]:
    """Cannula direction ``d`` (= ``z_N``), bending direction ``x_N`` and depth of ``N`` beyond the incision
    that put the IODR tip, bent by ``bend``, on ``target`` with the cannula through ``incision``. The tube
    bends in the plane of the incision-target line and ``bend_towards``, towards the latter. Raises
    ``ValueError`` when no such pose exists (target too close to the incision)."""
    m, t = np.asarray(incision, float), np.asarray(target, float)
    h_off = bend_radius * (1.0 - math.cos(bend))  # tip offset from N across the cannula (eq. of iodr_tip_offset)
    a_off = bend_radius * math.sin(bend)  # ... and along it
    w = t - m
    dist = float(np.linalg.norm(w))
    e1 = w / dist
    bt = np.asarray(bend_towards, float)
    e2 = bt - e1 * float(bt @ e1)
    if np.linalg.norm(e2) < 1e-12:
        raise ValueError("bend_towards is parallel to the incision-target line")
    e2 /= np.linalg.norm(e2)
    if h_off >= dist:
        raise ValueError("the target is too close to the incision for this bend")
    # t - m = (delta + a_off) d + h_off x_N, with (d, x_N) the (e1, e2) pair turned by asin(h_off / dist)
    ang = math.asin(h_off / dist)
    d = math.cos(ang) * e1 - math.sin(ang) * e2
    x_n = math.sin(ang) * e1 + math.cos(ang) * e2
    delta = dist * math.cos(ang) - a_off
    if delta <= 0:
        raise ValueError("the cannula end would lie outside the eye")
    return d, x_n, delta


def iodr_pose_for_target(geom: ArmGeometry, incision: np.ndarray, target: np.ndarray, bend: float,
                         bend_towards: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Platform pose and IODR joints ``(p, R_P, q_s)`` that put the IODR tip, bent by ``bend``, on
    ``target`` with the cannula through ``incision`` (see :func:`iodr_cannula_for_target`)."""
    d, x_n, delta = iodr_cannula_for_target(incision, target, bend, bend_towards, geom.bend_radius)
    p, r_p = platform_pose_for_cannula(geom, np.asarray(incision, float) + d * delta, d)
    x_q = r_p @ geom.q_rot_p[:, 0]
    y_q = r_p @ geom.q_rot_p[:, 1]
    q_s1 = math.atan2(float(x_n @ y_q), float(x_n @ x_q))
    return p, r_p, np.array([q_s1, bend])


# --- the standard two-arm set-up used by the analysis and the environments ---------------------------

# Incisions of the two arms: the superotemporal / superonasal ports of a vitrectomy (10 and 2 o'clock,
# azimuths 135 and 45 deg from x_W, y_W superior), chosen; 4 mm behind the limbus (section II-C 3)).
INCISION_AZIMUTHS_RAD = (3 * math.pi / 4, math.pi / 4)
INCISION_BEHIND_LIMBUS_M = 4e-3  # section II-C 3): incisions 4 mm from the pupil's circle
# Arms placed sideways (section II-C): arm 1 on the patient's -x side, arm 2 on the +x side (chosen).
BASE_AZIMUTHS_RAD = (math.pi, 0.0)
# Bending angle of the IODR at the set-up ("start") configuration and in the KCI scan: the middle of a
# 0-90 deg bend (chosen; the paper does not print the bend it scanned with).
SETUP_BEND_RAD = math.pi / 4


@dataclass(frozen=True)
class TwoArmSetup:
    """The two arms as set up for surgery: geometry, incisions (eye frame at rest) and the start pose.

    At the start pose every leg is at ``HOME_LEG_LENGTH_M`` and each IODR, bent by ``SETUP_BEND_RAD``,
    touches its set-up retinal point: the scan centre of section IV for arm 1, its mirror image for arm 2."""

    arms: tuple[ArmGeometry, ArmGeometry]
    incisions: np.ndarray  # (2, 3)
    setup_targets: np.ndarray  # (2, 3)
    home_q_s: np.ndarray  # (2, 2)


def retina_point_polar(radius: float, polar_from_z: float, azimuth: float) -> np.ndarray:
    """Point at ``radius`` with polar angle ``polar_from_z`` from ``+z_W`` and ``azimuth`` from ``x_W``."""
    st = math.sin(polar_from_z)
    return radius * np.array([st * math.cos(azimuth), st * math.sin(azimuth), math.cos(polar_from_z)])


def two_arm_setup(incisions: np.ndarray, retina_radius: float) -> TwoArmSetup:
    """Set the two arms up for the incisions ``(2, 3)`` of an eye whose retina has ``retina_radius``."""
    th, ph = SCAN_CENTER_RAD
    targets = np.array([retina_point_polar(retina_radius, th, ph), retina_point_polar(retina_radius, th, ph - math.pi / 2)])
    arms, q_s = [], []
    for i in range(2):
        d, x_n, delta = iodr_cannula_for_target(incisions[i], targets[i], SETUP_BEND_RAD, targets[i])
        geom = setup_arm(incisions[i], d, delta, BASE_AZIMUTHS_RAD[i], x_q=x_n)  # q_s1 = 0 at the start
        p, r_p = geom.home_platform()
        r_q = r_p @ geom.q_rot_p
        q_s.append([math.atan2(float(x_n @ r_q[:, 1]), float(x_n @ r_q[:, 0])), SETUP_BEND_RAD])
        arms.append(geom)
    return TwoArmSetup(arms=(arms[0], arms[1]), incisions=np.asarray(incisions, float), setup_targets=targets,
                       home_q_s=np.array(q_s))


# --- resolved rates on eq. (32), used by the environments' task modes and by the expert ---------------


def trocar_offsets_for_torque(r_q_axes: list[np.ndarray], incisions_w: np.ndarray, torque: np.ndarray,
                              sclera_stiffness: float, balanced: bool = False) -> np.ndarray:
    """Offsets ``axis point - incision`` (2, 3) of the two cannulas that make the scleral springs exert
    ``torque`` on the eye about its centre, forces perpendicular to each cannula.

    Four force components for three torque components leave one *internal* direction (the two incisions
    pulled against each other through the eye, no torque). ``balanced=False``: the least-force split (the
    least squares solution, no internal part); ``balanced=True``: the split with the smallest larger
    force of the two, i.e. the smallest larger offset (the internal part chosen to balance them).

    The coupling of ``vitreo.eye.add_trocar_coupling`` pulls each incision towards the cannula axis
    with ``sclera_stiffness`` times the offset: holding the eye turned against its orbit needs offsets."""
    cols = []
    for axes, m in zip(r_q_axes, incisions_w):
        for k in range(2):
            cols.append(cross3(m, axes[:, k]))
    a = np.column_stack(cols)  # torque per unit force along x_Q1, y_Q1, x_Q2, y_Q2
    f = np.linalg.lstsq(a, np.asarray(torque, float), rcond=None)[0]
    if balanced:
        f = f + minimax_internal_force(f, np.linalg.svd(a)[2][-1])
    out = np.zeros((2, 3))
    for i, axes in enumerate(r_q_axes):
        out[i] = (axes[:, 0] * f[2 * i] + axes[:, 1] * f[2 * i + 1]) / sclera_stiffness
    return out


def minimax_internal_force(f: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The multiple ``t n`` of the internal direction ``n`` (4,) that minimises the larger of the two force
    magnitudes ``|(f + t n)[0:2]|`` and ``|(f + t n)[2:4]|``. Both squared magnitudes are convex quadratics
    in ``t``; the minimum of their maximum lies at one's own minimum or where they cross."""
    f, n = np.asarray(f, float), np.asarray(n, float)
    quads = [(float(n[s] @ n[s]), 2.0 * float(f[s] @ n[s]), float(f[s] @ f[s])) for s in (slice(0, 2), slice(2, 4))]
    cands = [0.0] + [-b / (2 * a) for a, b, _ in quads if a > 1e-300]
    da, db, dc = (x - y for x, y in zip(*quads))
    if abs(da) > 1e-300:
        disc = db * db - 4 * da * dc
        if disc >= 0:
            cands += [(-db + sgn * math.sqrt(disc)) / (2 * da) for sgn in (1.0, -1.0)]
    elif abs(db) > 1e-300:
        cands.append(-dc / db)
    worst = [max(a * t * t + b * t + c for a, b, c in quads) for t in cands]
    return cands[int(np.argmin(worst))] * n


def _euler_rate_rows(z: np.ndarray) -> np.ndarray:
    """The first two rows of ``R_i^-1`` (eq. 37) for the end-effector axis ``z``, shape (2, 3): the rates
    ``phi'`` and ``theta'`` of the w-v-w Euler angles from ``w``. From ``w = R_i [phi', theta', psi']``:
    ``theta' = -s_phi w_x + c_phi w_y``, ``psi' = (c_phi w_x + s_phi w_y) / s_theta``, ``phi' = w_z - c_theta
    psi'``. Singular where ``sin theta = 0``, like :func:`euler_twist_matrix`."""
    phi, theta = zyz_angles_of_axis(z)
    sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
    return np.array([[-ct * cp / st, -ct * sp / st, 1.0], [-sp, cp, 0.0]])


def eq32_system(arms: list[tuple[ArmGeometry, np.ndarray, np.ndarray, np.ndarray]], incisions_w: np.ndarray,
                tip_twists: np.ndarray, w_e: np.ndarray, rcm_velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(L, b)`` of eq. (32) with its right-hand side applied: ``L`` is :func:`unified_system`'s (targets at
    the tips), ``b = Rhs [K_1 tw_1; K_2 tw_2; w_e]`` plus each incision row's ``G_i rcm_velocity_i`` — the
    system :func:`unified_system` builds from the paper's factor matrices, equal to it to round-off
    (``tests/robots/two_arm/test_two_arm_eq32.py``), in less than half the time (measured here: 358 against
    782 us a call at a new pose, 135 against 468 with the frames already computed), from its block structure:
    ``C B A = W(g - p)`` (the twist transforms of eqs. 4, 7 and 10 compose by adding their offsets), so
    ``J_h``'s platform block is ``[J_P^-1]_v - [g - p]x [J_P^-1]_w`` over ``[J_P^-1]_w``; ``K_i`` (eq. 40)
    keeps the three velocity rows and turns the angular ones by the first two rows of ``R_i^-1``;
    ``([I, 0] - E_i [0, I]) A_i = [I, -[m' - p]x]`` in ``F_i`` (eq. 28); ``K_i D_i = [[-t_i]x; R_i^-1 rows]``."""
    lhs = np.zeros((14, 16))
    b = np.zeros(14)
    w_e = np.asarray(w_e, float)
    for i, (geom, p, r_p, q_s) in enumerate(arms):
        f = arm_frames(geom, p, r_p, q_s)
        j_inv = stewart_jacobian_inverse(geom, p, r_p)
        jv, jw = j_inv[:3], j_inv[3:]
        c0 = 8 * i
        rr = _euler_rate_rows(f.r_g[:, 2])
        # K_i J_h (5 x 8): velocity rows of J_h, then R^-1's two rows times its angular rows
        lhs[5 * i:5 * i + 3, c0:c0 + 6] = jv - skew(f.g - f.p) @ jw
        lhs[5 * i + 3:5 * i + 5, c0:c0 + 6] = rr @ jw
        z_q = f.r_q[:, 2]
        # J_s of eq. (12): the roll about z_Q, the bend about y_N (r_G = r z_G)
        lhs[5 * i:5 * i + 3, c0 + 6] = -cross3(f.g - f.n, z_q)
        lhs[5 * i:5 * i + 3, c0 + 7] = geom.bend_radius * f.r_g[:, 2]
        lhs[5 * i + 3:5 * i + 5, c0 + 6] = rr @ z_q
        lhs[5 * i + 3:5 * i + 5, c0 + 7] = rr @ f.r_n[:, 1]
        tw = np.asarray(tip_twists[i], float)
        t = f.g  # the retinal point under the tip (eye centre at the origin)
        # b rows of the tip: K_i tw_i + K_i D_i w_e, with D_i w_e = [w_e x t; w_e]
        b[5 * i:5 * i + 3] = tw[:3] + cross3(w_e, t)
        b[5 * i + 3:5 * i + 5] = rr @ (tw[3:] + w_e)
        # incision rows (eqs. 28-31): G_i F_i and G_i M_i w_e + G_i rcm_velocity_i
        m = np.asarray(incisions_w[i], float)
        m_prime = f.q + z_q * float((m - f.q) @ z_q)
        g_rows = f.r_q[:, :2].T
        lhs[10 + 2 * i:12 + 2 * i, c0:c0 + 6] = g_rows @ (jv - skew(m_prime - f.p) @ jw)
        b[10 + 2 * i:12 + 2 * i] = g_rows @ (cross3(w_e, m) + np.asarray(rcm_velocity[i], float))
    return lhs, b


def resolved_rates(arms: list[tuple[ArmGeometry, np.ndarray, np.ndarray, np.ndarray]], incisions_w: np.ndarray,
                   tip_twists: np.ndarray, w_e: np.ndarray, rcm_velocity: np.ndarray,
                   row_weights: np.ndarray | None = None, prescribed: dict[int, float] | None = None,
                   damping: float = 1e-4, joint_weights: np.ndarray | None = None,
                   extra_rows: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Joint speeds ``q_h'`` (16,) of both arms from eq. (32).

    ``tip_twists`` (2, 6): the desired twist of each end effector relative to the eye material under it
    (``x~_i = K_i`` of it); ``w_e``: the desired eye angular velocity; ``rcm_velocity`` (2, 3): a corrective
    velocity added to each incision constraint's right-hand side (``v_m' = M_i w_e + rcm_velocity_i``, the
    feedback that keeps — or puts — each cannula at its incision). The eye-fixed point ``t_i`` of eqs.
    (15)-(20) is the point under the tip, so the tip twists are relative to the retina's own motion.
    ``prescribed`` fixes some joint speeds (index -> value) and solves for the rest. ``extra_rows``
    ``(A, b, w)`` adds secondary rows ``A q' = b`` with weights ``w`` to the weighted least squares (e.g.
    joint-limit avoidance), which then compete with the tip rows, not with well-weighted constraints."""
    lhs, b = eq32_system(arms, incisions_w, tip_twists, w_e, rcm_velocity)
    jw = np.ones(16) if joint_weights is None else np.array(joint_weights, float)
    qd_fixed = np.zeros(16)
    for k, v in (prescribed or {}).items():
        qd_fixed[k] = v
        jw[k] = 0.0
    rw = np.ones(lhs.shape[0]) if row_weights is None else np.asarray(row_weights, float)
    if extra_rows is not None:
        a_x, b_x, w_x = extra_rows
        lhs, b, rw = np.vstack([lhs, a_x]), np.concatenate([b, b_x]), np.concatenate([rw, w_x])
    b = b - lhs @ qd_fixed
    return qd_fixed + solve_rates(lhs, b, rw, jw, damping)
