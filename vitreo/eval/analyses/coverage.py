"""``vitreo analyze coverage --robot tum``: reachability / visibility / coverage of the TUM robot at the
eye (Nasseri et al., sections IV-VI), reproduced on our inferred geometry (``vitreo.robots.tum.kinematics``).

Method (our reading of the paper, every step computed here):

1. *Candidates.* The five actuators are sampled in 3 mm steps over ±15 mm (11^5 = 161051
   configurations, section IV); each configuration's tool tip is a candidate location of the **eye
   centre** in the robot's base frame (the paper's reference puts the eye centre at the tip of the
   all-zero configuration). The trocar (the RCM) is then the eye's trocar, 3.5 mm behind the limbus,
   wherever the eye's rotation puts it.
2. *Reachability under the RCM.* A retinal point is reachable when the tool, through the trocar, can
   put its tip there with every actuator within its travel — a closed-form RCM inverse kinematics
   (``rcm_inverse_kinematics``; for the search written as an affine function of the eye centre,
   ``affine_rcm_ik``, exact and tested against it). *Visible*: seen through the pupil, a hole of the
   cornea's radius, without refraction (section II-B); *coverage* = visible-and-reachable / visible, on a
   fixed equal-area grid of retinal points. *The microscope* (``--microscope``): ``fixed`` (default) —
   the microscope stays and the eye turns under it, so the line of sight transforms with the eye's
   rotation (section II-B) and the visible set moves over the retina; ``eye`` — the microscope turns
   with the eye (the visible set fixed in the eye frame, the former reading). Both readings are computed
   and reported side by side; the option picks the one that selects the locations.
3. *Search.* For each base tilt (0-30° in 10° steps about the paper's z) *every* candidate is scored
   under every eye rotation of section IV (-10..30° about z, -10..10° about y; performance = mean
   coverage over them) — exhaustive, the limit of the paper's filter, which only drops candidates much
   worse than the reference. (The former top-k of the unrotated filter kept grid-order-first candidates
   among hundreds tied at 1.000 and missed the best; its pick is still reported.) The best (exact ties:
   the larger worst-rotation coverage, then grid order) is the location of Table I; the candidates
   within a sphere of Ø 10 mm around it are its neighbourhood, whose performance mean / deviation /
   max / min form Table II. ``ref`` is the paper's reference: the eye centre at the zero
   configuration's tip, base untilted. At tilt 0 the unstated choices (aggregation over rotations,
   denominator of "overlap", rotation signs, areas on the sphere vs projected, microscope) are varied
   one at a time, each with its own best location.
4. *Automatic RCM location* (section VI-1): four registered marker points on the sclera (the trocar
   under four eye rotations, with Gaussian noise) -> sphere fit (the quadric ``x^T Q' x = 0``, linear in
   its unknowns) -> intersection of the tool axis ``p5 + lambda u`` with it, the smaller ``lambda``;
   its error against the true incision point over noisy trials.
5. *Model vs simulation* (section VI, eqs. 12-15): at the best location without tilt and eye rotations
   of -10, 0 and 30° about z, the analytic expert (``vitreo/RetinalReach-TUM-v0``, extended-Jacobian)
   is run once per point of a coarse retinal grid; ``E_r`` = points it reaches, ``M_r`` = points the
   model predicts; ``o_r``, ``o_rv`` (intersection over union), ``v_M``, ``v_E`` (share of the visible
   grid), for both microscope readings and with the areas on the sphere (equal-area grid) and projected
   onto the plane normal to the line of sight (the paper's "projected onto a plane").

Outputs: ``DIR/coverage.json`` (every number of the tables), ``coverage.md`` (with a section "Against
the paper"), ``coverage_fig6_areas.png``,
``coverage_fig7_locations.png``, ``coverage_fig8_performance.png``, ``coverage_fig10_model_vs_sim.png``.
``--quick`` uses a coarser search (6 mm actuator steps, fewer rotations and points, fewer episodes).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from vitreo.eval.analyses import figure_png, write_outputs
from vitreo import eye as eyemod
from vitreo.options import add_options, option
from vitreo.robots.tum import kinematics as kin

NAME = "coverage"
STEP_MM = 3.0  # Nasseri et al., section IV: actuators sampled in 3 mm steps (11^5 points)
TILTS_DEG = (0.0, 10.0, 20.0, 30.0)  # section IV: base tilt about z, 0-30° in 10° steps
EYE_ROT_Z_DEG = (-10.0, 0.0, 10.0, 20.0, 30.0)  # section IV: the eye rotated -10..30° about z
EYE_ROT_Y_DEG = (-10.0, 0.0, 10.0)  # section IV: and -10..10° about y
NEIGHBOURHOOD_RADIUS_MM = 5.0  # section V: a sphere of 10 mm diameter around the best candidate
SIM_ROT_Z_DEG = (-10.0, 0.0, 30.0)  # section VI, Table III: eye rotations about z of the evaluation runs
VISIBLE_SPACING_DEG = 4.0  # grid of visible retinal points for coverage (chosen: 174 points)
AREA_SPACING_DEG = 4.0  # grid over the posterior hemisphere for the area plots (chosen)
# The former search kept this many candidates of the unrotated filter (stable order, so grid-order-first
# among the hundreds tied at 1.000) and missed the best; its pick is still reported beside the exhaustive
# search's to show what the fix changes (issue #17). Chosen then, not a paper value.
TOP_K_OLD = 128
MICROSCOPES = ("fixed", "eye")  # fixed: the eye turns under the microscope (default); eye: it turns with it
SIM_SPACING_DEG = 12.0  # retinal grid of the simulated evaluation runs (chosen: 61 points per rotation)
# ... up to 80° from the posterior pole (chosen: the visible cap is ~30° for the unrotated eye, but under the
# fixed microscope a 30° turn moves the visible set out to ~75°, where the model also reaches)
SIM_MAX_POLAR_DEG = 80.0
START_DEPTH_M = 6e-3  # tip depth past the trocar at the start of an evaluation run (as the env's home)
SIM_MAX_STEPS = 300  # 6 s per evaluation episode (the expert needs < 4.5 s where it succeeds)
SPHERE_NOISE_MM = (0.0, 0.05, 0.1, 0.2)  # marker noise levels (chosen; 0.18 mm is hand tremor, DESIGN.md)
SPHERE_TRIALS = 200
# Eye rotations (z, y) of the four registrations (chosen: spread over the section IV range so that the
# four markers are far apart on the sphere) and of the relocated RCM that is then found automatically.
REGISTRATION_ROTATIONS_DEG = ((-10.0, 0.0), (30.0, 0.0), (10.0, -10.0), (10.0, 10.0))
# A sphere fitted to four noisy markers whose radius is this far from the eye's is implausible (adult eyes
# are 22-26 mm long, i.e. radius +-2 mm around the model's; chosen with a margin): the registration is
# rejected — a system would ask for it again — instead of relocating the RCM by a wild fit.
SPHERE_RADIUS_TOLERANCE_MM = 3.0
RELOCATED_ROTATION_DEG = (20.0, 5.0)
CHUNK = 2048  # candidates per vectorized block (chosen: ~50 MB of temporaries at 174 points)


@dataclass
class CoverageConfig:
    out: str = "runs/coverage"
    robot: str = "tum"
    quick: bool = False
    step_mm: float = STEP_MM
    tilts_deg: tuple[float, ...] = TILTS_DEG
    eye_rot_z_deg: tuple[float, ...] = EYE_ROT_Z_DEG
    eye_rot_y_deg: tuple[float, ...] = EYE_ROT_Y_DEG
    visible_spacing_deg: float = VISIBLE_SPACING_DEG
    microscope: str = option("fixed", "what the microscope sees when the eye turns: fixed (the microscope "
                             "stays, the eye turns under it, section II-B) or eye (it turns with the eye)",
                             choices=MICROSCOPES)
    neighbourhood_radius_mm: float = NEIGHBOURHOOD_RADIUS_MM
    sim: bool = True
    sim_rot_z_deg: tuple[float, ...] = SIM_ROT_Z_DEG
    sim_spacing_deg: float = SIM_SPACING_DEG
    sim_max_polar_deg: float = SIM_MAX_POLAR_DEG
    sphere_noise_mm: tuple[float, ...] = SPHERE_NOISE_MM
    sphere_trials: int = SPHERE_TRIALS
    seed: int = option(0, "seed of the sphere-fit trials and the simulated episodes")
    progress: bool = True
    extra: dict = field(default_factory=dict)


def quick_config(out: str, **kw) -> CoverageConfig:
    """The ``--quick`` search: 6 mm steps (6^5 configurations), 3 eye rotations, coarser grids, 2 tilts
    of the section's four, 2 simulated rotations on a 20° grid up to 70° from the pole."""
    base = dict(out=out, quick=True, step_mm=6.0, tilts_deg=(0.0, 20.0), eye_rot_z_deg=(-10.0, 0.0, 30.0),
                eye_rot_y_deg=(0.0,), visible_spacing_deg=8.0,
                sim_rot_z_deg=(0.0, 30.0), sim_spacing_deg=20.0, sim_max_polar_deg=70.0, sphere_trials=50)
    base.update(kw)
    return CoverageConfig(**base)


def add_arguments(parser) -> None:
    parser.add_argument("--robot", choices=["tum"], default="tum", help="the robot (the TUM micromanipulator)")
    parser.add_argument("--quick", action="store_true", help="coarser search (6 mm steps, fewer rotations/points)")
    parser.add_argument("--step-mm", type=float, default=None, help="actuator sampling step (default 3 mm)")
    parser.add_argument("--no-sim", action="store_true", help="skip the simulated evaluation runs (Table III)")
    add_options(parser, CoverageConfig, ["seed", "microscope"])


def config_from_args(args) -> CoverageConfig:
    kw = {"robot": args.robot, "sim": not args.no_sim, "seed": args.seed, "microscope": args.microscope}
    if args.step_mm is not None:
        kw["step_mm"] = args.step_mm
    return quick_config(args.out, **kw) if args.quick else CoverageConfig(out=args.out, **kw)


def _validate(cfg: CoverageConfig) -> None:
    if cfg.robot != "tum":
        raise ValueError(f"the coverage analysis is defined for the TUM robot only, got robot={cfg.robot!r}")
    if not 0 < cfg.step_mm <= 30.0:
        raise ValueError(f"step_mm must lie in (0, 30], got {cfg.step_mm}")
    if not cfg.tilts_deg or any(not 0 <= t <= 90 for t in cfg.tilts_deg):
        raise ValueError(f"tilts_deg must be angles in [0, 90], got {cfg.tilts_deg}")
    if not cfg.eye_rot_z_deg or not cfg.eye_rot_y_deg:
        raise ValueError("give at least one eye rotation about z and about y")
    if cfg.neighbourhood_radius_mm <= 0:
        raise ValueError(f"neighbourhood_radius_mm must be positive, got {cfg.neighbourhood_radius_mm}")
    if cfg.microscope not in MICROSCOPES:
        raise ValueError(f"microscope must be one of {', '.join(MICROSCOPES)}, got {cfg.microscope!r}")


# --- geometry --------------------------------------------------------------------------------------


def actuator_grid(step_mm: float) -> np.ndarray:
    """Every combination of the five actuators at ``step_mm`` over ±15 mm, shape (n^5, 5) [m]."""
    n = int(round(2 * kin.TRAVEL_M * 1e3 / step_mm)) + 1
    levels = np.linspace(-kin.TRAVEL_M, kin.TRAVEL_M, n)
    grids = np.meshgrid(*([levels] * 5), indexing="ij")
    return np.stack([g.reshape(-1) for g in grids], axis=-1)


def eye_to_base(tilt_deg: float, rot_z_deg: float = 0.0, rot_y_deg: float = 0.0) -> np.ndarray:
    """Rotation taking eye-frame vectors to base axes, for a base tilt and an eye rotation."""
    r_wb = kin.base_rotation_world(math.radians(tilt_deg))
    return r_wb.T @ kin.eye_rotation_world(math.radians(rot_z_deg), math.radians(rot_y_deg))


def reachable(centres_b: np.ndarray, r_eb: np.ndarray, points_eye: np.ndarray, trocar_eye: np.ndarray,
              g: kin.TumGeometry = kin.GEOM) -> np.ndarray:
    """Which retinal points each candidate eye centre reaches under the RCM, shape (n_centres, n_points).

    The tool passes through the trocar ``centre + R trocar_eye`` with its tip on the point; reachable
    when the closed-form RCM IK puts every actuator within its travel."""
    trocar = centres_b + trocar_eye @ r_eb.T  # (n, 3)
    pts = centres_b[:, None, :] + (points_eye @ r_eb.T)[None, :, :]  # (n, m, 3)
    q = kin.rcm_inverse_kinematics(trocar[:, None, :], pts, g)
    return kin.within_travel(q)


def coverage_of(centres_b: np.ndarray, r_eb: np.ndarray, visible_eye: np.ndarray, trocar_eye: np.ndarray,
                chunk: int = CHUNK) -> np.ndarray:
    """Coverage (visible-and-reachable share of the visible grid) of each candidate, chunked."""
    out = np.empty(len(centres_b))
    for i in range(0, len(centres_b), chunk):
        out[i:i + chunk] = reachable(centres_b[i:i + chunk], r_eb, visible_eye, trocar_eye).mean(axis=1)
    return out


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Sphere through (or, for more than four, closest in the algebraic sense to) ``points`` (n >= 4, 3).

    The sphere is the quadric ``x^T Q' x = 0`` with ``Q' = T^T diag(1, 1, 1, -1) T`` and
    ``T = [[s I, t], [0, 1]]`` (Nasseri et al., section VI-1): expanded it is
    ``|x|^2 - 2 c.x + (|c|^2 - r^2) = 0``, linear in ``(c, |c|^2 - r^2)``, so four points determine it.
    Raises ``ValueError`` for fewer than four points or (nearly) coplanar ones."""
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4:
        raise ValueError(f"need at least four 3-D points to fit a sphere, got shape {p.shape}")
    a = np.column_stack([2.0 * p, -np.ones(len(p))])
    b = np.sum(p * p, axis=1)
    s = np.linalg.svd(a, compute_uv=False)
    if s[-1] < 1e-9 * s[0]:
        raise ValueError("the registered points are (nearly) coplanar: they do not determine a sphere")
    sol = np.linalg.lstsq(a, b, rcond=None)[0]
    c, k = sol[:3], sol[3]
    r2 = c @ c - k
    if r2 <= 0:
        raise ValueError("the registered points give no real sphere")
    return c, math.sqrt(r2)


def axis_sphere_intersection(p5: np.ndarray, u: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """The entry point of the line ``p5 + lambda u`` into the sphere: the smaller ``lambda`` (section VI-1).

    Raises ``ValueError`` when the tool axis misses the sphere."""
    u = np.asarray(u, dtype=float) / np.linalg.norm(u)
    w = np.asarray(p5, dtype=float) - centre
    b = w @ u
    disc = b * b - (w @ w - radius * radius)
    if disc < 0:
        raise ValueError("the tool axis does not intersect the fitted eye sphere")
    lam = -b - math.sqrt(disc)
    return p5 + lam * u


# --- the analysis ----------------------------------------------------------------------------------


def _stats(v: np.ndarray) -> dict:
    v = np.asarray(v, dtype=float)
    return {"mean": float(v.mean()), "deviation": float(v.std()), "max": float(v.max()), "min": float(v.min()),
            "n": int(v.size)}


def _rotations(cfg: CoverageConfig) -> list[tuple[float, float]]:
    return [(z, y) for z in cfg.eye_rot_z_deg for y in cfg.eye_rot_y_deg]


def affine_rcm_ik(r_eb: np.ndarray, points_eye: np.ndarray, trocar_eye: np.ndarray,
                  g: kin.TumGeometry = kin.GEOM) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The RCM IK of every point as an affine function of the eye centre ``c`` (base frame):
    ``q = A + c @ B`` with ``A`` (m, 5), ``B`` (3, m, 5), and a mask of the points whose axis is
    perpendicular to ``x_B`` (never reachable).

    With the eye's rotation fixed, the tool axis ``u`` (trocar -> point) does not depend on where the eye
    is, so in ``rcm_inverse_kinematics`` only ``t = (-L_AB cos(phi) - p_rcm,x) / u_x`` and the pivot
    ``ob = p_rcm + t u`` move with ``c``, linearly: ``dt/dc = (-1/u_x, 0, 0)``, ``d ob/dc = I + u dt/dc``,
    so ``dq1/dc = dq2/dc = (-u_y/u_x, 1, 0)``, ``dq3/dc = dq4/dc = (-u_z/u_x, 0, 1)``,
    ``dq5/dc = (1/u_x, 0, 0)``. This turns the scoring of all candidates into one matrix product (the
    exhaustive search fits in about a minute); ``reachable`` (the IK itself) is the reference it is tested
    against."""
    tro = r_eb @ np.asarray(trocar_eye, dtype=float)
    pts = np.asarray(points_eye, dtype=float) @ r_eb.T
    d = pts - tro
    u = d / np.linalg.norm(d, axis=-1, keepdims=True)
    bad = np.abs(u[:, 0]) < 1e-9
    u = np.where(bad[:, None], np.array([1.0, 0.0, 0.0]), u)  # placeholder axis; these are masked out
    a = np.zeros((len(pts), 5))
    a[~bad] = kin.rcm_inverse_kinematics(tro[None, :], pts[~bad], g)
    m = len(pts)
    b = np.zeros((3, m, 5))
    b[0, :, 0] = b[0, :, 1] = -u[:, 1] / u[:, 0]
    b[1, :, 0] = b[1, :, 1] = 1.0
    b[0, :, 2] = b[0, :, 3] = -u[:, 2] / u[:, 0]
    b[2, :, 2] = b[2, :, 3] = 1.0
    b[0, :, 4] = 1.0 / u[:, 0]
    return a, b, bad


# A stroke end hit exactly (the 3 mm grid meets +-15 mm on the nose) counts as within travel whatever the
# last bit of rounding says (chosen: 1 pm, far below any physical meaning).
TRAVEL_TOL_M = 1e-12


def reach_matrix(centres_b: np.ndarray, r_eb: np.ndarray, points_eye: np.ndarray, trocar_eye: np.ndarray,
                 chunk: int = CHUNK) -> np.ndarray:
    """``reachable`` for many candidates at once through :func:`affine_rcm_ik`, shape (n, m), bool.

    ``q1, q2`` share their slope in ``c`` (and so do ``q3, q4``), so the five travel checks are three
    interval checks: ``c_y + k1 c_x``, ``c_z + k2 c_x`` and ``c_x`` each within a per-point interval."""
    a, b, bad = affine_rcm_ik(r_eb, points_eye, trocar_eye)
    t = kin.TRAVEL_M + TRAVEL_TOL_M
    k1, k2, k3 = b[0, :, 0], b[0, :, 2], b[0, :, 4]
    lo1, hi1 = -t - np.minimum(a[:, 0], a[:, 1]), t - np.maximum(a[:, 0], a[:, 1])
    lo2, hi2 = -t - np.minimum(a[:, 2], a[:, 3]), t - np.maximum(a[:, 2], a[:, 3])
    e1, e2 = (-t - a[:, 4]) / k3, (t - a[:, 4]) / k3  # k3 c_x + A5 within +-t
    lo3, hi3 = np.minimum(e1, e2), np.maximum(e1, e2)
    out = np.empty((len(centres_b), len(a)), dtype=bool)
    for i in range(0, len(centres_b), chunk):
        c = centres_b[i:i + chunk]
        cx = c[:, 0:1]
        s1 = c[:, 1:2] + cx * k1
        ok = (s1 >= lo1) & (s1 <= hi1)
        s1 = c[:, 2:3] + cx * k2
        ok &= (s1 >= lo2) & (s1 <= hi2)
        ok &= (cx >= lo3) & (cx <= hi3)
        out[i:i + chunk] = ok
    out[:, bad] = False
    return out


def visible_masks(eye: eyemod.EyeParams, points_eye: np.ndarray, rots, signs: float = 1.0) -> dict:
    """Visible points of ``points_eye`` under each eye rotation, for both readings of the microscope:
    ``fixed`` (the microscope stays, the eye turns under it: the line of sight transforms with the eye's
    rotation, section II-B) and ``eye`` (the microscope turns with the eye: the unrotated visible set for
    every rotation). Shape (n_rotations, m) each."""
    vis0 = eyemod.is_visible(eye, points_eye)
    fixed = np.stack([eyemod.visible_under_microscope(
        eye, points_eye, kin.eye_rotation_world(math.radians(signs * z), math.radians(signs * y)))
        for z, y in rots])
    return {"fixed": fixed, "eye": np.broadcast_to(vis0, fixed.shape).copy()}


def search_grid(eye: eyemod.EyeParams, spacing_deg: float) -> np.ndarray:
    """The equal-area retinal grid the search scores on: the rings of ``visible_target_grid`` out to 88°
    from the pole (the visible set moves over the retina when the eye turns under a fixed microscope).
    Its visible part for the unrotated eye is ``visible_target_grid`` point for point."""
    return _retina_grid(eye, spacing_deg, 90.0 - 1e-6)


def score_candidates(centres: np.ndarray, tilt: float, rots, eye: eyemod.EyeParams, spacing_deg: float,
                     signs: float = 1.0, progress=None) -> dict:
    """Coverage of every candidate under every eye rotation, for both microscope readings and for the
    areas counted on the sphere (equal weights) or projected onto the plane normal to the line of sight
    (weights ``|n . z|``): ``{"fixed": (n, n_rot), "eye": ..., "fixed_plane": ..., "eye_plane": ...}``.
    ``signs = -1`` turns every rotation the other way (a variant: the paper gives no signs)."""
    pts = search_grid(eye, spacing_deg)
    tro = eye.trocar_positions()[0]
    masks = visible_masks(eye, pts, rots, signs)
    out = {k: np.empty((len(centres), len(rots))) for k in ("fixed", "eye", "fixed_plane", "eye_plane")}
    nrm = pts / np.linalg.norm(pts, axis=-1, keepdims=True)
    for j, (z, y) in enumerate(rots):
        need = masks["fixed"][j] | masks["eye"][j]
        reach = reach_matrix(centres, eye_to_base(tilt, signs * z, signs * y), pts[need], tro)
        r_w = kin.eye_rotation_world(math.radians(signs * z), math.radians(signs * y))
        for mode in ("fixed", "eye"):
            sel = masks[mode][j][need]
            out[mode][:, j] = reach[:, sel].mean(axis=1) if sel.any() else np.nan
            # projected onto the plane normal to the line of sight (world z for a fixed microscope, the
            # eye's optical axis when the microscope turns with it)
            w = np.abs((nrm[need][sel] @ r_w.T)[:, 2] if mode == "fixed" else nrm[need][sel][:, 2])
            out[f"{mode}_plane"][:, j] = (reach[:, sel] @ w) / w.sum() if sel.any() else np.nan
        if progress is not None:
            progress.update(1)
    return out


AGGREGATE = {"mean": lambda p: p.mean(axis=1), "min": lambda p: p.min(axis=1),
             "median": lambda p: np.median(p, axis=1)}


def best_index(perf: np.ndarray, agg: str = "mean") -> tuple[int, int]:
    """The best candidate over *all* of them: the largest aggregated coverage; among exact ties the one
    with the largest worst-rotation coverage, then the first in grid order (both chosen, stated in the
    report). Returns (index, number of candidates tied at the largest aggregated value)."""
    score = AGGREGATE[agg](perf)
    top = score.max()
    tied = np.flatnonzero(score >= top - 1e-12)
    worst = perf[tied].min(axis=1)
    return int(tied[np.flatnonzero(worst >= worst.max() - 1e-12)[0]]), int(len(tied))


def _neighbourhood(centres: np.ndarray, best: np.ndarray, cfg: CoverageConfig) -> np.ndarray:
    d = np.linalg.norm(centres - best, axis=1)
    return np.flatnonzero(d <= cfg.neighbourhood_radius_mm * 1e-3 + 1e-12)


def _column(name_tilt: float, centres, q, perf_all: dict, i: int, nb: np.ndarray, n_tied: int, cfg) -> dict:
    """One column of Tables I-II: the location ``i`` and, under each microscope reading, its performance
    and its neighbourhood's statistics."""
    col = {"tilt_deg": float(name_tilt), "location_mm": (centres[i] * 1e3).tolist(), "q_mm": (q[i] * 1e3).tolist(),
           "candidates_tied_at_best": n_tied, "readings": {}}
    for mode in MICROSCOPES:
        p = perf_all[mode]
        col["readings"][mode] = {"performance": float(p[i].mean()), "per_rotation": p[i].tolist(),
                                 "neighbourhood": _stats(p[nb].mean(axis=1))}
    main_ = col["readings"][cfg.microscope]
    col.update(performance=main_["performance"], per_rotation=main_["per_rotation"],
               neighbourhood=main_["neighbourhood"])
    return col


def search(cfg: CoverageConfig, eye: eyemod.EyeParams) -> dict:
    """Steps 1-3: every candidate scored under every eye rotation (exhaustive), for both microscope
    readings; the best of each tilt under ``cfg.microscope``; neighbourhoods; the other reading's own best
    and the variants of the unstated choices."""
    q = actuator_grid(cfg.step_mm)
    centres = kin.tip(q)
    vis = eyemod.visible_target_grid(eye, cfg.visible_spacing_deg)
    tro = eye.trocar_positions()[0]
    rots = _rotations(cfg)
    other = "eye" if cfg.microscope == "fixed" else "fixed"
    cols: dict[str, dict] = {}
    other_best: dict[str, dict] = {}
    variants: dict[str, dict] = {}
    n_pass = (len(cfg.tilts_deg) + 1) * len(rots) + (len(rots) if 0.0 in cfg.tilts_deg else 0)
    bar = tqdm(total=n_pass, desc="coverage search (tilt x rotation)", unit="pass", disable=not cfg.progress)
    # the paper's reference: eye centre at the zero configuration's tip, base untilted
    ref_c = kin.tip(np.zeros(5))[None, :]
    nb = _neighbourhood(centres, ref_c[0], cfg)
    sub = np.vstack([ref_c, centres[nb]])
    p_ref = score_candidates(sub, 0.0, rots, eye, cfg.visible_spacing_deg, progress=bar)
    q_sub = np.vstack([np.zeros((1, 5)), q[nb]])
    cols["ref"] = _column(0.0, sub, q_sub, p_ref, 0, np.arange(1, len(sub)), 1, cfg)
    cols["ref"]["filter_coverage"] = float(coverage_of(ref_c, eye_to_base(0.0), vis, tro)[0])
    for tilt in cfg.tilts_deg:
        perf = score_candidates(centres, tilt, rots, eye, cfg.visible_spacing_deg, progress=bar)
        i, n_tied = best_index(perf[cfg.microscope])
        nb = _neighbourhood(centres, centres[i], cfg)
        # the paper's filter (the unrotated eye), reported; no longer used to select
        if (0.0, 0.0) in rots:
            filt = perf["eye"][:, rots.index((0.0, 0.0))]
        else:
            filt = coverage_of(centres, eye_to_base(tilt), vis, tro)
        col = _column(tilt, centres, q, perf, i, nb, n_tied, cfg)
        col["filter_coverage"] = float(filt[i])
        col["filter_all"] = {"mean": float(filt.mean()), "max": float(filt.max()),
                             "share_nonzero": float((filt > 0).mean()),
                             "candidates_at_max": int((filt >= filt.max() - 1e-12).sum())}
        # what the old search (top-k of the unrotated filter, stable order) would have kept
        top = np.argsort(-filt, kind="stable")[:TOP_K_OLD]
        k_old = int(top[np.argmax(perf[cfg.microscope][top].mean(axis=1))])
        col["old_top_k_search"] = {"top_k": TOP_K_OLD, "location_mm": (centres[k_old] * 1e3).tolist(),
                                   "performance": float(perf[cfg.microscope][k_old].mean())}
        cols[f"{tilt:g}"] = col
        j, n_t = best_index(perf[other])
        nb_o = _neighbourhood(centres, centres[j], cfg)
        other_best[f"{tilt:g}"] = {"location_mm": (centres[j] * 1e3).tolist(),
                                   "performance": float(perf[other][j].mean()),
                                   "performance_under_default": float(perf[cfg.microscope][j].mean()),
                                   "candidates_tied_at_best": n_t,
                                   "neighbourhood": _stats(perf[other][nb_o].mean(axis=1))}
        if tilt == 0.0:
            variants = _variants(cfg, eye, centres, perf, i, rots, bar)
    bar.close()
    return {"columns": cols, "rotations_deg": [list(r) for r in rots], "n_candidates": int(len(q)),
            "n_visible_points": int(len(vis)), "microscope": cfg.microscope,
            "other_reading": {"microscope": other, "best": other_best}, "variants_tilt0": variants,
            "_centres": centres}


def _variants(cfg, eye, centres, perf, i_best, rots, bar) -> dict:
    """The paper's unstated choices, each varied alone at tilt 0 (the others as the default): the best
    location and its value when the search is redone with the variant."""
    mode = cfg.microscope
    rows = {}

    def row(label, p, agg="mean"):
        k, n_t = best_index(p, agg)
        rows[label] = {"location_mm": (centres[k] * 1e3).tolist(), "value": float(AGGREGATE[agg](p[k:k + 1])[0]),
                       "value_at_default_best": float(AGGREGATE[agg](p[i_best:i_best + 1])[0]),
                       "moved_mm": float(np.linalg.norm(centres[k] - centres[i_best]) * 1e3), "tied": n_t}

    row("default (mean over rotations, sphere areas, / visible)", perf[mode])
    row("aggregation: worst rotation (min)", perf[mode], "min")
    row("aggregation: median rotation", perf[mode], "median")
    row("areas projected onto the plane normal to the line of sight", perf[f"{mode}_plane"])
    row(f"microscope: {'eye' if mode == 'fixed' else 'fixed'}", perf["eye" if mode == "fixed" else "fixed"])
    flipped = score_candidates(centres, 0.0, rots, eye, cfg.visible_spacing_deg, signs=-1.0, progress=bar)
    row("rotation signs reversed", flipped[mode])
    # "overlap" as intersection over union |V ∩ R| / |V ∪ R| instead of |V & R| / |V|: needs R over the
    # whole posterior retina, so it is evaluated at the default's best location and its neighbourhood
    nb = _neighbourhood(centres, centres[i_best], cfg)
    iou = _iou_performance(centres[nb], 0.0, rots, eye, cfg, mode)
    k = int(np.argmax(iou))
    rows["overlap = V ∩ R / V ∪ R (best in the default's neighbourhood)"] = {
        "location_mm": (centres[nb[k]] * 1e3).tolist(), "value": float(iou[k]),
        "value_at_default_best": float(iou[int(np.flatnonzero(nb == i_best)[0])]),
        "moved_mm": float(np.linalg.norm(centres[nb[k]] - centres[i_best]) * 1e3),
        "tied": int((iou >= iou[k] - 1e-12).sum())}
    return rows


def _iou_performance(centres, tilt, rots, eye, cfg, mode) -> np.ndarray:
    pts = search_grid(eye, cfg.visible_spacing_deg)
    masks = visible_masks(eye, pts, rots)[mode]
    tro = eye.trocar_positions()[0]
    vals = np.empty((len(centres), len(rots)))
    for j, (z, y) in enumerate(rots):
        reach = reach_matrix(centres, eye_to_base(tilt, z, y), pts, tro)
        v = masks[j][None, :]
        vals[:, j] = (reach & v).sum(axis=1) / np.maximum((reach | v).sum(axis=1), 1)
    return vals.mean(axis=1)


def area_sets(eye: eyemod.EyeParams, centre_b, tilt: float, rot=(0.0, 0.0), spacing: float = AREA_SPACING_DEG,
              max_polar_deg: float = 90.0):
    """Points of an equal-area grid of the retina (posterior, up to ``max_polar_deg`` from the pole) and
    which are visible, reachable (model) for one placement. Returns (points_eye, visible, reachable)."""
    pts = _retina_grid(eye, spacing, max_polar_deg)
    vis = eyemod.is_visible(eye, pts)
    reach = reachable(np.asarray(centre_b, dtype=float)[None, :], eye_to_base(tilt, *rot), pts,
                      eye.trocar_positions()[0])[0]
    return pts, vis, reach


def _retina_grid(eye: eyemod.EyeParams, spacing_deg: float, max_polar_deg: float) -> np.ndarray:
    step = math.radians(spacing_deg)
    pts = [eyemod.retina_point(eye, 0.0, 0.0)[None, :]]
    k = 1
    while k * step <= math.radians(max_polar_deg) + 1e-9:
        th = k * step
        n = max(1, int(round(2 * math.pi * math.sin(th) / step)))
        ph = np.arange(n) * (2 * math.pi / n) + 0.5 * k * (2 * math.pi / n)
        pts.append(eyemod.retina_point(eye, np.full(n, th), ph))
        k += 1
    return np.vstack(pts)


def sphere_fit_study(cfg: CoverageConfig, eye: eyemod.EyeParams, centre_b: np.ndarray, tilt: float) -> dict:
    """Step 4: register four noisy markers, fit the sphere, relocate the RCM by axis intersection."""
    rng = np.random.default_rng(cfg.seed + 1)
    tro = eye.trocar_positions()[0]
    marks = np.array([centre_b + eye_to_base(tilt, z, y) @ tro for z, y in REGISTRATION_ROTATIONS_DEG])
    r_new = eye_to_base(tilt, *RELOCATED_ROTATION_DEG)
    true_rcm = centre_b + r_new @ tro
    # the tool in the relocated trocar, aimed at the posterior pole, 6 mm inside
    pole = centre_b + r_new @ np.array([0.0, 0.0, -eye.retina_radius_m])
    u = (pole - true_rcm) / np.linalg.norm(pole - true_rcm)
    q = kin.rcm_inverse_kinematics(true_rcm, true_rcm + 6e-3 * u)
    p5, axis = kin.p5(q), kin.tool_axis(q)
    rows = []
    for sigma in cfg.sphere_noise_mm:
        errs, centre_errs, radius_errs, misses, rejected = [], [], [], 0, 0
        for _ in range(cfg.sphere_trials if sigma > 0 else 1):
            noisy = marks + rng.normal(0.0, sigma * 1e-3, marks.shape)
            try:
                c, r = fit_sphere(noisy)
                if abs(r - eye.radius_m) * 1e3 > SPHERE_RADIUS_TOLERANCE_MM:
                    rejected += 1
                    continue
                hit = axis_sphere_intersection(p5, axis, c, r)
            except ValueError:
                misses += 1
                continue
            errs.append(np.linalg.norm(hit - true_rcm) * 1e3)
            centre_errs.append(np.linalg.norm(c - centre_b) * 1e3)
            radius_errs.append(abs(r - eye.radius_m) * 1e3)
        e = np.array(errs)
        rows.append({"noise_mm": sigma, "trials": cfg.sphere_trials if sigma > 0 else 1, "misses": misses,
                     "rejected": rejected,
                     "rcm_error_mm_mean": float(e.mean()) if e.size else float("nan"),
                     "rcm_error_mm_median": float(np.median(e)) if e.size else float("nan"),
                     "rcm_error_mm_p95": float(np.percentile(e, 95)) if e.size else float("nan"),
                     "rcm_error_mm_max": float(e.max()) if e.size else float("nan"),
                     "centre_error_mm_mean": float(np.mean(centre_errs)) if centre_errs else float("nan"),
                     "radius_error_mm_mean": float(np.mean(radius_errs)) if radius_errs else float("nan")})
    return {"registration_rotations_deg": [list(r) for r in REGISTRATION_ROTATIONS_DEG],
            "relocated_rotation_deg": list(RELOCATED_ROTATION_DEG), "rows": rows}


def model_vs_sim(cfg: CoverageConfig, eye: eyemod.EyeParams, centre_b: np.ndarray) -> dict:
    """Step 5: the indicators of eqs. (12)-(15) at the untilted best location (Table III)."""
    from vitreo.envs.retinal_reach import RetinalReachTUMEnv
    from vitreo.policies.tum_expert import TUMReachExpert

    pts = _retina_grid(eye, cfg.sim_spacing_deg, cfg.sim_max_polar_deg)
    vis_eye = eyemod.is_visible(eye, pts)
    tro = eye.trocar_positions()[0]
    nrm = pts / np.linalg.norm(pts, axis=-1, keepdims=True)
    th, ph = eyemod.retina_angles(pts)
    out = {"points": int(len(pts)), "visible_points": int(vis_eye.sum()), "microscope": cfg.microscope,
           "rotations": {}}
    total = len(cfg.sim_rot_z_deg) * len(pts)
    bar = tqdm(total=total, desc="coverage model vs sim", unit="ep", disable=not cfg.progress)
    episodes = 0
    for rz in cfg.sim_rot_z_deg:
        r_w = kin.eye_rotation_world(math.radians(rz), 0.0)
        vis_by = {"fixed": eyemod.visible_under_microscope(eye, pts, r_w), "eye": vis_eye}
        vis = vis_by[cfg.microscope]
        m_r = reachable(centre_b[None, :], eye_to_base(0.0, rz, 0.0), pts, tro)[0]
        e_r = np.zeros(len(pts), dtype=bool)
        # the home axis aims at the visible model-reachable point whose IK is most central in the travel
        r_eb = eye_to_base(0.0, rz, 0.0)
        cand = np.flatnonzero(m_r & vis) if (m_r & vis).any() else np.flatnonzero(m_r)
        if cand.size:
            qc = kin.rcm_inverse_kinematics((centre_b + r_eb @ tro)[None, :], centre_b + pts[cand] @ r_eb.T)
            j = int(np.argmin(np.max(np.abs(qc[:, :4]), axis=1)))
            aim = int(cand[j])
            # start depth: 6 mm, or deeper where the axial actuator cannot retract the tip that far
            # (q1..q4 do not change along the axis; q5 changes one for one with the depth)
            chord = float(np.linalg.norm(centre_b + r_eb @ pts[aim] - (centre_b + r_eb @ tro)))
            depth = max(START_DEPTH_M, chord - (qc[j, 4] + kin.TRAVEL_M - 1e-3))
            env = RetinalReachTUMEnv(tilt_deg=0.0, eye_rotation_deg=(rz, 0.0), eye_center_base_m=tuple(centre_b),
                                     home_target_angles=(float(th[aim]), float(ph[aim])), home_depth_m=depth,
                                     randomize_start=False, max_episode_steps=SIM_MAX_STEPS)
            expert = TUMReachExpert(env)
            for i, p in enumerate(pts):
                obs, _ = env.reset(seed=cfg.seed + i, options={"target": p.tolist()})
                expert.reset(cfg.seed + i)
                while True:
                    obs, _, term, trunc, info = env.step(expert.act(obs))
                    if term or trunc:
                        break
                e_r[i] = bool(info["is_success"])
                episodes += 1
                bar.update(1)
            env.close()
        else:
            bar.update(len(pts))
        readings = {}
        for mode, v in vis_by.items():
            # areas on the sphere (equal weights: the grid is equal-area) and projected onto the plane
            # normal to the line of sight (weights |n . z|: the paper's "projected onto a plane")
            view = (nrm @ r_w.T)[:, 2] if mode == "fixed" else nrm[:, 2]
            for area, w in (("sphere", np.ones(len(pts))), ("plane", np.abs(view))):
                readings[f"{mode}_{area}"] = _indicators(m_r, e_r, v, w)
        row = dict(readings[f"{cfg.microscope}_sphere"])
        row.update(model_reachable=int(m_r.sum()), sim_reached=int(e_r.sum()), simulated=bool(cand.size),
                   readings=readings, _sets=(pts, vis, m_r, e_r))
        out["rotations"][f"{rz:g}"] = row
    bar.close()
    keys = ("o_r", "o_rv", "v_M", "v_E")
    rows = list(out["rotations"].values())
    out["avg"] = {k: float(np.nanmean([r[k] for r in rows])) for k in keys}
    out["avg_readings"] = {name: {k: float(np.nanmean([r["readings"][name][k] for r in rows])) for k in keys}
                           for name in rows[0]["readings"]} if rows else {}
    out["episodes"] = episodes
    return out


def _indicators(m_r, e_r, vis, w) -> dict:
    """Eqs. (12)-(15) with the areas as sums of the grid points' weights ``w``."""
    def area(mask):
        return float(w[mask].sum())
    m_rv, e_rv = m_r & vis, e_r & vis
    union, union_v, v = area(m_r | e_r), area(m_rv | e_rv), area(vis)
    nan = float("nan")
    return {"o_r": area(m_r & e_r) / union if union else nan,
            "o_rv": area(m_rv & e_rv) / union_v if union_v else nan,
            "v_M": area(m_rv) / v if v else nan, "v_E": area(e_rv) / v if v else nan}


# --- outputs ---------------------------------------------------------------------------------------


def _fmt(x, d=3):
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{d}f}"


def render_markdown(res: dict) -> str:
    cols = res["search"]["columns"]
    names = list(cols)
    head = "| | " + " | ".join("ref" if n == "ref" else f"{n}°" for n in names) + " |"
    sep = "|---|" + "---|" * len(names)
    lines = ["# Coverage analysis: TUM micromanipulator (Nasseri et al., sections IV-VI)", "",
             f"{res['search']['n_candidates']} candidate eye locations (actuators in {res['config']['step_mm']:g} mm "
             f"steps), {res['search']['n_visible_points']} visible retinal points, "
             f"{len(res['search']['rotations_deg'])} eye rotations (z, y) = "
             f"{', '.join(f'({z:g}, {y:g})' for z, y in res['search']['rotations_deg'])}°. "
             f"Coverage = visible-and-reachable share of the visible retina under the RCM constraint; "
             f"performance = its mean over the eye rotations. Geometry inferred (see vitreo/robots/tum/kinematics.py).", "",
             "## Table I — best location of the eye centre in each tilt configuration (base frame, mm)", "",
             head, sep]
    for i, ax in enumerate("xyz"):
        lines.append(f"| {ax} | " + " | ".join(_fmt(cols[n]["location_mm"][i], 2) for n in names) + " |")
    lines.append("| performance | " + " | ".join(_fmt(cols[n]["performance"]) for n in names) + " |")
    lines += ["", f"## Table II — performance in the neighbourhood (sphere of Ø "
              f"{2 * res['config']['neighbourhood_radius_mm']:g} mm around the best location)", "", head, sep]
    for k, label in (("mean", "Mean"), ("deviation", "Deviation"), ("max", "Max"), ("min", "Min"), ("n", "candidates")):
        lines.append(f"| {label} | " + " | ".join(
            str(cols[n]["neighbourhood"][k]) if k == "n" else _fmt(cols[n]["neighbourhood"][k]) for n in names) + " |")
    s_ = res["search"]
    other = s_["other_reading"]["microscope"]
    label = {"fixed": "fixed microscope (the eye turns under it)", "eye": "microscope turning with the eye"}
    lines += ["", f"Reading: **{label[s_['microscope']]}** (`--microscope {s_['microscope']}`). Search: exhaustive, "
              f"every one of the {s_['n_candidates']} candidates scored under every eye rotation; among exact "
              "ties of the mean the largest worst-rotation coverage wins, then the first in grid order.", "",
              "## Both readings of the microscope, side by side", "",
              "Each reading's own best location per tilt, its performance and its neighbourhood; the reference "
              "location's figures are the `ref` column of each.", "",
              "| | reading | " + " | ".join("ref" if n == "ref" else f"{n}°" for n in names) + " |",
              "|---|---|" + "---|" * len(names)]
    for mode in (s_["microscope"], other):
        def col_of(n, mode=mode):
            if n == "ref" or mode == s_["microscope"]:
                c = cols[n]
                return c["location_mm"], c["readings"][mode]["performance"], c["readings"][mode]["neighbourhood"]
            b = s_["other_reading"]["best"][n]
            return b["location_mm"], b["performance"], b["neighbourhood"]
        vals = [col_of(n) for n in names]
        lines.append(f"| best location [mm] | {mode} | " + " | ".join(
            "(" + ", ".join(f"{x:.1f}" for x in v[0]) + ")" for v in vals) + " |")
        lines.append(f"| performance | {mode} | " + " | ".join(_fmt(v[1]) for v in vals) + " |")
        for k in ("mean", "deviation", "max", "min"):
            lines.append(f"| neighbourhood {k} | {mode} | " + " | ".join(_fmt(v[2][k]) for v in vals) + " |")
    lines.append(f"| default's best, read with `{other}` | {other} | " + " | ".join(
        _fmt(cols[n]["readings"][other]["performance"]) for n in names) + " |")
    lines += ["", "## The location search: exhaustive vs the former top-k prefilter", "",
              "| tilt | candidates at the unrotated filter's max | former pick (top "
              f"{TOP_K_OLD} of the filter) [mm] | its performance | exhaustive best [mm] | performance | "
              "tied at best | neighbourhood max |", "|---|---|---|---|---|---|---|---|"]
    for n in names:
        if n == "ref":
            continue
        c = cols[n]
        o = c["old_top_k_search"]
        lines.append(f"| {n}° | {c['filter_all']['candidates_at_max']} | "
                     f"({', '.join(f'{x:.1f}' for x in o['location_mm'])}) | {_fmt(o['performance'])} | "
                     f"({', '.join(f'{x:.1f}' for x in c['location_mm'])}) | {_fmt(c['performance'])} | "
                     f"{c['candidates_tied_at_best']} | {_fmt(c['neighbourhood']['max'])} |")
    lines += ["", "The neighbourhood's maximum can no longer exceed the reported best: every candidate was "
              "scored.", ""]
    lines += _variants_md(res)
    lines += ["", "## Coverage of the best location per eye rotation", "",
              "| rotation (z, y) | " + " | ".join("ref" if n == "ref" else f"{n}°" for n in names) + " |", sep]
    for j, (z, y) in enumerate(res["search"]["rotations_deg"]):
        lines.append(f"| ({z:g}, {y:g})° | " + " | ".join(_fmt(cols[n]["per_rotation"][j]) for n in names) + " |")
    sf = res["sphere_fit"]
    lines += ["", "## Automatic RCM location (sphere from four registered markers, axis intersection)", "",
              "| marker noise σ [mm] | trials | RCM error median [mm] | mean | p95 | max | centre error mean [mm] "
              "| misses | rejected |", "|---|---|---|---|---|---|---|---|---|"]
    for r in sf["rows"]:
        lines.append(f"| {r['noise_mm']:g} | {r['trials']} | {_fmt(r['rcm_error_mm_median'])} | "
                     f"{_fmt(r['rcm_error_mm_mean'])} | "
                     f"{_fmt(r['rcm_error_mm_p95'])} | {_fmt(r['rcm_error_mm_max'])} | "
                     f"{_fmt(r['centre_error_mm_mean'])} | {r['misses']} | {r['rejected']} |")
    lines += ["", f"misses: the axis missed the fitted sphere or the markers gave no sphere; rejected: a fitted "
              f"radius more than {SPHERE_RADIUS_TOLERANCE_MM:g} mm from the eye's (the registration would be "
              "repeated)."]
    ms = res.get("model_vs_sim")
    if ms:
        rz = list(ms["rotations"])
        lines += ["", f"## Table III — model vs simulation at the best untilted location "
                  f"({ms['episodes']} episodes of the extended-Jacobian expert, {ms['points']} retinal points "
                  f"per rotation)", "", "| | " + " | ".join(f"{z}°" for z in rz) + " | avg. |", "|---|" + "---|" * (len(rz) + 1)]
        for k in ("o_r", "o_rv", "v_M", "v_E"):
            lines.append(f"| {k} | " + " | ".join(_fmt(ms["rotations"][z][k]) for z in rz) + f" | {_fmt(ms['avg'][k])} |")
        lines.append("| model reachable / reached in sim | " + " | ".join(
            f"{ms['rotations'][z]['model_reachable']} / {ms['rotations'][z]['sim_reached']}" for z in rz) + " | |")
        lines += ["", "The same runs read four ways (microscope reading x areas on the sphere / projected onto the "
                  "plane normal to the line of sight, as the paper's \"projected onto a plane\"), averages over the "
                  "rotations:", "", "| reading | o_r | o_rv | v_M | v_E |", "|---|---|---|---|---|"]
        for name, a in ms.get("avg_readings", {}).items():
            lines.append(f"| {name.replace('_', ', ')} | " + " | ".join(_fmt(a[k]) for k in ("o_r", "o_rv", "v_M", "v_E")) + " |")
        skipped = [z for z in rz if not ms["rotations"][z]["simulated"]]
        lines += ["", f"The table above: the `{ms.get('microscope', 'fixed')}` reading, areas counted on an "
                  "equal-area retinal grid on the sphere; the average skips n/a entries."]
        if skipped:
            lines.append(f"Not simulated (the model reaches no grid point, so no start pose exists; E is empty): "
                         f"{', '.join(z + '°' for z in skipped)}.")
    lines += _against_paper(res)
    lines += ["", f"Runtime: {res['runtime_s']['total']:.1f} s (search {res['runtime_s']['search']:.1f} s, "
              f"simulation {res['runtime_s']['sim']:.1f} s)."]
    return "\n".join(lines) + "\n"


def _variants_md(res: dict) -> list[str]:
    v = res["search"].get("variants_tilt0") or {}
    if not v:
        return []
    lines = ["## Unstated choices and how much each moves the result (tilt 0, each varied alone)", "",
             "| variant | best location [mm] | its value | value at the default's best | best moved by [mm] | tied |",
             "|---|---|---|---|---|---|"]
    for name, r in v.items():
        lines.append(f"| {name} | ({', '.join(f'{x:.1f}' for x in r['location_mm'])}) | {_fmt(r['value'])} | "
                     f"{_fmt(r['value_at_default_best'])} | {r['moved_mm']:.1f} | {r['tied']} |")
    lines += ["", "Values are each variant's own measure (min / median over the rotations, a weighted share, an "
              "intersection over union), so compare a row's two values with each other, and the rows by how far "
              "the best location moves."]
    return lines


def _against_paper(res: dict) -> list[str]:
    s_ = res["search"]
    cols = s_["columns"]
    ms = res.get("model_vs_sim")
    lines = ["", "## Against the paper", "",
             "**What the paper states.** The actuators sampled in 3 mm steps over ±15 mm (11^5 = 161051 "
             "candidates); a filter without eye rotation at tilts 0-30° in 10° steps that drops candidates "
             "\"much worse than our reference\"; the rest scored over eye rotations of -10..30° about z and "
             "-10..10° about y; coverage = \"overlap of visible and reachable points\"; a Ø 10 mm "
             "neighbourhood around each tilt's best (Tables I-II); the line of sight \"transforms accordingly\" "
             "when the eye is tilted (section II-B); Table III's areas \"projected onto a plane\". Its robot "
             "geometry and its table values are not in our copy (held out), so no number here is compared "
             "with a printed one.", "",
             "**What we computed with its method as literally as the text allows.** Every candidate scored "
             "(the paper's filter only drops much worse candidates, so an exhaustive search is its limit); "
             "the fixed microscope (section II-B); coverage = visible-and-reachable / visible; performance = "
             "mean over the rotations. Results, fixed microscope: " + ", ".join(
                 f"{'ref' if n == 'ref' else n + '°'} {cols[n]['readings']['fixed']['performance']:.3f}"
                 for n in cols) + "; microscope turning with the eye: " + ", ".join(
                 f"{'ref' if n == 'ref' else n + '°'} {cols[n]['readings']['eye']['performance']:.3f}"
                 for n in cols) + " (at the default reading's locations).", "",
             "**Choices the text leaves open (see the variants table).** (1) how the rotations are aggregated "
             "into one performance (mean taken; min and median shown); (2) the denominator of \"overlap\" "
             "(the visible set taken, as in v_M, eq. 14; intersection over union, as in eqs. 12-13, shown); "
             "(3) the rotations' signs (the paper gives none; ours in `eye_rotation_world`, reversed shown); "
             "(4) areas on the sphere or projected onto a plane (sphere for the search, where the paper "
             "counts points; both for Table III, where it projects); (5) the microscope's reading (fixed "
             "taken, from section II-B; turning with the eye shown)."]
    if ms:
        a = ms.get("avg_readings", {})
        if a:
            lines += ["", "Table III with the paper's projected areas and the fixed microscope: " + ", ".join(
                f"{k} {a['fixed_plane'][k]:.3f}" for k in ("o_r", "o_rv", "v_M", "v_E")) + " (averages over the "
                "rotations); on the sphere: " + ", ".join(f"{k} {a['fixed_sphere'][k]:.3f}"
                                                         for k in ("o_r", "o_rv", "v_M", "v_E")) + "."]
    lines += ["", "**What stays unknowable.** The robot's link lengths (our geometry is inferred, "
              "vitreo/robots/tum/kinematics.py), hence every absolute location and coverage; the paper's "
              "retinal sampling density and its visible-point set; how its manual RCM placement in the "
              "simulation (Table III) differed from the model's best; its tie-breaking among equally good "
              "candidates."]
    return lines


def _figures(res: dict, eye: eyemod.EyeParams, sim_sets) -> dict[str, bytes]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = res["search"]["columns"]
    names = list(cols)
    figs = {}
    # Fig. 6: visible / reachable / visible-reachable areas (top view, eye frame) for each column
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.4))
    for ax, n in zip(np.atleast_1d(axes), names):
        c = np.array(cols[n]["location_mm"]) * 1e-3
        pts, vis, reach = area_sets(eye, c, cols[n]["tilt_deg"])
        p = pts * 1e3
        for mask, col, lab in ((vis & ~reach, "tab:blue", "visible"), (reach & ~vis, "tab:red", "reachable"),
                               (vis & reach, "tab:green", "visible & reachable")):
            ax.scatter(p[mask, 0], p[mask, 1], s=6, c=col, label=lab)
        t = eye.trocar_positions()[0] * 1e3
        ax.plot(t[0], t[1], "ks", ms=5)
        label = "ref" if n == "ref" else f"tilt {n}°"
        ax.set_title(f"{label}: coverage {(vis & reach).sum() / max(int(vis.sum()), 1):.2f}", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlim(-12.5, 12.5)
        ax.set_ylim(-12.5, 12.5)
        ax.set_xlabel("x_eye [mm]")
    np.atleast_1d(axes)[0].set_ylabel("y_eye [mm]")
    np.atleast_1d(axes)[0].legend(fontsize=6, loc="lower left")
    fig.suptitle("Retina seen from the microscope, eye unrotated (blue visible, red reachable, green both)")
    figs["coverage_fig6_areas.png"] = figure_png(fig)
    # Fig. 7: candidate locations in the base frame and the best per tilt
    centres = res["search"]["_centres"] * 1e3
    rng = np.random.default_rng(0)
    sub = centres[rng.choice(len(centres), min(4000, len(centres)), replace=False)]
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.scatter(sub[:, 0], sub[:, 1], sub[:, 2], s=1, c="0.7", alpha=0.4)
    for n in names:
        x, y, z = cols[n]["location_mm"]
        ax.scatter([x], [y], [z], s=40, c="tab:orange" if n == "ref" else "tab:red")
        ax.text(x, y, z, " ref" if n == "ref" else f" {n}°", fontsize=8)
    ax.set_xlabel("x_B [mm]")
    ax.set_ylabel("y_B [mm]")
    ax.set_zlabel("z_B [mm]")
    ax.set_title("Candidate eye centres (workspace sample) and the best per tilt")
    figs["coverage_fig7_locations.png"] = figure_png(fig)
    # Fig. 8: mean and deviation of the neighbourhood's performance
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    x = np.arange(len(names))
    nb = [cols[n]["neighbourhood"] for n in names]
    ax.bar(x, [s["mean"] for s in nb], yerr=[s["deviation"] for s in nb], capsize=4, color="tab:green", alpha=0.8)
    ax.plot(x, [s["max"] for s in nb], "k^", label="max")
    ax.plot(x, [s["min"] for s in nb], "kv", label="min")
    ax.set_xticks(x, ["ref" if n == "ref" else f"{n}°" for n in names])
    ax.set_ylabel("coverage (mean over eye rotations)")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    ax.set_title("Neighbourhood performance: mean ± deviation")
    figs["coverage_fig8_performance.png"] = figure_png(fig)
    # Fig. 10: model vs simulation
    if sim_sets:
        fig, axes = plt.subplots(1, len(sim_sets), figsize=(3.4 * len(sim_sets), 3.6))
        for ax, (rz, (pts, vis, m_r, e_r)) in zip(np.atleast_1d(axes), sim_sets.items()):
            p = pts * 1e3
            ax.scatter(p[vis, 0], p[vis, 1], s=60, facecolors="none", edgecolors="tab:green", label="visible")
            ax.scatter(p[m_r, 0], p[m_r, 1], s=22, c="tab:blue", label="model reachable")
            ax.scatter(p[e_r, 0], p[e_r, 1], s=6, c="tab:red", label="reached in simulation")
            ax.set_aspect("equal")
            ax.set_xlim(-12.5, 12.5)
            ax.set_ylim(-12.5, 12.5)
            ax.set_title(f"eye rotated {rz}° about z", fontsize=9)
        np.atleast_1d(axes)[0].legend(fontsize=6, loc="lower left")
        figs["coverage_fig10_model_vs_sim.png"] = figure_png(fig)
    return figs


def run(cfg: CoverageConfig) -> dict:
    """Run the analysis and write ``coverage.json``, ``coverage.md`` and the PNGs into ``cfg.out``."""
    _validate(cfg)
    eye = eyemod.EyeParams()  # the TUM eye: Ø 24.2 mm, trocar 3.5 mm behind the limbus, pupil = cornea
    t0 = time.perf_counter()
    srch = search(cfg, eye)
    t1 = time.perf_counter()
    best0 = srch["columns"].get("0")
    anchor = best0 or srch["columns"]["ref"]
    centre0 = np.array(anchor["location_mm"]) * 1e-3
    sphere = sphere_fit_study(cfg, eye, centre0, anchor["tilt_deg"])
    sim, sim_sets = None, {}
    t2 = time.perf_counter()
    if cfg.sim:
        sim = model_vs_sim(cfg, eye, centre0)
        sim_sets = {k: v.pop("_sets") for k, v in sim["rotations"].items()}
        sim["location_mm"] = anchor["location_mm"]
    t3 = time.perf_counter()
    res = {"robot": cfg.robot, "config": {"step_mm": cfg.step_mm, "tilts_deg": list(cfg.tilts_deg),
                                          "neighbourhood_radius_mm": cfg.neighbourhood_radius_mm,
                                          "quick": cfg.quick, "microscope": cfg.microscope},
           "eye": {"radius_mm": eye.radius_m * 1e3, "cornea_radius_mm": eye.cornea_radius_m * 1e3,
                   "trocar_behind_limbus_mm": eye.trocar_behind_limbus_m * 1e3},
           "geometry_m": {k: getattr(kin.GEOM, k) for k in ("b_a", "b_b", "l_ab", "l_b5", "l_tool")},
           "search": srch, "sphere_fit": sphere, "model_vs_sim": sim}
    res["runtime_s"] = {"search": t1 - t0, "sphere_fit": t2 - t1, "sim": t3 - t2, "total": t3 - t0}
    figs = _figures(res, eye, sim_sets)
    srch.pop("_centres")
    md = render_markdown(res)
    write_outputs(cfg.out, NAME, cfg, res, md, figs)
    return res
