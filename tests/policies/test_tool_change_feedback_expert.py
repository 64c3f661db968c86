"""The tool change's feedback-law expert: the procedure from the observation alone (the oracle of DAgger)."""

import numpy as np
import pytest

import vitreo  # noqa: F401  (registers the ids)
from vitreo.envs import make
from vitreo.envs import tool_change as tc
from vitreo.policies import make_expert, make_oracle
from vitreo.policies.tool_change_expert import ToolChangeExpert, ToolChangeFeedbackExpert

ENV_ID = "vitreo/ToolChange-iORBIS-v0"


def _finish(env, obs, policy, steps_done=0):
    """Run ``policy`` from ``obs`` to the end of the episode: (its last info, the episode's steps)."""
    n = steps_done
    while True:
        obs, _, term, trunc, info = env.step(policy.act(obs))
        n += 1
        if term or trunc:
            return info, n


def test_the_feedback_law_changes_the_instrument_on_every_seed():
    env = make(ENV_ID)
    expert = make_oracle(ENV_ID, env)
    assert isinstance(expert, ToolChangeFeedbackExpert) and expert.stateless
    assert isinstance(make_expert(ENV_ID, env), ToolChangeExpert) and not make_expert(ENV_ID, env).stateless
    for seed in range(8):
        obs, _ = env.reset(seed=seed)
        expert.reset(seed)
        info, n = _finish(env, obs, expert)
        assert info["is_success"] and info.get("fault") is None, (seed, info.get("fault"))
        assert info["tip_error_mm"] <= tc.SUCCESS_TIP_ERROR_MM
        assert n < 500  # 10 s: the paper's changer needs < 10 s (section 4.4); the episode allows 15


@pytest.mark.parametrize("handover", [30, 70, 100, 130, 160, 200, 240])
def test_it_takes_over_from_a_state_the_state_machine_drove_to(handover):
    """Queried at a state another policy reached (here the state machine, stopped mid-procedure in every
    phase: retracting, on the way, docking, undocked, picking, entering, inserting), the feedback law
    finishes the change: its action is a function of the observation, not of its own past."""
    env = make(ENV_ID)
    machine, law = ToolChangeExpert(env), ToolChangeFeedbackExpert(env)
    obs, _ = env.reset(seed=3)
    machine.reset(3)
    for _ in range(handover):
        obs, _, term, _, _ = env.step(machine.act(obs))
        assert not term
    info, _ = _finish(env, obs, law, handover)
    assert info["is_success"] and info.get("fault") is None, (machine.phase, info.get("fault"))


def test_it_recovers_from_a_learner_that_stops_short_of_the_holder():
    """A learner that brings the instrument near its holder and stalls 0.5 mm off the seat (inside the
    capture radius) gets the way on: finish the docking, release, and so on to success."""
    env = make(ENV_ID)
    law = ToolChangeFeedbackExpert(env)
    obs, _ = env.reset(seed=5)
    while law.phase != "dock":
        obs, _, term, _, _ = env.step(law.act(obs))
        assert not term
    stalled = 0
    while True:  # follow the law, but with the stage's docking move scaled down: it creeps and stops short
        a = law.act(obs)
        base = env.unwrapped
        held = base.ee_instrument()
        dist = np.linalg.norm(np.asarray(obs[tc.S_STAGE]) * 1e-3 - base.shelf_stage_positions[held])
        if dist < 0.5e-3:
            a[:3] = 0.0
            a[7] = 0.0
            stalled += 1
            if stalled > 20:
                break
        obs, _, term, _, _ = env.step(a)
        assert not term
    assert base.ee_instrument() == held  # it did not release on its own ...
    info, _ = _finish(env, obs, law)
    assert info["is_success"] and info.get("fault") is None  # ... the law takes it from there


def test_the_stage_interlock_zeroes_stage_commands_only_while_the_tool_is_in_the_eye():
    """`--safety-filter` on the tool change: the iORBIS's stage is locked while the tool is in the eye
    (Chen et al. 2021, section 3.3), and in the last millimetre before it enters. A policy that adds a 2 % stage command to the expert's while the tool
    is in the eye drags the sclera and faults within steps unfiltered; behind the filter it changes the
    instrument, and its stage commands outside the eye pass (the stage still travels to the shelf)."""
    from vitreo.policies.wrappers import APPROACH_LOCK_MM, SafetyFilterWrapper

    class Drifting:
        def __init__(self, env):
            self.law = ToolChangeFeedbackExpert(env)

        def reset(self, seed=None):
            self.law.reset(seed)

        def act(self, obs):
            a = self.law.act(obs)
            if obs[tc.I_INSERTED] > 0.5:
                a[:3] = np.clip(a[:3] + 0.02, -1, 1)
            return a

    plain = make(ENV_ID)
    obs, _ = plain.reset(seed=2)
    info, n = _finish(plain, obs, Drifting(plain))
    assert info.get("fault") == tc.FAULT_STAGE_MOVED and n < 20

    env = SafetyFilterWrapper(make(ENV_ID))
    pol = Drifting(env)
    obs, _ = env.reset(seed=2)
    pol.reset(2)
    stage0 = np.array(obs[tc.S_STAGE])
    intervened_inside, far = 0, 0.0
    while True:
        inside = env.unwrapped.inserted
        near = env.unwrapped._metrics["trocar_depth_mm"] > -APPROACH_LOCK_MM  # the tip about to enter
        obs, _, term, trunc, info = env.step(pol.act(obs))
        intervened_inside += bool(info["safety_intervened"]) and inside
        if inside:
            assert info["safety_intervened"]  # the drift is stopped inside ...
        elif not near:
            assert not info["safety_intervened"]  # ... and passes outside, away from the incision
        far = max(far, float(np.linalg.norm(np.array(obs[tc.S_STAGE]) - stage0)))
        if term or trunc:
            break
    assert info["is_success"] and info.get("fault") is None
    assert intervened_inside > 50 and far > 30.0  # mm: it went to the shelf


def test_the_tolerant_oracle_changes_the_instrument_and_is_dagger_s():
    """DAgger's oracle on the tool change is the feedback law with the tolerances of the task's physics: on
    its own it changes the instrument as the law does."""
    from vitreo.policies.tool_change_expert import ToolChangeTolerantOracle

    env = make(ENV_ID)
    oracle = make_oracle(ENV_ID, env)
    assert type(oracle) is ToolChangeTolerantOracle and oracle.stateless
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        info, n = _finish(env, obs, oracle)
        assert info["is_success"] and info.get("fault") is None, (seed, info.get("fault"))
        assert n < 600


def _stall_short_of_the_seat(env, law, short_m):
    """Follow ``law`` into the first docking, then hold the stage ``short_m`` before the seat (a learner at rest
    there): the observation there."""
    obs, _ = env.reset(seed=5)
    while law.phase != "dock":
        obs, _, term, _, _ = env.step(law.act(obs))
        assert not term
    base = env.unwrapped
    seat = base.shelf_stage_positions[base.ee_instrument()]
    for _ in range(200):
        a = law.act(obs)
        if np.linalg.norm(np.asarray(obs[tc.S_STAGE]) * 1e-3 - seat) < short_m:
            break
        obs, _, term, _, _ = env.step(a)
        assert not term
    for _ in range(15):  # come to rest there: stage commands zero, the joints as the law says, no clamp
        a = law.act(obs)
        a[:3] = 0.0
        a[7] = 0.0
        obs, _, _, _, _ = env.step(a)
    return obs


def test_the_tolerant_oracle_closes_the_clips_where_the_law_would_dock_on():
    """0.3 mm before the seat, inside the 1 mm capture radius: the feedback law (0.05 mm tolerance) says "go on
    docking", the tolerant oracle (0.4 mm) "release" -- the label a learner at rest there can act on; after it
    the holder has the instrument and the oracle finishes the change."""
    from vitreo.policies.tool_change_expert import ToolChangeTolerantOracle

    env = make(ENV_ID)
    law, tolerant = ToolChangeFeedbackExpert(env), ToolChangeTolerantOracle(env)
    obs = _stall_short_of_the_seat(env, law, 0.3e-3)
    a_law, a_tol = law.act(obs), tolerant.act(obs)
    assert law.phase == "dock" and a_law[7] == 0.0
    assert tolerant.phase == "release" and a_tol[7] == -1.0
    held = env.unwrapped.ee_instrument()
    obs, _, term, _, _ = env.step(a_tol)
    assert not term and env.unwrapped.ee_instrument() == -1 and env.unwrapped.holder_of[held] == held
    info, _ = _finish(env, obs, tolerant)
    assert info["is_success"] and info.get("fault") is None


def test_the_tolerant_oracle_inserts_to_the_goal_from_an_entry_beside_home(load_script):
    """A learner enters the incision with the stage a little off home (a constant stage command error: it comes
    to rest ε v_max T from home, inside the tolerant entry's 0.15 mm), and the tool drags the eye as it goes in.
    The tolerant oracle's insertion follows the measured goal - tip and ends inside the 0.05 mm bound; with
    the goal IK about the stage-shifted RCM instead (the precision script's loose oracle's), the same oracle
    comes to rest outside it."""
    from vitreo.policies.tool_change_expert import ToolChangeTolerantOracle

    old_ik = type("OldIK", (ToolChangeTolerantOracle,),
                  {"_goal_joints": load_script("tool_change_precision").TolerantOracle._goal_joints})
    ends = {}
    for cls in (ToolChangeTolerantOracle, old_ik):
        env = make(ENV_ID)
        obs, _ = env.reset(seed=4)
        oracle = cls(env)
        while True:
            a = oracle.act(obs)
            if obs[tc.I_INSERTED] > 0.5:
                a[:3] = 0.0  # the stage interlock
            else:
                a[0] = np.clip(a[0] + 0.005, -1, 1)  # 0.005 of full scale on stage X: rests 0.04 mm or more off
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
        ends[cls] = info
    good, old = ends[ToolChangeTolerantOracle], ends[old_ik]
    assert good["is_success"] and good.get("fault") is None and good["tip_error_mm"] < 0.02
    assert not old["is_success"] and old["tip_error_mm"] > tc.SUCCESS_TIP_ERROR_MM and old["inserted"]


def test_the_interlock_stops_the_stage_before_the_tip_enters():
    """A policy that still drives the stage as the tip reaches the incision (a learner's rushed entry: the
    tolerant oracle with 2.5 % of full scale, 2.1 mm/s, added on stage Y in the last 0.3 mm before the tool is
    in) makes the stage coast on past the 0.05 mm bound after entry when the stage is locked only with the tool
    inside; locked from a millimetre before, it stands still and the change succeeds."""
    from vitreo.policies import wrappers
    from vitreo.policies.tool_change_expert import ToolChangeTolerantOracle

    def run():
        env = wrappers.SafetyFilterWrapper(make(ENV_ID))
        oracle = ToolChangeTolerantOracle(env)
        obs, _ = env.reset(seed=1)
        left = False
        while True:
            a = oracle.act(obs)
            left = left or obs[tc.I_INSERTED] < 0.5
            if left and obs[tc.I_INSERTED] < 0.5 and env.unwrapped._metrics["trocar_depth_mm"] > -0.3:
                a[1] = np.clip(a[1] + 0.025, -1, 1)
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                return info

    saved = wrappers.APPROACH_LOCK_MM
    try:
        wrappers.APPROACH_LOCK_MM = 0.0  # locked only with the tool in the eye
        late = run()
    finally:
        wrappers.APPROACH_LOCK_MM = saved
    early = run()
    assert late.get("fault") == tc.FAULT_STAGE_MOVED
    assert early["is_success"] and early.get("fault") is None
