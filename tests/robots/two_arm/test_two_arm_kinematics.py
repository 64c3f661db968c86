"""Kinematics of the two-arm Stewart-Gough + IODR robot (Wei et al. 2007, eqs. 1-40) against finite
differences of the closed-form poses."""

import math

import numpy as np
import pytest

from vitreo import eye as eyemod
from vitreo.robots.two_arm import kinematics as kin

RNG = np.random.default_rng(7)
EYE = eyemod.EyeParams(radius_m=eyemod.EYE_RADIUS_WEI_M, trocar_behind_limbus_m=kin.INCISION_BEHIND_LIMBUS_M,
                       trocar_azimuths_rad=kin.INCISION_AZIMUTHS_RAD)
SETUP = kin.two_arm_setup(EYE.trocar_positions(), EYE.retina_radius_m)
EPS = 1e-7


def random_pose(geom, scale=1.0):
    p0, r0 = geom.home_platform()
    p = p0 + RNG.uniform(-4e-3, 4e-3, 3) * scale
    r = kin.rotvec_to_matrix(RNG.uniform(-0.1, 0.1, 3) * scale) @ r0
    q_s = np.array([RNG.uniform(-3, 3), RNG.uniform(0.1, 1.4)])
    return p, r, q_s


def test_stewart_geometry_follows_section_ii_c():
    base, plat = kin.stewart_joint_points()
    np.testing.assert_allclose(np.linalg.norm(base, axis=1), 42e-3)
    np.testing.assert_allclose(np.linalg.norm(plat, axis=1), 30e-3)
    ang = lambda v: math.degrees(math.atan2(v[1], v[0]))  # noqa: E731
    assert ang(base[1]) - ang(base[0]) == pytest.approx(40.0)
    assert ang(plat[2]) - ang(plat[1]) == pytest.approx(20.0)
    np.testing.assert_allclose(kin.LEG_STROKE_M * 1e3, [34, 21, 40, 41, 27, 37])
    geom = SETUP.arms[0]
    legs = kin.stewart_inverse_kinematics(geom, *geom.home_platform())
    np.testing.assert_allclose(legs, kin.HOME_LEG_LENGTH_M, atol=1e-15)
    assert np.all(legs > kin.LEG_MIN_M) and np.all(legs < kin.LEG_MAX_M)


def test_stewart_forward_inverse_round_trip_and_jacobian():
    geom = SETUP.arms[1]
    for _ in range(20):
        p, r, _ = random_pose(geom)
        legs = kin.stewart_inverse_kinematics(geom, p, r)
        p2, r2 = kin.stewart_forward_kinematics(geom, legs, *geom.home_platform())
        np.testing.assert_allclose(p2, p, atol=1e-12)
        np.testing.assert_allclose(r2, r, atol=1e-10)
        jp = kin.stewart_jacobian(geom, p, r)  # eq. (1): q' = J_P x'
        num = np.zeros((6, 6))
        for k in range(6):
            dx = np.zeros(6)
            dx[k] = EPS
            num[:, k] = (kin.stewart_inverse_kinematics(geom, p + dx[:3], kin.rotvec_to_matrix(dx[3:]) @ r) - legs) / EPS
        np.testing.assert_allclose(jp, num, atol=2e-6)


def _fd_twist(f0, f1, eps=EPS):
    return np.concatenate([(f1.g - f0.g) / eps, kin.matrix_to_rotvec(f1.r_g @ f0.r_g.T) / eps])


@pytest.mark.parametrize("arm", [0, 1])
def test_hybrid_jacobian_matches_finite_differences(arm):
    geom = SETUP.arms[arm]
    for _ in range(15):
        p, r, q_s = random_pose(geom)
        legs = kin.stewart_inverse_kinematics(geom, p, r)
        j_h = kin.hybrid_jacobian(geom, p, r, q_s)  # eq. (13)
        f0 = kin.arm_frames(geom, p, r, q_s)
        num = np.zeros((6, 8))
        for k in range(8):
            dl, dq = np.zeros(6), q_s.copy()
            if k < 6:
                dl[k] = EPS
            else:
                dq[k - 6] += EPS
            p2, r2 = kin.stewart_forward_kinematics(geom, legs + dl, p, r)
            num[:, k] = _fd_twist(f0, kin.arm_frames(geom, p2, r2, dq))
        np.testing.assert_allclose(j_h, num, atol=1e-4 * np.abs(j_h).max())


def test_straight_cannula_jacobian_matches_finite_differences():
    geom = SETUP.arms[0]
    p, r, _ = random_pose(geom)
    legs = kin.stewart_inverse_kinematics(geom, p, r)
    j7 = kin.straight_cannula_jacobian(geom, p, r)
    f0 = kin.arm_frames(geom, p, r, None)
    for k in range(6):
        dl = np.zeros(6)
        dl[k] = EPS
        f1 = kin.arm_frames(geom, *kin.stewart_forward_kinematics(geom, legs + dl, p, r), None)
        num = np.concatenate([(f1.n - f0.n) / EPS, kin.matrix_to_rotvec(f1.r_q @ f0.r_q.T) / EPS])
        np.testing.assert_allclose(j7[:, k], num, atol=1e-4 * np.abs(j7).max())
    np.testing.assert_allclose(j7[:3, 6], 0.0)  # spinning a straight cannula does not move its tip
    np.testing.assert_allclose(j7[3:, 6], f0.r_q[:, 2])


def test_iodr_tip_is_the_constant_curvature_arc():
    for bend in (0.0, 0.3, math.pi / 2):
        off = kin.iodr_tip_offset(bend, 5e-3)
        centre = np.array([5e-3, 0, 0])  # centre of curvature on x_N
        assert np.linalg.norm(off - centre) == pytest.approx(5e-3)
        assert math.atan2(off[2], 5e-3 - off[0]) == pytest.approx(bend)  # arc length r * bend


def test_eye_rpy_rates_and_relative_twist():
    a = RNG.uniform(-0.4, 0.4, 3)
    rates = RNG.uniform(-1, 1, 3)
    r0 = kin.eye_rotation_rpy(*a)
    r1 = kin.eye_rotation_rpy(*(a + EPS * rates))
    w_num = kin.matrix_to_rotvec(r1 @ r0.T) / EPS
    np.testing.assert_allclose(kin.eye_rpy_rate_matrix(*a) @ rates, w_num, atol=1e-6)
    np.testing.assert_allclose(kin.eye_rpy_rate_matrix(0, 0, 0), np.eye(3))

    # eq. (20): the tool tip moving with the eye has zero twist relative to the retinal point
    geom = SETUP.arms[0]
    p, r, q_s = random_pose(geom)
    j_h = kin.hybrid_jacobian(geom, p, r, q_s)
    t = kin.arm_frames(geom, p, r, q_s).g  # a retinal point under the tip
    w_e = RNG.uniform(-0.5, 0.5, 3)
    twist_rigid = kin.eye_twist_matrix(t) @ w_e  # the twist of a frame glued to the eye at t
    qd = np.linalg.lstsq(j_h, twist_rigid, rcond=None)[0]
    np.testing.assert_allclose(kin.relative_twist(j_h, qd, t, w_e), 0.0, atol=1e-10)
    np.testing.assert_allclose(twist_rigid[:3], np.cross(w_e, t))  # eq. (15)


def test_five_dof_matrix_gives_euler_rates():
    for _ in range(10):
        z = RNG.normal(size=3)
        z /= np.linalg.norm(z)
        w = RNG.normal(size=3)
        v = RNG.normal(size=3)
        k = kin.five_dof_matrix(z)  # eqs. (37)-(40)
        x5 = k @ np.concatenate([v, w])
        np.testing.assert_allclose(x5[:3], v)
        z1 = kin.rotvec_to_matrix(w * EPS) @ z
        phi0, th0 = kin.zyz_angles_of_axis(z)
        phi1, th1 = kin.zyz_angles_of_axis(z1)
        np.testing.assert_allclose(x5[3:], [(phi1 - phi0) / EPS, (th1 - th0) / EPS], atol=1e-5)


def test_incision_constraint_and_unified_system_hold_the_rcm_while_the_eye_turns():
    arms = [(g, *g.home_platform(), q) for g, q in zip(SETUP.arms, SETUP.home_q_s)]
    m = SETUP.incisions
    targets = [kin.arm_frames(g, p, r, q).g for g, p, r, q in arms]
    lhs, rhs = kin.unified_system(arms, targets, list(m))
    assert lhs.shape == (14, 16) and rhs.shape == (14, 13)
    w_e = np.array([0.2, -0.1, 0.05])  # rad/s
    b = rhs @ np.concatenate([np.zeros(10), w_e])  # tools fixed relative to the retina, eye turning
    qd = kin.solve_rates(lhs, b, damping=0.0)
    np.testing.assert_allclose(lhs @ qd, b, atol=1e-9)
    # integrate a small step: tips follow the rotated targets, cannulas pass through the rotated incisions
    dt = 1e-5
    rot = kin.rotvec_to_matrix(w_e * dt)
    for i, (g, p, r, q) in enumerate(arms):
        legs = kin.stewart_inverse_kinematics(g, p, r) + qd[8 * i:8 * i + 6] * dt
        p2, r2 = kin.stewart_forward_kinematics(g, legs, p, r)
        f2 = kin.arm_frames(g, p2, r2, q + qd[8 * i + 6:8 * i + 8] * dt)
        assert np.linalg.norm(f2.g - rot @ targets[i]) < 1e-3 * np.linalg.norm(np.cross(w_e, targets[i])) * dt * 10
        z = f2.r_q[:, 2]
        w = rot @ m[i] - f2.q
        off = np.linalg.norm(w - z * (w @ z))
        assert off < 1e-11  # second order in dt: the RCM holds
    # the constraint rows alone: F_i gives the velocity of the cannula point at the incision
    g, p, r, _ = arms[0]
    gf, gm = kin.incision_constraint(g, p, r, m[0])
    assert gf.shape == (2, 8) and gm.shape == (2, 3)
    legs = kin.stewart_inverse_kinematics(g, p, r)
    dl = RNG.normal(size=6) * EPS
    p2, r2 = kin.stewart_forward_kinematics(g, legs + dl, p, r)
    f0, f1 = kin.arm_frames(g, p, r, None), kin.arm_frames(g, p2, r2, None)
    s = float((m[0] - f0.q) @ f0.r_q[:, 2])  # material point of the cannula at the incision
    v_num = ((f1.q + f1.r_q[:, 2] * s) - (f0.q + f0.r_q[:, 2] * s)) / EPS
    qd = np.concatenate([dl / EPS, [0.3, 0.2]])
    np.testing.assert_allclose(kin.needle_point_matrix(g, p, r, f0.q + f0.r_q[:, 2] * s) @ qd, v_num,
                               atol=1e-5 * np.abs(v_num).max())


def test_setup_puts_each_iodr_on_its_setup_target():
    for i, g in enumerate(SETUP.arms):
        f = kin.arm_frames(g, *g.home_platform(), SETUP.home_q_s[i])
        np.testing.assert_allclose(f.g, SETUP.setup_targets[i], atol=1e-12)
        z = f.r_q[:, 2]
        w = SETUP.incisions[i] - f.q
        assert np.linalg.norm(w - z * (w @ z)) < 1e-12  # the cannula passes through the incision
        assert g.base_rot[:, 0] @ [0, 0, 1] == pytest.approx(1.0)  # x_B parallel to z_W: placed sideways
        assert abs(g.base_rot[2, 2]) < 1e-12  # base normal horizontal


def test_kci_basics():
    assert kin.kci(np.diag([2.0, 1.0, 0.5])) == pytest.approx(0.25)
    assert kin.kci(np.eye(3)) == pytest.approx(1.0)
    j = RNG.normal(size=(6, 8))
    jt, jr = kin.normalized_sub_jacobians_8dof(j, 0.04, 0.005)
    np.testing.assert_allclose(jt[:, 6:], j[:3, 6:] / 0.005)
    np.testing.assert_allclose(jr[:, :6], j[3:, :6] * 0.04)
    with pytest.raises(ValueError, match="axis"):
        kin.rot("w", 0.1)


def test_trocar_offsets_produce_the_holding_torque_and_resolved_rates_prescribe_joints():
    arms = [(g, *g.home_platform(), q) for g, q in zip(SETUP.arms, SETUP.home_q_s)]
    r_q = [kin.arm_frames(g, p, r, None).r_q for g, p, r, _ in arms]
    tau = np.array([3e-4, -5e-4, 1e-4])
    offs = kin.trocar_offsets_for_torque(r_q, SETUP.incisions, tau, 130.0)
    np.testing.assert_allclose(sum(np.cross(m, 130.0 * d) for m, d in zip(SETUP.incisions, offs)), tau, atol=1e-12)
    for d, rq in zip(offs, r_q):
        assert abs(d @ rq[:, 2]) < 1e-15  # perpendicular to the cannula
    # the balanced split: the same torque, a smaller larger offset, the difference internal (no torque)
    bal = kin.trocar_offsets_for_torque(r_q, SETUP.incisions, tau, 130.0, balanced=True)
    np.testing.assert_allclose(sum(np.cross(m, 130.0 * d) for m, d in zip(SETUP.incisions, bal)), tau, atol=1e-12)
    assert max(np.linalg.norm(bal, axis=1)) < max(np.linalg.norm(offs, axis=1)) - 1e-6
    for d, rq in zip(bal, r_q):
        assert abs(d @ rq[:, 2]) < 1e-15
    tw = np.zeros((2, 6))
    tw[0, :3] = [1e-3, 0, -1e-3]
    rw = np.array([1.0] * 3 + [1e-4] * 2 + [1.0] * 3 + [1e-4] * 2 + [10.0] * 4)  # orientations left free
    qd = kin.resolved_rates(arms, SETUP.incisions, tw, np.zeros(3), np.zeros((2, 3)), rw, prescribed={7: 0.1})
    assert qd[7] == 0.1
    j_h = kin.hybrid_jacobian(*arms[0])
    np.testing.assert_allclose((j_h @ qd[:8])[:3], tw[0, :3], atol=1e-7)  # the tip moves as asked
    gf, _ = kin.incision_constraint(*arms[0][:3], SETUP.incisions[0])
    np.testing.assert_allclose(gf @ qd[:8], 0.0, atol=1e-8)  # ... with the cannula at its incision


def test_minimax_internal_force_minimises_the_larger_force():
    rng = np.random.default_rng(3)
    ts = np.linspace(-5.0, 5.0, 20001)
    for _ in range(20):
        f, n = rng.normal(size=4), rng.normal(size=4)
        n /= np.linalg.norm(n)
        g = f + kin.minimax_internal_force(f, n)
        scan = f[None] + ts[:, None] * n[None]
        best = np.min(np.maximum(np.linalg.norm(scan[:, :2], axis=1), np.linalg.norm(scan[:, 2:], axis=1)))
        assert max(np.linalg.norm(g[:2]), np.linalg.norm(g[2:])) <= best + 1e-9
