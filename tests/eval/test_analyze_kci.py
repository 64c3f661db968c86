"""``vitreo analyze kci`` (Wei et al. 2007, section IV, Table II, Figs. 6-7) on a small grid."""

import json
import math

import numpy as np
import pytest

from vitreo.cli import main
from vitreo.robots.two_arm import kinematics as kin
from vitreo.eval.analyses import kci
from vitreo.robots.two_arm.model import wei_eye


def test_kci_cli_writes_table_maps_and_figures(tmp_path):
    out = tmp_path / "kci"
    assert main(["analyze", "kci", "--out", str(out), "--grid", "5", "--no-progress"]) == 0
    res = json.loads((out / "kci.json").read_text())
    for f in ("kci.md", "kci_translational.png", "kci_rotational.png", "config.json"):
        assert (out / f).stat().st_size > 100
    assert (out / "kci_translational.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    tab = res["table_ii"]
    for name, k7, k8 in (("translational", "translational_7dof", "translational_8dof"),
                         ("rotational", "rotational_7dof", "rotational_8dof")):
        m7, m8 = np.array(res["maps"][k7]), np.array(res["maps"][k8])
        assert m7.shape == m8.shape == (5, 5)
        assert np.all((m7 > 0) & (m7 <= 1)) and np.all((m8 > 0) & (m8 <= 1))
        row = tab[name]
        assert row["rotary_cannula_no_iodr"] == pytest.approx(m7.mean())
        assert row["with_iodr"] == pytest.approx(m8.mean())
        assert row["improvement_percent"] == pytest.approx(100 * (m8.mean() - m7.mean()) / m7.mean())
        assert f"{row['with_iodr']:.4f}" in (out / "kci.md").read_text()
    assert res["offsets_deg"][0] == pytest.approx(-20) and res["offsets_deg"][-1] == pytest.approx(20)


def test_centre_of_the_map_is_the_kci_of_the_setup_pose():
    cfg = kci.KCIConfig(grid=3, progress=False)
    res = kci.scan(cfg)
    eye = wei_eye()
    setup = kin.two_arm_setup(eye.trocar_positions(), eye.retina_radius_m)
    g = setup.arms[0]
    # the arm is set up so that the IODR touches the scan centre with every leg at its home length
    j_h = kin.hybrid_jacobian(g, *g.home_platform(), setup.home_q_s[0])
    jt, jr = kin.normalized_sub_jacobians_8dof(j_h)
    assert res["maps"]["t8"][1, 1] == pytest.approx(kin.kci(jt), rel=1e-9)
    assert res["maps"]["r8"][1, 1] == pytest.approx(kin.kci(jr), rel=1e-9)
    # another bend changes the 8-DoF map but not the 7-DoF one
    res2 = kci.scan(kci.KCIConfig(grid=3, progress=False, bend_deg=70.0))
    np.testing.assert_allclose(res2["maps"]["t7"], res["maps"]["t7"])
    assert not np.allclose(res2["maps"]["t8"], res["maps"]["t8"])


@pytest.mark.parametrize("field, value, match", [("grid", 1, "grid"), ("half_range_deg", 95.0, "half_range"),
                                                  ("bend_deg", 0.0, "bend_deg"), ("l_p_mm", -1.0, "lengths")])
def test_bad_configuration_is_a_clear_error(field, value, match):
    cfg = kci.KCIConfig(progress=False, **{field: value})
    with pytest.raises(ValueError, match=match):
        kci.scan(cfg)


def test_scan_centre_is_in_the_lower_hemisphere():
    th, ph = kin.SCAN_CENTER_RAD
    assert th == pytest.approx(5 * math.pi / 6) and ph == pytest.approx(7 * math.pi / 4)
    assert kin.retina_point_polar(1.0, th, ph)[2] < 0


def test_sensitivity_table_sweeps_the_unstated_parameters(tmp_path):
    """Each unstated parameter swept alone; its default row is the plain scan on the same grid; the
    kinematics' constants the start-pose / pairing rows set are restored after."""
    saved = (kin.HOME_LEG_LENGTH_M, kin.PLATFORM_POINTS_P.copy(), kin.SETUP_BEND_RAD)
    cfg = kci.KCIConfig(out=str(tmp_path / "k"), grid=3, sensitivity_grid=3, progress=False)
    res = kci.run(cfg)
    assert (kin.HOME_LEG_LENGTH_M, kin.SETUP_BEND_RAD) == (saved[0], saved[2])
    np.testing.assert_array_equal(kin.PLATFORM_POINTS_P, saved[1])
    rows = res["sensitivity"]["rows"]
    params = {r["parameter"] for r in rows}
    assert len(params) == 6  # bend, bending plane, incision, home legs, start bend, pairing
    plain = kci.table(kci.scan(kci.KCIConfig(grid=3, progress=False))["maps"])
    for p in params:
        d = [r for r in rows if r["parameter"] == p and r["default"]]
        assert len(d) == 1, p  # every sweep contains our default once
        assert d[0]["translational"]["with_iodr"] == pytest.approx(plain["translational"]["with_iodr"])
        assert d[0]["rotational"]["no_iodr"] == pytest.approx(plain["rotational"]["rotary_cannula_no_iodr"])
    # the IODR-only parameters leave the 7-DoF arm alone; the set-up ones move it
    for p in ("IODR bend [deg]", "bending plane about the incision-target line [deg]"):
        vals = {round(r["translational"]["no_iodr"], 12) for r in rows if r["parameter"] == p}
        assert len(vals) == 1
    assert len({round(r["translational"]["no_iodr"], 9) for r in rows if r["parameter"].startswith("incision")}) > 1
    md = (tmp_path / "k" / "kci.md").read_text()
    assert "## Sensitivity" in md and "## Against the paper" in md
    with pytest.raises(ValueError, match="pairing"):
        with kci._stewart_variant(pairing="crossed"):
            pass
    assert kin.HOME_LEG_LENGTH_M == saved[0]
