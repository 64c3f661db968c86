"""``vitreo analyze assembly-errors``: estimate the iORBIS assembly errors from contour distortion.

Chen et al. 2021 (``../shared/seeds/chen2021_iorbis_parallelogram_rcm_tool_change.txt``), section 2.4,
Figs. 5-6, Table 2. The manipulator is commanded (with the nominal inverse kinematics, eqs. 5-7) to
follow a circle parallel to the ``X_oY_o`` plane, centre ``(0, 0, 15)`` mm, radius 5 mm. Assembly errors
distort the tool-tip contour (eqs. 2-4), which a motion-capture system records with ±0.1 mm uniform
noise. The shape of the contour, projected on the three coordinate planes, gives the errors:

- **phi** from the XY projection: its aspect ratio ``r_XY`` (long over short principal axis) grows with
  ``|phi|`` (``l_x s1 s_phi`` in eq. 3 scales the contour along ``Y_o``); the long-axis angle ``theta_XY``
  gives the sign (> 45°: ``phi < 0``). Estimating function: one cubic per sign (``poly3``).
- **epsilon** from the YZ projection: the ``-s1 epsilon`` term of eq. (4) tilts it; ``phi`` changes its
  length along ``Y_o``, so ``phi_hat`` is an argument (``poly55``: degree ≤ 5 in two variables, one per
  sign; ``theta_YZ > 90°``: ``epsilon < 0``).
- **delta** from the XZ projection: the ``-c1 s2 delta`` term of eq. (4) tilts it (one cubic per sign;
  ``theta_XZ < 90°``: ``delta < 0``).

Translations of the contour (from ``delta``, ``epsilon``, ``l_x (c_phi - 1)`` — and the unknown origin of
the motion-capture frame) do not change these shape features: every contour is centred first.

**Features, and where this implementation had to choose.** The paper names the features (aspect ratio and
long-axis angle of each projected contour) but not how they are computed. We use the contour's second
moments (principal axes of its 2x2 covariance): the aspect ratio is ``sqrt(lambda_max / lambda_min)`` and
the long-axis angle the direction of the major axis in [0°, 180°) from the plane's first axis. With them
the paper's sign rules hold exactly (checked on the fitting data, reported as
``sign_rules_agree_with_paper``). The YZ and XZ projections of the circle are thin: their width comes
from the *other* radial error (the YZ projection is thickened by ``delta``, the XZ one by ``epsilon``),
their tilt from the error sought. Two variants of the magnitude feature are therefore fitted and tested:

- ``"tilt"`` (used for the correction): the slope of the long axis, ``|tan theta|`` — the long-axis
  angle carries the magnitude as well as the sign, and it is blind to the other error;
- ``"aspect"``: the projection's height over width ``sqrt(var_2 / var_1)`` along the plane's axes — the
  literal "aspect ratio of the projected contour"; it mixes in the thickness set by the other error.

Both are reported; the paper's features (``"aspect"``) give the primary result, ours (``"tilt"``, chosen
before looking at test errors, for the reason above) is reported beside it and drives the correction. A
step-by-step study (``paper_method_study``: contour sampling, noise, a constant term, clipping, the
aspect ratio's definition, what the functions are fitted on, isolated errors) finds where the paper's
features lose: with all three errors random the height of the YZ projection is set by epsilon and delta
alike, which a function of ``(phi_hat, r_YZ)`` cannot separate; with the other error at zero they work.
Even the tilt is not entirely blind: for large positive ``phi`` the YZ contour shortens (to a third of its
length at 3°) and the thickness ``delta`` gives it starts to bias its slope — the epsilon error grows in
that corner of the range (``test_rms_by_phi``), as the paper's ``epsilon_hat(phi_hat, r_YZ)`` has no
``delta`` argument either.

**Test** (section 2.4): ``N`` = 20,000 random error sets, uniform in Table 2's ranges (|phi| ≤ 3°,
|delta|, |epsilon| ≤ 3 mm), contours from the forward kinematics plus uniform ±0.1 mm noise on every
coordinate; RMS estimation errors. Then the correction: the residual errors ``true - estimate`` after
the paper's corrections (section 3.1: a microstage shifts the tool by ``-epsilon_hat`` along ``Y_t``, the
holder by ``-delta_hat`` along ``X_t``; re-aligning the double-prismatic joint removes ``phi_hat``) give
the RCM precision/accuracy of eq. (11) before and after, for every test set.

**In MuJoCo.** For ``env_error_sets`` error sets drawn from the same distribution the contours are also
*measured on the simulated robot*: the compiled iORBIS model with those errors (eqs. 2-4 as body offsets,
``vitreo.robots.iorbis.model``), tool out of the eye, its servos commanded along the circle's joint trajectory, the tip
site recorded relative to the RCM frame plus the ±0.1 mm noise (:func:`measure_contour_mujoco`). These
estimates drive the correction in the environment (``vitreo/RetinalReach-iORBIS-v0``), ``env_seeds``
episodes per error set, run with the analytic expert (a) on the robot
with its true errors and the nominal model, (b) on the robot corrected with the estimates, and, when the
environment offers the stage to the controller (``action_mode="joint_stage"``), (c) on the uncorrected
robot with the expert using the *estimated* model (``IORBISReachExpert(model_errors=...)``), and (d) the
true model. The RCM error, scleral force and faults are the environment's own ``info``.

Outputs: ``assembly-errors.json`` (every number), ``assembly-errors.md``, ``contours.png`` (Fig. 5),
``estimating_functions.png`` (Fig. 6), ``test_errors.png``, ``rcm_before_after.png``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from vitreo.eval.analyses import figure_png, write_outputs
from vitreo.robots.iorbis import model as im
from vitreo.robots.iorbis import kinematics as kin
from vitreo.eval.analyses import rcm_sensitivity as rs
from vitreo.options import add_options, from_args, option
from vitreo.robots.iorbis.calibration import (  # the method; this module tests and reports it
    CIRCLE_CENTER_M, CIRCLE_RADIUS_M, FEATURE_VARIANTS, NOISE_MM, N_CONTOUR_POINTS, OFFSET_MAX_MM, PHI_MAX_DEG,
    PLANES, PRIMARY_VARIANT, contour_features, contours, estimate, estimate_errors, fit_estimators,
    fitting_data, magnitude_feature, random_errors, reference_joints, sign_from_angle, to_si)

NAME = "assembly-errors"

N_TEST = 20_000  # section 2.4
# One lap of the reference circle in MuJoCo takes 8 s (chosen: a tip speed of 3.9 mm/s, well inside Table 4's
# joint speeds; the servos' tracking lag of 2/omega * v = 0.08 mm is along the contour, which keeps its shape).
CIRCLE_PERIOD_S = 8.0
# Environment part (chosen: modest, a few seconds of MuJoCo): 10 error sets x 3 episodes per condition.
ENV_ERROR_SETS = 10
ENV_SEEDS = 3
ENV_ID = "vitreo/RetinalReach-iORBIS-v0"
PAPER_VARIANT = "aspect"  # r_YZ, r_XZ as the paper names them: the projection's height over width
# Error sets of the step-by-step study of the paper's method (chosen: a quarter of the test, enough for RMS
# to 0.01 mm) and the independent sets the "fit on joint sets" step fits on (chosen).
STUDY_N = 5000
STUDY_FIT_N = 8000
@dataclass
class AssemblyErrorsConfig:
    out: str = "runs/assembly-errors"
    n_test: int = option(N_TEST, "random error sets in the test (paper: 20000)")
    noise_mm: float = option(NOISE_MM, "uniform measurement noise, ±mm")
    n_contour_points: int = option(N_CONTOUR_POINTS, "samples per contour")
    phi_max_deg: float = PHI_MAX_DEG
    offset_max_mm: float = OFFSET_MAX_MM
    env_error_sets: int = option(ENV_ERROR_SETS, "error sets run in the MuJoCo environment (0: skip the "
                                                 "environment part)")
    env_seeds: int = option(ENV_SEEDS, "episodes per error set and condition")
    seed: int = option(0, "random seed of the test and environment error sets")
    # theta1 x theta2 grid (±45°, 7.5° steps) for eq. (11) on every test set (chosen)
    rcm_grid_n: int = option(13, "theta1 x theta2 grid for eq. (11) per test set")


def add_arguments(parser) -> None:
    add_options(parser, AssemblyErrorsConfig, ["n_test", "noise_mm", "n_contour_points", "env_error_sets", "env_seeds",
                                               "seed", "rcm_grid_n"])


def config_from_args(args) -> AssemblyErrorsConfig:
    return from_args(AssemblyErrorsConfig, args)


def _validate(cfg: AssemblyErrorsConfig) -> None:
    if cfg.n_test < 1:
        raise ValueError(f"n_test must be at least 1, got {cfg.n_test}")
    if not (math.isfinite(cfg.noise_mm) and cfg.noise_mm >= 0):
        raise ValueError(f"noise_mm must be a finite number >= 0, got {cfg.noise_mm!r}")
    if cfg.n_contour_points < 8:
        raise ValueError(f"n_contour_points must be at least 8, got {cfg.n_contour_points}")
    if cfg.env_error_sets < 0 or cfg.env_seeds < 1:
        raise ValueError("env_error_sets must be >= 0 and env_seeds >= 1")
    if cfg.rcm_grid_n < 2:
        raise ValueError("rcm_grid_n must be at least 2")


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=float)
    return {"rms": float(np.sqrt(np.mean(x ** 2))), "mean_abs": float(np.mean(np.abs(x))),
            "p95_abs": float(np.percentile(np.abs(x), 95)), "max_abs": float(np.max(np.abs(x)))}


def _dist(x: np.ndarray, bound: float) -> dict:
    x = np.asarray(x, dtype=float)
    return {"mean": float(x.mean()), "median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
            "max": float(x.max()), "fraction_below_bound": float(np.mean(x <= bound))}


# ------------------------------------------------------------------------------------------------ run
def run(cfg: AssemblyErrorsConfig) -> dict:
    _validate(cfg)
    from tqdm import tqdm

    timings = {}
    t0 = time.perf_counter()
    q = reference_joints(cfg.n_contour_points)
    data = fitting_data(q, cfg.phi_max_deg, cfg.offset_max_mm)
    ests = {v: fit_estimators(data, v) for v in FEATURE_VARIANTS}
    timings["fit_s"] = time.perf_counter() - t0

    # sign rules of Table 2 on the noise-free fitting data
    sign_ok = {}
    for kind in ("phi", "epsilon", "delta"):
        d = data[kind]
        sign_ok[kind] = float(np.mean(sign_from_angle(kind, d["feats"]) == np.sign(d["amount"])))

    # the data points of Fig. 6 (every number of estimating_functions.png) and the shape of r_XY(phi)
    fig6 = {}
    for kind, plane in (("phi", "XY"), ("epsilon", "YZ"), ("delta", "XZ")):
        d = data[kind]
        sel = np.isclose(d["phi_deg"], 0.0)
        fig6[kind] = {"amount": d["amount"][sel].tolist(),
                      "aspect": d["feats"][plane]["aspect"][sel].tolist(),
                      "angle_deg": d["feats"][plane]["angle_deg"][sel].tolist(),
                      "tilt": d["feats"][plane]["tilt"][sel].tolist(),
                      "axis_ratio": d["feats"][plane]["axis_ratio"][sel].tolist()}
    r_xy_linearity = {}
    for name, m in (("negative", data["phi"]["amount"] < 0), ("positive", data["phi"]["amount"] > 0)):
        x, y = np.abs(data["phi"]["amount"][m]), data["phi"]["feats"]["XY"]["aspect"][m]
        fit = np.polyval(np.polyfit(x, y, 1), x)
        r_xy_linearity[name] = {"linear_fit_r2": float(1 - np.sum((y - fit) ** 2) / np.sum((y - y.mean()) ** 2)),
                                "r_at_max": float(y[np.argmax(x)]),
                                "max_deviation_from_line": float(np.max(np.abs(y - fit)))}

    # zero errors and a known error set, noise-free
    zero_p = contours(0.0, 0.0, 0.0, q)
    known = {"phi_deg": 1.5, "delta_mm": -1.0, "epsilon_mm": 2.0}  # chosen: mid-range, all three non-zero
    known_p = contours(math.radians(known["phi_deg"]), known["delta_mm"] * 1e-3, known["epsilon_mm"] * 1e-3, q)
    checks = {}
    for v in FEATURE_VARIANTS:
        z = estimate(ests[v], contour_features(zero_p), v, cfg.phi_max_deg, cfg.offset_max_mm)
        k = estimate(ests[v], contour_features(known_p), v, cfg.phi_max_deg, cfg.offset_max_mm)
        checks[v] = {"zero_errors_estimate": {kk: float(vv[0]) for kk, vv in z.items()},
                     "known_set_estimate": {kk: float(vv[0]) for kk, vv in k.items()}}

    # test on N random error sets with noise (chunks, for memory and a progress bar)
    t1 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    truth = random_errors(rng, cfg.n_test, cfg.phi_max_deg, cfg.offset_max_mm)
    est_all = {v: {k: np.empty(cfg.n_test) for k in ("phi", "epsilon", "delta")} for v in FEATURE_VARIANTS}
    chunk = 5000
    for s in tqdm(range(0, cfg.n_test, chunk), desc="assembly-error test sets", unit="chunk", leave=False):
        sl = slice(s, s + chunk)
        p = contours(np.radians(truth["phi"][sl]), truth["delta"][sl] * 1e-3, truth["epsilon"][sl] * 1e-3, q,
                     cfg.noise_mm * 1e-3, rng)
        feats = contour_features(p)
        for v in FEATURE_VARIANTS:
            e = estimate(ests[v], feats, v, cfg.phi_max_deg, cfg.offset_max_mm)
            for k in e:
                est_all[v][k][sl] = e[k]
    timings["test_s"] = time.perf_counter() - t1
    test = {}
    for v in FEATURE_VARIANTS:
        test[v] = {k: _stats(est_all[v][k] - truth[k]) for k in ("phi", "epsilon", "delta")}
        test[v]["sign_correct"] = {k: float(np.mean(np.sign(est_all[v][k]) == np.sign(truth[k])))
                                   for k in ("phi", "epsilon", "delta")}

    # where the errors come from: RMS by band of the true phi (the YZ contour shortens as phi grows, so the
    # thickness the other radial error gives it weighs more on the epsilon estimate)
    edges = np.linspace(-cfg.phi_max_deg, cfg.phi_max_deg, 6)
    by_phi = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (truth["phi"] >= lo) & (truth["phi"] <= hi)
        if m.any():
            by_phi.append({"phi_deg": [float(lo), float(hi)], "n": int(m.sum()),
                           **{k: float(np.sqrt(np.mean((est_all[PRIMARY_VARIANT][k][m] - truth[k][m]) ** 2)))
                              for k in ("phi", "epsilon", "delta")}})

    # RCM precision / accuracy of eq. (11) before and after correcting with the estimates
    t2 = time.perf_counter()
    qg = rs.joint_grid(rs.ANGLE_RANGE_DEG, cfg.rcm_grid_n)
    before = rs.best_rcm(np.radians(truth["phi"]), truth["delta"] * 1e-3, truth["epsilon"] * 1e-3, qg)
    e = est_all[PRIMARY_VARIANT]
    after = rs.best_rcm(np.radians(truth["phi"] - e["phi"]), (truth["delta"] - e["delta"]) * 1e-3,
                        (truth["epsilon"] - e["epsilon"]) * 1e-3, qg)
    rcm = {"grid_n": cfg.rcm_grid_n, "bound_mm": rs.PRECISION_BOUND_MM}
    for name, r in (("before", before), ("after", after)):
        rcm[name] = {"precision_mm": _dist(r["precision_m"] * 1e3, rs.PRECISION_BOUND_MM),
                     "accuracy_mm": _dist(r["accuracy_m"] * 1e3, rs.PRECISION_BOUND_MM)}
    timings["rcm_s"] = time.perf_counter() - t2

    # the paper's method with its own features, after correction, and the step-by-step study of why it does
    # not reach our feature's errors
    e = est_all[PAPER_VARIANT]
    after_p = rs.best_rcm(np.radians(truth["phi"] - e["phi"]), (truth["delta"] - e["delta"]) * 1e-3,
                          (truth["epsilon"] - e["epsilon"]) * 1e-3, qg)
    rcm["after_paper_method"] = {"precision_mm": _dist(after_p["precision_m"] * 1e3, rs.PRECISION_BOUND_MM),
                                 "accuracy_mm": _dist(after_p["accuracy_m"] * 1e3, rs.PRECISION_BOUND_MM)}
    study = paper_method_study(cfg)

    # the environment
    t3 = time.perf_counter()
    env_res = run_env_comparison(cfg, ests[PRIMARY_VARIANT], q) if cfg.env_error_sets > 0 else None
    timings["env_s"] = time.perf_counter() - t3
    timings["total_s"] = time.perf_counter() - t0

    result = {
        "paper": "Chen et al. 2021, section 2.4, Figs. 5-6, Table 2",
        "reference_circle": {"center_mm": [c * 1e3 for c in CIRCLE_CENTER_M], "radius_mm": CIRCLE_RADIUS_M * 1e3,
                             "n_points": cfg.n_contour_points},
        "ranges": {"phi_deg": cfg.phi_max_deg, "delta_mm": cfg.offset_max_mm, "epsilon_mm": cfg.offset_max_mm},
        "noise_mm": cfg.noise_mm,
        "n_test": cfg.n_test,
        "primary_variant": PRIMARY_VARIANT,
        "paper_variant": PAPER_VARIANT,
        "headline": {"paper_method": {k: test[PAPER_VARIANT][k]["rms"] for k in ("phi", "epsilon", "delta")},
                     "ours": {k: test[PRIMARY_VARIANT][k]["rms"] for k in ("phi", "epsilon", "delta")}},
        "paper_method_study": study,
        "sign_rules_agree_with_paper": sign_ok,
        "fig6": fig6,
        "r_xy_linearity": r_xy_linearity,
        "estimating_functions": {v: {k: {("negative" if s < 0 else "positive"): b.as_dict() for s, b in br.items()}
                                     for k, br in ests[v].items()} for v in FEATURE_VARIANTS},
        "checks": {"known_set": known, **checks},
        "test": test,
        "test_rms_by_phi": by_phi,
        "rcm_eq11": rcm,
        "environment": env_res,
        "timings_s": timings,
    }
    write_outputs(cfg.out, NAME, cfg, result, markdown(result), _figures(result, data, ests, q, truth, est_all))
    return result


# ----------------------------------------------------------------------------------------- environment
def measure_contour_mujoco(errors: kin.AssemblyErrors, q: np.ndarray, noise_m: float = 0.0, rng=None,
                           period_s: float = CIRCLE_PERIOD_S) -> np.ndarray:
    """The reference circle commanded on the MuJoCo iORBIS with ``errors``: the joint set-points of ``q``
    (the nominal IK of the circle) fed to the integrated-velocity servos, one lap to settle and one
    recorded; returns the tip site relative to the RCM frame at each sample, ``(n, 3)`` [m], plus uniform
    noise of ±``noise_m`` (the motion-capture error)."""
    import mujoco

    model = im.build_model(im.IorbisConfig(errors=errors, stage_locked=True))
    model.eq_active0[:] = 0  # the tool is out of the eye for the calibration: the trocar pin is released
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    jq = [model.joint(n).qposadr[0] for n in kin.JOINT_NAMES]
    acts = [model.actuator(n).id for n in kin.JOINT_NAMES]
    data.qpos[jq] = q[0]
    data.act[acts] = q[0]
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)
    n = len(q)
    dt = period_s / n
    nstep = max(1, int(round(dt / model.opt.timestep)))
    dt = nstep * model.opt.timestep
    tip, rcm = model.site("tool_tip").id, model.site("rcm").id
    out = np.empty((n, 3))
    for lap in range(2):
        for k in range(n):
            target = q[(k + 1) % n]
            data.ctrl[acts] = (target - data.act[acts]) / dt
            mujoco.mj_step(model, data, nstep=nstep)
            if lap == 1:  # the sample of set-point k + 1
                out[(k + 1) % n] = data.site_xpos[tip] - data.site_xpos[rcm]
    if noise_m > 0:
        out = out + (rng or np.random.default_rng()).uniform(-noise_m, noise_m, size=out.shape)
    return out


def run_env_comparison(cfg: AssemblyErrorsConfig, est: dict, q: np.ndarray) -> dict:
    """Before/after in MuJoCo: the robot with true errors, the analytic expert; see the module docstring."""
    import gymnasium as gym
    from tqdm import tqdm

    import vitreo  # noqa: F401  (registers the environments)
    from vitreo.eval.run import rollout
    from vitreo.policies.iorbis_expert import IORBISReachExpert

    rng = np.random.default_rng(cfg.seed + 1)
    truth = random_errors(rng, cfg.env_error_sets, cfg.phi_max_deg, cfg.offset_max_mm)
    true_sets = [kin.AssemblyErrors(phi=math.radians(a), delta=b * 1e-3, epsilon=c * 1e-3)
                 for a, b, c in zip(truth["phi"], truth["delta"], truth["epsilon"])]
    p_fk = contours(np.radians(truth["phi"]), truth["delta"] * 1e-3, truth["epsilon"] * 1e-3, q)
    p_mj = np.stack([measure_contour_mujoco(t, q) for t in tqdm(true_sets, desc="MuJoCo contours", leave=False)])
    fk_vs_mj_mm = float(np.max(np.linalg.norm(p_fk - p_mj, axis=-1)) * 1e3)
    noise = rng.uniform(-cfg.noise_mm * 1e-3, cfg.noise_mm * 1e-3, size=p_mj.shape) if cfg.noise_mm > 0 else 0.0
    est_sets = estimate_errors(p_mj + noise, est, PRIMARY_VARIANT, cfg.phi_max_deg, cfg.offset_max_mm)

    probe = gym.make(ENV_ID)
    stage_ok = "joint_stage" in getattr(probe.unwrapped, "ACTION_NAMES", {})
    probe.close()
    conditions = {
        "uncorrected (true errors, nominal model)": lambda t, e: (t, "joint", None),
        "robot corrected with the estimates (section 3.1)": lambda t, e: (_residual(t, e), "joint", None),
    }
    if stage_ok:
        conditions["stage: expert with the nominal model"] = lambda t, e: (t, "joint_stage", None)
        conditions["stage: expert with the estimated model"] = lambda t, e: (t, "joint_stage", e)
        conditions["stage: expert with the true model"] = lambda t, e: (t, "joint_stage", t)

    out = {"env_id": ENV_ID, "error_sets": cfg.env_error_sets, "episodes_per_set": cfg.env_seeds,
           "stage_control_available": stage_ok,
           "contours_measured_in": "MuJoCo (servos tracking the commanded circle) + uniform noise",
           "mujoco_vs_forward_kinematics_contour_max_mm": fk_vs_mj_mm,
           "true_errors": [{"phi_deg": a, "delta_mm": b, "epsilon_mm": c}
                           for a, b, c in zip(truth["phi"], truth["delta"], truth["epsilon"])],
           "estimated_errors": [{"phi_deg": math.degrees(e.phi), "delta_mm": e.delta * 1e3, "epsilon_mm": e.epsilon * 1e3}
                                for e in est_sets],
           "conditions": {}}
    bar = tqdm(total=len(conditions) * cfg.env_error_sets * cfg.env_seeds, desc="env episodes", leave=False)
    for cname, make in conditions.items():
        rcm, force, n_succ, faults, per_set = [], [], 0, {}, []
        for t, e in zip(true_sets, est_sets):
            errors, mode, model = make(t, e)
            env = gym.make(ENV_ID, assembly_errors=errors, action_mode=mode)
            expert = IORBISReachExpert(env, model_errors=model)
            set_rcm = []
            for k in range(cfg.env_seeds):
                opts = expert.reset_options() if hasattr(expert, "reset_options") else None
                rec = rollout(env, expert, cfg.seed + k, options=opts)
                r = [x for x in rec.rcm_error_mm if math.isfinite(x)]
                rcm += r
                set_rcm += r
                force += [x for x in rec.scleral_force_mN if math.isfinite(x)]
                n_succ += int(rec.success)
                if rec.fault:
                    faults[rec.fault] = faults.get(rec.fault, 0) + 1
                bar.update()
            env.close()
            per_set.append({"rcm_error_mm_max": max(set_rcm) if set_rcm else float("nan"),
                            "rcm_error_mm_mean": float(np.mean(set_rcm)) if set_rcm else float("nan")})
        n = cfg.env_error_sets * cfg.env_seeds
        out["conditions"][cname] = {
            "episodes": n, "success_rate": n_succ / n, "faults": faults,
            "rcm_error_mm": {"mean": float(np.mean(rcm)), "p95": float(np.percentile(rcm, 95)), "max": float(np.max(rcm))},
            "scleral_force_mN": {"mean": float(np.mean(force)), "max": float(np.max(force))},
            "per_set": per_set,
        }
    bar.close()
    return out


def _study_features(errs: dict, q: np.ndarray, noise_mm: float, seed: int) -> dict:
    p = contours(np.radians(errs["phi"]), errs["delta"] * 1e-3, errs["epsilon"] * 1e-3, q, noise_mm * 1e-3,
                 np.random.default_rng(seed))
    return contour_features(p)


def _study_design(x, y, degree, const):
    lo = 0 if const else 1
    if y is None:
        return np.stack([x ** k for k in range(lo, degree + 1)], axis=-1)
    return np.stack([x ** i * y ** j for i in range(lo, degree + 1) for j in range(degree + 1 - i)], axis=-1)


def _study_feature(kind: str, feats: dict, feature: str) -> np.ndarray:
    plane = "YZ" if kind == "epsilon" else "XZ"
    return {"axis_ratio": feats[plane]["axis_ratio"], "principal": feats[plane]["aspect"] - 1.0,
            "tilt": feats[plane]["tilt"]}[feature]


def _study_rms(cfg, test: dict, *, feature="axis_ratio", const=False, clip=True, noise_mm=None, n_points=None,
               fit_on="sweeps", kinds=("epsilon", "delta")) -> dict:
    """RMS errors of epsilon, delta for one variant of the paper's method on the error sets ``test``."""
    q = reference_joints(n_points or cfg.n_contour_points)
    noise = cfg.noise_mm if noise_mm is None else noise_mm
    data = fitting_data(q, cfg.phi_max_deg, cfg.offset_max_mm)
    ft = _study_features(test, q, noise, cfg.seed + 11)
    phi_hat = estimate(fit_estimators(data, PRIMARY_VARIANT), ft, PRIMARY_VARIANT, cfg.phi_max_deg,
                       cfg.offset_max_mm)["phi"]  # phi's function is the same in every variant
    if fit_on == "joint":
        tj = random_errors(np.random.default_rng(cfg.seed + 12), STUDY_FIT_N, cfg.phi_max_deg, cfg.offset_max_mm)
        fj = _study_features(tj, q, noise, cfg.seed + 13)
    n = len(test["phi"])
    out = {}
    for kind in kinds:
        if fit_on == "sweeps":
            d = data[kind]
            x, amount, y = _study_feature(kind, d["feats"], feature), d["amount"], d["phi_deg"]
        else:
            x, amount, y = _study_feature(kind, fj, feature), tj[kind], tj["phi"]
        xs = float(np.max(np.abs(x))) or 1.0
        ys = cfg.phi_max_deg
        deg = 5 if kind == "epsilon" else 3
        sign_t, x_t = sign_from_angle(kind, ft), _study_feature(kind, ft, feature)
        val = np.zeros(n)
        for sgn in (-1.0, 1.0):
            m, mt = np.sign(amount) == sgn, sign_t == sgn
            a = _study_design(x[m] / xs, y[m] / ys if kind == "epsilon" else None, deg, const)
            coef = np.linalg.lstsq(a, np.abs(amount[m]), rcond=None)[0]
            v = sgn * (_study_design(x_t[mt] / xs, phi_hat[mt] / ys if kind == "epsilon" else None, deg, const) @ coef)
            val[mt] = np.clip(v, 0.0, cfg.offset_max_mm) if (clip and sgn > 0) else (
                np.clip(v, -cfg.offset_max_mm, 0.0) if clip else v)
        out[kind] = float(np.sqrt(np.mean((val - test[kind]) ** 2)))
    return out


def paper_method_study(cfg: AssemblyErrorsConfig) -> dict:
    """The paper's method (r_YZ, r_XZ, Table 2's functions fitted on single-error sweeps) varied one step at
    a time, to find where its epsilon / delta errors come from: the contour sampling, the noise, the
    polynomial's constant term, the clipping, the aspect ratio's definition, what the functions are fitted
    on, and test sets where only the error sought (and phi) is non-zero."""
    rng = np.random.default_rng(cfg.seed + 10)
    n = min(STUDY_N, cfg.n_test)
    test = random_errors(rng, n, cfg.phi_max_deg, cfg.offset_max_mm)
    rows = []

    def add(step, label, **kw):
        rows.append({"step": step, "variant": label, **_study_rms(cfg, test, **kw)})

    add("as printed", "r = height / width of the projection, poly3 / poly55 without constant, clipped to "
        "Table 2's ranges, fitted on single-error sweeps, ±0.1 mm uniform noise")
    add("contour sampling", "1000 samples per contour instead of 100", n_points=1000)
    add("noise model", "no measurement noise", noise_mm=0.0)
    add("polynomial form", "with a constant term", const=True)
    add("clipping", "no clipping", clip=False)
    add("aspect ratio", "long / short principal axis (as r_XY) instead of height / width", feature="principal")
    add("fitting sweeps", "fitted on random joint error sets (the test's distribution) instead of sweeps",
        fit_on="joint")
    add("ours", "slope of the long axis, abs(tan theta) (our feature)", feature="tilt")
    for kind, other in (("epsilon", "delta"), ("delta", "epsilon")):
        iso = {k: (v if k in (kind, "phi") else np.zeros(n)) for k, v in test.items()}
        rows.append({"step": "isolated errors", "variant": f"test sets with {other} = 0 (only {kind} and phi "
                     f"non-zero)", **_study_rms(cfg, iso, kinds=(kind,))})
    # the sign rules on the noisy test sets
    q = reference_joints(cfg.n_contour_points)
    ft = _study_features(test, q, cfg.noise_mm, cfg.seed + 11)
    signs = {k: float(np.mean(sign_from_angle(k, ft) == np.sign(test[k]))) for k in ("epsilon", "delta")}
    return {"n_sets": n, "rows": rows, "sign_rules_right_on_noisy_sets": signs}


def _residual(true: kin.AssemblyErrors, est: kin.AssemblyErrors) -> kin.AssemblyErrors:
    return kin.AssemblyErrors(phi=true.phi - est.phi, delta=true.delta - est.delta, epsilon=true.epsilon - est.epsilon)


# ------------------------------------------------------------------------------------------- reporting
def markdown(res: dict) -> str:
    u = {"phi": "deg", "epsilon": "mm", "delta": "mm"}
    L = [
        "# iORBIS assembly-error estimation from contour distortion (Chen et al. 2021, section 2.4)",
        "",
        f"Reference circle: centre {res['reference_circle']['center_mm']} mm, radius "
        f"{res['reference_circle']['radius_mm']:g} mm, {res['reference_circle']['n_points']} samples, commanded "
        f"with the nominal IK. Test: N = {res['n_test']} error sets uniform in |phi| ≤ {res['ranges']['phi_deg']:g}°, "
        f"|delta|, |epsilon| ≤ {res['ranges']['delta_mm']:g} mm, uniform ±{res['noise_mm']:g} mm noise on every "
        f"coordinate. Primary result: the paper's features r_YZ, r_XZ (variant `{res['paper_variant']}`); ours "
        f"beside it: variant `{res['primary_variant']}`, which the correction and the environment runs use (see "
        f"the module docstring and \"Against the paper\").",
        "",
        "## Estimating functions (Table 2)",
        "",
        "| estimate | variant | sign rule | branch | model | fitting points | fitting RMS error |",
        "|---|---|---|---|---|---|---|",
    ]
    rules = {"phi": "theta_XY > 45° → negative", "epsilon": "theta_YZ > 90° → negative",
             "delta": "theta_XZ > 90° → positive"}
    for v, fe in res["estimating_functions"].items():
        for k in ("phi", "epsilon", "delta"):
            if k == "phi" and v != res["primary_variant"]:
                continue  # phi's function does not depend on the variant
            for br in ("negative", "positive"):
                b = fe[k][br]
                model = "poly55 (phi_hat, feature)" if k == "epsilon" else "poly3"
                L.append(f"| {k} [{u[k]}] | {v if k != 'phi' else 'aspect r_XY'} | {rules[k]} | {br} | {model} | "
                         f"{b['n_fit']} | {b['fitting_rms']:.4f} {u[k]} |")
    L += ["", "Sign rules of Table 2 on the noise-free fitting data (fraction classified right): " +
          ", ".join(f"{k} {v:.3f}" for k, v in res["sign_rules_agree_with_paper"].items()), "",
          "## Test: RMS estimation errors", "",
          "| variant | error | RMS | mean abs | 95th pct abs | max abs | sign right |", "|---|---|---|---|---|---|---|"]
    for v in (res["paper_variant"], res["primary_variant"]):
        t = res["test"][v]
        who = "paper" if v == res["paper_variant"] else "ours"
        for k in ("phi", "epsilon", "delta"):
            s = t[k]
            L.append(f"| {who}: {v} | {k} [{u[k]}] | {s['rms']:.4f} | {s['mean_abs']:.4f} | {s['p95_abs']:.4f} | "
                     f"{s['max_abs']:.4f} | {t['sign_correct'][k]:.3f} |")
    L += ["", f"RMS errors of the `{res['primary_variant']}` variant by band of the true phi:", "",
          "| phi band [deg] | sets | phi RMS [deg] | epsilon RMS [mm] | delta RMS [mm] |", "|---|---|---|---|---|"]
    for b in res["test_rms_by_phi"]:
        L.append(f"| {b['phi_deg'][0]:+.1f} … {b['phi_deg'][1]:+.1f} | {b['n']} | {b['phi']:.4f} | {b['epsilon']:.4f} | "
                 f"{b['delta']:.4f} |")
    ch = res["checks"]
    L += ["", "## Checks (noise-free)", "",
          "| variant | zero errors → estimate (deg, mm, mm) | known set " +
          f"(phi {ch['known_set']['phi_deg']}°, delta {ch['known_set']['delta_mm']} mm, epsilon "
          f"{ch['known_set']['epsilon_mm']} mm) → estimate |", "|---|---|---|"]
    for v in FEATURE_VARIANTS:
        z, k = ch[v]["zero_errors_estimate"], ch[v]["known_set_estimate"]
        L.append(f"| {v} | {z['phi']:.2e}, {z['delta']:.2e}, {z['epsilon']:.2e} | "
                 f"{k['phi']:.4f}°, {k['delta']:.4f} mm, {k['epsilon']:.4f} mm |")
    r = res["rcm_eq11"]
    L += ["", f"## RCM precision / accuracy of eq. (11) before and after correction (all {res['n_test']} test sets, "
          f"{r['grid_n']}×{r['grid_n']} centrelines over ±45°)", "",
          f"| | mean [mm] | median | 95th pct | max | fraction ≤ {r['bound_mm']} mm |", "|---|---|---|---|---|---|"]
    for when in ("before", "after"):
        for q in ("precision_mm", "accuracy_mm"):
            d = r[when][q]
            L.append(f"| {q.split('_')[0]} {when} | {d['mean']:.4f} | {d['median']:.4f} | {d['p95']:.4f} | "
                     f"{d['max']:.4f} | {d['fraction_below_bound']:.4f} |")
    env = res["environment"]
    if env:
        L += ["", f"## In the environment ({env['env_id']}, MuJoCo): {env['error_sets']} error sets × "
              f"{env['episodes_per_set']} episodes per condition", "",
              f"Contours measured on the MuJoCo robot (max deviation from the forward kinematics "
              f"{env['mujoco_vs_forward_kinematics_contour_max_mm']:.3f} mm: servo lag along the contour) plus the "
              f"noise; the estimates below come from them.", "",
              "| condition | episodes | success | faults | RCM error mean [mm] | p95 | max | scleral force mean [mN] | max |",
              "|---|---|---|---|---|---|---|---|---|"]
        for cname, c in env["conditions"].items():
            L.append(f"| {cname} | {c['episodes']} | {c['success_rate']:.2f} | {c['faults'] or '—'} | "
                     f"{c['rcm_error_mm']['mean']:.4f} | {c['rcm_error_mm']['p95']:.4f} | {c['rcm_error_mm']['max']:.4f} | "
                     f"{c['scleral_force_mN']['mean']:.2f} | {c['scleral_force_mN']['max']:.2f} |")
        if not env["stage_control_available"]:
            L += ["", "The environment offers no stage control to the controller here, so the rows with the "
                  "expert's own (estimated / true) model are not run."]
        L += ["", "| set | true phi [deg] | delta [mm] | epsilon [mm] | estimated phi | delta | epsilon |",
              "|---|---|---|---|---|---|---|"]
        for i, (t, e) in enumerate(zip(env["true_errors"], env["estimated_errors"])):
            L.append(f"| {i} | {t['phi_deg']:+.3f} | {t['delta_mm']:+.3f} | {t['epsilon_mm']:+.3f} | "
                     f"{e['phi_deg']:+.3f} | {e['delta_mm']:+.3f} | {e['epsilon_mm']:+.3f} |")
    L += ["", "## Against the paper's qualitative statements", ""] + _claims(res)
    L += _against_paper(res)
    tm = res["timings_s"]
    L += ["", "Timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in tm.items()), ""]
    return "\n".join(L)


def _against_paper(res: dict) -> list[str]:
    h = res["headline"]
    st = res["paper_method_study"]
    r = res["rcm_eq11"]
    L = ["", "## Against the paper", "",
         "**What the paper states** (section 2.4, Table 2): phi from the aspect ratio r_XY of the XY projection, "
         "epsilon from phi_hat and the aspect ratio r_YZ, delta from r_XZ; signs from the long-axis angles; poly3 / "
         "poly55 fitted to the points of Fig. 6; N = 20,000 random sets, ±0.1 mm uniform noise; RCM precision and "
         "accuracy better than 0.5 mm after the correction. Its RMS values are not in our copy (held out), so "
         "none is compared here.", "",
         "**What we computed with its method as literally as the text allows** (primary result; r_YZ, r_XZ as the "
         "projection's height over width, functions fitted on single-error sweeps): RMS "
         f"phi {h['paper_method']['phi']:.4f}°, epsilon {h['paper_method']['epsilon']:.3f} mm, delta "
         f"{h['paper_method']['delta']:.3f} mm. **Ours** (the slope of the long axis as the magnitude feature, "
         f"everything else the same): epsilon {h['ours']['epsilon']:.3f} mm, delta {h['ours']['delta']:.3f} mm. "
         f"After correcting with the paper's method, precision ≤ 0.5 mm for "
         f"{r['after_paper_method']['precision_mm']['fraction_below_bound'] * 100:.1f}% and accuracy for "
         f"{r['after_paper_method']['accuracy_mm']['fraction_below_bound'] * 100:.1f}% of the test sets (ours: "
         f"{r['after']['precision_mm']['fraction_below_bound'] * 100:.1f}% / "
         f"{r['after']['accuracy_mm']['fraction_below_bound'] * 100:.1f}%).", "",
         f"**Step by step: where the paper's method loses** ({st['n_sets']} random sets; each row changes one step "
         "of the row \"as printed\"):", "",
         "| step | variant | epsilon RMS [mm] | delta RMS [mm] |", "|---|---|---|---|"]
    for row in st["rows"]:
        L.append(f"| {row['step']} | {row['variant']} | " + " | ".join(
            f"{row[k]:.3f}" if k in row else "—" for k in ("epsilon", "delta")) + " |")
    L += ["", "Sign rules on the noisy sets: " + ", ".join(
        f"{k} {v:.3f}" for k, v in st["sign_rules_right_on_noisy_sets"].items()) + " right.", "",
          "**Finding.** Sampling, noise and a constant term move the errors by hundredths of a mm, dropping the "
          "clipping makes them about a tenth worse; the sign rules hold. With the other radial error set to zero the printed method works (the isolated "
          "rows); with all three errors random, as the paper's test draws them, the projection's height is set by "
          "epsilon *and* delta alike (the YZ projection is thickened by delta, the XZ one tilted by epsilon), and "
          "a function of r_YZ and phi_hat alone cannot tell them apart — even fitted on the test's own "
          "distribution it stays far above our feature. So either the paper's r_YZ, r_XZ are computed in a way "
          "it does not print (one that isolates the tilt, as our slope does), or its test did not vary the errors "
          "jointly; its figure does not reproduce with the features as named, and stays here with this reason.", "",
          "**What stays unknowable.** How the paper computes an aspect ratio of a contour that is nearly a line; "
          "the sampling and fitting points behind Fig. 6; the printed RMS values (held out)."]
    return L


def _claims(res: dict) -> list[str]:
    out = []
    sr = res["sign_rules_agree_with_paper"]
    out.append(f"- *The long-axis angle decides the sign (Table 2's thresholds)*: right on "
               f"{min(sr.values()) * 100:.1f}% (the worst of the three) of the noise-free fitting points — "
               f"{'agrees' if min(sr.values()) > 0.99 else 'DISAGREES'}.")
    lin = res["r_xy_linearity"]
    ok = lin["negative"]["max_deviation_from_line"] < 0.1 * lin["positive"]["max_deviation_from_line"]
    out.append(f"- *r_XY grows with |phi|, nonlinearly for phi > 0 and linearly for phi < 0*: a straight line "
               f"through r_XY(|phi|) leaves {lin['negative']['max_deviation_from_line']:.4f} at most for phi < 0 "
               f"(R² {lin['negative']['linear_fit_r2']:.5f}) and {lin['positive']['max_deviation_from_line']:.4f} for "
               f"phi > 0 (R² {lin['positive']['linear_fit_r2']:.5f}); r_XY at ∓{res['ranges']['phi_deg']:g}°: "
               f"{lin['negative']['r_at_max']:.3f} / {lin['positive']['r_at_max']:.3f} — "
               f"{'agrees' if ok else 'DISAGREES'}.")
    t = res["test"][res["primary_variant"]]
    out.append(f"- *The method estimates all three errors from the contours*: test RMS {t['phi']['rms']:.4f}° (phi), "
               f"{t['epsilon']['rms']:.4f} mm (epsilon), {t['delta']['rms']:.4f} mm (delta) with ±{res['noise_mm']:g} mm "
               f"noise. The literal height-over-width reading of r_YZ, r_XZ (variant `aspect`) gives "
               f"{res['test']['aspect']['epsilon']['rms']:.3f} / {res['test']['aspect']['delta']['rms']:.3f} mm: the "
               f"other radial error thickens those projections.")
    r = res["rcm_eq11"]
    out.append(f"- *After correcting with the estimates the RCM precision and accuracy will be better than 0.5 mm*: "
               f"precision ≤ 0.5 mm for {r['after']['precision_mm']['fraction_below_bound'] * 100:.1f}% of the test sets "
               f"after (vs {r['before']['precision_mm']['fraction_below_bound'] * 100:.1f}% before), accuracy for "
               f"{r['after']['accuracy_mm']['fraction_below_bound'] * 100:.1f}% (vs "
               f"{r['before']['accuracy_mm']['fraction_below_bound'] * 100:.1f}%).")
    return out


def _figures(res, data, ests, q, truth, est_all) -> dict[str, bytes]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = {}
    # Fig. 5: contours for each error type
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for ax, (kind, plane) in zip(axes, (("phi", "XY"), ("epsilon", "YZ"), ("delta", "XZ"))):
        i, j = PLANES[plane]
        for amt in (2, 1, 0, -1, -2):
            args = {"phi": 0.0, "delta": 0.0, "epsilon": 0.0}
            args[kind] = float(to_si(kind, amt))
            p = contours(args["phi"], args["delta"], args["epsilon"], q)[0] * 1e3
            ax.plot(np.r_[p[:, i], p[0, i]], np.r_[p[:, j], p[0, j]], label=f"{amt:+d}")
        ax.set_xlabel(f"{plane[0]}_o [mm]")
        ax.set_ylabel(f"{plane[1]}_o [mm]")
        ax.set_title(f"{kind}: {plane} projection")
        ax.legend(title="deg" if kind == "phi" else "mm", fontsize=7)
        ax.grid(alpha=0.3)
        if plane == "XY":
            ax.set_aspect("equal")
    figs["contours.png"] = figure_png(fig)

    # Fig. 6: features vs error and the fitted functions
    v = res["primary_variant"]
    fig, axes = plt.subplots(1, 4, figsize=(20, 4.2), gridspec_kw={"wspace": 0.45})
    d = data["phi"]
    axes[0].plot(d["amount"], d["feats"]["XY"]["aspect"], ".", ms=3, label="contours")
    for s, b in ests[v]["phi"].items():
        xs = np.linspace(0, b.x_scale, 50)
        axes[0].plot(b(xs), xs + 1.0, "-", label=f"fit ({'+' if s > 0 else '-'})")
    axes[0].set_xlabel("phi [deg]")
    axes[0].set_ylabel("aspect ratio r_XY")
    axes[0].set_title("(a) aspect ratio")
    axes[0].legend(fontsize=7)
    axes[1].plot(d["amount"], np.minimum(d["feats"]["XY"]["angle_deg"], 180 - d["feats"]["XY"]["angle_deg"]), ".", ms=3)
    axes[1].axhline(45, color="k", ls=":")
    axes[1].set_xlabel("phi [deg]")
    axes[1].set_ylabel("long-axis angle theta_XY [deg]")
    axes[1].set_title("(b) long-axis angle")
    d = data["epsilon"]
    m0 = np.isclose(d["phi_deg"], 0.0)
    for plane, kind, ax in (("YZ", "epsilon", axes[2]), ("XZ", "delta", axes[3])):
        dd = data[kind]
        sel = m0 if kind == "epsilon" else slice(None)
        ax.plot(dd["amount"][sel], magnitude_feature(kind, dd["feats"], v)[sel], ".", ms=3, label=f"{v} (phi = 0)")
        ax2 = ax.twinx()
        ax2.plot(dd["amount"][sel], dd["feats"][plane]["angle_deg"][sel], "r.", ms=2)
        ax2.set_ylabel(f"theta_{plane} [deg]", color="r")
        ax.set_xlabel(f"{kind} [mm]")
        ax.set_ylabel(f"feature ({v})")
        ax.set_title(f"{kind} from the {plane} projection")
        ax.legend(fontsize=7, loc="upper center")
    figs["estimating_functions.png"] = figure_png(fig)

    # test errors
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, k in zip(axes, ("phi", "epsilon", "delta")):
        for vv in FEATURE_VARIANTS:
            ax.hist(est_all[vv][k] - truth[k], bins=80, histtype="step", label=vv)
        ax.set_xlabel(f"{k} estimate − truth [{'deg' if k == 'phi' else 'mm'}]")
        ax.set_yscale("log")
        ax.legend(fontsize=7)
    fig.suptitle(f"estimation errors over {len(truth['phi'])} random sets")
    figs["test_errors.png"] = figure_png(fig)

    # before / after
    r = res["rcm_eq11"]
    env = res["environment"]
    fig, axes = plt.subplots(1, 2 if env else 1, figsize=(14 if env else 5.5, 4), squeeze=False,
                             gridspec_kw={"wspace": 0.9} if env else None)
    ax = axes[0, 0]
    names = ["precision before", "precision after", "accuracy before", "accuracy after"]
    vals = [r["before"]["precision_mm"], r["after"]["precision_mm"], r["before"]["accuracy_mm"], r["after"]["accuracy_mm"]]
    ax.bar(range(4), [x["mean"] for x in vals], yerr=None, color=["C3", "C2", "C3", "C2"], label="mean")
    ax.plot(range(4), [x["p95"] for x in vals], "k_", ms=20, label="95th pct")
    ax.axhline(r["bound_mm"], color="k", ls=":", lw=1)
    ax.set_xticks(range(4), names, rotation=20)
    ax.set_ylabel("mm")
    ax.set_yscale("log")
    ax.set_title("eq. (11) over the test sets")
    ax.legend(fontsize=7)
    if env:
        ax = axes[0, 1]
        cn = list(env["conditions"])
        ax.barh(range(len(cn)), [env["conditions"][c]["rcm_error_mm"]["mean"] for c in cn], color="C0", label="mean")
        ax.plot([env["conditions"][c]["rcm_error_mm"]["max"] for c in cn], range(len(cn)), "k|", ms=20, label="max")
        ax.set_yticks(range(len(cn)), [c.replace(" (", "\n(") for c in cn], fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel("RCM error in MuJoCo [mm]")
        ax.set_xscale("log")
        ax.set_title("environment")
        ax.legend(fontsize=7)
    figs["rcm_before_after.png"] = figure_png(fig)
    return figs
