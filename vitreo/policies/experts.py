"""The analytic expert of every registered environment (each calls its robot's ``control.py``)."""

from __future__ import annotations

from vitreo.envs import check_env_id
from vitreo.policies.iorbis_expert import IORBISReachExpert
from vitreo.policies.tool_change_expert import ToolChangeExpert, ToolChangeTolerantOracle
from vitreo.policies.tum_expert import TUMReachExpert
from vitreo.policies.two_arm_expert import TwoArmExpert

EXPERTS = {
    "vitreo/RetinalReach-iORBIS-v0": IORBISReachExpert,
    "vitreo/ToolChange-iORBIS-v0": ToolChangeExpert,
    "vitreo/RetinalReach-TUM-v0": TUMReachExpert,
    "vitreo/EyeRotation-TwoArm-v0": TwoArmExpert,
    "vitreo/RetinalReach-TwoArm-v0": TwoArmExpert,
}


def make_expert(env_id: str, env, **kwargs):
    """The analytic expert of a registered environment (``kwargs`` go to its constructor, e.g.
    ``method="task_priority"`` for the TUM expert)."""
    check_env_id(env_id)
    if env_id not in EXPERTS:
        raise ValueError(f"environment {env_id!r} has no analytic expert yet")
    return EXPERTS[env_id](env, **kwargs)


# The oracle DAgger queries at a learner's states: the analytic expert itself where it is a function of the
# observation, else its feedback-law twin (the tool change's expert is a state machine with set-points that
# integrate its own commands; ToolChangeFeedbackExpert follows the same procedure from the observation alone, and
# ToolChangeTolerantOracle, the one queried, does so with the tolerances of the task's physics: README issue #14).
ORACLES = {
    "vitreo/ToolChange-iORBIS-v0": ToolChangeTolerantOracle,
}


def make_oracle(env_id: str, env, **kwargs):
    """The expert that can label any state of ``env_id`` (the analytic expert, or its feedback-law twin)."""
    check_env_id(env_id)
    if env_id in ORACLES:
        return ORACLES[env_id](env, **kwargs)
    return make_expert(env_id, env, **kwargs)
