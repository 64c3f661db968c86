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

**Sensitivity** (``sensitivity``, on by default; ``--no-sensitivity`` skips it): Table II's averages on a
coarser grid (``--sensitivity-grid``, default 11) as each parameter the paper does not give is swept alone
over a plausible range (the ``SENS_*`` constants say which and why): the IODR bend, the bending plane
(turned about the incision-target line), the scanning arm's incision azimuth, the Stewart start pose (home
leg length; the IODR bend at set-up) and the legs' joint pairing. The start pose and pairing are module
constants of the kinematics; each such scan sets them and restores them after. The Markdown ends with a
section "Against the paper".

Outputs: ``kci.json`` (every number of the table, the grid, the maps and the sensitivity rows), ``kci.md``, ``kci_translational.png``
(Fig. 6), ``kci_rotational.png`` (Fig. 7), ``config.json``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from vitreo.robots.two_arm import kinematics as kin
from vitreo.robots.two_arm.model import wei_eye
from vitreo.eval.analyses import figure_png, write_outputs
from vitreo.options import add_options, from_args, option

NAME = "kci"

# --- sensitivity to what the paper does not give (each swept alone, the others at their defaults) -------
SENS_GRID = 11  # grid per axis of each sensitivity scan (chosen: 4° spacing over ±20°, ~0.3 s a scan)
# IODR bend during the scan: the pre-bent tube leaves the cannula bent by 0 (retracted) to 90° (a quarter
# circle of r = 5 mm); the paper prints no scan bend. Chosen: 15-90° (at 0° the IODR adds no direction).
SENS_BEND_DEG = (15.0, 30.0, 45.0, 60.0, 75.0, 90.0)
# Bending plane: turned about the incision-target line from "towards the retinal normal" (ours), the whole
# circle in 45° steps (the IODR's own roll, q_s1, can put it anywhere).
SENS_BEND_PLANE_DEG = (-135.0, -90.0, -45.0, 0.0, 45.0, 90.0, 135.0, 180.0)
# Incision azimuth of the scanning arm about the optical axis (ours 135°, the superotemporal 10 o'clock
# port): ±30° covers the ports a vitrectomy uses on that side (chosen). The distance behind the limbus is
# stated (4 mm, section II-C 3)) and not swept.
SENS_INCISION_AZIMUTH_DEG = (105.0, 120.0, 135.0, 150.0, 165.0)
# Start pose of the Stewart platform: the home leg length (ours 84.5 mm, the middle of the range common to
# all six legs of Table I, 74-95 mm) over that common range, and the IODR bend at the start pose.
SENS_HOME_LEG_MM = (76.0, 80.0, 84.5, 89.0, 93.0)
SENS_SETUP_BEND_DEG = (30.0, 45.0, 60.0)
# Joint pairing: each base joint to the nearer (ours) or the farther platform joint of the neighbouring
# pair (the paper does not draw the legs).
SENS_PAIRING = ("nearer", "farther")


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
    sensitivity: bool = option(True, "skip the sensitivity table over the unstated parameters (made by default)",
                               flag="no-sensitivity")
    sensitivity_grid: int = option(SENS_GRID, "grid points per axis of each sensitivity scan", minimum=2)
    progress: bool = True


def add_arguments(parser) -> None:
    add_options(parser, KCIConfig, ["grid", "half_range_deg", "bend_deg", "sensitivity", "sensitivity_grid"])
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")


def config_from_args(args) -> KCIConfig:
    return from_args(KCIConfig, args)


@contextmanager
def _stewart_variant(home_leg_mm: float | None = None, pairing: str = "nearer", setup_bend_deg: float | None = None):
    """The kinematics with another start pose (home leg length, start bend) or leg pairing, for one scan.

    These are module constants of ``vitreo.robots.two_arm.kinematics`` (one truth for the environments);
    the sensitivity scans set them for their duration and restore them after."""
    saved = (kin.HOME_LEG_LENGTH_M, kin.PLATFORM_POINTS_P, kin.SETUP_BEND_RAD)
    try:
        if home_leg_mm is not None:
            kin.HOME_LEG_LENGTH_M = home_leg_mm * 1e-3
        if pairing == "farther":
            # swap the two joints of every platform pair: base joint j then joins the farther one
            kin.PLATFORM_POINTS_P = kin.PLATFORM_POINTS_P[[5, 2, 1, 4, 3, 0]].copy()
        elif pairing != "nearer":
            raise ValueError(f"pairing must be one of {', '.join(SENS_PAIRING)}, got {pairing!r}")
        if setup_bend_deg is not None:
            kin.SETUP_BEND_RAD = math.radians(setup_bend_deg)
        yield
    finally:
        kin.HOME_LEG_LENGTH_M, kin.PLATFORM_POINTS_P, kin.SETUP_BEND_RAD = saved


def _turn_about(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    return v * math.cos(angle) + np.cross(k, v) * math.sin(angle) + k * float(k @ v) * (1 - math.cos(angle))


def scan(cfg: KCIConfig, *, bend_plane_deg: float = 0.0, incision_azimuth_deg: float | None = None) -> dict:
    """KCI maps over the grid: arrays of shape (grid, grid) indexed [i_theta, i_phi].

    ``bend_plane_deg`` turns the IODR's bending plane about the incision-target line away from the retinal
    normal; ``incision_azimuth_deg`` moves the scanning arm's incision about the optical axis (the arm is
    set up anew for it). Both default to our choices (see the module docstring)."""
    if cfg.grid < 2:
        raise ValueError("grid must be at least 2")
    if not 0 < cfg.half_range_deg < 90:
        raise ValueError("half_range_deg must lie in (0, 90)")
    if not 0 < cfg.bend_deg < 180:
        raise ValueError("bend_deg must lie in (0, 180)")
    if cfg.l_p_mm <= 0 or cfg.l_s_mm <= 0:
        raise ValueError("the characteristic lengths must be positive")
    eye = wei_eye()  # the geometry only: the KCI does not depend on the incision stiffness
    if incision_azimuth_deg is not None:
        az = list(eye.trocar_azimuths_rad)
        az[cfg.arm] = math.radians(incision_azimuth_deg)
        eye = dataclasses.replace(eye, trocar_azimuths_rad=tuple(az))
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
            towards = t
            if bend_plane_deg:
                e1 = (t - m) / np.linalg.norm(t - m)
                e2 = t - e1 * float(t @ e1)
                towards = _turn_about(e2, e1, math.radians(bend_plane_deg))
            p, r_p, q_s = kin.iodr_pose_for_target(geom, m, t, bend, towards)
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


def sensitivity(cfg: KCIConfig) -> dict:
    """Table II's averages as each unstated parameter is swept alone (see the ``SENS_*`` constants): rows
    ``{parameter, value, default, translational/rotational: {no_iodr, with_iodr, improvement_percent}}``."""
    base = dataclasses.replace(cfg, grid=cfg.sensitivity_grid, progress=False)
    rows = []

    def add(param, value, default, **kw):
        stew = {k: kw.pop(k) for k in ("home_leg_mm", "pairing", "setup_bend_deg") if k in kw}
        c = dataclasses.replace(base, bend_deg=kw.pop("bend_deg", base.bend_deg))
        with _stewart_variant(**stew):
            res = scan(c, **kw)
        tab = table(res["maps"])
        rows.append({"parameter": param, "value": value, "default": bool(default),
                     "legs_within_limits_8dof": float(np.mean(res["legs_ok"]["8"])),
                     **{name: {"no_iodr": r["rotary_cannula_no_iodr"], "with_iodr": r["with_iodr"],
                               "improvement_percent": r["improvement_percent"]} for name, r in tab.items()}})

    jobs = ([("IODR bend [deg]", v, abs(v - cfg.bend_deg) < 1e-9, {"bend_deg": v}) for v in SENS_BEND_DEG]
            + [("bending plane about the incision-target line [deg]", v, v == 0.0, {"bend_plane_deg": v})
               for v in SENS_BEND_PLANE_DEG]
            + [("incision azimuth [deg]", v, abs(math.radians(v) - kin.INCISION_AZIMUTHS_RAD[cfg.arm]) < 1e-9,
                {"incision_azimuth_deg": v}) for v in SENS_INCISION_AZIMUTH_DEG]
            + [("Stewart start pose: home leg length [mm]", v, abs(v * 1e-3 - kin.HOME_LEG_LENGTH_M) < 1e-9,
                {"home_leg_mm": v}) for v in SENS_HOME_LEG_MM]
            + [("start pose: IODR bend at set-up [deg]", v, abs(math.radians(v) - kin.SETUP_BEND_RAD) < 1e-9,
                {"setup_bend_deg": v}) for v in SENS_SETUP_BEND_DEG]
            + [("Stewart joint pairing", v, v == "nearer", {"pairing": v}) for v in SENS_PAIRING])
    for param, value, default, kw in tqdm(jobs, desc="kci sensitivity", unit="scan", disable=not cfg.progress):
        add(param, value, default, **kw)
    return {"grid": cfg.sensitivity_grid, "rows": rows}


def _sensitivity_md(sens: dict, tab: dict, cfg: KCIConfig) -> list[str]:
    rows = sens["rows"]
    L = [f"## Sensitivity to what the paper does not give ({sens['grid']}×{sens['grid']} grid, each parameter "
         "swept alone; * = our default)", "",
         "| parameter | value | transl. no IODR | transl. with IODR | improvement | rot. no IODR | rot. with IODR "
         "| improvement | 8-DoF legs in range |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t, o = r["translational"], r["rotational"]
        v = f"{r['value']:g}" if isinstance(r["value"], float) else str(r["value"])
        L.append(f"| {r['parameter']} | {v}{' *' if r['default'] else ''} | {t['no_iodr']:.4f} | {t['with_iodr']:.4f} | "
                 f"{t['improvement_percent']:+.1f} % | {o['no_iodr']:.4f} | {o['with_iodr']:.4f} | "
                 f"{o['improvement_percent']:+.1f} % | {100 * r['legs_within_limits_8dof']:.0f} % |")
    imp_t = [r["translational"]["improvement_percent"] for r in rows]
    imp_r = [r["rotational"]["improvement_percent"] for r in rows]
    bt, br = rows[int(np.argmax(imp_t))], rows[int(np.argmax(imp_r))]
    L += ["", f"Improvement over every row: translational {min(imp_t):+.1f} … {max(imp_t):+.1f} %, rotational "
          f"{min(imp_r):+.1f} … {max(imp_r):+.1f} %. Largest translational improvement: {bt['parameter']} = "
          f"{bt['value']}; largest rotational: {br['parameter']} = {br['value']}. The IODR "
          + ("improves both KCIs in every row." if min(imp_t) > 0 and min(imp_r) > 0 else
             "does not improve both KCIs in every row: the conclusion depends on the unstated geometry."),
          "", "Ranges (chosen): bend 15-90° (the tube leaves the cannula bent up to a quarter circle); bending plane "
          "the whole circle about the incision-target line (the IODR's roll can set it); incision azimuth ±30° "
          "about ours (the ports of that side; the 4 mm behind the limbus is the paper's and kept); home leg "
          "length over 76-93 mm, inside the range all six legs of Table I share (74-95 mm); the start bend "
          "30-60°; the two ways a base joint can join the neighbouring platform pair."]
    return L


def _against_paper(tab: dict, sens: dict | None) -> list[str]:
    L = ["", "## Against the paper", "",
         "**What the paper states** (section IV, Table II, Figs. 6-7): one arm scans ±20° about the w-v-w Euler "
         "angles [5π/6, 7π/4] with the eye fixed; the KCI of the normalized translational and rotational "
         "sub-Jacobians (eqs. 33-36, L_p = 40 mm, L_s = r = 5 mm) is averaged over the scan with and without the "
         "IODR; the IODR improves dexterity. Its table values are not in our copy (held out), so none is "
         "compared here.", "",
         "**What we computed with its method as literally as the text allows**: eqs. 33-36 as printed on our "
         "reading of the geometry: translational " + f"{tab['translational']['rotary_cannula_no_iodr']:.4f} → "
         f"{tab['translational']['with_iodr']:.4f} ({tab['translational']['improvement_percent']:+.1f} %), rotational "
         f"{tab['rotational']['rotary_cannula_no_iodr']:.4f} → {tab['rotational']['with_iodr']:.4f} "
         f"({tab['rotational']['improvement_percent']:+.1f} %).", ""]
    if sens:
        imp_t = [r["translational"]["improvement_percent"] for r in sens["rows"]]
        imp_r = [r["rotational"]["improvement_percent"] for r in sens["rows"]]
        L += [f"**Variants** (the sensitivity table above): the improvement ranges over {min(imp_t):+.1f} … "
              f"{max(imp_t):+.1f} % (translational) and {min(imp_r):+.1f} … {max(imp_r):+.1f} % (rotational).", ""]
    L += ["**What stays unknowable**: the bend, bending plane, incision, start pose and leg pairing the paper "
          "scanned with; how its w-v-w angles map onto the eye (our reading in `SCAN_CENTER_RAD`); how it posed "
          "the 7-DoF arm's redundant cannula roll."]
    return L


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
              f"8 DoF {100 * lf['8dof']:.1f} %."]
    sens = None
    if cfg.sensitivity:
        t1 = time.perf_counter()
        sens = sensitivity(cfg)
        result["sensitivity"] = sens
        lines += [""] + _sensitivity_md(sens, tab, cfg)
        elapsed += time.perf_counter() - t1
        result["seconds"] = elapsed
    lines += _against_paper(tab, sens)
    lines += ["", f"Computed in {elapsed:.1f} s.", ""]
    figs = {
        "kci_translational.png": figure_png(_figure(result["offsets_deg"], maps["t7"], maps["t8"],
                                                    "Translational KCI of one arm (Fig. 6)")),
        "kci_rotational.png": figure_png(_figure(result["offsets_deg"], maps["r7"], maps["r8"],
                                                 "Rotational KCI of one arm (Fig. 7)")),
    }
    write_outputs(cfg.out, NAME, cfg, result, "\n".join(lines), figs)
    return result
