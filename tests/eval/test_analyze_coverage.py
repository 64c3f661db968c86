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


def test_affine_reach_is_the_rcm_inverse_kinematics():
    """The search's matrix form of the reachability is the IK's, candidate for candidate (up to a stroke
    end hit exactly, where only the last bit of rounding differs)."""
    eye = eyemod.EyeParams()
    tro = eye.trocar_positions()[0]
    centres = kin.tip(cov.actuator_grid(6.0))[::3]
    pts = cov.search_grid(eye, 8.0)
    for tilt, (z, y) in ((0.0, (0.0, 0.0)), (20.0, (30.0, 10.0)), (10.0, (-10.0, -10.0))):
        r = cov.eye_to_base(tilt, z, y)
        a = cov.reach_matrix(centres, r, pts, tro)
        b = cov.reachable(centres, r, pts, tro)
        assert a.any()
        i, j = np.nonzero(a != b)
        if i.size:
            q = kin.rcm_inverse_kinematics(centres[i] + r @ tro, centres[i] + pts[j] @ r.T)
            assert np.abs(np.abs(q).max(axis=1) - kin.TRAVEL_M).max() < 1e-12


def test_fixed_microscope_sees_a_different_set_when_the_eye_turns():
    """Under the fixed microscope (the default) turning the eye moves the visible set over the retina;
    with the microscope turning with the eye it stays; unrotated, both are the paper's pupil model."""
    eye = eyemod.EyeParams()
    pts = cov.search_grid(eye, 4.0)
    m = cov.visible_masks(eye, pts, [(0.0, 0.0), (30.0, 0.0), (-10.0, 10.0)])
    np.testing.assert_array_equal(m["fixed"][0], eyemod.is_visible(eye, pts))
    np.testing.assert_array_equal(pts[m["fixed"][0]], eyemod.visible_target_grid(eye, 4.0))
    for j in (1, 2):
        assert (m["fixed"][j] != m["fixed"][0]).sum() > 20  # the visible set moved
        np.testing.assert_array_equal(m["eye"][j], m["eye"][0])
    # the vectorized reading is the per-point one the eye-rotation task uses
    r_w = kin.eye_rotation_world(math.radians(30.0), 0.0)
    single = [eyemod.is_visible_rotated(eye, p, r_w) for p in pts]
    np.testing.assert_array_equal(eyemod.visible_under_microscope(eye, pts, r_w), single)
    # turning the eye about z by +30° lifts the trocar side towards the microscope: the line of sight
    # moves the visible patch's centre away from the pole
    th0 = eyemod.retina_angles(pts[m["fixed"][0]])[0].mean()
    th1 = eyemod.retina_angles(pts[m["fixed"][1]])[0].mean()
    assert th1 > th0 + math.radians(10.0)


def test_search_best_is_the_best_of_every_candidate(tmp_path):
    """The reported best of each tilt is the best over all candidates (scored here with the IK itself, one
    by one), no neighbourhood candidate beats it, and the readings differ."""
    cfg = cov.quick_config(str(tmp_path / "s"), sim=False, progress=False)
    eye = eyemod.EyeParams()
    res = cov.search(cfg, eye)
    centres = res["_centres"]
    vis0 = eyemod.visible_target_grid(eye, cfg.visible_spacing_deg)
    pts = cov.search_grid(eye, cfg.visible_spacing_deg)
    tro = eye.trocar_positions()[0]
    rots = cov._rotations(cfg)
    for tilt in cfg.tilts_deg:
        col = res["columns"][f"{tilt:g}"]
        nb = col["neighbourhood"]
        assert nb["max"] <= col["performance"] + 1e-12
        assert nb["max"] == pytest.approx(col["performance"])  # the best is in its own neighbourhood
        # brute force with the IK: fixed microscope, mean over the rotations
        perf = np.zeros(len(centres))
        for z, y in rots:
            v = eyemod.visible_under_microscope(eye, pts, kin.eye_rotation_world(math.radians(z), math.radians(y)))
            perf += cov.coverage_of(centres, cov.eye_to_base(tilt, z, y), pts[v], tro)
        perf /= len(rots)
        assert col["performance"] == pytest.approx(perf.max(), abs=1e-12)
        i = int(np.argmin(np.linalg.norm(centres * 1e3 - np.array(col["location_mm"]), axis=1)))
        assert perf[i] == pytest.approx(perf.max(), abs=1e-12)
        assert col["old_top_k_search"]["performance"] <= col["performance"] + 1e-12
        # the other reading: the microscope turning with the eye (the unrotated visible set throughout)
        perf_e = np.mean([cov.coverage_of(centres, cov.eye_to_base(tilt, z, y), vis0, tro) for z, y in rots], axis=0)
        assert res["other_reading"]["best"][f"{tilt:g}"]["performance"] == pytest.approx(perf_e.max(), abs=1e-12)
        assert col["readings"]["eye"]["performance"] == pytest.approx(perf_e[i], abs=1e-12)
    assert res["columns"]["0"]["readings"]["fixed"]["performance"] != res["columns"]["0"]["readings"]["eye"]["performance"]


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
    # both readings side by side, the variants and the comparison with the paper
    for n, c in cols.items():
        assert set(c["readings"]) == {"fixed", "eye"}
        assert c["performance"] == c["readings"]["fixed"]["performance"]  # the fixed microscope is the default
    assert "Both readings of the microscope" in md and "Against the paper" in md and "Unstated choices" in md
    assert set(ms["avg_readings"]) == {"fixed_sphere", "fixed_plane", "eye_sphere", "eye_plane"}
    assert res["runtime_s"]["total"] > 0


def test_cli_quick_without_simulation(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["analyze", "coverage", "--robot", "tum", "--quick", "--no-sim", "--out", str(out)]) == 0
    data = json.loads((out / "coverage.json").read_text())
    assert data["model_vs_sim"] is None and data["config"]["quick"]
    assert "Table I" in (out / "coverage.md").read_text()
    assert data["config"]["microscope"] == "fixed"
    assert main(["analyze", "coverage", "--robot", "tum", "--quick", "--no-sim", "--microscope", "eye",
                 "--out", str(tmp_path / "e")]) == 0
    data_e = json.loads((tmp_path / "e" / "coverage.json").read_text())
    assert data_e["search"]["microscope"] == "eye"
    assert data_e["search"]["columns"]["0"]["performance"] == data_e["search"]["columns"]["0"]["readings"]["eye"]["performance"]
    with pytest.raises(ValueError, match="microscope"):
        cov.run(cov.CoverageConfig(out=str(tmp_path / "x"), microscope="telescope"))
    with pytest.raises(ValueError, match="step_mm"):
        cov.run(cov.CoverageConfig(out=str(tmp_path / "x"), step_mm=0.0))
