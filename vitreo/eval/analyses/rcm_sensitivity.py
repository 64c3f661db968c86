"""``vitreo analyze rcm-sensitivity``: RCM precision and accuracy of the iORBIS under assembly errors.

Chen et al. 2021 (``../shared/seeds/chen2021_iorbis_parallelogram_rcm_tool_change.txt``), section 2.3 and
Fig. 4. For each assembly error type (the angular misalignment ``phi`` of the double-prismatic joint and
the radial misalignments ``delta`` and ``epsilon``), one at a time and over a range of amounts, the
instrument centrelines of eq. (1) are collected while ``theta1`` and ``theta2`` are commanded uniformly
over ±45°. The best RCM location is the point closest to all of them in the least-squares sense, eq. (11):

    p_RCM = argmin_p J,   J = sqrt( sum_j ||d_j||^2 / n ),

``d_j`` the perpendicular from ``p`` to centreline ``j``. The **RCM precision** is the minimal cost ``J``
and the **RCM accuracy** is ``||p_RCM||`` (the distance of the best RCM from the ideal RCM, the origin of
the reference frame). Both are in mm here.

Because ``J`` is quadratic in ``p``, eq. (11) has the closed-form solution ``(sum_j P_j) p = sum_j P_j a_j``
with ``P_j = I - u_j u_j^T`` the projector perpendicular to centreline ``j`` (direction ``u_j``, through
point ``a_j``). :func:`best_rcm` solves it for many error sets at once (numpy, no loops over lines), which
the assembly-error analysis reuses to judge its corrections.

Outputs: ``rcm-sensitivity.json`` (every number), ``rcm-sensitivity.md`` (tables, comparison with the
paper's qualitative statements), ``rcm_precision.png`` and ``rcm_accuracy.png`` (Fig. 4 a and b).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from vitreo.eval.analyses import figure_png, write_outputs
from vitreo.options import add_options, from_args, option
from vitreo.robots.iorbis import kinematics as kin
# error ranges: we sweep Table 2's, the range of assembly errors the paper's estimation covers
from vitreo.robots.iorbis.calibration import OFFSET_MAX_MM, PHI_MAX_DEG, to_si

NAME = "rcm-sensitivity"

ANGLE_RANGE_DEG = 45.0  # theta1, theta2 commanded over ±45° (section 2.3)
N_LEVELS = 25  # error amounts per type (chosen: 0.25 deg / 0.25 mm steps over ±3)
GRID_N = 31  # theta1 x theta2 grid per axis (chosen: 3° steps, 961 centrelines per error amount)
# The paper's RCM precision claim: "better than 0.5 mm" (abstract, section 4.2).
PRECISION_BOUND_MM = 0.5

ERROR_TYPES = ("phi", "delta", "epsilon")
ERROR_UNITS = {"phi": "deg", "delta": "mm", "epsilon": "mm"}


@dataclass
class RcmSensitivityConfig:
    out: str = "runs/rcm-sensitivity"
    phi_max_deg: float = option(PHI_MAX_DEG, "sweep phi over ±this (deg)")
    offset_max_mm: float = option(OFFSET_MAX_MM, "sweep delta and epsilon over ±this (mm)")
    n_levels: int = option(N_LEVELS, "error amounts per type (odd: includes 0)")
    angle_range_deg: float = option(ANGLE_RANGE_DEG, "theta1, theta2 commanded over ±this (deg)")
    grid_n: int = option(GRID_N, "theta1 x theta2 grid points per axis")


def add_arguments(parser) -> None:
    add_options(parser, RcmSensitivityConfig, ["phi_max_deg", "offset_max_mm", "n_levels", "angle_range_deg", "grid_n"])


def config_from_args(args) -> RcmSensitivityConfig:
    return from_args(RcmSensitivityConfig, args)


def _validate(cfg: RcmSensitivityConfig) -> None:
    for name in ("phi_max_deg", "offset_max_mm", "angle_range_deg"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    if cfg.angle_range_deg >= 90.0:
        raise ValueError("angle_range_deg must stay below 90 deg (theta2 = ±90 deg is singular, eq. 10)")
    if cfg.n_levels < 3 or cfg.n_levels % 2 == 0:  # odd, so that the levels include the error-free 0
        raise ValueError(f"n_levels must be odd and at least 3 (the levels include 0), got {cfg.n_levels}")
    if cfg.grid_n < 2:
        raise ValueError(f"grid_n must be at least 2, got {cfg.grid_n}")


def joint_grid(angle_range_deg: float = ANGLE_RANGE_DEG, n: int = GRID_N) -> np.ndarray:
    """``(n*n, 4)`` joint vectors: theta1, theta2 uniform over ±range, d3 = l_p, theta4 = 0.

    The centreline does not depend on ``d3`` (eqs. 1-4: the insertion moves the tip along the fixed
    direction ``Z_t``), so any insertion gives the same lines; ``d3 = l_p`` puts the error-free tip at
    the RCM."""
    a = np.radians(np.linspace(-angle_range_deg, angle_range_deg, n))
    t1, t2 = np.meshgrid(a, a, indexing="ij")
    q = np.zeros((n * n, 4))
    q[:, 0], q[:, 1], q[:, 2] = t1.ravel(), t2.ravel(), kin.L_P_M
    return q


def best_rcm(phi, delta, epsilon, q: np.ndarray, chunk: int = 2048) -> dict[str, np.ndarray]:
    """Eq. (11) for many error sets at once.

    ``phi`` [rad], ``delta``, ``epsilon`` [m]: arrays of one shape ``(S,)`` (or scalars); ``q``: ``(L, 4)``
    joint vectors. Returns ``p_rcm_m`` ``(S, 3)``, ``precision_m`` ``(S,)`` (the minimal RMS distance
    ``J``), ``accuracy_m`` ``(S,)`` (``||p_RCM||``) and ``max_distance_m`` ``(S,)`` (the largest
    distance of a centreline from ``p_RCM``)."""
    phi, delta, epsilon = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (phi, delta, epsilon))
    phi, delta, epsilon = np.broadcast_arrays(phi, delta, epsilon)
    if phi.ndim != 1:
        raise ValueError("best_rcm takes 1-D arrays of errors")
    u = kin.tool_axis(q)  # (L, 3), unaffected by the assembly errors (section 2.2)
    n_lines = len(q)
    a_mat = n_lines * np.eye(3) - u.T @ u  # sum_j (I - u_j u_j^T), the same for every error set
    a_inv = np.linalg.inv(a_mat)
    out = {k: np.empty((len(phi), 3) if k == "p_rcm_m" else len(phi))
           for k in ("p_rcm_m", "precision_m", "accuracy_m", "max_distance_m")}
    for s in range(0, len(phi), chunk):
        sl = slice(s, s + chunk)
        err = kin.AssemblyErrors(phi=phi[sl, None], delta=delta[sl, None], epsilon=epsilon[sl, None])
        pts = kin.tip_position(q[None], err)  # (S, L, 3): one point of every centreline
        along = np.einsum("slk,lk->sl", pts, u)
        b = pts.sum(axis=1) - np.einsum("sl,lk->sk", along, u)  # sum_j P_j a_j
        p = b @ a_inv.T
        w = p[:, None, :] - pts
        perp = w - np.einsum("slk,lk->sl", w, u)[..., None] * u
        d2 = np.einsum("slk,slk->sl", perp, perp)
        out["p_rcm_m"][sl] = p
        out["precision_m"][sl] = np.sqrt(d2.mean(axis=1))
        out["accuracy_m"][sl] = np.linalg.norm(p, axis=1)
        out["max_distance_m"][sl] = np.sqrt(d2.max(axis=1))
    return out


def error_levels(cfg: RcmSensitivityConfig) -> dict[str, np.ndarray]:
    """The swept amounts per error type, in the display unit (deg for phi, mm for delta and epsilon)."""
    return {"phi": np.linspace(-cfg.phi_max_deg, cfg.phi_max_deg, cfg.n_levels),
            "delta": np.linspace(-cfg.offset_max_mm, cfg.offset_max_mm, cfg.n_levels),
            "epsilon": np.linspace(-cfg.offset_max_mm, cfg.offset_max_mm, cfg.n_levels)}


def sweep(kind: str, levels: np.ndarray, q: np.ndarray) -> dict[str, np.ndarray]:
    """Eq. (11) for one error type at the given amounts (display units)."""
    zeros = np.zeros(len(levels))
    args = {"phi": zeros, "delta": zeros, "epsilon": zeros}
    args[kind] = to_si(kind, levels)
    return best_rcm(args["phi"], args["delta"], args["epsilon"], q)


def _slope(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of ``y = k |x|`` through the origin and its R^2."""
    ax = np.abs(x)
    k = float(ax @ y / (ax @ ax))
    ss_res = float(((y - k * ax) ** 2).sum())
    ss_tot = float(((y - y.mean()) ** 2).sum())
    return k, (1.0 - ss_res / ss_tot) if ss_tot > 0 else 1.0


def _tolerance(levels: np.ndarray, values: np.ndarray, bound: float) -> float | None:
    """Largest |error| in the sweep below which the value stays under ``bound`` on both sides (linear
    interpolation between levels); ``None`` when the bound holds over the whole range."""
    best = math.inf
    for side in (levels >= 0, levels <= 0):
        x, y = np.abs(levels[side]), values[side]
        order = np.argsort(x)
        x, y = x[order], y[order]
        over = np.flatnonzero(y > bound)
        if len(over) == 0:
            continue
        i = over[0]
        if i == 0:
            return 0.0
        best = min(best, float(x[i - 1] + (bound - y[i - 1]) * (x[i] - x[i - 1]) / (y[i] - y[i - 1])))
    return None if math.isinf(best) else best


def run(cfg: RcmSensitivityConfig) -> dict:
    _validate(cfg)
    t0 = time.perf_counter()
    q = joint_grid(cfg.angle_range_deg, cfg.grid_n)
    levels = error_levels(cfg)
    per_type = {}
    for kind in ERROR_TYPES:
        r = sweep(kind, levels[kind], q)
        prec, acc = r["precision_m"] * 1e3, r["accuracy_m"] * 1e3
        k_prec, r2_prec = _slope(levels[kind], prec)
        k_acc, r2_acc = _slope(levels[kind], acc)
        per_type[kind] = {
            "unit": ERROR_UNITS[kind],
            "levels": levels[kind].tolist(),
            "precision_mm": prec.tolist(),
            "accuracy_mm": acc.tolist(),
            "max_distance_mm": (r["max_distance_m"] * 1e3).tolist(),
            "p_rcm_mm": (r["p_rcm_m"] * 1e3).tolist(),
            "precision_per_unit_mm": k_prec,  # mm of precision per deg (phi) or per mm (delta, epsilon)
            "precision_linear_r2": r2_prec,
            "accuracy_per_unit_mm": k_acc,
            "accuracy_linear_r2": r2_acc,
            "tolerance_for_precision_bound": _tolerance(levels[kind], prec, PRECISION_BOUND_MM),
            "precision_monotone_in_abs_error": bool(_monotone_in_abs(levels[kind], prec)),
            "accuracy_monotone_in_abs_error": bool(_monotone_in_abs(levels[kind], acc)),
        }
    zero = best_rcm(0.0, 0.0, 0.0, q)
    result = {
        "paper": "Chen et al. 2021, section 2.3, eq. (11), Fig. 4",
        "n_centrelines": len(q),
        "angle_range_deg": cfg.angle_range_deg,
        "precision_bound_mm": PRECISION_BOUND_MM,
        "zero_errors": {"precision_mm": float(zero["precision_m"][0] * 1e3),
                        "accuracy_mm": float(zero["accuracy_m"][0] * 1e3)},
        "errors": per_type,
        "runtime_s": time.perf_counter() - t0,
    }
    write_outputs(cfg.out, NAME, cfg, result, markdown(result), _figures(result))
    return result


def _monotone_in_abs(levels: np.ndarray, values: np.ndarray, tol: float = 1e-9) -> bool:
    ok = True
    for side in (levels >= 0, levels <= 0):
        x, y = np.abs(levels[side]), values[side]
        y = y[np.argsort(x)]
        ok &= bool(np.all(np.diff(y) >= -tol))
    return ok


def markdown(res: dict) -> str:
    e = res["errors"]
    lines = [
        "# iORBIS RCM sensitivity to assembly errors (Chen et al. 2021, section 2.3, eq. 11)",
        "",
        f"{res['n_centrelines']} instrument centrelines per error amount, theta1 and theta2 uniform over "
        f"±{res['angle_range_deg']:g}°. RCM precision = the minimal RMS distance J of eq. (11); RCM accuracy "
        "= ||p_RCM||, the distance of the best RCM from the ideal one. One error type at a time.",
        "",
        f"Zero errors: precision {res['zero_errors']['precision_mm']:.2e} mm, accuracy "
        f"{res['zero_errors']['accuracy_mm']:.2e} mm.",
        "",
        "## Sensitivity per unit of error",
        "",
        "| error | unit | precision per unit [mm] | R² (linear in abs) | accuracy per unit [mm] | R² | "
        f"abs error keeping precision ≤ {res['precision_bound_mm']} mm |",
        "|---|---|---|---|---|---|---|",
    ]
    for k in ERROR_TYPES:
        d = e[k]
        tol = d["tolerance_for_precision_bound"]
        tol_s = "whole range" if tol is None else f"{tol:.3f} {d['unit']}"
        lines.append(f"| {k} | {d['unit']} | {d['precision_per_unit_mm']:.4f} | {d['precision_linear_r2']:.4f} | "
                     f"{d['accuracy_per_unit_mm']:.4f} | {d['accuracy_linear_r2']:.4f} | {tol_s} |")
    lines += ["", "## Precision and accuracy per amount of error (Fig. 4)", "",
              "| amount | phi: precision [mm] | phi: accuracy [mm] | delta: precision | delta: accuracy | "
              "epsilon: precision | epsilon: accuracy |", "|---|---|---|---|---|---|---|"]
    for i, x in enumerate(e["phi"]["levels"]):
        row = [f"{x:+.2f} deg / {e['delta']['levels'][i]:+.2f} mm"]
        for k in ERROR_TYPES:
            row += [f"{e[k]['precision_mm'][i]:.4f}", f"{e[k]['accuracy_mm'][i]:.4f}"]
        lines.append("| " + " | ".join(row) + " |")
    kp = {k: e[k]["precision_per_unit_mm"] for k in ERROR_TYPES}
    mono = all(e[k]["precision_monotone_in_abs_error"] and e[k]["accuracy_monotone_in_abs_error"]
               for k in ERROR_TYPES)
    lines += [
        "",
        "## Against the paper's qualitative statements",
        "",
        f"- *A perfect RCM with zero assembly errors*: precision {res['zero_errors']['precision_mm']:.1e} mm, "
        f"accuracy {res['zero_errors']['accuracy_mm']:.1e} mm — {'agrees' if res['zero_errors']['precision_mm'] < 1e-6 else 'DISAGREES'}.",
        f"- *Precision and accuracy get worse as the errors increase*: monotone in |error| for every type: "
        f"{'yes — agrees' if mono else 'NO — disagrees'}.",
        f"- *epsilon affects the precision more than delta*: {kp['epsilon']:.4f} vs {kp['delta']:.4f} mm per mm — "
        f"{'agrees' if kp['epsilon'] > kp['delta'] else 'DISAGREES'}.",
        f"- *Accurate alignment of the double-prismatic joint matters*: 1° of phi costs {kp['phi']:.4f} mm of "
        f"precision, {kp['phi'] / max(kp['epsilon'], 1e-12):.1f}× what 1 mm of epsilon costs and "
        f"{kp['phi'] / max(kp['delta'], 1e-12):.1f}× 1 mm of delta.",
        "- *The accuracy can be improved by calibration, so the RCM performance mainly depends on its "
        "precision*: the accuracy column is the offset of the best RCM, which aligning the stage on p_RCM removes; "
        "the precision is what remains (see `vitreo analyze assembly-errors`).",
        "",
        f"Runtime {res['runtime_s']:.2f} s.",
        "",
    ]
    return "\n".join(lines)


def _figures(res: dict) -> dict[str, bytes]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = {}
    labels = {"phi": "φ [deg]", "delta": "δ [mm]", "epsilon": "ε [mm]"}
    for key, fname, title in (("precision_mm", "rcm_precision.png", "(a) RCM precision"),
                              ("accuracy_mm", "rcm_accuracy.png", "(b) RCM accuracy")):
        fig, ax = plt.subplots(figsize=(5.5, 4))
        for k in ERROR_TYPES:
            d = res["errors"][k]
            ax.plot(d["levels"], d[key], marker="o", ms=3, label=labels[k])
        if key == "precision_mm":
            ax.axhline(res["precision_bound_mm"], color="k", ls=":", lw=1, label="0.5 mm")
        ax.set_xlabel("amount of error [deg or mm]")
        ax.set_ylabel(key.replace("_mm", "") + " [mm]")
        ax.set_title(f"{title} vs assembly errors (eq. 11)")
        ax.grid(alpha=0.3)
        ax.legend()
        figs[fname] = figure_png(fig)
    return figs
