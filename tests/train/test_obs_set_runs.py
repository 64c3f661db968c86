"""The observation set travels with the data and the runs (issue #15): recorded by `vitreo demos` and the
trainers, taken by `vitreo eval`, and a policy is refused on the set it was not trained on."""

import json

import pytest

from vitreo.cli import main
from vitreo.datasets.demos import DemosConfig, run as run_demos
from vitreo.datasets.store import read_sidecar
from vitreo.train.bc import train as train_bc
from vitreo.train.config import BCConfig, SB3Config
from vitreo.train.sb3 import train as train_sb3


@pytest.fixture(scope="module")
def sensors_demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("sensors") / "demos"
    run_demos(DemosConfig(root=str(root), episodes=3, obs_set="sensors", progress=False))
    return root


def test_demos_record_the_observation_set(sensors_demos, tmp_path):
    side = read_sidecar(sensors_demos)
    assert side["obs_set"] == "sensors"
    info = json.loads((sensors_demos / "meta" / "info.json").read_text())
    names = info["features"]["observation.state"]["names"]
    assert "model_tip_w_x_mm" in names and not any(n.startswith("rcm_err") for n in names)
    assert info["features"]["observation.environment_state"]["names"][-3:] == ["model_axis_w_x", "model_axis_w_y",
                                                                               "model_axis_w_z"]
    assert "observation set: `sensors`" in (sensors_demos / "README.md").read_text()
    # resuming the folder with the other set is refused before anything is written
    with pytest.raises(ValueError, match="recorded with obs_set 'sensors', not 'privileged'"):
        run_demos(DemosConfig(root=str(sensors_demos), episodes=4, progress=False))
    assert len(read_sidecar(sensors_demos)["episodes"]) == 3


def test_a_bc_policy_is_evaluated_on_its_dataset_s_set_and_refused_on_the_other(sensors_demos, tmp_path, capsys):
    run = tmp_path / "bc"
    train_bc(BCConfig(dataset=str(sensors_demos), out=str(run), steps=30, batch_size=32, progress=False))
    out = tmp_path / "eval"
    assert main(["eval", "--policy", str(run), "--baseline", "analytic", "--episodes", "2", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["obs_set"] == "sensors" and m["baseline_summary"]["episodes"] == 2
    assert "observations: the sensors set" in (out / "report.md").read_text()
    capsys.readouterr()
    rc = main(["eval", "--policy", str(run), "--obs-set", "privileged", "--episodes", "1",
               "--out", str(tmp_path / "eval2")])
    err = capsys.readouterr().err
    assert rc != 0 and "trained with obs_set='sensors'" in err and "obs_set='privileged'" in err
    assert not (tmp_path / "eval2" / "metrics.json").exists()


def test_an_sb3_run_records_its_set_and_action_mode(tmp_path, capsys):
    run = tmp_path / "ppo"
    train_sb3(SB3Config(algo="ppo", out=str(run), steps=256, n_envs=1, workers=1, obs_set="sensors",
                        action_mode="joint_stage", progress=False))
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["obs_set"] == "sensors" and cfg["action_mode"] == "joint_stage"
    out = tmp_path / "eval"
    assert main(["eval", "--policy", str(run), "--episodes", "1", "--out", str(out)]) == 0
    assert json.loads((out / "metrics.json").read_text())["obs_set"] == "sensors"
    # one checkpoint of the run (here the untrained policy of step 0) evaluates with the run's settings
    first = run / "checkpoints" / "step-000000000"
    assert main(["eval", "--policy", str(first), "--episodes", "1", "--out", str(tmp_path / "e0")]) == 0
    assert json.loads((tmp_path / "e0" / "metrics.json").read_text())["obs_set"] == "sensors"
    capsys.readouterr()
    assert main(["eval", "--policy", str(run), "--action-mode", "joint", "--episodes", "1",
                 "--out", str(tmp_path / "e2")]) != 0
    assert "trained with action_mode='joint_stage'" in capsys.readouterr().err
    # resuming on another observation set is refused by name, not by a shape error inside SB3
    with pytest.raises(ValueError, match="has obs_set 'sensors', not 'privileged'"):
        train_sb3(SB3Config(algo="ppo", out=str(run), steps=512, n_envs=1, workers=1, action_mode="joint_stage",
                            progress=False), resume=True)


def test_train_options_that_belong_to_the_dataset_are_refused(sensors_demos, tmp_path, capsys):
    rc = main(["train", "bc", "--dataset", str(sensors_demos), "--out", str(tmp_path / "r"), "--obs-set", "sensors"])
    assert rc != 0 and "--obs-set: only for ppo, sac and dagger" in capsys.readouterr().err


def test_eval_draws_the_same_miscalibrated_robots_for_policy_and_baseline(tmp_path):
    out = tmp_path / "eval"
    assert main(["eval", "--policy", "analytic", "--baseline", "analytic", "--assembly-errors", "1,1",
                 "--episodes", "3", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["assembly_error_range"] == [1.0, 1.0]
    assert "assembly errors drawn per episode" in (out / "report.md").read_text()
    # the same seeds, the same robots: the nominal expert does exactly the same on both sides
    pol = [(e["success"], e["rcm_error_mm"]["max"]) for e in m["per_episode"]]
    bas = [(e["success"], e["rcm_error_mm"]["max"]) for e in m["baseline_per_episode"]]
    assert pol == bas
    plain = json.loads((tmp_path / "p" / "metrics.json").read_text()) if main(
        ["eval", "--policy", "analytic", "--episodes", "3", "--out", str(tmp_path / "p")]) == 0 else None
    assert [e["rcm_error_mm"]["max"] for e in plain["per_episode"]] != [x for _, x in pol]  # the errors act


def test_assembly_errors_on_another_robot_are_refused(tmp_path, capsys):
    rc = main(["eval", "--env", "vitreo/RetinalReach-TUM-v0", "--assembly-errors", "1,1", "--episodes", "1",
               "--out", str(tmp_path / "e")])
    assert rc != 0 and "has no assembly-error model" in capsys.readouterr().err
    assert main(["eval", "--assembly-errors", "1", "--episodes", "1", "--out", str(tmp_path / "f")]) != 0
    assert "expected two numbers" in capsys.readouterr().err


def test_training_faults_are_counted_by_kind(tmp_path):
    """Every training episode's end is counted, and its fault by kind (log.csv and training_faults.json)."""
    r = train_sb3(SB3Config(algo="ppo", out=str(tmp_path / "ppo"), steps=2048, n_envs=2, workers=1,
                            max_episode_steps=60, progress=False))
    tf = json.loads((tmp_path / "ppo" / "training_faults.json").read_text())
    assert tf["episodes"] == r["training_episodes"]
    assert 2048 // 60 <= tf["episodes"] <= 2048  # at least every truncation, at most one per step
    assert tf["faults"] == r["training_faults"] and set(tf["faults"]) <= {
        "retina_contact", "rcm_error", "scleral_force", "instability", "non_finite_state", "tool_left_eye"}
    import csv

    last = list(csv.DictReader(open(tmp_path / "ppo" / "log.csv")))[-1]
    assert int(last["training_episodes"]) == tf["episodes"] and int(last["training_faults"]) == sum(tf["faults"].values())
    # the learning-curve figure of SB3 runs reads the same log
    from vitreo.train.curves import read_sb3_log, rl_curve_png

    png = rl_curve_png({"ppo": tmp_path / "ppo"}, tmp_path / "curve.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert read_sb3_log(tmp_path / "ppo")[-1]["training_episodes"] == tf["episodes"]
    with pytest.raises(ValueError, match="is missing"):
        read_sb3_log(tmp_path)


def test_a_faulting_episode_is_counted_under_its_kind():
    """The count of :func:`count_episode_ends` on real step results: the TUM robot driven by one actuator
    alone breaks its software RCM (an rcm_error fault); a truncated episode counts without a fault."""
    import numpy as np

    import vitreo.envs as venvs
    from vitreo.train.sb3 import count_episode_ends

    env = venvs.make("vitreo/RetinalReach-TUM-v0", max_episode_steps=400)
    counters: dict = {}
    env.reset(seed=0)
    for _ in range(400):
        _, _, term, trunc, info = env.step(np.array([1.0, 0, 0, 0, 0], np.float32))
        count_episode_ends([info], [term or trunc], counters)
        if term or trunc:
            break
    assert info.get("fault") in ("rcm_error", "scleral_force")
    env.reset(seed=1)
    short = venvs.make("vitreo/RetinalReach-TUM-v0", max_episode_steps=3)
    short.reset(seed=1)
    for _ in range(3):
        _, _, term, trunc, info2 = short.step(np.zeros(5, np.float32))
        count_episode_ends([info2], [term or trunc], counters)
    assert counters["episodes_done"] == 2 and counters["faults"] == {info["fault"]: 1}


def test_the_dataset_view_draws_a_sensors_dataset_as_the_robot_believed_it(sensors_demos):
    """The sensors state has no eye-frame tip: the dataset view draws the model's tip and the microscope's
    goal from the registered incision (where, on the nominal robot with the eye nearly still, they are)."""
    import numpy as np

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from vitreo.eval.dataset_view import _camera, episode_trace

    ds = LeRobotDataset("vitreo/demos", root=sensors_demos, episodes=[0])
    names = ds.meta.features["observation.state"]["names"]
    frames = {k: np.stack([np.asarray(ds[i][k]) for i in range(len(ds))]) for k in ("observation.state", "action")}
    camera = _camera("vitreo/RetinalReach-iORBIS-v0")
    tr = episode_trace(frames, names, camera[-1], 50.0, camera)
    tip, goal = np.array(tr["tip_mm"]), np.array(tr["target_mm"])
    # an expert episode ends at the goal: the drawn tip ends where the drawn goal is (the stand-off point),
    # both inside the eye, millimetres from the start
    assert np.linalg.norm(tip[-1] - goal) < 0.1
    assert np.linalg.norm(tip[0] - tip[-1]) > 1.0 and np.linalg.norm(tip[-1]) < 12.1


def test_a_linear_learning_rate_decays_to_zero_at_the_run_s_steps(tmp_path, capsys):
    from vitreo.policies.sb3 import SB3Policy

    run = tmp_path / "ppo"
    # PPO's default schedule is the linear one (SB3Config.lr_schedule None)
    train_sb3(SB3Config(algo="ppo", out=str(run), steps=1024, n_envs=2, workers=1, save_every=512, progress=False))
    model = SB3Policy.load(run).model
    assert model.lr_schedule(1.0) == pytest.approx(3e-4) and model.lr_schedule(0.25) == pytest.approx(7.5e-5)
    assert model.policy.optimizer.param_groups[0]["lr"] < 3e-5  # at the end of the run: nearly 0
    assert json.loads((run / "config.json").read_text())["lr_schedule"] == "linear"
    with pytest.raises(ValueError, match="has lr_schedule 'linear', not 'constant'"):
        train_sb3(SB3Config(algo="ppo", out=str(run), steps=2048, n_envs=2, workers=1, lr_schedule="constant",
                            progress=False), resume=True)
    # a resume that names no schedule keeps the run's: the rate goes on down to 0 at the new --steps
    train_sb3(SB3Config(algo="ppo", out=str(run), steps=2048, n_envs=2, workers=1, progress=False), resume=True)
    model = SB3Policy.load(run).model
    assert model.num_timesteps == 2048 and model.policy.optimizer.param_groups[0]["lr"] < 3e-5
    # a constant-rate run (PPO's former default) resumes as one
    const = tmp_path / "ppo_const"
    train_sb3(SB3Config(algo="ppo", out=str(const), steps=512, n_envs=2, workers=1, lr_schedule="constant",
                        progress=False))
    train_sb3(SB3Config(algo="ppo", out=str(const), steps=1024, n_envs=2, workers=1, progress=False), resume=True)
    assert SB3Policy.load(const).model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(3e-4)
    assert json.loads((const / "config.json").read_text())["lr_schedule"] == "constant"
    # SAC's default stays constant
    sac = tmp_path / "sac"
    train_sb3(SB3Config(algo="sac", out=str(sac), steps=64, n_envs=1, workers=1, progress=False))
    assert json.loads((sac / "config.json").read_text())["lr_schedule"] == "constant"
    assert main(["train", "bc", "--dataset", str(run), "--out", str(tmp_path / "b"), "--lr-schedule", "linear"]) != 0
    assert "--lr-schedule linear: only for ppo, sac and act" in capsys.readouterr().err


@pytest.mark.slow
def test_the_safety_filter_prevents_the_training_faults_of_the_same_run(tmp_path):
    """Issue #15's filter row in small: the same seed and budget, with and without ``--safety-filter``; the
    exploring policy hits the retina or takes the tool out of the eye without the filter, and with it no
    training episode ends in a ``retina_contact``, ``rcm_error`` or ``tool_left_eye`` fault."""
    runs = {}
    for name, filt in (("plain", False), ("filtered", True)):
        # 20k steps: the unfiltered run's first faults came after ~12k steps (8 by 20k, measured), once the
        # policy had learned to push the tool in
        train_sb3(SB3Config(algo="ppo", out=str(tmp_path / name), steps=20480, n_envs=4, workers=1,
                            safety_filter=filt, save_every=20480, progress=False))
        runs[name] = json.loads((tmp_path / name / "training_faults.json").read_text())
    plain, filtered = runs["plain"], runs["filtered"]
    full = 4 * (20480 // 4 // 400)  # every env's completed 400-step episodes, at least
    assert plain["episodes"] >= full and filtered["episodes"] >= full
    # what the filter guards: the RCM, the retina and the trocar (the tool kept >= 1 mm inside it)
    guarded = ("retina_contact", "rcm_error", "tool_left_eye")
    assert sum(plain["faults"].get(k, 0) for k in guarded) >= 3, plain
    assert sum(filtered["faults"].get(k, 0) for k in guarded) == 0, filtered
    stats = json.loads((tmp_path / "filtered" / "safety_filter.json").read_text())
    assert stats["interventions"] > 0
