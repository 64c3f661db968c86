"""``vitreo analyze coverage --robot tum`` (Nasseri et al., sections IV-VI) and its geometry helpers."""

import json
import math

import numpy as np
import pytest

from vitreo.cli import main
from vitreo import eye as eyemod
from vitreo.robots.tum import kinematics as kin
from vitreo.robots.tum import model as tm
from vitreo.eval.analyses import coverage as cov

RNG = np.random.default_rng(11)


def _sphere_points(c, r, n, cap_deg=180.0):
    z = RNG.uniform(math.cos(math.radians(cap_deg)), 1.0, n)
    az = RNG.uniform(0, 2 * math.pi, n)
    s = np.sqrt(1 - z * z)
    return c + r * np.column_stack([s * np.cos(az), s * np.sin(az), z])


def test_sphere_fit_exact_and_noisy():
    c, r = np.array([0.01, -0.03, 0.05]), 12.1e-3
    p4 = _sphere_points(c, r, 4)
    c4, r4 = cov.fit_sphere(p4)
    np.testing.assert_allclose(c4, c, atol=1e-12)
    assert r4 == pytest.approx(r, abs=1e-12)
    # noisy markers (50 um): four points spread over the sphere give the centre to a fraction of a mm,
    # and many points (least squares) do better still
    errs4, errs40 = [], []
    for _ in range(50):
        errs4.append(np.linalg.norm(cov.fit_sphere(_sphere_points(c, r, 4) + RNG.normal(0, 50e-6, (4, 3)))[0] - c))
        errs40.append(np.linalg.norm(cov.fit_sphere(_sphere_points(c, r, 40) + RNG.normal(0, 50e-6, (40, 3)))[0] - c))
    assert np.median(errs4) < 0.5e-3
    assert np.median(errs40) < 0.06e-3 and np.median(errs40) < np.median(errs4)
    with pytest.raises(ValueError, match="coplanar"):
        cov.fit_sphere(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]))
    with pytest.raises(ValueError, match="at least four"):
        cov.fit_sphere(p4[:3])


def test_axis_sphere_intersection_takes_the_entry_point():
    c, r = np.zeros(3), 12.1e-3
    p5 = np.array([0.0, 0.0, 0.05])
    hit = cov.axis_sphere_intersection(p5, np.array([0.0, 0.0, -1.0]), c, r)
    np.testing.assert_allclose(hit, [0, 0, r], atol=1e-15)  # the near side, the smaller lambda
    with pytest.raises(ValueError, match="does not intersect"):
        cov.axis_sphere_intersection(p5, np.array([1.0, 0.0, 0.0]), c, r)


def test_reachability_model_is_the_rcm_inverse_kinematics():
    eye = eyemod.EyeParams()
    pl = tm.placement(tm.TumConfig())  # the environment's default placement (tilt 20°)
    centre = pl.eye_center_b
    r_eb = cov.eye_to_base(20.0)
    pts, vis, reach = cov.area_sets(eye, centre, 20.0)
    assert reach.any() and (~reach).any() and vis.any()
    # where the model says reachable, the IK puts the axis through the trocar, the tip on the point, all
    # actuators within travel
    tro = centre + r_eb @ eye.trocar_positions()[0]
    pb = centre + pts[reach] @ r_eb.T
    q = kin.rcm_inverse_kinematics(tro, pb)
    assert np.all(np.abs(q) <= kin.TRAVEL_M)
    np.testing.assert_allclose(kin.tip(q), pb, atol=1e-12)
    np.testing.assert_allclose(kin.rcm_distance(q, tro), 0.0, atol=1e-12)
    # the environment's target patch (±20° about the pole) is inside the model's reach
    patch = eyemod.sample_retinal_targets(eye, RNG, 300, math.radians(20.0))
    assert cov.reachable(centre[None, :], r_eb, patch, eye.trocar_positions()[0]).all()
    assert kin.within_travel(kin.rcm_inverse_kinematics(tro, centre + patch @ r_eb.T), margin_m=1e-3).all()


def test_actuator_grid_is_the_papers_sampling():
    g = cov.actuator_grid(3.0)
    assert g.shape == (11**5, 5)  # Nasseri et al., section IV: 161051 configurations
    np.testing.assert_allclose(np.unique(g[:, 0]), np.linspace(-0.015, 0.015, 11))


def test_quick_analysis_writes_consistent_outputs(tmp_path):
    cfg = cov.quick_config(str(tmp_path / "cov"), sim_rot_z_deg=(0.0,), sphere_trials=20, progress=False)
    res = cov.run(cfg)
    out = tmp_path / "cov"
    for f in ("coverage.json", "coverage.md", "config.json", "coverage_fig6_areas.png",
              "coverage_fig7_locations.png", "coverage_fig8_performance.png", "coverage_fig10_model_vs_sim.png"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert (out / "coverage_fig6_areas.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((out / "coverage.json").read_text())
    md = (out / "coverage.md").read_text()
    cols = data["search"]["columns"]
    assert list(cols) == ["ref", "0", "20"]
    assert data["search"]["n_candidates"] == 6**5
    for name, c in cols.items():
        assert c["performance"] == pytest.approx(np.mean(c["per_rotation"]))
        assert len(c["per_rotation"]) == len(data["search"]["rotations_deg"]) == 3
        nb = c["neighbourhood"]
        assert 0.0 <= nb["min"] <= nb["mean"] <= nb["max"] <= 1.0 and nb["deviation"] >= 0.0
        # every number of Tables I-II is in the Markdown, as formatted there
        for v in c["location_mm"]:
            assert f"{v:.2f}" in md
        for k in ("mean", "deviation", "max", "min"):
            assert f"{nb[k]:.3f}" in md
    # the best of each tilt is at least as good as the filter's view of the reference
    assert cols["20"]["performance"] >= cols["ref"]["performance"]
    ms = data["model_vs_sim"]
    assert ms["episodes"] == ms["points"]  # one episode per grid point and rotation
    row = ms["rotations"]["0"]
    for k in ("o_r", "o_rv", "v_M", "v_E"):
        assert 0.0 <= row[k] <= 1.0
        assert f"{row[k]:.3f}" in md
    assert row["sim_reached"] > 0 and row["model_reachable"] > 0
    sf = data["sphere_fit"]["rows"]
    assert sf[0]["noise_mm"] == 0.0 and sf[0]["rcm_error_mm_max"] < 1e-6  # exact markers: exact RCM
    assert sf[1]["rcm_error_mm_median"] < 0.5  # 50 um marker noise: the relocated RCM within 0.5 mm
    for r in sf:  # implausible fits are rejected, not averaged: no wild relocation survives
        assert r["misses"] + r["rejected"] <= r["trials"]
        if r["trials"] > r["misses"] + r["rejected"]:
            assert r["rcm_error_mm_max"] < 2.0, r
    assert res["runtime_s"]["total"] > 0


def test_cli_quick_without_simulation(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["analyze", "coverage", "--robot", "tum", "--quick", "--no-sim", "--out", str(out)]) == 0
    data = json.loads((out / "coverage.json").read_text())
    assert data["model_vs_sim"] is None and data["config"]["quick"]
    assert "Table I" in (out / "coverage.md").read_text()
    with pytest.raises(ValueError, match="step_mm"):
        cov.run(cov.CoverageConfig(out=str(tmp_path / "x"), step_mm=0.0))
