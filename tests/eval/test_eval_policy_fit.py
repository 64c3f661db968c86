"""`vitreo eval` refuses, before any episode runs, a policy evaluated in an environment it does not fit: another
action mode than it was trained in (recorded in its run's config, or read from its dataset's action names), or
observations and actions of other sizes where nothing records its environment any more."""

import json
import shutil

import pytest

from vitreo.cli import main
from vitreo.datasets.demos import DemosConfig
from vitreo.datasets.demos import run as run_demos
from vitreo.eval.run import dataset_action_mode, policy_env_kwargs
from vitreo.train.bc import BCConfig, train


@pytest.fixture(scope="module")
def bc_tool_change(tmp_path_factory):
    """A BC run on 2 tool-change demos, recorded in the task's default (joint) action mode."""
    root = tmp_path_factory.mktemp("fit")
    ds = root / "ds"
    run_demos(DemosConfig(env_id="vitreo/ToolChange-iORBIS-v0", root=str(ds), episodes=2, progress=False))
    out = root / "bc"
    train(BCConfig(dataset=str(ds), out=str(out), steps=5, save_every=5, log_every=5, progress=False))
    return ds, out


def test_the_action_mode_of_a_dataset_is_read_from_its_action_names(bc_tool_change):
    ds, out = bc_tool_change
    assert dataset_action_mode(ds, "vitreo/ToolChange-iORBIS-v0") == "joint"
    assert dataset_action_mode(ds, "vitreo/RetinalReach-iORBIS-v0") is None  # not that env's names
    assert policy_env_kwargs(str(out))["action_mode"] == "joint"


def test_a_policy_is_refused_in_another_action_mode_than_its_own(bc_tool_change, tmp_path, capsys):
    # both modes of the tool change take 8 commands: without the check the joint-mode policy ran in tip mode
    _, out = bc_tool_change
    code = main(["eval", "--policy", str(out), "--env", "vitreo/ToolChange-iORBIS-v0", "--action-mode", "tip",
                 "--episodes", "1", "--out", str(tmp_path / "ev")])
    assert code == 2
    err = capsys.readouterr().err
    assert "action_mode='joint'" in err and "action_mode='tip'" in err
    assert not (tmp_path / "ev").exists()


def test_an_sb3_run_at_its_tasks_default_mode_records_that_mode(tmp_path):
    run = tmp_path / "ppo"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"kind": "SB3Config", "env_id": "vitreo/RetinalReach-TwoArm-v0"}))
    assert policy_env_kwargs(str(run)) == {"obs_set": "privileged", "action_mode": "task"}


def test_a_policy_that_does_not_fit_the_environment_is_a_clear_error(bc_tool_change, tmp_path, capsys):
    # the run's dataset is gone, so nothing tells its environment: the TUM reach's 25 state entries meet a
    # network fitted on the tool change's; before, a tensor-size error from torch in the first episode
    ds, out = bc_tool_change
    gone = tmp_path / "bc"
    shutil.copytree(out, gone)
    cfg = json.loads((gone / "config.json").read_text())
    cfg["dataset"] = str(tmp_path / "deleted")
    (gone / "config.json").write_text(json.dumps(cfg))
    code = main(["eval", "--policy", str(gone), "--env", "vitreo/RetinalReach-TUM-v0", "--episodes", "1",
                 "--out", str(tmp_path / "ev")])
    assert code == 2
    err = capsys.readouterr().err
    assert "does not fit vitreo/RetinalReach-TUM-v0" in err and "(25,)" in err and "Traceback" not in err
    assert not (tmp_path / "ev").exists()
