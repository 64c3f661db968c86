"""The README's account of why the tool change is not learned yet rests on scripts/tool_change_precision.py:
the oracle DAgger queries succeeds with an exact command and stops at the first holder once every motion
command errs by 0.001-0.003 of full scale (a learner's error); with the widened tolerances 0.001 passes."""

from __future__ import annotations

import pytest

from vitreo.policies import tool_change_expert as tce


@pytest.fixture(scope="module")
def precision(load_script):
    return load_script("tool_change_precision")


def test_exact_oracle_changes_the_instrument(precision):
    row = precision.run(0.0, 2)
    assert row["successes"] == 2 and not row["faults"]
    assert row["final_tip_error_mm_median"] < 0.05


def test_a_small_command_error_stalls_the_change_at_the_dock(precision):
    row = precision.run(0.003, 1)
    assert row["successes"] == 0
    assert row["failed_in_phase"] == {"dock": 1}  # short of the first holder's seat, clips never closed
    assert row["final_tip_error_mm_median"] > 10.0  # the tool never came back to the eye


def test_widened_tolerances_belong_to_the_loose_oracle_alone(precision):
    row = precision.run(0.001, 1, precision.TolerantOracle)
    assert row["successes"] == 1  # the widened oracle tolerates 0.001 of full scale ...
    assert tce.ToolChangeFeedbackExpert.clamp_stage_tol_m == tce.CLAMP_STAGE_TOL_M == 0.05e-3  # ... the law keeps its own
    assert precision.run(0.001, 1)["successes"] == 0
