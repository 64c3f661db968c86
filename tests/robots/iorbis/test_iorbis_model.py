"""The compiled iORBIS model agrees with the paper's kinematics and enforces Table 4."""

import math

import mujoco
import numpy as np
import pytest

from vitreo.robots.iorbis import kinematics as kin
from vitreo.robots.iorbis import model as im

ERRORS = [kin.NO_ERRORS, kin.AssemblyErrors(phi=math.radians(1.5), delta=2e-3, epsilon=-1e-3)]


@pytest.mark.parametrize("err", ERRORS)
def test_mujoco_fk_equals_paper_fk(err):
    m = im.build_model(im.IorbisConfig(errors=err))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(7)
    qadr = [m.joint(n).qposadr[0] for n in kin.JOINT_NAMES]
    for _ in range(200):
        q = np.array([rng.uniform(-2.4, 2.3), rng.uniform(-0.8, 0.8), rng.uniform(0.02, 0.17), rng.uniform(-6, 6)])
        d.qpos[:] = m.qpos0
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        rcm = d.site("rcm").xpos
        np.testing.assert_allclose(d.site("tool_tip").xpos - rcm, kin.tip_position(q, err), atol=1e-12)
        np.testing.assert_allclose(d.body("tool").xmat.reshape(3, 3), kin.tool_rotation(q), atol=1e-12)


def test_home_keyframe_puts_the_rcm_at_the_trocar_and_holds_still():
    m = im.build_model()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.site("rcm").xpos, d.site("trocar0").xpos, atol=1e-12)
    tip0 = d.site("tool_tip").xpos.copy()
    depth = np.linalg.norm(tip0 - d.site("trocar0").xpos)
    assert depth == pytest.approx(im.HOME_DEPTH_M)
    mujoco.mj_step(m, d, nstep=2000)
    assert int(d.warning.number.sum()) == 0
    np.testing.assert_allclose(d.site("tool_tip").xpos, tip0, atol=1e-9)


def test_table4_limits_and_speeds_are_enforced_by_the_actuators():
    m = im.build_model()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    # detach the eye so the stage and tool can move freely in this test
    d.eq_active[:] = 0
    names = kin.JOINT_NAMES
    ids = [m.actuator(n).id for n in names]
    d.ctrl[ids] = 100.0  # far above the maximum speed: clamped by ctrlrange
    q_prev = np.array([d.joint(n).qpos[0] for n in names])
    peak = np.zeros(4)
    for _ in range(4000):
        mujoco.mj_step(m, d)
        peak = np.maximum(peak, np.abs([d.joint(n).qvel[0] for n in names]))
    vmax = np.array([kin.MAX_SPEED[n] for n in names])
    # the set-point moves at exactly the clamped speed; the servoed joint follows it, with < 1 % of
    # transient overshoot from the coupling of the four joints moving at once
    assert np.all(peak <= vmax * 1.01)
    assert np.all(peak >= vmax * 0.95)
    q = np.array([d.joint(n).qpos[0] for n in names])
    # after 4 s at full speed theta2 and d3 sit at their upper limits
    assert q[1] == pytest.approx(kin.JOINT_LIMITS["theta2"][1], abs=2e-3)
    assert q[2] == pytest.approx(kin.JOINT_LIMITS["d3"][1], abs=1e-4)
    assert q[0] > q_prev[0] and q[3] > q_prev[3]


def test_reaching_scene_is_the_same_without_gravity_and_with_the_stage_locked():
    """The reach env leaves gravity out and locks the stage (IorbisConfig): both must change nothing. The
    same joint commands on the full scene (stage joints held by their servos, gravity on) and on the
    lean one give the same tool-tip path and the same scleral deflection."""
    import mujoco

    paths = []
    for cfg in (im.IorbisConfig(), im.IorbisConfig(stage_locked=True, gravity=False)):
        m = im.build_model(cfg)
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
        tip, lat = m.site("tool_tip").id, m.joint("trocar0_lat_x").qposadr[0]
        out = []
        for k in range(400):
            d.ctrl[:4] = [0.2 * np.sin(k / 40), -0.15, 1e-3 * np.cos(k / 30), 0.1]  # theta1, theta2, d3, theta4
            mujoco.mj_step(m, d, nstep=5)
            out.append([*d.site_xpos[tip], d.qpos[lat], d.qpos[lat + 1]])
        paths.append(np.array(out))
    assert np.ptp(paths[0][:, :3], axis=0).max() > 1e-3  # the tip really moved (by millimetres)
    # within 5 um: the full scene's stage servos give a little under the tool's reaction (measured 2.9 um)
    np.testing.assert_allclose(paths[1][:, :3], paths[0][:, :3], atol=5e-6)
    np.testing.assert_allclose(paths[1][:, 3:], paths[0][:, 3:], atol=5e-6)
