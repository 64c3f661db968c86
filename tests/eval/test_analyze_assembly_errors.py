"""`vitreo analyze assembly-errors`: contour-distortion estimation of the iORBIS assembly errors (Chen et al.
2021, section 2.4), its test on random error sets, and the correction measured in MuJoCo."""

import json
import math

import numpy as np
import pytest

from vitreo.cli import main
from vitreo.robots.iorbis import kinematics as kin
from vitreo.eval.analyses import assembly_errors as ae
from vitreo.robots.iorbis import calibration as cal

# Recovery tolerance for a known error set from a noise-free contour: 0.05 deg / 0.05 mm. What is left
# without noise is the estimating functions' fitting error (Table 2 models: up to ~0.03 deg for the cubic
# in r_XY on phi > 0, whose true shape is 1 / (1 - k phi)) and the cross-terms the single-error fits
# neglect (s1 s2 delta in eq. 3, phi in the XZ projection): a few hundredths; 0.05 is 1/60 of the ranges.
TOL_DEG, TOL_MM = 0.05, 0.05
KNOWN = kin.AssemblyErrors(phi=math.radians(-1.2), delta=0.8e-3, epsilon=-1.7e-3)


@pytest.fixture(scope="module")
def fitted():
    q = cal.reference_joints()
    return q, cal.fit_estimators(cal.fitting_data(q), cal.PRIMARY_VARIANT)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ae")
    cfg = ae.AssemblyErrorsConfig(out=str(out), n_test=2000, env_error_sets=2, env_seeds=2)
    return out, ae.run(cfg)


def _err(e: kin.AssemblyErrors, t: kin.AssemblyErrors):
    return abs(math.degrees(e.phi - t.phi)), abs(e.delta - t.delta) * 1e3, abs(e.epsilon - t.epsilon) * 1e3


def test_outputs_are_written_and_consistent(small_run):
    out, res = small_run
    for f in ("config.json", "assembly-errors.json", "assembly-errors.md", "contours.png",
              "estimating_functions.png", "test_errors.png", "rcm_before_after.png"):
        assert (out / f).stat().st_size > 0, f
    on_disk = json.loads((out / "assembly-errors.json").read_text())
    assert on_disk["n_test"] == 2000 and on_disk["test"] == res["test"]
    md = (out / "assembly-errors.md").read_text()
    for k in ("phi", "epsilon", "delta"):
        assert f"{res['test']['tilt'][k]['rms']:.4f}" in md
        assert res["test"]["tilt"][k]["rms"] <= res["test"]["tilt"][k]["max_abs"]
    assert all(v == 1.0 for v in res["sign_rules_agree_with_paper"].values())  # Table 2's sign rules hold
    assert set(res["environment"]["conditions"]) >= {"uncorrected (true errors, nominal model)",
                                                     "stage: expert with the estimated model"}


def test_estimates_are_accurate_and_correction_meets_the_papers_bound(small_run):
    _, res = small_run
    t = res["test"]["tilt"]
    # RMS over 2000 noisy sets: far below the ranges (3 deg, 3 mm), the paper's "better than 0.5 mm" scale
    assert t["phi"]["rms"] < 0.05 and t["delta"]["rms"] < 0.1 and t["epsilon"]["rms"] < 0.15
    r = res["rcm_eq11"]
    assert r["after"]["precision_mm"]["mean"] < 0.05 * r["before"]["precision_mm"]["mean"]
    assert r["after"]["precision_mm"]["fraction_below_bound"] > 0.99
    assert r["before"]["precision_mm"]["fraction_below_bound"] < 0.2


def test_paper_method_is_the_primary_result_and_its_loss_is_located(small_run):
    """The paper's features (r_YZ, r_XZ) are the headline with ours beside them; the step-by-step study
    shows the loss is the other radial error's share of the projection, not noise, sampling, the
    polynomial's constant or the clipping."""
    out, res = small_run
    h = res["headline"]
    assert h["paper_method"]["epsilon"] == res["test"]["aspect"]["epsilon"]["rms"]
    assert h["ours"]["delta"] == res["test"]["tilt"]["delta"]["rms"]
    rows = {r["step"] + ": " + r["variant"]: r for r in res["paper_method_study"]["rows"]}
    printed = next(r for r in res["paper_method_study"]["rows"] if r["step"] == "as printed")
    assert printed["epsilon"] > 0.5 and printed["delta"] > 0.5  # far from our feature
    for step in ("contour sampling", "noise model", "polynomial form", "clipping"):
        r = next(r for r in rows.values() if r["step"] == step)
        for k in ("epsilon", "delta"):
            assert abs(r[k] - printed[k]) < 0.15, (step, k)  # none of these explains it
    iso = [r for r in rows.values() if r["step"] == "isolated errors"]
    assert len(iso) == 2 and all(r.get("epsilon", r.get("delta")) < 0.3 for r in iso)  # alone, it works
    md = (out / "assembly-errors.md").read_text()
    assert "## Against the paper" in md and f"{printed['epsilon']:.3f}" in md


def test_zero_errors_estimate_zero(fitted):
    q, est = fitted
    e = cal.estimate_errors(cal.contours(0.0, 0.0, 0.0, q), est)[0]
    assert max(_err(e, kin.NO_ERRORS)) < 1e-9
    rng = np.random.default_rng(4)
    noisy = cal.estimate_errors(cal.contours(np.zeros(50), 0.0, 0.0, q, 0.1e-3, rng), est)
    assert np.sqrt(np.mean([math.degrees(x.phi) ** 2 for x in noisy])) < 0.05
    assert np.sqrt(np.mean([(x.delta * 1e3) ** 2 + (x.epsilon * 1e3) ** 2 for x in noisy])) < 0.1


def test_a_known_error_set_is_recovered(fitted):
    q, est = fitted
    p = cal.contours(KNOWN.phi, KNOWN.delta, KNOWN.epsilon, q)
    dphi, ddelta, deps = _err(cal.estimate_errors(p, est)[0], KNOWN)
    assert dphi < TOL_DEG and ddelta < TOL_MM and deps < TOL_MM
    # with the ±0.1 mm noise: each estimate stays within a few test RMS, their mean within the tolerance
    rng = np.random.default_rng(7)
    n = 20
    ests = cal.estimate_errors(cal.contours(np.full(n, KNOWN.phi), KNOWN.delta, KNOWN.epsilon, q, 0.1e-3, rng), est)
    errs = np.array([_err(e, KNOWN) for e in ests])
    assert errs[:, 0].max() < 0.1 and errs[:, 1:].max() < 0.35
    mean = kin.AssemblyErrors(phi=np.mean([e.phi for e in ests]), delta=np.mean([e.delta for e in ests]),
                              epsilon=np.mean([e.epsilon for e in ests]))
    assert max(_err(mean, KNOWN)) < TOL_MM


def test_contour_measured_on_the_mujoco_robot_gives_the_same_estimate(fitted):
    q, est = fitted
    p_mj = ae.measure_contour_mujoco(KNOWN, q)
    p_fk = cal.contours(KNOWN.phi, KNOWN.delta, KNOWN.epsilon, q)[0]
    lag = np.linalg.norm(p_mj - p_fk, axis=1)
    assert 1e-6 < lag.max() < 0.2e-3  # the servos lag a little behind the set-points, along the contour
    dphi, ddelta, deps = _err(cal.estimate_errors(p_mj[None], est)[0], KNOWN)
    assert dphi < TOL_DEG and ddelta < TOL_MM and deps < TOL_MM


def test_correction_reduces_the_rcm_error_in_the_environment(small_run):
    _, res = small_run
    c = res["environment"]["conditions"]
    before = c["uncorrected (true errors, nominal model)"]
    for name in ("robot corrected with the estimates (section 3.1)", "stage: expert with the estimated model"):
        after = c[name]
        assert after["rcm_error_mm"]["mean"] < 0.2 * before["rcm_error_mm"]["mean"], name
        assert after["scleral_force_mN"]["max"] < before["scleral_force_mN"]["max"], name
        assert after["success_rate"] >= before["success_rate"] and after["faults"] == {}, name
    assert c["stage: expert with the true model"]["rcm_error_mm"]["mean"] <= \
        c["stage: expert with the estimated model"]["rcm_error_mm"]["mean"] * 1.05


def test_cli_and_bad_configuration(tmp_path):
    out = tmp_path / "cli"
    assert main(["analyze", "assembly-errors", "--out", str(out), "--n-test", "200", "--env-error-sets", "0"]) == 0
    res = json.loads((out / "assembly-errors.json").read_text())
    assert res["n_test"] == 200 and res["environment"] is None
    with pytest.raises(ValueError, match="n_test"):
        ae.run(ae.AssemblyErrorsConfig(out=str(tmp_path), n_test=0))
    with pytest.raises(ValueError, match="noise_mm"):
        ae.run(ae.AssemblyErrorsConfig(out=str(tmp_path), noise_mm=float("nan")))
