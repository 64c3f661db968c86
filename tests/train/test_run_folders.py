"""A new run's --out: what `check_new_run_folder` lets a run start in and what it refuses, and a refused start
(an option the environment rejects after the run folder was made) that does not block the corrected retry."""

import json

import pytest

from vitreo.runs import check_new_run_folder, enclosing_kind, folder_kind
from vitreo.train.sb3 import SB3Config, train


def test_what_a_new_run_may_start_in(tmp_path):
    check_new_run_folder(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    check_new_run_folder(tmp_path / "empty")
    refused = tmp_path / "refused"  # what a start refused after its config.json was written leaves
    refused.mkdir()
    (refused / "config.json").write_text(json.dumps({"kind": "SB3Config", "algo": "ppo"}))
    assert folder_kind(refused) == "a training run"
    check_new_run_folder(refused)
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"kind": "BCConfig"}))
    with pytest.raises(ValueError, match="already holds a run; pass --resume"):
        check_new_run_folder(run)
    ds = tmp_path / "ds"
    (ds / "meta").mkdir(parents=True)
    (ds / "meta" / "info.json").write_text("{}")
    with pytest.raises(ValueError, match="is a LeRobotDataset, not a run folder"):
        check_new_run_folder(ds)
    assert enclosing_kind(ds / "meta" / "info.json") == (ds, "a LeRobotDataset")
    other = tmp_path / "eval"  # another command's output: named, not called a run
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"policy": "analytic"}))
    (other / "metrics.json").write_text("{}")
    with pytest.raises(ValueError, match=r"is not empty \(it holds config.json, metrics.json\)"):
        check_new_run_folder(other)
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(ValueError, match="a file is there, not a folder"):
        check_new_run_folder(afile)


def test_a_refused_start_does_not_block_the_corrected_retry(tmp_path):
    out = tmp_path / "ppo"
    with pytest.raises(ValueError, match="action_mode must be one of"):
        train(SB3Config(algo="ppo", env_id="vitreo/RetinalReach-TUM-v0", action_mode="joint_stage", out=str(out),
                        steps=10, workers=1, progress=False))
    assert sorted(p.name for p in out.iterdir()) == ["config.json"]  # the refused start wrote its config only
    r = train(SB3Config(algo="ppo", env_id="vitreo/RetinalReach-TUM-v0", out=str(out), steps=10, workers=1,
                        progress=False))
    assert r["steps"] >= 10
    assert json.loads((out / "config.json").read_text())["action_mode"] is None  # the retry's configuration
