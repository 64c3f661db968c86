"""`vitreo demos --target-region`: the region is recorded in meta/vitreo.json and cannot change mid-dataset."""

import json

import numpy as np
import pytest

from vitreo.cli import main
from vitreo.datasets.demos import DemosConfig, run
from vitreo.eval.config import EvalConfig
from vitreo.eval.run import training_region
from vitreo.eye import retina_angles
from vitreo.train.bc import BCConfig, train


def _side(root):
    return json.loads((root / "meta" / "vitreo.json").read_text())


def test_visible_demos_record_their_region_and_eval_reads_it(tmp_path):
    root = tmp_path / "vis"
    run(DemosConfig(root=str(root), episodes=3, target_region="visible", progress=False))
    assert _side(root)["target_region"] == {"name": "visible"}
    assert "whole region of the retina the microscope sees" in (root / "README.md").read_text()
    # the episodes' targets are drawn over the visible region: regenerate them from the recorded seeds
    import vitreo.envs as venvs

    env = venvs.make("vitreo/RetinalReach-iORBIS-v0", target_region="visible")
    for e in _side(root)["episodes"]:
        env.reset(seed=e["seed"])
        assert np.degrees(retina_angles(env.unwrapped.target_eye)[0]) <= 31.0
    # resuming with another region is refused; the same region resumes
    with pytest.raises(ValueError, match="recorded with target_region"):
        run(DemosConfig(root=str(root), episodes=4, target_region="patch", progress=False))
    assert len(_side(root)["episodes"]) == 3
    # a BC run on this dataset: eval's training region comes from the dataset's metadata
    out = tmp_path / "bc"
    train(BCConfig(dataset=str(root), out=str(out), steps=5, progress=False))
    r = training_region(EvalConfig(policy=str(out)))
    assert r["spec"] == {"name": "visible"} and str(root) in r["source"]
    # a LeRobot run folder (its vitreo_config.json names the dataset) and a checkpoint inside it: the same
    lerobot_run = tmp_path / "act"
    (lerobot_run / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
    (lerobot_run / "vitreo_config.json").write_text(json.dumps({"kind": "LeRobotTrainConfig", "dataset": str(root)}))
    for spec in (lerobot_run, lerobot_run / "checkpoints" / "last" / "pretrained_model"):
        assert training_region(EvalConfig(policy=str(spec)))["spec"] == {"name": "visible"}, spec
    assert training_region(EvalConfig(policy="analytic"))["spec"]["name"] == "patch"
    assert training_region(EvalConfig(env_id="vitreo/ToolChange-iORBIS-v0")) is None


def test_default_demos_record_the_patch(state_dataset):
    assert _side(state_dataset)["target_region"] == {"name": "patch", "half_angle_deg": 20.0,
                                                     "center_angles_rad": [0.0, 0.0]}


def test_region_on_a_task_without_one_is_a_clear_error(tmp_path, capsys):
    root = tmp_path / "tc"
    rc = main(["demos", "--env", "vitreo/ToolChange-iORBIS-v0", "--episodes", "1", "--root", str(root),
               "--target-region", "visible"])
    assert rc == 2 and "does not draw retinal targets" in capsys.readouterr().err
    assert not root.exists()
    with pytest.raises(SystemExit) as exc:  # argparse refuses a region that is not one of the choices
        main(["demos", "--episodes", "1", "--root", str(root), "--target-region", "everywhere"])
    assert exc.value.code == 2 and "invalid choice: 'everywhere'" in capsys.readouterr().err


def test_a_resume_with_another_seed_env_or_region_is_refused_even_when_nothing_is_left_to_write(tmp_path):
    """Resuming with another --seed would give a new slot a seed a recorded one has (slot i draws seed + i):
    refused by name, as another env or region is, also on a complete dataset (nothing to write) and
    before any episode runs; the dataset stays as it was and its check passes."""
    from vitreo.datasets.check import check_dataset

    root = tmp_path / "ds"
    run(DemosConfig(root=str(root), episodes=2, seed=3, progress=False))
    assert _side(root)["seed"] == 3
    with pytest.raises(ValueError, match="recorded with seed 3, not 0"):
        run(DemosConfig(root=str(root), episodes=4, seed=0, progress=False))
    for cfg in (DemosConfig(root=str(root), episodes=2, seed=3, target_region="visible", progress=False),
                DemosConfig(root=str(root), episodes=2, seed=3, env_id="vitreo/RetinalReach-TUM-v0", progress=False)):
        with pytest.raises(ValueError, match="recorded with target_region|holds episodes of"):
            run(cfg)
    assert [e["seed"] for e in _side(root)["episodes"]] == [3, 4] and check_dataset(root)[0] == []
    # a dataset recorded before the seed was: a seed already held is still refused, the right one resumes
    side = _side(root)
    del side["seed"]
    (root / "meta" / "vitreo.json").write_text(json.dumps(side))
    with pytest.raises(ValueError, match="would record seed 4 again"):
        run(DemosConfig(root=str(root), episodes=3, seed=2, progress=False))
    assert run(DemosConfig(root=str(root), episodes=3, seed=3, progress=False))["written_now"] == 1
