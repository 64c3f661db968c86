"""vitreo/ToolChange-iORBIS-v0: the instrument changer's physics, its faults, and the analytic expert."""

import math

import mujoco
import numpy as np
import pytest

import vitreo  # noqa: F401  (registers the ids)
from vitreo.robots.iorbis import kinematics as kin
from vitreo.envs import make
from vitreo.envs import tool_change as tc
from vitreo.policies import make_expert

ENV_ID = "vitreo/ToolChange-iORBIS-v0"
SEEDS = range(10)


def _clamp_holders(base):
    """For each instrument, the holders whose clamp weld MuJoCo has switched on (read from MjData)."""
    act = base.data.eq_active
    out = []
    for k in range(tc.N):
        hs = [h for h, ids in base._clamp.items() if act[ids[k]]]
        out.append(hs)
    return out


def _seat_distance(base, holder, k):
    d = base.data
    seat = base._ee_seat if holder == tc.EE else base._holder_seat[holder]
    return float(np.linalg.norm(d.site_xpos[seat] - d.site_xpos[base._inst_coupler[k]]))


def _rcm_mm(base, k):
    """Distance from the trocar to instrument k's shaft line, from MuJoCo's site and body frames."""
    d = base.data
    tip = d.site_xpos[base._inst_tip[k]]
    axis = d.xmat[base._inst_body[k]].reshape(3, 3)[:, 2]
    w = d.site_xpos[base._trocar_site] - tip
    return float(np.linalg.norm(w - (w @ axis) * axis)) * 1e3


@pytest.fixture(scope="module")
def expert_runs():
    """The analytic expert over 10 seeded changes, with per-step checks made from MuJoCo's own state."""
    env = make(ENV_ID)
    base = env.unwrapped
    expert = make_expert(ENV_ID, env)
    runs = []
    for seed in SEEDS:
        obs, info = env.reset(seed=seed)
        expert.reset(seed)
        start, req = base.start_instrument, base.requested_instrument
        rec = {"seed": seed, "start": start, "request": req, "task": base.task_string, "holders_ok": True,
               "max_seat_mm": 0.0, "rcm_inside_mm": [], "stage_moved_inserted_mm": 0.0, "max_speed_ratio": 0.0,
               "transfers": [], "was_out": False}
        stage_at = np.array([base.data.qpos[i] for i in base._sq])
        prev_holders = _clamp_holders(base)
        vmax = np.array([kin.MAX_SPEED[n] for n in kin.JOINT_NAMES] + [kin.STAGE_MAX_SPEED[n] for n in kin.STAGE_NAMES])
        steps = 0
        while True:
            obs, r, term, trunc, info = env.step(expert.act(obs))
            steps += 1
            holders = _clamp_holders(base)
            for k, hs in enumerate(holders):
                if len(hs) != 1:
                    rec["holders_ok"] = False
                else:
                    rec["max_seat_mm"] = max(rec["max_seat_mm"], _seat_distance(base, hs[0], k) * 1e3)
                if hs != prev_holders[k]:
                    rec["transfers"].append((k, prev_holders[k], hs))
            prev_holders = holders
            stage = np.array([base.data.qpos[i] for i in base._sq])
            if info["inserted"]:
                ee = base.ee_instrument()
                rec["rcm_inside_mm"].append(_rcm_mm(base, ee))
                rec["stage_moved_inserted_mm"] = max(rec["stage_moved_inserted_mm"],
                                                     float(np.linalg.norm(stage - stage_at)) * 1e3)
            else:
                rec["was_out"] = True
                stage_at = stage
            qd = np.array([base.data.qvel[i] for i in base._jv] + [base.data.qvel[i] for i in base._sv])
            rec["max_speed_ratio"] = max(rec["max_speed_ratio"], float(np.max(np.abs(qd) / vmax)))
            if term or trunc:
                break
        rec.update(success=info["is_success"], fault=info.get("fault"), time_s=steps * base.control_dt,
                   final_holders=_clamp_holders(base), final_tip_error_mm=info["tip_error_mm"])
        runs.append(rec)
    env.close()
    return runs


def test_expert_changes_the_instrument_on_every_seed_in_under_ten_seconds(expert_runs):
    for r in expert_runs:
        assert r["success"] and r["fault"] is None, r
        assert r["time_s"] < 10.0, r  # Chen et al. 2021, section 4.4: a change takes less than 10 s
        assert r["was_out"]  # the tool really left the eye
        # the requested instrument ends on the end effector, the start one back in its own holder
        assert r["final_holders"][r["request"]] == [tc.EE]
        assert r["final_holders"][r["start"]] == [r["start"]]
        assert r["final_tip_error_mm"] <= tc.SUCCESS_TIP_ERROR_MM
        assert r["task"] == f"change to instrument {r['request']}"
    assert {r["request"] for r in expert_runs} == {0, 1, 2}  # the seeds pick from every holder
    assert len({(r["start"], r["request"]) for r in expert_runs}) >= 3


def test_every_instrument_is_held_by_exactly_one_holder_and_never_dropped(expert_runs):
    for r in expert_runs:
        assert r["holders_ok"], r
        assert r["max_seat_mm"] < tc.HOLD_TOLERANCE_M * 1e3, r
        # exactly two hand-overs: the start instrument to the shelf, then the requested one to the robot
        assert [(k, before, after) for k, before, after in r["transfers"]] == [
            (r["start"], [tc.EE], [r["start"]]), (r["request"], [r["request"]], [tc.EE])]


def test_rcm_error_stays_within_0_05_mm_while_the_tool_is_inside(expert_runs):
    for r in expert_runs:
        assert len(r["rcm_inside_mm"]) > 50
        assert max(r["rcm_inside_mm"]) <= 0.05, r["seed"]
        assert r["stage_moved_inserted_mm"] < tc.STAGE_MOVE_TOLERANCE_M * 1e3


def test_expert_respects_table_4_speeds(expert_runs):
    for r in expert_runs:
        assert r["max_speed_ratio"] <= 1.02, r  # measured joint and stage speeds (servo transients included)


def test_moving_the_stage_with_the_tool_inserted_is_a_fault_and_the_scleral_force_shows_it():
    env = make(ENV_ID)
    _, info = env.reset(seed=0)
    forces = [info["scleral_force_mN"]]
    rot = [info["eye_rotation_deg"]]
    a = np.zeros(8)
    a[0] = 0.01  # 0.84 mm/s along X_o with the tool in the eye
    for _ in range(50):
        _, _, term, trunc, info = env.step(a)
        forces.append(info["scleral_force_mN"])
        rot.append(info["eye_rotation_deg"])
        if term or trunc:
            break
    assert term and info["fault"] == tc.FAULT_STAGE_MOVED and not info["is_success"]
    assert len(forces) >= 3
    assert np.all(np.diff(forces) > 0)  # the pinned trocar is dragged: the force grows every step
    # the eye yields in its soft orbit, so at the 0.05 mm fault threshold the sclera takes ~1 mN
    assert forces[-1] > 0.5 and forces[-1] > 100 * max(forces[0], 1e-3)
    assert rot[-1] > rot[0]  # and the eye is pulled round in its orbit


def test_without_the_stage_check_the_dragged_sclera_ends_the_episode(monkeypatch):
    """The physical consequence the stage rule prevents: the force keeps growing until a safety limit."""
    monkeypatch.setattr(tc, "STAGE_MOVE_TOLERANCE_M", 1.0)
    env = make(ENV_ID)
    env.reset(seed=0)
    a = np.zeros(8)
    a[0] = 0.1  # 8.4 mm/s along X_o
    forces = []
    for _ in range(200):
        _, _, term, _, info = env.step(a)
        forces.append(info["scleral_force_mN"])
        if term:
            break
    assert term and info["fault"] in ("scleral_force", "rcm_error")
    assert max(forces) > 100.0 and forces[-1] > forces[len(forces) // 2] > forces[0]


def _run_expert_until(env, expert, phase, seed=0):
    obs, _ = env.reset(seed=seed)
    expert.reset(seed)
    for _ in range(1000):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        assert not (term or trunc), info
        if expert.phase == phase:
            return obs, info
    raise AssertionError(f"the expert never reached phase {phase}")


def test_release_and_grip_do_nothing_unless_the_holders_are_connected():
    env = make(ENV_ID)
    base = env.unwrapped
    expert = make_expert(ENV_ID, env)
    _, info = _run_expert_until(env, expert, "to_return")  # the tool is out of the eye, in free space
    k = base.ee_instrument()
    assert k >= 0 and not info["inserted"]
    for c in (-1.0, 1.0, -1.0):
        for _ in range(5):
            a = np.zeros(8)
            a[7] = c
            _, _, term, _, info = env.step(a)
            assert not term, info
    assert base.ee_instrument() == k and _clamp_holders(base)[k] == [tc.EE]  # never dropped in free space


def test_a_returned_instrument_stays_in_the_shelf_holder_when_the_robot_backs_off():
    env = make(ENV_ID)
    base = env.unwrapped
    expert = make_expert(ENV_ID, env)
    obs, _ = _run_expert_until(env, expert, "undock_return")  # released into its holder just now
    k = base.start_instrument
    coupler0 = base.data.site_xpos[base._inst_coupler[k]].copy()
    for _ in range(15):
        obs, _, term, _, info = env.step(expert.act(obs))
        assert not term
    ee_gap = float(np.linalg.norm(base.data.site_xpos[base._ee_seat] - base.data.site_xpos[base._inst_coupler[k]]))
    assert ee_gap > 0.010  # the end effector has moved > 10 mm away ...
    moved = float(np.linalg.norm(base.data.site_xpos[base._inst_coupler[k]] - coupler0))
    assert moved < 1e-5  # ... and the instrument stayed in the shelf holder (it feels gravity)


def test_entering_beside_the_trocar_punctures_the_sclera():
    env = make(ENV_ID)
    env.reset(seed=1)
    base = env.unwrapped
    a = np.zeros(8)
    a[5] = 1.0  # retract at full speed
    for _ in range(200):
        _, _, term, _, info = env.step(a)
        assert not term, info
        if not info["inserted"] and info["trocar_depth_mm"] < -1.0:
            break
    assert not base.inserted
    a = np.zeros(8)
    a[0] = 0.1  # 8.4 mm/s along X_o, tool outside: allowed
    for _ in range(10):
        _, _, term, _, info = env.step(a)
        assert not term, info
    a = np.zeros(8)
    a[5] = -1.0  # insert 1.7 mm beside the incision
    for _ in range(300):
        _, _, term, _, info = env.step(a)
        if term:
            break
    assert term and info["fault"] == tc.FAULT_PUNCTURE


def test_seeded_start_and_request_and_options():
    env = make(ENV_ID)
    base = env.unwrapped
    seen = set()
    for seed in range(30):
        env.reset(seed=seed)
        s, r = base.start_instrument, base.requested_instrument
        assert s != r and base.task_string == tc.task_string(r)
        seen.add((s, r))
        env.reset(seed=seed)
        assert (base.start_instrument, base.requested_instrument) == (s, r)
    assert len(seen) == 6  # all six (start, request) pairs occur
    obs, _ = env.reset(seed=0, options={"start_instrument": 2, "request": 0})
    assert base.ee_instrument() == 2 and obs[14 + 2] == 1.0 and obs[17] == 1.0 and obs[20 + 2] == 0.0
    with pytest.raises(ValueError, match="different instruments"):
        env.reset(seed=0, options={"start_instrument": 1, "request": 1})
    with pytest.raises(ValueError, match="different instruments"):
        env.reset(seed=0, options={"start_instrument": 0, "request": 3})


def test_model_seats_match_the_adapter_interface():
    """Every instrument's tip is 100 mm from its coupler (section 3.2), and a seated instrument's tip is
    where the end effector's nominal tool tip is."""
    env = make(ENV_ID)
    base = env.unwrapped
    env.reset(seed=0)
    d = base.data
    for k in range(tc.N):
        gap = np.linalg.norm(d.site_xpos[base._inst_tip[k]] - d.site_xpos[base._inst_coupler[k]])
        assert gap == pytest.approx(0.100, abs=1e-9)
    k = base.ee_instrument()
    np.testing.assert_allclose(d.site_xpos[base._inst_tip[k]], d.site_xpos[base._ee_tip_site], atol=1e-6)
    m = base.model
    assert m.nkey >= 1 and mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "microscope") >= 0
    assert math.isclose(m.opt.timestep, 1e-3)


def test_repeatability_analysis_writes_its_tables(tmp_path):
    import json

    from vitreo.cli import main

    assert main(["analyze", "tool-change-repeatability", "--episodes", "6", "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "tool-change-repeatability.json").read_text())
    assert r["success_rate"] == 1.0 and r["episodes"] == 6
    # the requests cycle over the holders: the fewest episodes (6) give each two changes, so no sigma is nan
    assert {h: v["seat"]["n"] for h, v in r["per_holder"].items()} == {"0": 2, "1": 2, "2": 2}
    assert all(math.isfinite(x) for v in r["per_holder"].values() for w in ("seat", "final")
               for x in v[w].values())
    assert 0.0 <= r["max_sigma_mm"] < 0.1  # Table 5's bound (Chen et al. 2021): below 0.1 mm
    for name in ("tool-change-repeatability.md", "repeatability.png", "config.json"):
        assert (tmp_path / name).stat().st_size > 0
    assert all(len(e["seat_offset_mm"]) == 3 for e in r["per_episode"])


def test_repeatability_refuses_fewer_changes_than_two_per_holder(tmp_path, capsys):
    from vitreo.cli import main

    assert main(["analyze", "tool-change-repeatability", "--episodes", "5", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--episodes must be at least 6, got 5" in err[0] and "3 holders" in err[0], err
    assert not (tmp_path / "o").exists()


def test_a_retinal_target_option_is_a_clear_error():
    env = make(ENV_ID)
    with pytest.raises(ValueError, match="no retinal target"):
        env.reset(seed=0, options={"target": [0.0, 0.0, -0.011]})
