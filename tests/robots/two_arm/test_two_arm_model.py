"""The two-arm MuJoCo model against the closed-form kinematics (Wei et al. 2007), and its physics."""

import math

import mujoco
import numpy as np
import pytest

from vitreo.robots.two_arm import kinematics as kin
from vitreo.robots.two_arm import model as tm

CFG = tm.TwoArmConfig()
MODEL = tm.build_model(CFG)
RNG = np.random.default_rng(11)


def test_model_has_named_elements_home_key_and_microscope():
    m = MODEL
    assert m.key("home").id >= 0 and m.camera("microscope").id >= 0
    for i in range(2):
        for n in (*tm.PLATFORM_JOINTS, "roll", "bend"):
            assert m.actuator(f"arm{i}_{n}").id >= 0
        assert m.site(f"arm{i}_tip").id >= 0 and m.site(f"trocar{i}").id >= 0
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_step(m, d, nstep=500)
    assert d.warning.number.sum() == 0  # the home pose is at rest: no warnings, nothing moves
    lat = [d.qpos[m.joint(f"trocar{i}_lat_x").qposadr[0]] for i in range(2)]
    assert max(abs(x) for x in lat) < 1e-6


@pytest.mark.parametrize("arm", [0, 1])
def test_mujoco_forward_kinematics_matches_the_closed_form(arm):
    d = mujoco.MjData(MODEL)
    g = CFG.setup.arms[arm]
    p0, r0 = g.home_platform()
    for _ in range(10):
        p = p0 + RNG.uniform(-5e-3, 5e-3, 3)
        r = kin.rotvec_to_matrix(RNG.uniform(-0.15, 0.15, 3)) @ r0
        q_s = np.array([RNG.uniform(-3, 3), RNG.uniform(0.0, math.pi / 2)])
        mujoco.mj_resetDataKeyframe(MODEL, d, MODEL.key("home").id)
        tm.set_arm_state(MODEL, d, CFG, arm, p, r, q_s)
        mujoco.mj_kinematics(MODEL, d)
        f = kin.arm_frames(g, p, r, q_s)
        a = f"arm{arm}"
        np.testing.assert_allclose(d.site(f"{a}_q").xpos, f.q, atol=1e-12)
        np.testing.assert_allclose(d.site(f"{a}_n").xpos, f.n, atol=1e-12)
        np.testing.assert_allclose(d.site(f"{a}_tip").xpos, f.g, atol=1e-9)  # cubic chord series: < 1 nm
        np.testing.assert_allclose(d.site(f"{a}_tip").xmat.reshape(3, 3)[:, 2], f.r_g[:, 2], atol=1e-12)
        legs = [np.linalg.norm(d.site(f"{a}_plat_joint{j}").xpos - d.site(f"{a}_base_joint{j}").xpos) for j in range(6)]
        np.testing.assert_allclose(legs, kin.stewart_inverse_kinematics(g, p, r), atol=1e-12)


def test_bending_the_tube_in_the_simulation_follows_the_constant_curvature_arc():
    m = MODEL
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    d.ctrl[m.actuator("arm0_bend").id] = math.radians(30.0) / (2 * tm.N_TUBE_LINKS)  # +30 deg/s of bend
    mujoco.mj_step(m, d, nstep=round(0.5 / m.opt.timestep))  # for 0.5 s
    d.ctrl[:] = 0.0
    mujoco.mj_step(m, d, nstep=round(0.2 / m.opt.timestep))
    beta = d.qpos[m.joint("arm0_bend").qposadr[0]]
    bend = beta * 2 * tm.N_TUBE_LINKS
    assert math.degrees(bend) == pytest.approx(45.0 + 15.0, abs=0.5)
    n = d.site("arm0_n").xpos
    r_n = d.xmat[m.body("arm0_tool").id].reshape(3, 3)
    expected = n + r_n @ kin.iodr_tip_offset(bend)
    assert np.linalg.norm(d.site("arm0_tip").xpos - expected) < 2e-6  # equality constraints hold to ~um


def test_pushing_a_cannula_sideways_turns_the_eye_through_the_incision():
    m = MODEL
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    d.ctrl[m.actuator("arm0_py").id] = 2e-3  # platform of arm 1 moves 2 mm/s along y_B
    mujoco.mj_step(m, d, nstep=round(0.3 / m.opt.timestep))  # 0.3 s
    quat = d.qpos[m.joint("eye_ball").qposadr[0]:][:4]
    angle = 2 * math.acos(min(1.0, abs(quat[0])))
    lq = m.joint("trocar0_lat_x").qposadr[0]
    offset = math.hypot(d.qpos[lq], d.qpos[lq + 1])
    force = CFG.eye.sclera_stiffness_n_per_m * offset
    # the eye turned; the scleral force's moment arm is at most the eye radius, so the force must at least
    # match the orbit's restoring torque (more: the other cannula holds the eye too)
    assert math.degrees(angle) > 0.5
    torque_orbit = CFG.eye.stiffness_nm_per_rad * angle
    assert force * CFG.eye.radius_m > 0.7 * torque_orbit
