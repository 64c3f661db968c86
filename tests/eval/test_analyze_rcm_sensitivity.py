"""`vitreo analyze rcm-sensitivity`: eq. (11) of Chen et al. 2021 and its outputs."""

import json
import math

import numpy as np
import pytest
from scipy.optimize import minimize

from vitreo.cli import main
from vitreo.robots.iorbis import kinematics as kin
from vitreo.eval.analyses import rcm_sensitivity as rs


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rs")
    cfg = rs.RcmSensitivityConfig(out=str(out), n_levels=9, grid_n=11)
    return out, rs.run(cfg)


def test_cli_writes_json_markdown_and_plots(tmp_path):
    out = tmp_path / "cli"
    assert main(["analyze", "rcm-sensitivity", "--out", str(out), "--n-levels", "5", "--grid-n", "7"]) == 0
    for f in ("config.json", "rcm-sensitivity.json", "rcm-sensitivity.md", "rcm_precision.png", "rcm_accuracy.png"):
        assert (out / f).stat().st_size > 0, f
    assert (out / "rcm_precision.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["kind"] == "RcmSensitivityConfig" and cfg["n_levels"] == 5 and cfg["grid_n"] == 7


def test_outputs_are_consistent(small_run):
    out, res = small_run
    on_disk = json.loads((out / "rcm-sensitivity.json").read_text())
    assert on_disk["errors"]["epsilon"]["precision_mm"] == pytest.approx(res["errors"]["epsilon"]["precision_mm"])
    md = (out / "rcm-sensitivity.md").read_text()
    for k in rs.ERROR_TYPES:
        d = res["errors"][k]
        assert len(d["levels"]) == len(d["precision_mm"]) == len(d["accuracy_mm"]) == len(d["p_rcm_mm"]) == 9
        assert f"{d['precision_per_unit_mm']:.4f}" in md  # the table shows the JSON's numbers
        assert np.allclose(np.linalg.norm(d["p_rcm_mm"], axis=1), d["accuracy_mm"])
        # precision is an RMS of distances: never above their maximum
        assert np.all(np.asarray(d["precision_mm"]) <= np.asarray(d["max_distance_mm"]) + 1e-12)


def test_zero_errors_give_a_perfect_rcm_and_errors_make_it_worse(small_run):
    _, res = small_run
    assert res["zero_errors"]["precision_mm"] < 1e-9 and res["zero_errors"]["accuracy_mm"] < 1e-9
    for k in rs.ERROR_TYPES:
        d = res["errors"][k]
        mid = len(d["levels"]) // 2
        assert d["levels"][mid] == 0.0 and d["precision_mm"][mid] < 1e-9
        assert d["precision_monotone_in_abs_error"] and d["accuracy_monotone_in_abs_error"]
        assert d["precision_mm"][0] > 0.05 and d["accuracy_mm"][-1] > 0.05
    # the paper's reading of Fig. 4: epsilon costs more precision than delta
    assert res["errors"]["epsilon"]["precision_per_unit_mm"] > res["errors"]["delta"]["precision_per_unit_mm"]


def test_closed_form_minimiser_matches_a_numerical_minimisation_of_eq11():
    q = rs.joint_grid(45.0, 9)
    err = kin.AssemblyErrors(phi=math.radians(1.3), delta=0.7e-3, epsilon=-1.1e-3)
    r = rs.best_rcm(err.phi, err.delta, err.epsilon, q)

    def cost(p):  # eq. (11) straight from its definition, point-to-line distances of kin.rcm_offset
        return math.sqrt(np.mean(kin.rcm_offset(q, err, point=p) ** 2))

    res = minimize(cost, np.zeros(3), method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-13, "maxiter": 20000})
    assert np.allclose(r["p_rcm_m"][0], res.x, atol=2e-7)
    assert r["precision_m"][0] == pytest.approx(cost(r["p_rcm_m"][0]), rel=1e-9)
    assert r["precision_m"][0] <= res.fun + 1e-12
    # a batch gives the same as one at a time
    rb = rs.best_rcm([0.0, err.phi], [0.0, err.delta], [0.0, err.epsilon], q, chunk=1)
    assert rb["precision_m"][1] == pytest.approx(r["precision_m"][0], rel=1e-12) and rb["precision_m"][0] < 1e-15


def test_pure_radial_error_is_an_rcm_shift_at_theta2_zero():
    # with theta2 = 0 only, every centreline is offset by the same delta along X_o (eq. 2: c2 delta):
    # the best RCM is at (delta, 0, 0) and the precision is exactly zero
    q = np.zeros((7, 4))
    q[:, 0] = np.radians(np.linspace(-45, 45, 7))
    r = rs.best_rcm(0.0, 0.8e-3, 0.0, q)
    assert np.allclose(r["p_rcm_m"][0], [0.8e-3, 0, 0], atol=1e-12) and r["precision_m"][0] < 1e-12


def test_bad_configuration_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="angle_range_deg"):
        rs.run(rs.RcmSensitivityConfig(out=str(tmp_path), angle_range_deg=95.0))
    with pytest.raises(ValueError, match="n_levels"):
        rs.run(rs.RcmSensitivityConfig(out=str(tmp_path), n_levels=1))
