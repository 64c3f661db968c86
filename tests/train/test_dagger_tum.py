"""A smaller version of issue #14's headline row: DAgger in joint mode on the TUM robot, whose RCM exists only in
software, so the learned policy must hold it itself.

The row (README, issue #14: 8 rounds of 20 episodes, 6000 BC steps, ~8 min) covers 322/338 of the grid, every
target the analytic expert reaches, with RCM error p95 0.012 and max 0.033 mm; this version (2 rounds of 10
episodes, 2000 steps: ~1 min) already carries the tip from mm away to within a fraction of a millimetre of
each of 20 targets over the visible region with the RCM held to the row's bounds (measured on training seed 0:
final tip error 0.03-0.56 mm, 3 of 20 inside the 0.05 mm success bound, RCM error max 0.008 mm).
"""

import pytest

TUM_ID = "vitreo/RetinalReach-TUM-v0"
EVAL_SEED, EPISODES = 1000, 20  # random visible-region targets; none a rollout or log seed of the run
MAX_FINAL_TIP_MM = 1.0  # measured max 0.56 mm
MIN_SUCCESS = 0.1  # 2 of 20; measured 3
RCM_P95_MM, RCM_MAX_MM = 0.05, 0.2  # the bounds for the row


@pytest.mark.slow
def test_a_small_joint_mode_dagger_run_holds_the_software_rcm_while_it_reaches(small_dagger_reach):
    m, start, final = small_dagger_reach(TUM_ID, eval_seed=EVAL_SEED, episodes=EPISODES, target_region="visible")
    assert min(start) > 5 * MAX_FINAL_TIP_MM, start  # the tool travels, so holding the RCM means something
    assert max(final) <= MAX_FINAL_TIP_MM, final
    assert m["success_rate"] >= MIN_SUCCESS, m["success_rate"]
    assert m["rcm_error_mm"]["p95"] <= RCM_P95_MM and m["rcm_error_mm"]["max"] <= RCM_MAX_MM, m["rcm_error_mm"]
    assert not {"rcm_error", "scleral_force"} & set(m["faults"]), m["faults"]
