"""A smaller version of issue #14's two-arm reach row: DAgger on the two-armed Stewart-Gough robot, whose arm-1
tip the policy drives in task mode (eq. 32 resolves it with both cannulas held in their incisions and the eye
steadied by arm 2).

The row (README, issue #14; the default benchmark suite's `dagger-two-arm-reach`) reaches the goal in 0.983 of
its 200 episodes over three training seeds, no fault. This version (2 rounds of 10 episodes, 2000 BC steps:
~2 min) is far from that bound's precision (success 0-0.05 here), but it already carries the tip from ~5 mm
to within a fraction of a millimetre of each of 20 targets with both incisions held (measured on training
seeds 0 / 1 / 2: final tip error max 0.71 / 0.49 / 0.63 mm, mean 0.42 / 0.18 / 0.22 mm, RCM error max
0.0010 / 0.0024 / 0.0011 mm, retina contacts 2 / 0 / 0 of 20, no other fault).
"""

import numpy as np
import pytest

TWO_ARM_ID = "vitreo/RetinalReach-TwoArm-v0"
EVAL_SEED, EPISODES = 1000, 20  # random targets in the task's patch; none a rollout or log seed of the run
MIN_START_MM = 4.5  # the targets' start distances: 4.9-5.8 mm
MAX_FINAL_TIP_MM = 1.0  # every episode; measured max 0.49-0.71 mm
MAX_MEAN_FINAL_TIP_MM = 0.5  # measured 0.18-0.42 mm
RCM_MAX_MM = 0.05  # the analytic expert's bound in the benchmark suite; measured <= 0.0024 mm
MAX_RETINA_CONTACTS = 3  # of 20; measured 0-2 (the row's full run: none)


@pytest.mark.slow
def test_a_small_dagger_run_on_the_two_arm_robot_carries_the_tip_to_its_targets(small_dagger_reach):
    m, start, final = small_dagger_reach(TWO_ARM_ID, eval_seed=EVAL_SEED, episodes=EPISODES)
    assert min(start) > MIN_START_MM, start  # the tool travels, so holding the incisions means something
    assert max(final) <= MAX_FINAL_TIP_MM, final
    assert float(np.mean(final)) <= MAX_MEAN_FINAL_TIP_MM, final
    assert m["rcm_error_mm"]["max"] <= RCM_MAX_MM, m["rcm_error_mm"]
    faults = dict(m["faults"])
    assert faults.pop("retina_contact", 0) <= MAX_RETINA_CONTACTS, m["faults"]
    assert not faults, m["faults"]  # no RCM error, scleral force, tool out or numerical fault
