"""The eye: retinal geometry and the scleral interaction in MuJoCo."""

import math

import mujoco
import numpy as np
import pytest

from vitreo import eye as eyemod
from vitreo.robots.iorbis import model as im

EYE = eyemod.EyeParams()


def test_retina_points_round_trip():
    th = np.linspace(0, 1.5, 20)
    ph = np.linspace(-3, 3, 20)
    p = eyemod.retina_point(EYE, th, ph)
    np.testing.assert_allclose(np.linalg.norm(p, axis=-1), EYE.retina_radius_m)
    th2, ph2 = eyemod.retina_angles(p)
    np.testing.assert_allclose(th2, th, atol=1e-12)
    np.testing.assert_allclose(ph2[1:], ph[1:], atol=1e-12)


def test_visibility_through_the_pupil():
    pole = eyemod.retina_point(EYE, 0.0, 0.0)
    equator = eyemod.retina_point(EYE, math.pi / 2, 0.3)
    assert eyemod.is_visible(EYE, pole)
    assert not eyemod.is_visible(EYE, equator)
    # the boundary of visibility (telecentric view) is where the retina's radius from the axis equals
    # the cornea's radius
    th_edge = math.asin(EYE.cornea_radius_m / EYE.retina_radius_m)
    assert eyemod.is_visible(EYE, eyemod.retina_point(EYE, th_edge - 1e-3, 1.0))
    assert not eyemod.is_visible(EYE, eyemod.retina_point(EYE, th_edge + 1e-3, 1.0))
    # lines of sight converging on a microscope at a finite distance pass the pupil closer to the axis,
    # so they reach further into the periphery than the telecentric view
    p = eyemod.retina_point(EYE, th_edge + 0.05, 0.0)
    assert not eyemod.is_visible(EYE, p) and eyemod.is_visible(EYE, p, microscope_distance_m=0.05)
    with pytest.raises(ValueError, match="above the limbus"):
        eyemod.is_visible(EYE, p, microscope_distance_m=0.005)


def test_visible_grid_is_fixed_and_visible():
    g1, g2 = eyemod.visible_target_grid(EYE), eyemod.visible_target_grid(EYE)
    np.testing.assert_array_equal(g1, g2)
    assert len(g1) > 50
    assert eyemod.is_visible(EYE, g1).all()


def test_target_sampling_patch():
    rng = np.random.default_rng(0)
    pts = eyemod.sample_retinal_targets(EYE, rng, 500, math.radians(20))
    th, _ = eyemod.retina_angles(pts)
    assert th.max() <= math.radians(20) + 1e-9
    assert th.max() > math.radians(18)  # the whole patch is used
    assert eyemod.is_visible(EYE, pts).all()
    # uniform by area: half the points within the cap of half the area
    half = math.acos((1 + math.cos(math.radians(20))) / 2)
    assert 0.4 < np.mean(th < half) < 0.6


def test_trocar_is_behind_the_limbus_on_the_sclera():
    tro = EYE.trocar_positions()[0]
    assert np.linalg.norm(tro) == pytest.approx(EYE.radius_m)
    polar = math.acos(tro[2] / EYE.radius_m)
    arc_behind_limbus = (polar - EYE.limbus_polar_rad) * EYE.radius_m
    assert 3.5e-3 <= arc_behind_limbus + 1e-12 <= 4e-3


def test_eye_inertia_and_orbit():
    m = im.build_model()
    j = m.joint("eye_ball")
    assert m.jnt_stiffness[j.id] == pytest.approx(EYE.stiffness_nm_per_rad)
    assert m.dof_damping[j.dofadr[0]] == pytest.approx(EYE.damping_nms_per_rad)
    assert 3e-7 <= m.body("eye").inertia[0] <= 5e-7  # DESIGN.md: 3-5e-7 kg m^2


def test_broken_rcm_rotates_the_eye_and_shows_as_scleral_force():
    """Move the stage 1 mm sideways with the tool inserted: the sclera pushes back with ~k * offset and
    the eye rotates until the orbital torque balances the scleral force's moment."""
    m = im.build_model()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    ax = m.actuator("stage_x").id
    d.act[ax] += 1e-3  # command the stage 1 mm along +x (perpendicular to the tool, which lies in y-z)
    mujoco.mj_step(m, d, nstep=3000)
    assert int(d.warning.number.sum()) == 0
    lat = np.array([d.qpos[m.joint(n).qposadr[0]] for n in ("trocar0_lat_x", "trocar0_lat_y")])
    offset = np.linalg.norm(lat)
    force = EYE.sclera_stiffness_n_per_m * offset
    # geometric RCM error: distance from the eye's trocar to the tool axis
    tip = d.site("tool_tip").xpos
    axis = d.body("tool").xmat.reshape(3, 3)[:, 2]
    w = d.site("trocar0").xpos - tip
    rcm_err = np.linalg.norm(w - (w @ axis) * axis)
    assert rcm_err == pytest.approx(offset, rel=0.02)
    # the eye carried part of the displacement by rotating
    quat = d.qpos[:4]
    angle = 2 * math.acos(min(1.0, abs(quat[0])))
    assert angle > math.radians(0.5)
    assert 0.1e-3 < offset < 1e-3
    # torque balance on the eye: orbital stiffness * angle = force * lever arm (trocar at the radius,
    # force tangential)
    assert EYE.stiffness_nm_per_rad * angle == pytest.approx(force * EYE.radius_m, rel=0.1)
    # the force MuJoCo applies through the lateral slides is the scleral stiffness times the offset:
    # 130 mN per mm of RCM error, in the 100-150 mN range measured ex vivo
    dofs = [m.joint(n).dofadr[0] for n in ("trocar0_lat_x", "trocar0_lat_y")]
    applied = np.linalg.norm(d.qfrc_passive[dofs])
    assert applied == pytest.approx(force, rel=0.02)
    assert applied / (offset * 1e3) * 1e3 == pytest.approx(130.0, rel=0.02)  # mN per mm
