"""``vitreo analyze kci``: kinematic conditioning of one arm with and without the IODR (Wei et al. 2007).

Section IV of the paper: one arm of the two-armed robot scans the retina over ±20° (in the first two
w-v-w Euler angles) around the scan centre ``[5 pi/6, 7 pi/4]`` with the eye fixed. At every scanned
retinal point the arm is posed with its tool tip on the point and its cannula through the incision, and
the KCI — smallest over largest singular value — of the normalized translational and rotational
sub-Jacobians is computed for

- the **7-DoF** arm: the Stewart platform plus a straight cannula rotating about its axis, tip at the
  cannula end (eqs. 33-34);
- the **8-DoF** arm: the Stewart platform plus the IODR (cannula rotation and the pre-bent tube, bent by
  ``bend_deg``), tip at the tube end (eqs. 35-36);

normalized with ``L_p`` = 40 mm (the adjustable link) and ``L_s`` = r = 5 mm (the bending radius). The
table (Table II) holds the averages over the scanned grid and the improvement of the 8-DoF arm over the
7-DoF one, ``(KCI_8 - KCI_7) / KCI_7``; the maps are Figs. 6 (translational) and 7 (rotational).

How the arm is posed (the paper does not say; our choices): the straight cannula runs along the line
from the incision to the point; the IODR tube bends in the plane of that line and the retinal normal,
towards the normal, and the cannula leans so that the tube end lands on the point; the platform turns
from its home orientation by the smallest rotation that aligns the cannula (the locked set-up joint
fixes the rest, section II-C). The arm is set up (``vitreo.robots.two_arm.kinematics.two_arm_setup``) with every leg
at its home length when the IODR touches the scan centre. Poses needing a leg outside Table I's range
are counted (``legs_within_limits_fraction``) but still enter the averages, as in a pure dexterity map.
Where the scanned point is (nearly) diametrically opposite the incision, the incision-target line passes
through the eye centre, the retinal normal lies along it and the bending plane flips: the 8-DoF maps show
a seam there (near Δθ = −20°, Δφ = 0 for the standard set-up).

Outputs: ``kci.json`` (every number of the table, the grid and the maps), ``kci.md``, ``kci_translational.png``
(Fig. 6), ``kci_rotational.png`` (Fig. 7), ``config.json``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from vitreo.robots.two_arm import kinematics as kin
from vitreo.robots.two_arm.model import wei_eye
from vitreo.eval.analyses import figure_png, write_outputs
from vitreo.options import add_options, from_args, option

NAME = "kci"


@dataclass
class KCIConfig:
    """Configuration of ``vitreo analyze kci``."""

    out: str = "outputs/analyze/kci"
    half_range_deg: float = option(20.0, "half width of the scan around its centre in both Euler angles "
                                         "(section IV: ±20 deg around the scan centre)")
    grid: int = option(41, "grid points per axis (41: 1 deg spacing over ±20 deg)")
    bend_deg: float = option(math.degrees(kin.SETUP_BEND_RAD), "IODR bend during the scan (chosen)")
    l_p_mm: float = kin.LINK_LENGTH_M * 1e3  # section IV: L_p, the adjustable link
    l_s_mm: float = kin.BEND_RADIUS_M * 1e3  # section IV: L_s, the bending radius r
    arm: int = 0  # which arm scans (0: the arm set up on the scan centre)
    progress: bool = True


def add_arguments(parser) -> None:
    add_options(parser, KCIConfig, ["grid", "half_range_deg", "bend_deg"])
    parser.add_argument("--no-progress", dest="progress", action="store_false")


def config_from_args(args) -> KCIConfig:
    return from_args(KCIConfig, args)


def scan(cfg: KCIConfig) -> dict:
    """KCI maps over the grid: arrays of shape (grid, grid) indexed [i_theta, i_phi]."""
    if cfg.grid < 2:
        raise ValueError("grid must be at least 2")
    if not 0 < cfg.half_range_deg < 90:
        raise ValueError("half_range_deg must lie in (0, 90)")
    if not 0 < cfg.bend_deg < 180:
        raise ValueError("bend_deg must lie in (0, 180)")
    if cfg.l_p_mm <= 0 or cfg.l_s_mm <= 0:
        raise ValueError("the characteristic lengths must be positive")
    eye = wei_eye()  # the geometry only: the KCI does not depend on the incision stiffness
    setup = kin.two_arm_setup(eye.trocar_positions(), eye.retina_radius_m)
    geom, m = setup.arms[cfg.arm], setup.incisions[cfg.arm]
    th0, ph0 = kin.SCAN_CENTER_RAD
    offs = np.radians(np.linspace(-cfg.half_range_deg, cfg.half_range_deg, cfg.grid))
    bend = math.radians(cfg.bend_deg)
    l_p, l_s = cfg.l_p_mm * 1e-3, cfg.l_s_mm * 1e-3
    shape = (cfg.grid, cfg.grid)
    out = {k: np.full(shape, np.nan) for k in ("t7", "r7", "t8", "r8")}
    legs_ok = {k: np.zeros(shape, bool) for k in ("7", "8")}
    for a, dth in enumerate(tqdm(offs, desc="kci scan", unit="row", disable=not cfg.progress)):
        for b, dph in enumerate(offs):
            t = kin.retina_point_polar(eye.retina_radius_m, th0 + dth, ph0 + dph)
            # 7 DoF: straight rotary cannula, tip (= N) on the point
            d = (t - m) / np.linalg.norm(t - m)
            p, r_p = kin.platform_pose_for_cannula(geom, t, d)
            jt, jr = kin.normalized_sub_jacobians_7dof(kin.straight_cannula_jacobian(geom, p, r_p), l_p, l_s)
            out["t7"][a, b], out["r7"][a, b] = kin.kci(jt), kin.kci(jr)
            legs = kin.stewart_inverse_kinematics(geom, p, r_p)
            legs_ok["7"][a, b] = bool(np.all((legs >= kin.LEG_MIN_M) & (legs <= kin.LEG_MAX_M)))
            # 8 DoF: Stewart + IODR, the tube end on the point
            p, r_p, q_s = kin.iodr_pose_for_target(geom, m, t, bend, t)
            jt, jr = kin.normalized_sub_jacobians_8dof(kin.hybrid_jacobian(geom, p, r_p, q_s), l_p, l_s)
            out["t8"][a, b], out["r8"][a, b] = kin.kci(jt), kin.kci(jr)
            legs = kin.stewart_inverse_kinematics(geom, p, r_p)
            legs_ok["8"][a, b] = bool(np.all((legs >= kin.LEG_MIN_M) & (legs <= kin.LEG_MAX_M)))
    return {"offsets_deg": np.degrees(offs), "maps": out, "legs_ok": legs_ok}


def table(maps: dict[str, np.ndarray]) -> dict:
    """Table II: average KCI without / with the IODR and the improvement in percent."""
    rows = {}
    for name, k7, k8 in (("translational", "t7", "t8"), ("rotational", "r7", "r8")):
        a7, a8 = float(np.mean(maps[k7])), float(np.mean(maps[k8]))
        rows[name] = {"rotary_cannula_no_iodr": a7, "with_iodr": a8, "improvement_percent": 100.0 * (a8 - a7) / a7}
    return rows


def _figure(offsets, left, right, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), constrained_layout=True)
    vmax = float(max(np.nanmax(left), np.nanmax(right)))
    for ax, data, sub in zip(axes, (left, right), ("without distal dexterity (7 DoF)", "with the IODR (8 DoF)")):
        im = ax.contourf(offsets, offsets, data, levels=20, vmin=0.0, vmax=vmax, cmap="viridis")
        ax.set_xlabel("Δφ [deg] (azimuth about the scan centre)")
        ax.set_ylabel("Δθ [deg] (polar angle about the scan centre)")
        ax.set_title(f"{sub}\nmean KCI {np.mean(data):.3f}")
        ax.set_aspect("equal")
        fig.colorbar(im, ax=ax, shrink=0.85)
    fig.suptitle(title)
    return fig


def run(cfg: KCIConfig) -> dict:
    """Scan, tabulate and write ``kci.json``, ``kci.md`` and the two figures."""
    t0 = time.perf_counter()
    res = scan(cfg)
    maps = res["maps"]
    tab = table(maps)
    elapsed = time.perf_counter() - t0
    result = {
        "table_ii": tab,
        "scan_center_rad": list(kin.SCAN_CENTER_RAD),
        "offsets_deg": res["offsets_deg"],
        "points": int(cfg.grid * cfg.grid),
        "kci_range": {k: [float(np.min(v)), float(np.max(v))] for k, v in maps.items()},
        "legs_within_limits_fraction": {f"{k}dof": float(np.mean(v)) for k, v in res["legs_ok"].items()},
        "maps": {"translational_7dof": maps["t7"], "rotational_7dof": maps["r7"],
                 "translational_8dof": maps["t8"], "rotational_8dof": maps["r8"]},
        "seconds": elapsed,
    }
    lines = [
        "# KCI of one arm with and without the IODR (Wei et al. 2007, Table II)",
        "",
        f"Scan: ±{cfg.half_range_deg:g}° around [5π/6, 7π/4], {cfg.grid}×{cfg.grid} points; "
        f"L_p = {cfg.l_p_mm:g} mm, L_s = {cfg.l_s_mm:g} mm; IODR bend {cfg.bend_deg:g}°.",
        "",
        "| average KCI | rotary cannula (no IODR) | with IODR | improvement |",
        "|---|---|---|---|",
    ]
    for name, row in tab.items():
        lines.append(f"| {name} | {row['rotary_cannula_no_iodr']:.4f} | {row['with_iodr']:.4f} | "
                     f"{row['improvement_percent']:+.1f} % |")
    lf = result["legs_within_limits_fraction"]
    lines += ["", f"Poses with every leg inside Table I's range: 7 DoF {100 * lf['7dof']:.1f} %, "
              f"8 DoF {100 * lf['8dof']:.1f} %.", f"Computed in {elapsed:.1f} s.", ""]
    figs = {
        "kci_translational.png": figure_png(_figure(result["offsets_deg"], maps["t7"], maps["t8"],
                                                    "Translational KCI of one arm (Fig. 6)")),
        "kci_rotational.png": figure_png(_figure(result["offsets_deg"], maps["r7"], maps["r8"],
                                                 "Rotational KCI of one arm (Fig. 7)")),
    }
    write_outputs(cfg.out, NAME, cfg, result, "\n".join(lines), figs)
    return result
