"""TUM micromanipulator kinematics (inferred geometry; Nasseri et al. eqs. 1-9) against MuJoCo's own
forward kinematics of the compiled model and against finite differences."""

import math

import mujoco
import numpy as np
import pytest

from vitreo.robots.tum import kinematics as kin
from vitreo.robots.tum import model as tm

RNG = np.random.default_rng(2024)


def random_q(n, span=kin.TRAVEL_M):
    return RNG.uniform(-span, span, (n, 5))


@pytest.fixture(scope="module")
def scene():
    cfg = tm.TumConfig(tilt_deg=20.0)
    model = tm.build_model(cfg)
    return cfg, tm.placement(cfg), model, mujoco.MjData(model)


def _set(model, data, q):
    data.qpos[model.joint("a_slide").qposadr[0]:model.joint("a_slide").qposadr[0] + 5] = tm.joints_from_actuators(q)
    mujoco.mj_forward(model, data)


def test_fk_matches_mujoco(scene):
    _, pl, model, data = scene
    tip_site, p5_site, tool = model.site("tool_tip").id, model.site("p5").id, model.body("tool").id
    for q in random_q(40):
        _set(model, data, q)
        np.testing.assert_allclose(data.actuator_length, q, atol=1e-12)  # the tendons are q1..q5
        np.testing.assert_allclose(data.site_xpos[tip_site], pl.to_world(kin.tip(q)), atol=1e-12)
        np.testing.assert_allclose(data.site_xpos[p5_site], pl.to_world(kin.p5(q)), atol=1e-12)
        axis_w = data.xmat[tool].reshape(3, 3)[:, 2]  # the tool's z: along the shaft towards the tip
        np.testing.assert_allclose(axis_w, pl.r_wb @ kin.tool_axis(q), atol=1e-12)
        np.testing.assert_allclose(data.site_xpos[model.site("stage_b_pivot").id],
                                   pl.to_world(kin.stage_b_origin(q)), atol=1e-12)


def test_jacobians_match_mujoco(scene):
    _, pl, model, data = scene
    j0 = model.joint("a_slide").dofadr[0]
    # d joints / d q: the (linear) inverse of the tendons
    dj_dq = np.stack([tm.joints_from_actuators(np.eye(5)[i]) for i in range(5)], axis=-1)
    jacp = np.zeros((3, model.nv))
    for q in random_q(20):
        _set(model, data, q)
        for site, fn in (("tool_tip", kin.jacobian_tip), ("p5", kin.jacobian_p5)):
            mujoco.mj_jacSite(model, data, jacp, None, model.site(site).id)
            np.testing.assert_allclose(jacp[:, j0:j0 + 5] @ dj_dq, pl.r_wb @ fn(q), atol=1e-12)


@pytest.mark.parametrize("fn, jac", [(kin.p5, kin.jacobian_p5), (kin.tip, kin.jacobian_tip),
                                     (kin.task, kin.task_jacobian)])
def test_jacobians_match_finite_differences(fn, jac):
    q = random_q(30)
    eps = 1e-7
    num = np.stack([(fn(q + eps * e) - fn(q - eps * e)) / (2 * eps) for e in np.eye(5)], axis=-1)
    np.testing.assert_allclose(jac(q), num, atol=1e-8)


def test_rcm_and_extended_jacobians_match_finite_differences():
    q = random_q(30)
    lam = RNG.uniform(0.1, 0.9, 30)
    x = np.concatenate([q, lam[:, None]], axis=1)
    eps = 1e-7

    def ext(x):
        return np.concatenate([kin.task(x[:, :5]), kin.rcm_point(x[:, :5], x[:, 5])], axis=-1)

    num_rcm = np.stack([(kin.rcm_point((x + eps * e)[:, :5], (x + eps * e)[:, 5]) -
                         kin.rcm_point((x - eps * e)[:, :5], (x - eps * e)[:, 5])) / (2 * eps)
                        for e in np.eye(6)], axis=-1)
    np.testing.assert_allclose(kin.rcm_jacobian(q, lam), num_rcm, atol=1e-8)
    num_ext = np.stack([(ext(x + eps * e) - ext(x - eps * e)) / (2 * eps) for e in np.eye(6)], axis=-1)
    jext = kin.extended_jacobian(q, lam)
    assert jext.shape == (30, 6, 6)
    np.testing.assert_allclose(jext, num_ext, atol=1e-8)
    np.testing.assert_array_equal(jext[:, :3, 5], 0.0)  # eq. (9): the task does not depend on lambda


def test_rcm_point_lies_on_the_axis_between_p5_and_tip():
    q = random_q(50)
    lam = RNG.uniform(0, 1, 50)
    p = kin.rcm_point(q, lam)
    np.testing.assert_allclose(kin.rcm_distance(q, p), 0.0, atol=1e-15)
    np.testing.assert_allclose(kin.lambda_of_point(q, p), lam, atol=1e-12)


def test_rcm_inverse_kinematics_round_trip():
    q = random_q(200)
    lam = RNG.uniform(0.2, 0.8, 200)
    sol = kin.rcm_inverse_kinematics(kin.rcm_point(q, lam), kin.tip(q))
    np.testing.assert_allclose(sol, q, atol=1e-12)
    with pytest.raises(ValueError, match="coincides"):
        kin.rcm_inverse_kinematics(np.zeros(3), np.zeros(3))


def test_angles_and_axis_round_trip():
    phi, psi = RNG.uniform(-1.2, 1.2, 100), RNG.uniform(-1.2, 1.2, 100)
    u = kin.axis_from_angles(phi, psi)
    np.testing.assert_allclose(np.linalg.norm(u, axis=-1), 1.0)
    p2, s2 = kin.angles_from_axis(u)
    np.testing.assert_allclose(p2, phi, atol=1e-12)
    np.testing.assert_allclose(s2, psi, atol=1e-12)


def test_translation_cube_and_base_tilt():
    # common mode of each pair translates without turning the tool; q5 moves along it: the 30 mm cube
    q0 = np.zeros(5)
    for q, d in (([1, 1, 0, 0, 0], [0, 1, 0]), ([0, 0, 1, 1, 0], [0, 0, 1]), ([0, 0, 0, 0, 1], [-1, 0, 0])):
        dq = kin.TRAVEL_M * np.array(q, dtype=float)
        np.testing.assert_allclose(kin.tip(q0 + dq) - kin.tip(q0), kin.TRAVEL_M * np.array(d), atol=1e-15)
        np.testing.assert_allclose(kin.tool_axis(q0 + dq), kin.tool_axis(q0), atol=1e-15)
    for tilt in (0.0, 10.0, 30.0):
        r = kin.base_rotation_world(math.radians(tilt))
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(r) == pytest.approx(1.0)
        down = r @ kin.tool_axis(q0)  # the untilted tool points down; the tilt leans it towards -y
        assert down[2] == pytest.approx(-math.cos(math.radians(tilt)))
        assert down[1] == pytest.approx(-math.sin(math.radians(tilt)))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="5 entries"):
        kin.tip(np.zeros(4))
