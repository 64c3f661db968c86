"""Rotations as plain functions of numpy arrays (a leaf: imports nothing of vitreo)."""

from __future__ import annotations

import math

import numpy as np


def skew(a: np.ndarray) -> np.ndarray:
    """``[a x]``, the cross-product matrix: ``skew(a) @ b == cross(a, b)``."""
    ax, ay, az = (float(x) for x in a)
    return np.array([[0.0, -az, ay], [az, 0.0, -ax], [-ay, ax, 0.0]])


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation matrix of the rotation vector ``v`` (axis * angle)."""
    v = np.asarray(v, dtype=float)
    th = float(np.linalg.norm(v))
    if th < 1e-15:
        return np.eye(3) + skew(v)
    k = skew(v / th)
    return np.eye(3) + math.sin(th) * k + (1.0 - math.cos(th)) * (k @ k)


def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (angle in [0, pi])."""
    c = (np.trace(r) - 1.0) / 2.0
    th = math.acos(min(1.0, max(-1.0, c)))
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if th < 1e-9:
        return 0.5 * w
    if th > math.pi - 1e-6:  # near pi: take the axis from the symmetric part
        m = (r + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(m)))
        ax = m[:, k] / math.sqrt(max(m[k, k], 1e-300))
        return ax * th
    return w * (th / (2.0 * math.sin(th)))


def rotate_by_rotvec(rv, v, inverse: bool = False) -> tuple[float, float, float]:
    """Rotate the 3-vector ``v`` by the rotation vector ``rv`` (Rodrigues), in plain floats (fast path)."""
    rx, ry, rz = float(rv[0]), float(rv[1]), float(rv[2])
    vx, vy, vz = float(v[0]), float(v[1]), float(v[2])
    th = math.sqrt(rx * rx + ry * ry + rz * rz)
    if th < 1e-12:
        return vx, vy, vz
    kx, ky, kz = rx / th, ry / th, rz / th
    if inverse:
        th = -th
    c, s = math.cos(th), math.sin(th)
    dot = (kx * vx + ky * vy + kz * vz) * (1.0 - c)
    return (vx * c + (ky * vz - kz * vy) * s + kx * dot,
            vy * c + (kz * vx - kx * vz) * s + ky * dot,
            vz * c + (kx * vy - ky * vx) * s + kz * dot)



def rotvec_to_matrix_floats(v) -> tuple[float, ...]:
    """:func:`rotvec_to_matrix` in plain floats (the same formula, to round-off), as 9 floats, row-major."""
    vx, vy, vz = float(v[0]), float(v[1]), float(v[2])
    th = math.sqrt(vx * vx + vy * vy + vz * vz)
    if th < 1e-15:
        return (1.0, -vz, vy, vz, 1.0, -vx, -vy, vx, 1.0)
    kx, ky, kz = vx / th, vy / th, vz / th
    s, c1 = math.sin(th), 1.0 - math.cos(th)
    # I + sin K + (1 - cos) K K, K = [k x]
    return (1.0 + c1 * (-kz * kz - ky * ky), -s * kz + c1 * (kx * ky), s * ky + c1 * (kx * kz),
            s * kz + c1 * (kx * ky), 1.0 + c1 * (-kz * kz - kx * kx), -s * kx + c1 * (ky * kz),
            -s * ky + c1 * (kx * kz), s * kx + c1 * (ky * kz), 1.0 + c1 * (-ky * ky - kx * kx))


def matrix_to_rotvec_floats(r) -> tuple[float, float, float]:
    """:func:`matrix_to_rotvec` of a matrix given as 9 floats (row-major), in plain floats."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
    th = math.acos(min(1.0, max(-1.0, (r00 + r11 + r22 - 1.0) / 2.0)))
    wx, wy, wz = r21 - r12, r02 - r20, r10 - r01
    if th < 1e-9:
        return 0.5 * wx, 0.5 * wy, 0.5 * wz
    if th > math.pi - 1e-6:  # near pi: the axis from the symmetric part (r + I) / 2, its largest diagonal
        m = ((r00 + 1.0) / 2.0, r01 / 2.0, r02 / 2.0, r10 / 2.0, (r11 + 1.0) / 2.0, r12 / 2.0,
             r20 / 2.0, r21 / 2.0, (r22 + 1.0) / 2.0)
        diag = (m[0], m[4], m[8])
        k = diag.index(max(diag))
        n = math.sqrt(max(diag[k], 1e-300))
        return m[k] / n * th, m[3 + k] / n * th, m[6 + k] / n * th
    f = th / (2.0 * math.sin(th))
    return wx * f, wy * f, wz * f
