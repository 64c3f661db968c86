"""The iORBIS's self-calibration: its assembly errors estimated from the distortion of a measured tip
contour (Chen et al. 2021, section 2.4, Figs. 5-6, Table 2). ``vitreo analyze assembly-errors`` reports
it (``vitreo.eval.analyses.assembly_errors``: the test, the correction, the environment runs); the
estimated :class:`~vitreo.robots.iorbis.kinematics.AssemblyErrors` feed the controller's model
(:class:`~vitreo.robots.iorbis.control.ControllerModel`).

The manipulator is commanded (with the nominal inverse kinematics, eqs. 5-7) to follow a circle parallel
to the ``X_oY_o`` plane, centre ``(0, 0, 15)`` mm, radius 5 mm. Assembly errors distort the tool-tip
contour (eqs. 2-4). The shape of the contour, projected on the three coordinate planes, gives the errors:
phi from the XY projection's aspect ratio (sign from its long-axis angle), epsilon from the YZ projection
(with phi_hat as an argument), delta from the XZ projection; every contour is centred first (translations
do not change the shape). How the features are computed, and the two variants of the magnitude feature
(``"tilt"``, ``"aspect"``), are explained in the analysis module's docstring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vitreo.robots.iorbis import kinematics as kin

# Section 2.4: reference circle parallel to X_oY_o, centre (0, 0, 15) mm, radius 5 mm.
CIRCLE_CENTER_M = (0.0, 0.0, 0.015)
CIRCLE_RADIUS_M = 0.005
# Samples per contour (chosen): one circle in ~4 s at the PhaseSpace system's 26 Hz (section 4.3) is about 100.
N_CONTOUR_POINTS = 100
NOISE_MM = 0.1  # ±0.1 mm uniform measurement noise (section 2.4)
# Error ranges: Table 2 of Chen et al. 2021 designates |phi| <= 3 deg and |delta|, |epsilon| <= 3 mm as
# the range of assembly errors its estimation covers.
PHI_MAX_DEG = 3.0
OFFSET_MAX_MM = 3.0
# Fitting data (chosen): 120 noise-free amounts per single-error sweep (60 per sign, as the points of
# Fig. 6), and for epsilon a 25-level phi axis (0.25° steps) since its estimating function takes phi.
N_FIT_PER_SIGN = 60
N_FIT_PHI = 25
POLY3, POLY55 = 3, 5
PLANES = {"XY": (0, 1), "YZ": (1, 2), "XZ": (0, 2)}
FEATURE_VARIANTS = ("tilt", "aspect")
PRIMARY_VARIANT = "tilt"
# The sign rules of Table 2 ("long-axis angle" column), as (plane, threshold_deg, sign when above).
SIGN_RULES = {"phi": ("XY", 45.0, -1.0), "epsilon": ("YZ", 90.0, -1.0), "delta": ("XZ", 90.0, +1.0)}


def to_si(kind: str, values) -> np.ndarray:
    """Display unit (deg for phi, mm for delta and epsilon) to SI (rad / m)."""
    v = np.asarray(values, dtype=float)
    return np.radians(v) if kind == "phi" else v * 1e-3


def reference_joints(n: int = N_CONTOUR_POINTS) -> np.ndarray:
    """``(n, 4)`` joint commands that put the *nominal* tip on the reference circle (IK, eqs. 5-7)."""
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    cx, cy, cz = CIRCLE_CENTER_M
    pts = np.stack([cx + CIRCLE_RADIUS_M * np.cos(t), cy + CIRCLE_RADIUS_M * np.sin(t), np.full(n, cz)], axis=-1)
    q = np.zeros((n, 4))
    q[:, :3] = [kin.inverse_kinematics(p) for p in pts]
    return q


def contours(phi, delta, epsilon, q: np.ndarray, noise_m: float = 0.0, rng=None) -> np.ndarray:
    """Measured tip contours ``(S, n, 3)`` [m] for ``S`` error sets (arrays ``(S,)``, SI units): the forward
    kinematics of eqs. (2)-(4) at the commanded joints ``q`` plus uniform noise of ±``noise_m``."""
    phi, delta, epsilon = np.broadcast_arrays(*(np.atleast_1d(np.asarray(x, float)) for x in (phi, delta, epsilon)))
    err = kin.AssemblyErrors(phi=phi[:, None], delta=delta[:, None], epsilon=epsilon[:, None])
    p = kin.tip_position(q[None], err)
    if noise_m > 0:
        p = p + (rng or np.random.default_rng()).uniform(-noise_m, noise_m, size=p.shape)
    return p


def contour_features(p: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """Shape features of each projection (see the module docstring), for contours ``(S, n, 3)``.

    Per plane: ``aspect`` = sqrt(lambda_max / lambda_min) of the centred contour's covariance, ``angle_deg``
    = direction of its major axis in [0, 180) from the plane's first axis, ``tilt`` = |tan(angle)|, and
    ``axis_ratio`` = sqrt(var_2 / var_1) along the plane's own axes (height over width)."""
    c = p - p.mean(axis=1, keepdims=True)
    out = {}
    for plane, (i, j) in PLANES.items():
        a, b = c[..., i], c[..., j]
        sxx, syy, sxy = (a * a).mean(axis=1), (b * b).mean(axis=1), (a * b).mean(axis=1)
        half_tr, half_diff = 0.5 * (sxx + syy), 0.5 * (sxx - syy)
        rad = np.sqrt(half_diff ** 2 + sxy ** 2)
        lmax, lmin = half_tr + rad, np.maximum(half_tr - rad, 1e-30)
        ang = np.degrees(0.5 * np.arctan2(2.0 * sxy, sxx - syy)) % 180.0
        out[plane] = {"aspect": np.sqrt(lmax / lmin), "angle_deg": ang, "tilt": np.abs(np.tan(np.radians(ang))),
                      "axis_ratio": np.sqrt(syy / np.maximum(sxx, 1e-30))}
    return out


def sign_from_angle(kind: str, feats: dict) -> np.ndarray:
    """The sign of an error from the long-axis angle, by Table 2's rules (XY angle folded to [0, 90])."""
    plane, thr, above = SIGN_RULES[kind]
    ang = feats[plane]["angle_deg"]
    if plane == "XY":
        ang = np.minimum(ang, 180.0 - ang)
    return np.where(ang > thr, above, -above)


def magnitude_feature(kind: str, feats: dict, variant: str) -> np.ndarray:
    """The feature the estimating function of ``kind`` takes (besides phi_hat for epsilon)."""
    if kind == "phi":
        return feats["XY"]["aspect"] - 1.0
    plane = "YZ" if kind == "epsilon" else "XZ"
    return feats[plane]["tilt"] if variant == "tilt" else feats[plane]["axis_ratio"]


# ----------------------------------------------------------------------------------- estimating functions
def _design(x: np.ndarray, y: np.ndarray | None, degree: int) -> np.ndarray:
    """Polynomial design matrix: ``x^k`` (1-D, ``poly3``) or ``x^i y^j`` with ``i + j <= degree`` (``poly55``).

    ``x`` is the shape feature, which is 0 for an undistorted contour (a circle: aspect ratio 1, no tilt),
    where the error is 0 whatever ``y`` (= phi) is: the terms without ``x`` are left out, so every
    estimating function passes through zero error at zero distortion."""
    if y is None:
        return np.stack([x ** k for k in range(1, degree + 1)], axis=-1)
    return np.stack([x ** i * y ** j for i in range(1, degree + 1) for j in range(degree + 1 - i)], axis=-1)


@dataclass
class Branch:
    """One sign branch of an estimating function: value = sign * poly(scaled features)."""

    sign: float
    coef: np.ndarray
    x_scale: float
    y_scale: float | None
    degree: int
    fit_rms: float
    n_fit: int

    def __call__(self, x: np.ndarray, y: np.ndarray | None = None) -> np.ndarray:
        yy = None if self.y_scale is None else y / self.y_scale
        return self.sign * (_design(x / self.x_scale, yy, self.degree) @ self.coef)

    def as_dict(self) -> dict:
        return {"sign": self.sign, "coefficients": self.coef.tolist(), "x_scale": self.x_scale,
                "y_scale": self.y_scale, "degree": self.degree, "fitting_rms": self.fit_rms, "n_fit": self.n_fit}


def _fit_branch(sign: float, x: np.ndarray, target_abs: np.ndarray, y: np.ndarray | None, degree: int) -> Branch:
    xs = float(np.max(np.abs(x))) or 1.0
    ys = None if y is None else (float(np.max(np.abs(y))) or 1.0)
    a = _design(x / xs, None if y is None else y / ys, degree)
    coef, *_ = np.linalg.lstsq(a, target_abs, rcond=None)
    resid = a @ coef - target_abs
    return Branch(sign, coef, xs, ys, degree, float(np.sqrt(np.mean(resid ** 2))), len(x))


def fitting_data(q: np.ndarray, phi_max_deg: float = PHI_MAX_DEG, offset_max_mm: float = OFFSET_MAX_MM) -> dict:
    """Noise-free features of single-error sweeps (phi, delta) and of the (phi, epsilon) grid."""
    mags = np.linspace(0.0, 1.0, N_FIT_PER_SIGN + 1)[1:]
    data = {}
    for kind, vmax in (("phi", phi_max_deg), ("delta", offset_max_mm)):
        amounts = np.concatenate([-mags[::-1], mags]) * vmax
        args = {"phi": 0.0, "delta": 0.0, "epsilon": 0.0}
        args[kind] = to_si(kind, amounts)
        feats = contour_features(contours(args["phi"], args["delta"], args["epsilon"], q))
        data[kind] = {"amount": amounts, "phi_deg": np.zeros_like(amounts), "feats": feats}
    eps_amounts = np.concatenate([-mags[::-1], mags]) * offset_max_mm
    phis = np.linspace(-phi_max_deg, phi_max_deg, N_FIT_PHI)
    pg, eg = np.meshgrid(phis, eps_amounts, indexing="ij")
    feats = contour_features(contours(np.radians(pg.ravel()), 0.0, eg.ravel() * 1e-3, q))
    data["epsilon"] = {"amount": eg.ravel(), "phi_deg": pg.ravel(), "feats": feats}
    return data


def fit_estimators(data: dict, variant: str) -> dict[str, dict[float, Branch]]:
    """Fit the estimating functions of Table 2 (one per sign and error type) on the fitting data."""
    est = {}
    for kind in ("phi", "epsilon", "delta"):
        d = data[kind]
        x = magnitude_feature(kind, d["feats"], variant)
        est[kind] = {}
        for sign in (-1.0, 1.0):
            m = np.sign(d["amount"]) == sign
            y = d["phi_deg"][m] if kind == "epsilon" else None
            deg = POLY55 if kind == "epsilon" else POLY3
            est[kind][sign] = _fit_branch(sign, x[m], np.abs(d["amount"][m]), y, deg)
    return est


def estimate(est: dict, feats: dict, variant: str, phi_max_deg: float, offset_max_mm: float) -> dict[str, np.ndarray]:
    """Estimates (phi in deg, delta and epsilon in mm) from contour features: phi first, then epsilon with
    phi_hat as an argument, then delta (section 2.4). Each estimate is clipped to its branch's range."""
    out = {}
    for kind in ("phi", "epsilon", "delta"):
        vmax = phi_max_deg if kind == "phi" else offset_max_mm
        sign = sign_from_angle(kind, feats)
        x = magnitude_feature(kind, feats, variant)
        y = out["phi"] if kind == "epsilon" else None
        val = np.where(sign > 0, est[kind][1.0](x, y), est[kind][-1.0](x, y))
        out[kind] = np.where(sign > 0, np.clip(val, 0.0, vmax), np.clip(val, -vmax, 0.0))
    return out


def estimate_errors(p: np.ndarray, est: dict, variant: str = PRIMARY_VARIANT, phi_max_deg: float = PHI_MAX_DEG,
                    offset_max_mm: float = OFFSET_MAX_MM) -> list[kin.AssemblyErrors]:
    """Estimated :class:`AssemblyErrors` (SI) from measured contours ``(S, n, 3)``."""
    e = estimate(est, contour_features(p), variant, phi_max_deg, offset_max_mm)
    return [kin.AssemblyErrors(phi=math.radians(float(a)), delta=float(b) * 1e-3, epsilon=float(c) * 1e-3)
            for a, b, c in zip(e["phi"], e["delta"], e["epsilon"])]


def random_errors(rng, n: int, phi_max_deg: float, offset_max_mm: float) -> dict[str, np.ndarray]:
    """Error sets uniform in Table 2's ranges (deg, mm)."""
    return {"phi": rng.uniform(-phi_max_deg, phi_max_deg, n), "delta": rng.uniform(-offset_max_mm, offset_max_mm, n),
            "epsilon": rng.uniform(-offset_max_mm, offset_max_mm, n)}
