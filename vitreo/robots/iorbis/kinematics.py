"""Kinematics of the iORBIS parallelogram RCM manipulator, as plain numpy functions.

Source: C.-W. Chen et al., "intraOcular RoBotic Interventional System (iORBIS): Mechanical design for
distally-actuated instrument insertion and automatic tool change", Mechanism and Machine Theory 2021
(``../shared/seeds/chen2021_iorbis_parallelogram_rcm_tool_change.txt``), section 2.2.

Reference frame ``(X_o, Y_o, Z_o)``: origin at the ideal RCM, ``Z_o`` up. Joints ``q = (theta1, theta2,
d3, theta4)``: ``theta1`` roll about ``X_o``, ``theta2`` pitch about the (rolled) ``Y`` axis, ``d3`` the
prismatic joint (the tip is ``d3 - l_p`` along the tool axis from the RCM, so the tip lies *below* the
RCM, i.e. inside the eye, when ``d3 < l_p``), ``theta4`` roll of the instrument about its centreline.
Assembly errors: ``phi`` angular misalignment of the double-prismatic joint, ``delta`` and ``epsilon``
radial misalignments along ``X_t`` and ``Y_t``.

All lengths in metres, angles in radians. The functions broadcast over leading dimensions of ``q``; the
fields of :class:`AssemblyErrors` may also be arrays that broadcast with ``q[..., 0]`` (many error sets at
once, as in the assembly-error analyses).

Structure of eqs. (2)-(4), used to build the MuJoCo model (``vitreo/robots/iorbis/model.py``)::

    p = Rx(theta1) [ l_x (Ry(phi) - I) e_x - epsilon e_y + Ry(theta2) (delta e_x + (d3 - l_p) e_z) ]

i.e. a roll joint at the RCM, a constant offset set by ``phi`` and ``epsilon``, the pitch joint, an offset
``delta`` and the prismatic joint along the rolled-and-pitched ``z`` axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Table 1 (Chen et al. 2021): kinematic parameters of the iORBIS manipulator
L_X_M = 0.200
L_P_M = 0.150
L_Q_M = 0.037  # holder offset; it does not enter eqs. (2)-(4): the holder shifts the tool back by l_q

# Table 4 (Chen et al. 2021): joint limits and maximum speeds, in SI units
DEG = math.pi / 180.0
JOINT_NAMES = ("theta1", "theta2", "d3", "theta4")
JOINT_LIMITS = {
    "theta1": (-140 * DEG, 132 * DEG),
    "theta2": (-47 * DEG, 47 * DEG),
    "d3": (0.020, 0.170),
    "theta4": (-math.inf, math.inf),
}
MAX_SPEED = {"theta1": 48.00 * DEG, "theta2": 100.00 * DEG, "d3": 8.62e-3, "theta4": 45.00 * DEG}
STAGE_NAMES = ("stage_x", "stage_y", "stage_z")
STAGE_LIMITS = {"stage_x": (0.0, 0.200), "stage_y": (0.0, 0.200), "stage_z": (0.0, 0.075)}
STAGE_MAX_SPEED = {"stage_x": 84.03e-3, "stage_y": 84.03e-3, "stage_z": 9.62e-3}


class SingularityError(ValueError):
    """A requested pose needs one of the singular configurations of eq. (10)."""


@dataclass(frozen=True)
class AssemblyErrors:
    """Assembly errors of eqs. (2)-(4): ``phi`` [rad], ``delta`` and ``epsilon`` [m]."""

    phi: float = 0.0
    delta: float = 0.0
    epsilon: float = 0.0

    @property
    def is_zero(self) -> bool:
        return self.phi == 0.0 and self.delta == 0.0 and self.epsilon == 0.0


NO_ERRORS = AssemblyErrors()


def _split(q: np.ndarray):
    q = np.asarray(q, dtype=float)
    return q[..., 0], q[..., 1], q[..., 2], (q[..., 3] if q.shape[-1] > 3 else np.zeros_like(q[..., 0]))


def tip_position(q: np.ndarray, err: AssemblyErrors = NO_ERRORS, l_x: float = L_X_M,
                 l_p: float = L_P_M) -> np.ndarray:
    """Tool-tip position ``p_tip`` in the RCM frame, eqs. (2)-(4). ``q[..., :3] = (theta1, theta2, d3)``."""
    t1, t2, d3, _ = _split(q)
    s1, c1, s2, c2 = np.sin(t1), np.cos(t1), np.sin(t2), np.cos(t2)
    sp, cp = np.sin(err.phi), np.cos(err.phi)  # numpy: the errors may be arrays that broadcast with q
    h = d3 - l_p
    px = s2 * h + c2 * err.delta + l_x * (cp - 1.0)  # eq. (2)
    py = -s1 * c2 * h + s1 * s2 * err.delta + l_x * s1 * sp - c1 * err.epsilon  # eq. (3)
    pz = c1 * c2 * h - c1 * s2 * err.delta - l_x * c1 * sp - s1 * err.epsilon  # eq. (4)
    return np.stack([px, py, pz], axis=-1)


def tool_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation of the tool-tip frame in the RCM frame, eq. (1); unaffected by assembly errors."""
    t1, t2, _, t4 = _split(q)
    s1, c1, s2, c2, s4, c4 = np.sin(t1), np.cos(t1), np.sin(t2), np.cos(t2), np.sin(t4), np.cos(t4)
    r = np.stack(
        [
            np.stack([-c2 * c4, c2 * s4, -s2], axis=-1),
            np.stack([c1 * s4 - c4 * s1 * s2, c1 * c4 + s2 * s4 * s1, c2 * s1], axis=-1),
            np.stack([s1 * s4 + s2 * c4 * c1, c4 * s1 - s2 * s4 * c1, -c1 * c2], axis=-1),
        ],
        axis=-2,
    )
    return r


def forward_kinematics(q: np.ndarray, err: AssemblyErrors = NO_ERRORS, l_x: float = L_X_M,
                       l_p: float = L_P_M) -> np.ndarray:
    """Homogeneous transform ``T_t^o`` of eq. (1), shape ``(..., 4, 4)``."""
    q = np.asarray(q, dtype=float)
    t = np.zeros(q.shape[:-1] + (4, 4))
    t[..., :3, :3] = tool_rotation(q)
    t[..., :3, 3] = tip_position(q, err, l_x, l_p)
    t[..., 3, 3] = 1.0
    return t


def tool_axis(q: np.ndarray) -> np.ndarray:
    """Unit direction of the instrument centreline from the shaft towards the tip (``Z_t``)."""
    t1, t2, _, _ = _split(q)
    return np.stack([-np.sin(t2), np.cos(t2) * np.sin(t1), -np.cos(t1) * np.cos(t2)], axis=-1)


def jacobian(q: np.ndarray, err: AssemblyErrors = NO_ERRORS, l_x: float = L_X_M,
             l_p: float = L_P_M) -> np.ndarray:
    """Jacobian of eq. (9): ``d p_tip / d (theta1, theta2, d3)``, shape ``(..., 3, 3)``."""
    t1, t2, d3, _ = _split(q)
    s1, c1, s2, c2 = np.sin(t1), np.cos(t1), np.sin(t2), np.cos(t2)
    sp = np.sin(err.phi)
    h = d3 - l_p
    dl, ep = err.delta, err.epsilon
    zero = np.zeros_like(t1)
    rows = [
        [zero, c2 * h - s2 * dl, s2],
        [-c1 * c2 * h + c1 * s2 * dl + l_x * c1 * sp + s1 * ep, s1 * s2 * h + s1 * c2 * dl, -s1 * c2],
        [-s1 * c2 * h + s1 * s2 * dl + l_x * s1 * sp - c1 * ep, -c1 * s2 * h - c1 * c2 * dl, c1 * c2],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def singularity_margin(q: np.ndarray, l_p: float = L_P_M) -> tuple[float, float]:
    """Distances to the singularities of eq. (10) (error-free model): ``(|cos theta2|, |d3 - l_p|)``."""
    return abs(math.cos(float(q[1]))), abs(float(q[2]) - l_p)


def tip_position_nominal(theta1: float, theta2: float, d3: float, l_p: float = L_P_M) -> tuple[float, float, float]:
    """Scalar fast path of eqs. (2)-(4) without assembly errors (for controllers)."""
    h = d3 - l_p
    s1, c1, s2, c2 = math.sin(theta1), math.cos(theta1), math.sin(theta2), math.cos(theta2)
    return s2 * h, -s1 * c2 * h, c1 * c2 * h


def inverse_kinematics(p: np.ndarray, l_p: float = L_P_M, tol: float = 1e-9) -> np.ndarray:
    """Closed-form inverse kinematics of eqs. (5)-(7) for the error-free mechanism.

    Returns ``(theta1, theta2, d3)`` that put the tip at ``p`` (RCM frame). Valid for ``|theta1| < 90
    deg``, the branch the paper's formulas select. Raises :class:`SingularityError` when the target
    needs one of the singularities of eq. (10): the tip at the RCM (``d3 = l_p``) or the tool
    horizontal (``theta2 = ±90 deg``).
    """
    px, py, pz = float(p[0]), float(p[1]), float(p[2])
    rho = math.sqrt(py * py + pz * pz)
    r = math.sqrt(px * px + rho * rho)
    if r < tol:
        raise SingularityError("target is at the RCM: d3 = l_p is singular (Chen et al. 2021, eq. 10)")
    if rho < tol:
        raise SingularityError("target needs theta2 = ±90 deg, singular (Chen et al. 2021, eq. 10)")
    sgn = 1.0 if pz >= 0 else -1.0
    theta1 = -sgn * math.asin(py / rho)  # eq. (5)
    theta2 = sgn * math.atan(px / rho)  # eq. (6)
    d3 = sgn * r + l_p  # eq. (7)
    return np.array([theta1, theta2, d3])


def inverse_kinematics_scalar(px: float, py: float, pz: float, l_p: float = L_P_M,
                              tol: float = 1e-9) -> tuple[float, float, float]:
    """:func:`inverse_kinematics` on plain floats, returning a tuple (controllers' fast path)."""
    rho = math.sqrt(py * py + pz * pz)
    r = math.sqrt(px * px + rho * rho)
    if r < tol or rho < tol:
        return tuple(inverse_kinematics(np.array([px, py, pz]), l_p, tol))  # raises SingularityError
    sgn = 1.0 if pz >= 0 else -1.0
    return -sgn * math.asin(py / rho), sgn * math.atan(px / rho), sgn * r + l_p


def centreline(q: np.ndarray, err: AssemblyErrors = NO_ERRORS, l_x: float = L_X_M,
               l_p: float = L_P_M) -> tuple[np.ndarray, np.ndarray]:
    """A point on the instrument centreline (the tip) and its unit direction, RCM frame."""
    return tip_position(q, err, l_x, l_p), tool_axis(q)


def rcm_offset(q: np.ndarray, err: AssemblyErrors = NO_ERRORS, point: np.ndarray | None = None,
               l_x: float = L_X_M, l_p: float = L_P_M) -> np.ndarray:
    """Distance from ``point`` (default the nominal RCM, the origin) to the centreline, broadcast."""
    tip, u = centreline(q, err, l_x, l_p)
    pt = np.zeros(3) if point is None else np.asarray(point, dtype=float)
    w = pt - tip
    perp = w - np.sum(w * u, axis=-1, keepdims=True) * u
    return np.linalg.norm(perp, axis=-1)
