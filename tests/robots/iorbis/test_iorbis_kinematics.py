"""Paper kinematics of the iORBIS (Chen et al. 2021, eqs. 1-10)."""

import math

import numpy as np
import pytest

from vitreo.robots.iorbis import kinematics as kin

RNG = np.random.default_rng(1234)
ERROR_SETS = [kin.NO_ERRORS, kin.AssemblyErrors(phi=math.radians(2.0), delta=1.5e-3, epsilon=-2e-3),
              kin.AssemblyErrors(phi=math.radians(-3.0), delta=-3e-3, epsilon=3e-3)]


def random_q(n):
    return np.column_stack([RNG.uniform(-1.2, 1.2, n), RNG.uniform(-0.8, 0.8, n),
                            RNG.uniform(0.02, 0.17, n), RNG.uniform(-3, 3, n)])


def rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_fk_ik_round_trip_without_errors():
    q = random_q(500)
    q = q[np.abs(q[:, 2] - kin.L_P_M) > 1e-3]  # away from the d3 = l_p singularity
    p = kin.tip_position(q)
    for qi, pi in zip(q, p):
        sol = kin.inverse_kinematics(pi)
        np.testing.assert_allclose(kin.tip_position(sol), pi, atol=1e-12)
        np.testing.assert_allclose(sol, qi[:3], atol=1e-9)  # |theta1| < 90 deg: the paper's branch


def test_scalar_fast_paths_agree():
    for qi in random_q(50):
        np.testing.assert_allclose(kin.tip_position_nominal(*qi[:3]), kin.tip_position(qi), atol=1e-15)
        p = kin.tip_position(qi)
        np.testing.assert_allclose(kin.inverse_kinematics_scalar(*p), kin.inverse_kinematics(p), atol=1e-12)


@pytest.mark.parametrize("err", ERROR_SETS)
def test_jacobian_matches_finite_differences(err):
    eps = 1e-7
    for qi in random_q(100):
        jac = kin.jacobian(qi, err)
        num = np.zeros((3, 3))
        for j in range(3):
            dq = np.zeros(4)
            dq[j] = eps
            num[:, j] = (kin.tip_position(qi + dq, err) - kin.tip_position(qi - dq, err)) / (2 * eps)
        np.testing.assert_allclose(jac, num, atol=1e-7)


def test_rotation_is_roll_pitch_then_tool_frame():
    """Eq. (1)'s rotation equals Rx(theta1) Ry(theta2) Ry(pi) Rz(theta4): the structure the MJCF uses."""
    for qi in random_q(50):
        expected = rx(qi[0]) @ ry(qi[1]) @ ry(math.pi) @ rz(qi[3])
        np.testing.assert_allclose(kin.tool_rotation(qi), expected, atol=1e-12)
        np.testing.assert_allclose(kin.tool_rotation(qi)[:, 2], kin.tool_axis(qi), atol=1e-12)


def test_errors_do_not_change_attitude_but_move_the_centreline():
    q = random_q(20)
    err = ERROR_SETS[1]
    np.testing.assert_allclose(kin.forward_kinematics(q, err)[..., :3, :3], kin.forward_kinematics(q)[..., :3, :3])
    assert np.all(kin.rcm_offset(q) < 1e-12)  # exact mechanical RCM without errors
    assert np.all(kin.rcm_offset(q, err) > 1e-4)  # broken by the assembly errors


def test_singularities_are_reported():
    with pytest.raises(kin.SingularityError, match="RCM"):
        kin.inverse_kinematics(np.zeros(3))
    with pytest.raises(kin.SingularityError, match="theta2"):
        kin.inverse_kinematics(np.array([0.01, 0.0, 0.0]))
    # det(J) vanishes at the singular configurations of eq. (10)
    for q in ([0.3, math.pi / 2, 0.1, 0.0], [0.3, 0.2, kin.L_P_M, 0.0]):
        assert abs(np.linalg.det(kin.jacobian(np.array(q)))) < 1e-12
    assert abs(np.linalg.det(kin.jacobian(np.array([0.3, 0.2, 0.1, 0.0])))) > 1e-6
