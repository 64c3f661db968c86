"""A smaller version of issue #14's tool-change row: DAgger with the task's defaults learns the instrument change.

The row (README, issue #14: 20 rounds of 20 episodes, 8000 BC steps) reaches 0.99-1.0 over 200 episodes in
~14 min; this version (6 rounds of 10 episodes, 3000 steps: ~2.5 min on one core with its evaluation) is
measured at 0.40 / 0.55 / 0.90 of the 20 seeds below on training seeds 0 / 1 / 2, and at 0 of 20 on seed 0
with the fine outputs off (the task's default before 24 December), so the threshold tells a learner that
changes instruments from one that stalls.
"""

import pytest

from vitreo.eval.config import EvalConfig
from vitreo.eval.run import run
from vitreo.train.config import DAggerConfig
from vitreo.train.dagger import train

TC_ID = "vitreo/ToolChange-iORBIS-v0"
EVAL_SEED = 1000  # seeds 1000-1019: none of them a rollout or log seed of the run (those come from SeedSequence)
MIN_SUCCESS = 0.3  # 6 of 20; seed 0 measured 8 of 20


@pytest.mark.slow
def test_a_small_dagger_run_changes_the_instrument(tmp_path):
    out = tmp_path / "tc"
    r = train(DAggerConfig(env_id=TC_ID, out=str(out), rounds=6, bc_steps=3000, episodes_per_round=10,
                           initial_episodes=10, eval_episodes=0, progress=False))
    assert r["rounds"] == 6
    m = run(EvalConfig(env_id=TC_ID, policy=str(out), baseline=None, episodes=20, seed=EVAL_SEED,
                       out=str(tmp_path / "eval"), progress=False))
    assert m["success_rate"] >= MIN_SUCCESS, m["success_rate"]
    assert not m["faults"], m["faults"]  # no instrument_dropped, sclera_puncture or stage_moved_with_tool_inserted
