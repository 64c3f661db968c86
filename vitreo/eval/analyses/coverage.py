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
   (``rcm_inverse_kinematics``), evaluated vectorized for every candidate and point. *Visible*: seen
   through the pupil, a hole of the cornea's radius, without refraction (section II-B); *coverage* =
   visible-and-reachable / visible, on a fixed equal-area grid of visible retinal points.
3. *Search.* For each base tilt (0-30° in 10° steps about the paper's z) every candidate is scored with
   the eye unrotated (the paper's filter); the best ``top_k`` are scored over the eye rotations of
   section IV (-10..30° about z, -10..10° about y; performance = mean coverage over them); the best is
   the location of Table I, and the candidates within a sphere of Ø 10 mm around it are its
   neighbourhood, whose performance mean / deviation / max / min form Table II. ``ref`` is the paper's
   reference: the eye centre at the zero configuration's tip, base untilted.
4. *Automatic RCM location* (section VI-1): four registered marker points on the sclera (the trocar
   under four eye rotations, with Gaussian noise) -> sphere fit (the quadric ``x^T Q' x = 0``, linear in
   its unknowns) -> intersection of the tool axis ``p5 + lambda u`` with it, the smaller ``lambda``;
   its error against the true incision point over noisy trials.
5. *Model vs simulation* (section VI, eqs. 12-15): at the best location without tilt and eye rotations
   of -10, 0 and 30° about z, the analytic expert (``vitreo/RetinalReach-TUM-v0``, extended-Jacobian)
   is run once per point of a coarse retinal grid; ``E_r`` = points it reaches, ``M_r`` = points the
   model predicts; ``o_r``, ``o_rv`` (intersection over union), ``v_M``, ``v_E`` (share of the visible
   grid). Areas are counted on equal-area grids on the sphere rather than projected on a plane.

Outputs: ``DIR/coverage.json`` (every number of the tables), ``coverage.md``, ``coverage_fig6_areas.png``,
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
TOP_K = 128  # filtered candidates analysed over all eye rotations (chosen)
MAX_NEIGHBOURS = 600  # neighbourhood members scored (a deterministic subsample beyond this; chosen)
SIM_SPACING_DEG = 12.0  # retinal grid of the simulated evaluation runs (chosen: 61 points per rotation)
SIM_MAX_POLAR_DEG = 50.0  # ... up to 50° from the posterior pole (chosen: the visible cap is ~30°)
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
    top_k: int = TOP_K
    max_neighbours: int = MAX_NEIGHBOURS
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
    of the section's four, 2 simulated rotations on a 20° grid up to 40° from the pole."""
    base = dict(out=out, quick=True, step_mm=6.0, tilts_deg=(0.0, 20.0), eye_rot_z_deg=(-10.0, 0.0, 30.0),
                eye_rot_y_deg=(0.0,), visible_spacing_deg=8.0, top_k=32, max_neighbours=150,
                sim_rot_z_deg=(0.0, 30.0), sim_spacing_deg=20.0, sim_max_polar_deg=40.0, sphere_trials=50)
    base.update(kw)
    return CoverageConfig(**base)


def add_arguments(parser) -> None:
    parser.add_argument("--robot", choices=["tum"], default="tum", help="the robot (the TUM micromanipulator)")
    parser.add_argument("--quick", action="store_true", help="coarser search (6 mm steps, fewer rotations/points)")
    parser.add_argument("--step-mm", type=float, default=None, help="actuator sampling step (default 3 mm)")
    parser.add_argument("--no-sim", action="store_true", help="skip the simulated evaluation runs (Table III)")
    add_options(parser, CoverageConfig, ["seed"])


def config_from_args(args) -> CoverageConfig:
    kw = {"robot": args.robot, "sim": not args.no_sim, "seed": args.seed}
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
    if cfg.top_k < 1 or cfg.max_neighbours < 1 or cfg.neighbourhood_radius_mm <= 0:
        raise ValueError("top_k, max_neighbours and neighbourhood_radius_mm must be positive")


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


def _performance(centres: np.ndarray, tilt: float, cfg: CoverageConfig, vis: np.ndarray, tro: np.ndarray):
    """Coverage of each centre under every eye rotation, shape (n, n_rotations)."""
    rots = _rotations(cfg)
    return np.stack([coverage_of(centres, eye_to_base(tilt, z, y), vis, tro) for z, y in rots], axis=1)


def _neighbourhood(centres: np.ndarray, best: np.ndarray, cfg: CoverageConfig, rng) -> np.ndarray:
    d = np.linalg.norm(centres - best, axis=1)
    idx = np.flatnonzero(d <= cfg.neighbourhood_radius_mm * 1e-3)
    if len(idx) > cfg.max_neighbours:
        idx = np.sort(rng.choice(idx, cfg.max_neighbours, replace=False))
    return idx


def search(cfg: CoverageConfig, eye: eyemod.EyeParams) -> dict:
    """Steps 1-3: candidates, filter, full-rotation analysis, neighbourhoods (ref and every tilt)."""
    rng = np.random.default_rng(cfg.seed)
    q = actuator_grid(cfg.step_mm)
    centres = kin.tip(q)
    vis = eyemod.visible_target_grid(eye, cfg.visible_spacing_deg)
    tro = eye.trocar_positions()[0]
    rots = _rotations(cfg)
    cols: dict[str, dict] = {}
    bar = tqdm(total=len(cfg.tilts_deg) + 1, desc="coverage search (tilts)", unit="tilt", disable=not cfg.progress)
    # the paper's reference: eye centre at the zero configuration's tip, base untilted
    ref_c = kin.tip(np.zeros(5))[None, :]
    perf = _performance(ref_c, 0.0, cfg, vis, tro)[0]
    nb = _neighbourhood(centres, ref_c[0], cfg, rng)
    nb_perf = _performance(centres[nb], 0.0, cfg, vis, tro).mean(axis=1)
    cols["ref"] = {"tilt_deg": 0.0, "location_mm": (ref_c[0] * 1e3).tolist(), "q_mm": [0.0] * 5,
                   "performance": float(perf.mean()), "per_rotation": perf.tolist(),
                   "filter_coverage": float(coverage_of(ref_c, eye_to_base(0.0), vis, tro)[0]),
                   "neighbourhood": _stats(nb_perf)}
    bar.update(1)
    for tilt in cfg.tilts_deg:
        filt = coverage_of(centres, eye_to_base(tilt), vis, tro)  # the paper's filter: eye not rotated
        top = np.argsort(-filt, kind="stable")[:cfg.top_k]
        p_top = _performance(centres[top], tilt, cfg, vis, tro)
        k = int(np.argmax(p_top.mean(axis=1)))
        best_i = int(top[k])
        nb = _neighbourhood(centres, centres[best_i], cfg, rng)
        nb_perf = _performance(centres[nb], tilt, cfg, vis, tro).mean(axis=1)
        cols[f"{tilt:g}"] = {
            "tilt_deg": float(tilt), "location_mm": (centres[best_i] * 1e3).tolist(),
            "q_mm": (q[best_i] * 1e3).tolist(), "performance": float(p_top[k].mean()),
            "per_rotation": p_top[k].tolist(), "filter_coverage": float(filt[best_i]),
            "filter_all": {"mean": float(filt.mean()), "max": float(filt.max()),
                           "share_nonzero": float((filt > 0).mean())},
            "neighbourhood": _stats(nb_perf)}
        bar.update(1)
    bar.close()
    return {"columns": cols, "rotations_deg": [list(r) for r in rots], "n_candidates": int(len(q)),
            "n_visible_points": int(len(vis)), "_centres": centres}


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
    vis = eyemod.is_visible(eye, pts)
    tro = eye.trocar_positions()[0]
    th, ph = eyemod.retina_angles(pts)
    out = {"points": int(len(pts)), "visible_points": int(vis.sum()), "rotations": {}}
    total = len(cfg.sim_rot_z_deg) * len(pts)
    bar = tqdm(total=total, desc="coverage model vs sim", unit="ep", disable=not cfg.progress)
    episodes = 0
    for rz in cfg.sim_rot_z_deg:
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
        m_rv, e_rv = m_r & vis, e_r & vis
        union = (m_r | e_r).sum()
        union_v = (m_rv | e_rv).sum()
        out["rotations"][f"{rz:g}"] = {
            "o_r": float((m_r & e_r).sum() / union) if union else float("nan"),
            "o_rv": float((m_rv & e_rv).sum() / union_v) if union_v else float("nan"),
            "v_M": float(m_rv.sum() / vis.sum()), "v_E": float(e_rv.sum() / vis.sum()),
            "model_reachable": int(m_r.sum()), "sim_reached": int(e_r.sum()), "simulated": bool(cand.size),
            "_sets": (pts, vis, m_r, e_r)}
    bar.close()
    keys = ("o_r", "o_rv", "v_M", "v_E")
    rows = list(out["rotations"].values())
    out["avg"] = {k: float(np.nanmean([r[k] for r in rows])) for k in keys}
    out["episodes"] = episodes
    return out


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
        skipped = [z for z in rz if not ms["rotations"][z]["simulated"]]
        lines += ["", "Areas are counted on an equal-area retinal grid (not projected on a plane); the average "
                  "skips n/a entries."]
        if skipped:
            lines.append(f"Not simulated (the model reaches no grid point, so no start pose exists; E is empty): "
                         f"{', '.join(z + '°' for z in skipped)}.")
    lines += ["", f"Runtime: {res['runtime_s']['total']:.1f} s (search {res['runtime_s']['search']:.1f} s, "
              f"simulation {res['runtime_s']['sim']:.1f} s)."]
    return "\n".join(lines) + "\n"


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
                                          "quick": cfg.quick, "top_k": cfg.top_k,
                                          "max_neighbours": cfg.max_neighbours},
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
