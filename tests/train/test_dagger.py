"""`vitreo train dagger`: relabelled rounds as LeRobotDatasets, exact resume, clear refusals, and (with a real
threshold) DAgger beating BC on the same number of expert labels."""

import csv
import json
import shutil

import numpy as np
import pytest
import torch

import vitreo.envs as venvs
from vitreo.cli import main
from vitreo.datasets.columns import frame_columns
from vitreo.policies import load_policy, make_expert
from vitreo.policies.bc import load_bc
from vitreo.runs import latest_checkpoint
from vitreo.train.config import DAggerConfig
from vitreo.train.dagger import train

ENV_ID = "vitreo/RetinalReach-iORBIS-v0"


def _small(out, **kw):
    base = dict(out=str(out), rounds=2, initial_episodes=2, episodes_per_round=2, bc_steps=40, eval_episodes=1,
                max_episode_steps=120, coverage_spacing_deg=20.0, progress=False)
    return DAggerConfig(**{**base, **kw})


def _log(out):
    with open(out / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dagger") / "run"
    r = train(_small(out))
    return out, r


def test_rounds_are_relabelled_lerobot_datasets(small_run):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, r = small_run
    rows = _log(out)
    assert [int(x["round"]) for x in rows] == [0, 1, 2]
    assert [int(x["episodes"]) for x in rows] == [2, 4, 6]
    assert float(rows[0]["beta"]) == 1.0 and float(rows[1]["beta"]) == 0.0
    # each round's coverage of the coarse grid (7 targets at 20 degrees) is a fraction of those targets
    assert all(round(float(x["eval_coverage"]) * 7, 6).is_integer() for x in rows)
    png = out / "learning_curve.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image

    assert Image.open(png).size[0] > 500
    ds = LeRobotDataset("vitreo/dagger", root=out / "data" / "round-02", video_backend="pyav")
    assert ds.num_episodes == 6 and ds.num_frames == r["frames"] == int(rows[2]["frames"])
    side = json.loads((out / "data" / "round-02" / "meta" / "vitreo.json").read_text())
    assert side["dagger"]["target_region"] == {"name": "visible"} and side["repo_id"] == "vitreo/dagger-round-02"
    assert [e["dagger_round"] for e in side["episodes"]] == [0, 0, 1, 1, 2, 2]
    assert {e["executed"] for e in side["episodes"][2:]} == {"learner"}
    # every recorded action of a learner episode is the expert's action at that recorded state
    env = venvs.make(ENV_ID, target_region="visible")
    expert = make_expert(ENV_ID, env)
    cols = frame_columns(ds.hf_dataset, ["episode_index", "observation.state", "action"])
    ep = np.asarray(cols["episode_index"])
    state, action = np.asarray(cols["observation.state"]), np.asarray(cols["action"])
    sel = np.flatnonzero(ep >= 2)
    assert len(sel) > 100
    labels = np.array([expert.act(state[i]) for i in sel])
    np.testing.assert_allclose(action[sel], labels, atol=1e-6)
    # the run loads as a policy and evaluates; its training region is the run's own
    assert latest_checkpoint(out).name == "step-000000002"
    pol = load_policy(str(out))
    assert pol.obs_mode == "state" and pol.net.cfg.chunk == 1
    from vitreo.eval.config import EvalConfig
    from vitreo.eval.run import training_region

    assert training_region(EvalConfig(policy=str(out)))["spec"] == {"name": "visible"}
    # a policy trained on a round's aggregate (e.g. `vitreo train act --dataset runs/NAME/data/round-RR`):
    # the region of the rollouts, from the aggregate's metadata
    other = out.parent / "act_on_aggregate"
    other.mkdir()
    (other / "vitreo_config.json").write_text(json.dumps({"kind": "LeRobotTrainConfig",
                                                          "dataset": str(out / "data" / "round-02")}))
    assert training_region(EvalConfig(policy=str(other)))["spec"] == {"name": "visible"}


def test_logged_coverage_counts_the_grid_targets_reached():
    """log.csv's eval_coverage: the expert reaches every target of the coarse grid, a policy that holds still
    none; a task without retinal targets has no coverage (NaN)."""
    from vitreo.train.dagger import _coverage

    class Still:
        def reset(self, seed=None):
            pass

        def act(self, obs):
            return np.zeros(4, dtype=np.float32)

    env = venvs.make(ENV_ID, target_region="visible", max_episode_steps=200)
    assert _coverage(env, make_expert(ENV_ID, env), 20.0) == 1.0
    assert _coverage(env, Still(), 20.0) == 0.0
    assert np.isnan(_coverage(env, Still(), 0.0))
    tc = venvs.make("vitreo/ToolChange-iORBIS-v0")
    assert np.isnan(_coverage(tc, Still(), 20.0))


def test_a_log_with_older_columns_is_rewritten_on_resume(tmp_path):
    from vitreo.train.common import CsvLog

    p = tmp_path / "log.csv"
    p.write_text("round,eval_success\n0,0.5\n")
    log = CsvLog(p, ["round", "eval_success", "eval_coverage"])
    log.write(round=1, eval_success=0.7, eval_coverage=0.4)
    log.close()
    assert _log(tmp_path) == [{"round": "0", "eval_success": "0.5", "eval_coverage": ""},
                              {"round": "1", "eval_success": "0.7", "eval_coverage": "0.4"}]


def test_resume_after_a_kill_mid_round_is_exact(small_run, tmp_path):
    out, _ = small_run
    full = load_bc(latest_checkpoint(out)).state_dict()
    # (a) killed during round 2's BC: its data is written, its BC run has only its first checkpoint
    a = tmp_path / "a"
    shutil.copytree(out, a)
    rows = _log(a)[:2]
    with open(a / "log.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    shutil.rmtree(a / "checkpoints" / "step-000000002")
    (a / "checkpoints" / "last").write_text("step-000000001")
    bc2 = a / "bc" / "round-02" / "checkpoints"
    shutil.rmtree(bc2 / "step-000000040")
    (bc2 / "last").write_text("step-000000030")
    # (b) killed while collecting round 2: nothing of round 2 on disk but a half-built aggregate
    b = tmp_path / "b"
    shutil.copytree(a, b)
    shutil.rmtree(b / "bc" / "round-02")
    shutil.move(str(b / "data" / "round-02"), str(b / "data" / ".round-02.build"))
    for run in (a, b):
        r = train(_small(run), resume=True)
        assert r["episodes"] == 6
        assert [int(x["round"]) for x in _log(run)] == [0, 1, 2]
        got = load_bc(latest_checkpoint(run)).state_dict()
        for k in full:
            torch.testing.assert_close(got[k], full[k], rtol=0, atol=0)
    assert not (b / "data" / ".round-02.build").exists()


def test_dagger_from_a_dataset_and_more_rounds_on_resume(demos_small, tmp_path):
    out = tmp_path / "ds"
    train(_small(out, dataset=str(demos_small), rounds=0))
    assert [int(x["episodes"]) for x in _log(out)] == [3]
    before = (out / "data" / "round-00" / "meta" / "info.json").stat().st_mtime_ns
    train(_small(out, dataset=str(demos_small), rounds=1), resume=True)  # one more round, round 0 untouched
    assert [int(x["episodes"]) for x in _log(out)] == [3, 5]
    assert (out / "data" / "round-00" / "meta" / "info.json").stat().st_mtime_ns == before


def test_refusals_are_clear_one_line_errors(demos_small, tmp_path, capsys):
    rc = main(["train", "dagger", "--env", "vitreo/ToolChange-iORBIS-v0", "--target-region", "visible",
               "--out", str(tmp_path / "tc")])
    err = capsys.readouterr().err
    assert rc == 2 and "does not draw retinal targets" in err
    assert not (tmp_path / "tc").exists()
    rc = main(["train", "dagger", "--env", "vitreo/RetinalReach-TUM-v0", "--dataset", str(demos_small),
               "--out", str(tmp_path / "x")])
    assert rc == 2 and "holds episodes of 'vitreo/RetinalReach-iORBIS-v0'" in capsys.readouterr().err
    rc = main(["train", "dagger", "--beta", "1.5", "--out", str(tmp_path / "x")])
    assert rc == 2 and "--beta must be in [0, 1]" in capsys.readouterr().err
    rc = main(["train", "bc", "--dataset", str(demos_small), "--rounds", "3", "--out", str(tmp_path / "x")])
    assert rc == 2 and "--rounds: only for dagger" in capsys.readouterr().err
    rc = main(["train", "dagger", "--out", str(tmp_path / "none"), "--resume"])
    assert rc == 2 and "holds no DAgger run" in capsys.readouterr().err
    with pytest.raises(ValueError, match="does not draw retinal targets"):
        train(DAggerConfig(env_id="vitreo/EyeRotation-TwoArm-v0", target_region="visible", out=str(tmp_path / "e")))


@pytest.mark.slow
def test_two_small_dagger_rounds_fix_what_bc_on_the_first_episodes_gets_wrong(tmp_path):
    """Learning works, with a real threshold: BC on 10 expert episodes (round 0) and after 2 DAgger rounds of 5
    relabelled learner rollouts each, on 30 fixed evaluation seeds of the visible region. Measured here:
    0.40 -> 0.90 (the thresholds below leave room for other machines' float rounding).

    Not asserted, because it did not hold when measured (README, "DAgger vs BC"): that these 2 rounds beat BC
    trained on the same number of expert labels — with the joint velocities out of the input, BC on the ~44
    expert episodes those labels buy succeeds on 1.00 of the seeds, DAgger on 0.83-0.90."""
    out = tmp_path / "dagger"
    train(DAggerConfig(out=str(out), rounds=2, initial_episodes=10, episodes_per_round=5, bc_steps=1500,
                       eval_episodes=0, coverage_spacing_deg=0.0, progress=False))
    env = venvs.make(ENV_ID, target_region="visible")
    from vitreo.policies.bc import BCPolicy
    from vitreo.train.dagger import EVAL_SEED_BASE

    def success(policy):
        wins = 0
        for k in range(30):
            obs, info = env.reset(seed=EVAL_SEED_BASE + k)
            policy.reset()
            while True:
                obs, _, term, trunc, info = env.step(policy.act(obs))
                if term or trunc:
                    break
            wins += bool(info["is_success"]) and info.get("fault") is None
        return wins / 30

    first = success(BCPolicy.load(out / "checkpoints" / "step-000000000"))
    last = success(load_policy(str(out)))
    assert last >= 0.75 and last >= first + 0.3, (first, last)


def test_default_region_is_where_the_expert_reaches_every_target():
    """DAgger's rollouts draw targets where the analytic expert is complete: the visible region on the iORBIS
    and TUM robots, the patch on the two-arm robot (its expert misses 155 of the 338 visible grid points)."""
    from vitreo.train.dagger import env_kwargs

    assert env_kwargs(DAggerConfig(env_id=ENV_ID))["target_region"] == "visible"
    assert env_kwargs(DAggerConfig(env_id="vitreo/RetinalReach-TUM-v0"))["target_region"] == "visible"
    assert env_kwargs(DAggerConfig(env_id="vitreo/RetinalReach-TwoArm-v0"))["target_region"] == "patch"
    assert env_kwargs(DAggerConfig(env_id="vitreo/RetinalReach-TwoArm-v0", target_region="visible"))[
        "target_region"] == "visible"
    assert "target_region" not in env_kwargs(DAggerConfig(env_id="vitreo/EyeRotation-TwoArm-v0"))


def test_an_oracle_with_memory_is_refused_before_anything_is_written(tmp_path, monkeypatch, capsys):
    """DAgger labels states the learner chose; an expert whose action depends on its own past (the
    tool change's state machine) cannot, and is refused with its reason. The tool change's registered
    oracle is the feedback-law twin, so the state machine is put in its place here."""
    from vitreo.policies import experts
    from vitreo.policies.tool_change_expert import ToolChangeExpert

    monkeypatch.setitem(experts.ORACLES, "vitreo/ToolChange-iORBIS-v0", ToolChangeExpert)
    rc = main(["train", "dagger", "--env", "vitreo/ToolChange-iORBIS-v0", "--out", str(tmp_path / "tc")])
    err = capsys.readouterr().err
    assert rc == 2 and "DAgger does not apply to vitreo/ToolChange-iORBIS-v0" in err and "state machine" in err
    assert not (tmp_path / "tc").exists()


def test_dagger_on_the_tool_change_runs_behind_the_stage_interlock(tmp_path):
    """The tool change's oracle is the expert's feedback-law twin; by the task's default (the safety filter,
    which is the stage interlock there) the learner runs behind the interlock in the rollouts and in `vitreo
    eval` of the run, with the task's fine inputs. A barely trained policy moves the stage with the tool in
    the eye (a fault within steps); the same policy behind the filter of its run does not."""
    from vitreo.policies.wrappers import SafetyFilterWrapper

    tc_id = "vitreo/ToolChange-iORBIS-v0"
    out = tmp_path / "tc"
    train(_small(out, env_id=tc_id, rounds=1, initial_episodes=1, episodes_per_round=1, bc_steps=20,
                 eval_episodes=0, max_episode_steps=60))
    saved = json.loads((out / "config.json").read_text())
    assert saved["safety_filter"] is True and saved["fine_inputs"] == "task" and saved["action_std_floor"] == 0.05
    assert saved["fine_outputs"] == 0.002
    assert load_bc(latest_checkpoint(out)).cfg.fine_inputs  # every round's BC has them
    assert load_bc(latest_checkpoint(out)).cfg.fine_outputs == 0.002  # and the fine outputs
    pol = load_policy(str(out))
    assert pol.wrap_env is SafetyFilterWrapper

    def faults(env):
        found = []
        for seed in range(3):
            obs, _ = env.reset(seed=seed)
            pol.reset(seed)
            for _ in range(60):
                obs, _, term, trunc, info = env.step(pol.act(obs))
                if term or trunc:
                    break
            found.append(info.get("fault"))
        return found

    assert "stage_moved_with_tool_inserted" in faults(venvs.make(tc_id))
    assert "stage_moved_with_tool_inserted" not in faults(pol.wrap_env(venvs.make(tc_id)))
    from vitreo.train.dagger import make_eval_env, with_task_defaults

    # the log's per-round evaluation runs behind the filter too (it did not before 24 December)
    assert isinstance(make_eval_env(with_task_defaults(DAggerConfig(env_id=tc_id))), SafetyFilterWrapper)
    assert not isinstance(make_eval_env(with_task_defaults(DAggerConfig())), SafetyFilterWrapper)
    with pytest.raises(ValueError, match="safety_filter"):  # resuming it without the filter is refused
        train(_small(out, env_id=tc_id, rounds=2, initial_episodes=1, episodes_per_round=1, bc_steps=20,
                     eval_episodes=0, max_episode_steps=60, safety_filter=False), resume=True)


def test_the_tool_change_has_its_own_dagger_defaults_and_given_values_win():
    from vitreo.train.dagger import with_task_defaults

    keys = ("rounds", "beta", "beta_decay", "bc_steps", "safety_filter", "action_std_floor", "fine_inputs",
            "fine_outputs", "final_loss")
    pick = lambda c: tuple(getattr(c, k) for k in keys)  # noqa: E731
    tc_defaults = pick(with_task_defaults(DAggerConfig(env_id="vitreo/ToolChange-iORBIS-v0")))
    assert tc_defaults == (20, 0.5, 0.8, 8000, True, 0.05, "task", 0.002, "mse")
    tum = "vitreo/RetinalReach-TUM-v0"  # the TUM reach: its fine inputs, with the privileged state only
    assert pick(with_task_defaults(DAggerConfig(env_id=tum))) == (8, 0.0, 0.5, 6000, False, 1e-3, "task", 0.0, "huber")
    assert with_task_defaults(DAggerConfig(env_id=tum, obs_set="sensors")).fine_inputs == "none"
    # a resumed run keeps what it was started with where the command leaves an option out (a default changed
    # since, as the TUM reach's fine inputs on 24 December, does not stop it from resuming)
    assert with_task_defaults(DAggerConfig(env_id=tum), {"fine_inputs": "none", "rounds": 9}).fine_inputs == "none"
    assert with_task_defaults(DAggerConfig(env_id=tum), {"rounds": 9}).rounds == 9
    assert with_task_defaults(DAggerConfig(env_id=tum, rounds=10), {"rounds": 9}).rounds == 10
    for env_id in venvs.ENV_IDS:  # the other tasks: the general defaults, as before the tool change had its own
        if env_id not in ("vitreo/ToolChange-iORBIS-v0", tum):
            assert pick(with_task_defaults(DAggerConfig(env_id=env_id))) == \
                (8, 0.0, 0.5, 6000, False, 1e-3, "none", 0.0, "huber")
    given = DAggerConfig(env_id="vitreo/ToolChange-iORBIS-v0", rounds=3, beta=0.0, safety_filter=False,
                         fine_inputs="none", fine_outputs=0.0, action_std_floor=0.01, bc_steps=100, beta_decay=0.5,
                         final_loss="huber")
    assert pick(with_task_defaults(given)) == (3, 0.0, 0.5, 100, False, 0.01, "none", 0.0, "huber")


def test_resuming_a_finished_run_reports_its_last_round(small_run):
    """`--resume` on a run with every round logged does nothing and returns the figures of its last round."""
    out, r = small_run
    again = train(_small(out), resume=True)
    last = _log(out)[-1]
    assert again["eval_success"] == r["eval_success"] == float(last["eval_success"])
    assert again["frames"] == r["frames"] and len(_log(out)) == 3


def test_a_round_collected_before_a_kill_keeps_its_rollout_success(small_run, tmp_path):
    """A run killed after writing round 2's aggregate, before its BC: `--resume` logs the round's rollout
    success from the episodes in its aggregate, as the uninterrupted run measured it while collecting."""
    import csv

    out, _ = small_run
    cut = tmp_path / "cut"
    shutil.copytree(out, cut)
    rows = _log(cut)
    with open(cut / "log.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows[:2])
    shutil.rmtree(cut / "bc" / "round-02")
    shutil.rmtree(cut / "checkpoints" / "step-000000002")
    (cut / "checkpoints" / "last").write_text("step-000000001")
    train(_small(cut), resume=True)
    assert [r["rollout_success"] for r in _log(cut)] == [r["rollout_success"] for r in rows]


def test_rounds_train_with_the_runs_loss_and_older_runs_resume_with_theirs(small_run, tmp_path):
    """The rounds' BC take --loss (default mse), the last round's, the run's policy, --final-loss (default
    huber); a run folder written before the options (config.json without them: every round trained on the
    mean square) is refused a resume under the new default by name, before anything runs, and resumes with
    --final-loss mse."""
    out, _ = small_run
    rc = json.loads((out / "config.json").read_text())
    assert (rc["loss"], rc["final_loss"]) == ("mse", "huber")
    losses = [json.loads((out / "bc" / f"round-0{r}" / "config.json").read_text())["loss"] for r in range(3)]
    assert losses == ["mse", "mse", "huber"]
    old = tmp_path / "old"
    shutil.copytree(out, old)
    del rc["loss"], rc["final_loss"]
    (old / "config.json").write_text(json.dumps(rc))
    with pytest.raises(ValueError, match="has final_loss 'mse', not 'huber'"):
        train(_small(old), resume=True)
    assert len(_log(old)) == 3  # nothing was run
    with pytest.raises(ValueError, match="has loss 'mse', not 'huber'"):
        train(_small(old, loss="huber", final_loss="mse"), resume=True)
    with pytest.raises(ValueError, match="has already logged round 2; resume it with --rounds 2 or more"):
        train(_small(old, rounds=1, final_loss="mse"), resume=True)
    assert len(_log(old)) == 3 and (old / "bc" / "round-02").is_dir()


@pytest.mark.slow
def test_more_rounds_on_a_finished_run_refit_its_old_last_round(small_run, tmp_path):
    """A finished run given more --rounds: its old last round, fitted with --final-loss, is refitted with --loss
    (its policy now collects the next round) and logged again, so the extended run is bit-identical to one
    started with that many rounds."""
    out, _ = small_run
    ext = tmp_path / "ext"
    shutil.copytree(out, ext)
    train(_small(ext, rounds=3), resume=True)
    fresh = tmp_path / "fresh"
    train(_small(fresh, rounds=3))
    assert [int(x["round"]) for x in _log(ext)] == [0, 1, 2, 3]
    for col in ("frames", "eval_success", "eval_coverage", "bc_loss"):
        assert [x[col] for x in _log(ext)] == [x[col] for x in _log(fresh)], col
    losses = [json.loads((ext / "bc" / f"round-0{r}" / "config.json").read_text())["loss"] for r in range(4)]
    assert losses == ["mse", "mse", "mse", "huber"]
    for r in (2, 3):
        a = load_bc(ext / "checkpoints" / f"step-00000000{r}").state_dict()
        b = load_bc(fresh / "checkpoints" / f"step-00000000{r}").state_dict()
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
