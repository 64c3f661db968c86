"""`vitreo eval`, `vitreo quickstart` and `vitreo bench env` from the command line."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from vitreo.cli import main
from vitreo.eval.metrics import stats, wilson_interval


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo, hi = wilson_interval(200, 200)
    assert hi == 1.0 and lo == pytest.approx(0.9812, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_stats_ignore_non_finite():
    s = stats([1.0, 2.0, float("nan"), 3.0])
    assert s["mean"] == 2.0 and s["max"] == 3.0


def test_eval_writes_metrics_and_report(tmp_path, capsys):
    out = tmp_path / "ev"
    rc = main(["eval", "--env", "vitreo/RetinalReach-iORBIS-v0", "--policy", "analytic", "--episodes", "4",
               "--seed", "11", "--out", str(out)])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    for key in ("env_id", "policy", "episodes", "success_rate", "success_ci95", "tip_error_mm", "rcm_error_mm",
                "scleral_force_mN"):
        assert key in m
    for key in ("tip_error_mm", "rcm_error_mm", "scleral_force_mN"):
        assert set(m[key]) >= {"mean", "p95", "max"}
    assert m["episodes"] == 4 and len(m["per_episode"]) == 4
    assert [e["seed"] for e in m["per_episode"]] == [11, 12, 13, 14]
    assert m["success_rate"] == 1.0
    report = (out / "report.md").read_text()
    assert "success rate" in report and "RCM error" in report
    assert report in capsys.readouterr().out  # the same table is printed
    assert json.loads((out / "config.json").read_text())["episodes"] == 4


def test_eval_is_deterministic(tmp_path):
    runs = []
    for name in ("a", "b"):
        main(["eval", "--episodes", "2", "--seed", "3", "--out", str(tmp_path / name)])
        runs.append(json.loads((tmp_path / name / "metrics.json").read_text()))
    assert runs[0]["per_episode"] == runs[1]["per_episode"]


def test_unknown_env_is_a_clear_cli_error(tmp_path, capsys):
    rc = main(["eval", "--env", "vitreo/Nope-v0", "--out", str(tmp_path)])
    assert rc == 2
    assert "unknown environment id 'vitreo/Nope-v0'" in capsys.readouterr().err


def test_console_script_quickstart(tmp_path):
    r = subprocess.run([sys.executable, "-m", "vitreo.cli", "quickstart", "--episodes", "3", "--bc-steps", "50",
                        "--out", str(tmp_path / "qs")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "success rate" in r.stdout and "coverage" in r.stdout
    for f in ("demos/meta/info.json", "bc/checkpoints/last", "eval/metrics.json", "eval/report.md",
              "eval/coverage_map.png"):
        assert (tmp_path / "qs" / f).exists(), f
    # its defaults: demonstrations over the whole visible region (the grid's), BC blind to the velocities
    assert json.load(open(tmp_path / "qs" / "demos" / "meta" / "vitreo.json"))["target_region"]["name"] == "visible"
    assert json.load(open(tmp_path / "qs" / "bc" / "config.json"))["drop_velocities"] is True
    # a rerun into the same folder with other options is refused by name: it would reuse the trained policy
    r = subprocess.run([sys.executable, "-m", "vitreo.cli", "quickstart", "--episodes", "3", "--bc-steps", "60",
                        "--target-region", "patch", "--out", str(tmp_path / "qs")], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 2 and "was made with --bc-steps 50, --target-region visible" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr


def test_eval_against_the_baseline_on_the_grid(tmp_path):
    from vitreo.eval.run import EvalConfig, run

    m = run(EvalConfig(policy="analytic", baseline="analytic", targets="grid", out=str(tmp_path / "g"), workers=2,
                       progress=False))
    assert m["episodes"] > 300 and m["coverage"] == 1.0 and m["coverage_vs_baseline"] == 1.0
    assert m["per_episode"] == m["baseline_per_episode"]  # identical seeds and targets, deterministic
    assert set(m["rcm_share_over_mm"]) == {"0.1", "0.5"}
    # inside / outside the training region (the analytic expert: the task's default ±20° patch)
    assert m["training_region"]["spec"]["name"] == "patch"
    assert (m["targets_inside"], m["targets_outside"]) == (132, 206)
    assert m["coverage_inside"] == m["coverage_outside"] == 1.0
    assert m["baseline_summary"]["targets_inside"] == 132
    assert sum(e["in_training_region"] for e in m["per_episode"]) == 132
    m1 = run(EvalConfig(policy="analytic", episodes=6, out=str(tmp_path / "w1"), workers=1, progress=False))
    m2 = run(EvalConfig(policy="analytic", episodes=6, out=str(tmp_path / "w2"), workers=2, progress=False))
    assert m1["per_episode"] == m2["per_episode"]  # workers do not change results
    assert m1["coverage"] is None  # coverage is defined on the grid
    png = (tmp_path / "g" / "coverage_map.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    report = (tmp_path / "g" / "report.md").read_text()
    assert "| metric | analytic | analytic |" in report
    assert "| coverage inside / outside the training region (targets) | 1.000 (132) / 1.000 (206) |" in report
    assert "Training region: the ±20° patch" in report


def test_bench_env_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "env", "--steps", "300", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["env_physics_steps_per_s"] > 0 and r["raw_mj_step_steps_per_s"] > 0
    assert r["env_over_raw_total"] == pytest.approx(r["env_physics_steps_per_s"] / r["raw_mj_step_steps_per_s"])
    assert r["env_over_raw"] == pytest.approx(float(np.median(r["env_over_raw_rounds"])), abs=1e-3)
    assert len(r["env_over_raw_rounds"]) == 8
    assert r["expert_act_ms"]["p99"] >= r["expert_act_ms"]["p50"] > 0
    assert r["expert_act_cpu_ms"]["p99"] >= r["expert_act_cpu_ms"]["p50"] > 0
    assert r["env_over_raw_cpu"] > 0 and len(r["env_over_raw_cpu_rounds"]) == 8
    assert "ratio env / raw" in capsys.readouterr().out


def test_bench_env_all_reports_every_env(tmp_path, capsys):
    from vitreo.envs import ENV_IDS

    out = tmp_path / "all.json"
    assert main(["bench", "env", "--all", "--steps", "40", "--expert-episodes", "1", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert [e["env_id"] for e in r["envs"]] == list(ENV_IDS)
    assert all(e["env_over_raw"] > 0 and e["expert_act_ms"]["n"] > 0 for e in r["envs"])
    # the timed commands keep every episode going: the figure times steps, not resets (random stage
    # commands ended the tool change after 3.6 steps on average, 11 resets in these 40 steps)
    assert all(e["resets_during_run"] == 0 for e in r["envs"]), [e["resets_during_run"] for e in r["envs"]]
    assert r["goals_met"] == all(e["goals_met"] for e in r["envs"])
    text = capsys.readouterr().out
    assert all(env_id in text for env_id in ENV_IDS)
    assert main(["bench", "env", "--expert-episodes", "0"]) == 2  # a clear error, nothing measured
    assert "expert-episodes must be at least 1" in capsys.readouterr().err


def test_bench_demos_and_train_report_their_figures():
    from vitreo.eval.bench import BenchDemosConfig, BenchTrainConfig, format_demos, format_train, run_demos, run_train

    d = run_demos(BenchDemosConfig(rollout_episodes=2, state_episodes=2, pixel_episodes=1, speedup_episodes=4))
    for k in ("rollout_frames_per_s", "written_state_frames_per_s", "written_video_frames_per_s"):
        assert d[k] > 0
    assert d["speedup_2_over_1"] == pytest.approx(d["workers_1_seconds"] / d["workers_2_seconds"])
    assert d["written_state_over_rollout"] == pytest.approx(d["written_state_frames_per_s"] / d["rollout_frames_per_s"])
    assert d["rollout_frames_per_s"] > d["written_state_frames_per_s"] > d["written_video_frames_per_s"]
    assert "speed-up" in format_demos(d)
    t = run_train(BenchTrainConfig(demo_episodes=2, bc_steps=20, ppo_steps=512, ppo_warmup=256, ppo_rounds=2,
                                   substeps_sweep=[5], reader_samples=40))
    assert t["reader_speedup"] == pytest.approx(t["cached_reader_samples_per_s"] / t["lerobot_reader_samples_per_s"])
    assert len(t["reader_rounds"]["cached"]) == 2 and t["reader_dataset_frames"] > 0
    assert "cached columns" in format_train(t)
    from lerobot.datasets import dataset_reader  # the bench leaves LeRobot's reader as it found it
    assert not getattr(dataset_reader.DatasetReader._query_hf_dataset, "vitreo_cached", False)
    assert "__getstate__" not in dataset_reader.DatasetReader.__dict__
    assert t["bc_samples_per_s"] > 0 and 0 <= t["bc_data_wait_fraction"] <= 1
    assert t["ppo_ratio"] == pytest.approx(t["ppo_steps_per_s_ours"] / t["ppo_steps_per_s_reacher_v5"])
    assert len(t["ppo_round_ratios"]) == 2 and t["ppo_steps_per_s_ours"] == max(t["ppo_rounds_ours"])
    assert "Reacher-v5" in format_train(t)
    # per physics step: ours integrates 20 physics steps per control step, Reacher-v5 2 (its frame_skip)
    assert t["reacher_v5_frame_skip"] == 2
    assert t["ppo_ratio_per_physics_step"] == pytest.approx(t["ppo_ratio"] * 20 / 2)
    # issue #16 retired the Reacher-v5 goal: goals_met is the BC data wait and the env-process scaling only
    assert t["goals_met"] == (t["bc_data_wait_fraction"] <= t["bc_data_wait_goal"]
                              and t["ppo_workers_speedup"] >= t["ppo_workers_speedup_goal"])
    assert t["substeps_shipped"] == 20 and set(t["substeps_sweep"]) == {"5"}
    assert t["substeps_sweep"]["5"]["ppo_ratio"] == pytest.approx(
        t["substeps_sweep"]["5"]["ppo_steps_per_s"] / t["ppo_steps_per_s_reacher_v5"])
    assert "substeps per control step" in format_train(t)
    assert t["ppo_workers_speedup"] == pytest.approx(t["ppo_steps_per_s_workers"] / t["ppo_steps_per_s_1_worker"])
    assert t["ppo_steps_per_s_1_worker"] == t["ppo_steps_per_s_ours"] and "env processes" in format_train(t)
    with pytest.raises(ValueError, match="substeps_sweep"):
        run_train(BenchTrainConfig(substeps_sweep=[0]))
    s = run_train(BenchTrainConfig(ppo_steps=512, ppo_warmup=256, ppo_rounds=1, workers=2, scaling_only=True))
    assert s["ppo_workers"] == 2 and len(s["ppo_rounds_workers"]) == 1 and "bc_samples_per_s" not in s
    assert "worker scaling only" in format_train(s)
    # Amdahl's bound from the share of one process's time spent stepping the environments
    e = s["ppo_env_share_1_worker"]
    assert 0.05 < e < 1 and s["ppo_workers_speedup_bound"] == pytest.approx(1 / ((1 - e) + e / 2))
    assert t["ppo_workers_speedup_bound"] < 2 and "(Amdahl)" in format_train(s) and "(Amdahl)" in format_train(t)
    with pytest.raises(ValueError, match="between 1 and the number of environments"):
        run_train(BenchTrainConfig(workers=9, scaling_only=True))


def test_bench_substeps_sweep_integrates_that_many_physics_steps():
    from vitreo.eval.bench import _with_substeps
    from vitreo.train.sb3 import SB3Config, make_env_fn

    env = _with_substeps(make_env_fn(SB3Config(algo="ppo"), 0), 5)()
    t0 = env.unwrapped.data.time
    env.step(env.action_space.sample() * 0)
    assert env.unwrapped.data.time - t0 == pytest.approx(5 * env.unwrapped.model.opt.timestep)
    env.close()


def test_rerun_dashboard_verifies_and_has_the_documented_entities(tmp_path):
    from pathlib import Path

    from vitreo.eval.dashboard import entity_paths
    from vitreo.eval.run import EvalConfig, run

    rrd = tmp_path / "run.rrd"
    run(EvalConfig(policy="analytic", baseline="analytic", episodes=2, out=str(tmp_path / "e"), rerun=str(rrd),
                   env_kwargs={"obs_mode": "pixels", "image_size": 32}, progress=False))
    rerun = str(Path(sys.executable).with_name("rerun"))
    env = dict(os.environ, RERUN_ANALYTICS="false")
    v = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120, env=env)
    assert v.returncode == 0, v.stderr[-2000:]
    assert "verified without error" in v.stdout + v.stderr
    p = subprocess.run([rerun, "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120, env=env)
    for role in ("policy", "baseline"):
        for ep in (0, 1):
            for path in entity_paths(role, ep):
                assert path in p.stdout, path


def test_view_needs_an_existing_recording(tmp_path, capsys):
    assert main(["view", str(tmp_path / "missing.rrd")]) == 2
    assert "no such recording" in capsys.readouterr().err


def test_viewer_ports_need_the_web_viewer(tmp_path, capsys):
    rec = tmp_path / "x.rrd"
    rec.write_bytes(b"RRF2")
    # before: the native viewer opened and --port was ignored without a word
    assert main(["view", str(rec), "--port", "9191"]) == 2
    err = capsys.readouterr().err
    assert "--port set the web viewer's ports: add --web" in err
    assert main(["view", str(rec), "--grpc-port", "9877", "--port", "9191"]) == 2
    assert "--port and --grpc-port" in capsys.readouterr().err
    # `dataset view` refuses them before it writes its recording
    assert main(["dataset", "view", str(tmp_path / "missing"), "--out", str(tmp_path / "d.rrd"),
                 "--port", "9191"]) == 2
    assert "add --web" in capsys.readouterr().err and not (tmp_path / "d.rrd").exists()


def test_train_help_marks_the_dataset_required_where_it_is(capsys):
    for algo, required in (("bc", True), ("act", True), ("dagger", False)):
        assert main(["train", algo, "--help"]) == 0
        usage = capsys.readouterr().out.split("\n\n")[0]
        assert ("[--dataset DATASET]" not in usage and "--dataset DATASET" in usage) == required, usage


def test_view_refuses_a_file_that_is_no_recording_and_a_missing_display(tmp_path, capsys, monkeypatch):
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a recording")
    assert main(["view", str(junk)]) == 2
    assert "is not a rerun recording" in capsys.readouterr().err
    import rerun as rr

    rec = tmp_path / "ok.rrd"
    stream = rr.RecordingStream("vitreo_test")
    stream.save(str(rec))
    stream.log("x", rr.Points3D([[0.0, 0.0, 0.0]]))
    stream.disconnect()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform.startswith("linux"):  # before: rerun's own winit error after the viewer started
        assert main(["view", str(rec)]) == 2
        err = capsys.readouterr().err
        assert "no display" in err and "--web" in err


def _reject_nan(name):
    raise AssertionError(f"non-standard JSON constant {name}")


def test_outputs_are_strict_json_with_ordinary_permissions(tmp_path):
    import stat

    from vitreo.eval.run import EvalConfig, run

    # the tip mode cannot turn the eye: no success, so no time to target — a NaN mean, written as null
    out = tmp_path / "e"
    run(EvalConfig(env_id="vitreo/EyeRotation-TwoArm-v0", policy="analytic", episodes=1, out=str(out),
                   env_kwargs={"action_mode": "tip", "max_episode_steps": 20}, progress=False))
    m = json.loads((out / "metrics.json").read_text(), parse_constant=_reject_nan)
    assert m["success_rate"] == 0.0 and m["time_to_target_s"]["mean"] is None
    umask = os.umask(0)
    os.umask(umask)
    for p in ("metrics.json", "report.md", "config.json"):
        assert stat.S_IMODE(os.stat(out / p).st_mode) == 0o666 & ~umask, p  # not mkstemp's owner-only 0600


def test_grid_targets_are_refused_where_the_task_has_none(tmp_path, capsys):
    for env_id in ("vitreo/EyeRotation-TwoArm-v0", "vitreo/ToolChange-iORBIS-v0"):
        assert main(["eval", "--env", env_id, "--targets", "grid", "--out", str(tmp_path / "g")]) == 2
        assert "--targets grid" in capsys.readouterr().err
    # the bound comes from EvalConfig (vitreo.options): exit status 2 and one line naming the option
    assert main(["eval", "--workers", "0", "--out", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err
    assert "workers must be at least 1, got 0" in err and len(err.strip().splitlines()) == 1


def test_eval_of_a_policy_defaults_to_the_environment_it_was_trained_on(tmp_path, capsys):
    """`vitreo eval --policy RUN` without --env evaluates on the run's own environment (here a TUM DAgger run;
    the default iORBIS env would not even fit its input), and another --env is refused by name."""
    from vitreo.train.config import DAggerConfig
    from vitreo.train.dagger import train

    run = tmp_path / "tum"
    train(DAggerConfig(env_id="vitreo/RetinalReach-TUM-v0", out=str(run), rounds=0, initial_episodes=1, bc_steps=5,
                       eval_episodes=0, coverage_spacing_deg=0.0, max_episode_steps=20, progress=False))
    out = tmp_path / "ev"
    assert main(["eval", "--policy", str(run), "--baseline", "none", "--episodes", "1", "--out", str(out)]) == 0
    assert json.loads((out / "metrics.json").read_text())["env_id"] == "vitreo/RetinalReach-TUM-v0"
    capsys.readouterr()
    rc = main(["eval", "--env", "vitreo/RetinalReach-iORBIS-v0", "--policy", str(run), "--episodes", "1",
               "--out", str(tmp_path / "no")])
    err = capsys.readouterr().err
    assert rc == 2 and "was trained on vitreo/RetinalReach-TUM-v0, not vitreo/RetinalReach-iORBIS-v0" in err
    assert not (tmp_path / "no").exists()


def test_one_checkpoint_of_a_dagger_run_is_a_policy(tmp_path):
    """`vitreo eval --policy runs/NAME/checkpoints/step-RRRRRRRRR` evaluates round RR's policy of a DAgger run
    (the README's promise), with the run's own environment and settings; an incomplete one is refused."""
    import shutil

    import torch

    from vitreo.policies import load_policy
    from vitreo.train.config import DAggerConfig
    from vitreo.train.dagger import train

    run = tmp_path / "dag"
    train(DAggerConfig(out=str(run), rounds=1, initial_episodes=1, episodes_per_round=1, bc_steps=5,
                       eval_episodes=0, coverage_spacing_deg=0.0, max_episode_steps=20, progress=False))
    r0, r1 = (run / "checkpoints" / f"step-{r:09d}" for r in (0, 1))
    w0, w1, last = (load_policy(str(p)).net.state_dict() for p in (r0, r1, run))
    assert any(not torch.equal(w0[k], w1[k]) for k in w0)  # two rounds, two policies
    assert all(torch.equal(w1[k], last[k]) for k in w1)  # the run folder is its last round
    out = tmp_path / "ev"
    assert main(["eval", "--policy", str(r0), "--baseline", "none", "--episodes", "1", "--out", str(out)]) == 0
    assert json.loads((out / "metrics.json").read_text())["episodes"] == 1
    broken = tmp_path / "broken" / "checkpoints" / "step-000000000"
    shutil.copytree(run, broken.parent.parent)
    (broken / "model.safetensors").unlink()
    with pytest.raises(ValueError, match="incomplete"):
        load_policy(str(broken))
