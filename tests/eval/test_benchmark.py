"""`vitreo benchmark`: the quick suite runs every policy family on Ray; the local backend gives the same
figures; finished cells are not run again (also after a SIGKILL); a failed cell is recorded and the others
go on; `--only` filters; bad suites are clear errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vitreo.eval.bench import same_figures, speedup_anatomy
from vitreo.eval.benchmark import DONE, FAMILIES, SuiteError, _last_checkpoint, load_suite, run, shipped_suite, status
from vitreo.eval.config import BenchmarkConfig

# the quick suite's cells that train in this process (no lerobot-train start-up): the local run of the
# comparison, so that the test stays within a few minutes on 2 loaded cores
CHEAP = "analytic-iorbis-reach,analytic-tum-*,bc-*,dagger-*,ppo-*,sac-*,residual-*"
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def quick_ray(tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark") / "ray"
    r = run(BenchmarkConfig(quick=True, out=str(out), backend="ray", workers=2, progress=False))
    return out, r


def test_quick_suite_on_ray_runs_every_family(quick_ray):
    out, r = quick_ray
    suite = load_suite(shipped_suite("quick"))
    assert {c.family for c in suite.cells} == set(FAMILIES)  # every family that exists is exercised
    assert r["failed"] == 0, [e.get("error") for row in r["cells"] for e in row["seeds"].values()]
    assert r["finished"] == sum(len(c.seeds) for c in suite.cells)
    written = json.loads((out / "benchmark.json").read_text())
    assert [row["name"] for row in written["cells"]] == [c.name for c in suite.cells]
    for row in written["cells"]:
        for s, e in row["seeds"].items():
            assert e["status"] == "finished", (row["name"], s)
            d = Path(e["folder"])
            assert (d / DONE).is_file() and (d / "eval" / "metrics.json").is_file()
            f = e["figures"]
            assert f["env_id"] == row["env"] and f["episodes"] >= 1 and 0.0 <= f["success_rate"] <= 1.0
            assert f["rcm_error_mm"]["max"] is not None
            if row["family"] != "analytic":
                assert (d / "run").is_dir() and e["train_wall_s"] > 0
                # a kill mid-training would resume from it: every trainer's layout, LeRobot's link included
                assert _last_checkpoint(d / "run") is not None, row["name"]
                assert f["baseline"] == "analytic" and f["baseline_summary"]["episodes"] == f["episodes"]
        agg = row["aggregate"]
        assert agg["seeds"] == len(row["seeds"]) and agg["episodes"] == sum(
            e["figures"]["episodes"] for e in row["seeds"].values())
        lo, hi = agg["success_ci95_pooled"]
        assert lo <= agg["success_mean"] <= hi
        assert row["baseline"] is not None
    bc = next(row for row in written["cells"] if row["name"] == "bc-iorbis")
    assert len(bc["seeds"]) == 2 and bc["aggregate"]["success_std"] is not None
    assert bc["target_status"]["met"] in (True, False)  # a target, judged
    # the residual policy adds at most 30 % to the expert: on these two seeds it succeeds where the expert does
    res = next(row for row in written["cells"] if row["name"] == "residual-iorbis")
    assert res["aggregate"]["success_mean"] == res["baseline"]["success_rate"] == 1.0
    md = (out / "benchmark.md").read_text()
    for c in suite.cells:
        assert f"| {c.name} |" in md
    assert len(written["plots"]) == 3
    for p in written["plots"]:
        assert (out / p).read_bytes()[:8] == PNG
    # the demonstrations were shared: bc seed 0, act and diffusion use one folder, bc seed 1 another
    assert len(list((out / "demos").iterdir())) == 2
    # bc-dagger-data trained on dagger-iorbis's final aggregate, after that cell had finished
    used = json.loads((out / "cells" / "bc-dagger-data" / "seed-0" / "cell.json").read_text())["dataset"]
    assert Path(used) == (out / "cells" / "dagger-iorbis" / "seed-0" / "run" / "data" / "round-01").resolve()
    src_done = json.loads((out / "cells" / "dagger-iorbis" / "seed-0" / DONE).read_text())
    assert src_done["ended"] <= json.loads((out / "cells" / "bc-dagger-data" / "seed-0" / DONE).read_text())["started"]
    timing = json.loads((out / "timing.json").read_text())
    assert all(c["submitted"] <= c["started"] <= c["ended"] <= c["returned"] for c in timing["cells"])
    assert timing["ray_init_s"] > 0 and timing["ray_shutdown_s"] >= 0
    a = speedup_anatomy(timing, timing, timing["wall_s"], timing["wall_s"], 2)
    # the tasks ran inside the pool's wall time, two at a time at most
    assert 0 < a["ray_busy_span_s"] < timing["wall_s"] and a["ray_task_s"] <= 2 * a["ray_busy_span_s"] + 1e-6
    assert a["ray_first_worker_start_s"] >= 0


def test_ray_pool_submits_a_task_only_when_its_cpus_are_free():
    """A 2-CPU task behind a 1-CPU one on a 2-CPU Ray is not submitted (nor shown running) while the first
    runs, and the tasks after it keep their place; without the CPU count it was submitted at once and waited
    inside Ray, its wait counted as scheduling overhead."""
    import ray

    from vitreo.eval.benchmark import _Progress, _ray_pool, _RayItem

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        @ray.remote(max_retries=0)
        def work(seconds):
            t = time.time()
            time.sleep(seconds)
            return {"status": "finished", "started": t, "ended": time.time()}

        def items():
            return [_RayItem((k,), work.options(num_cpus=c), (s,), k, cpus=c)
                    for k, c, s in (("a", 1, 1.5), ("b", 2, 0.3), ("c", 1, 0.8), ("d", 1, 0.8))]

        recs = {it.key[0]: rec for it, rec in _ray_pool(ray, items(), 2, _Progress(4, 0, False), cpus=2)}
        old = {it.key[0]: rec for it, rec in _ray_pool(ray, items(), 2, _Progress(4, 0, False))}
    finally:
        ray.shutdown()
    assert all(r["status"] == "finished" for r in recs.values())
    a, b, c, d = (recs[k] for k in "abcd")
    assert b["submitted"] >= a["returned"]  # b waited for a's CPU outside Ray
    assert b["started"] - b["submitted"] < a["ended"] - a["started"]  # so its own wait is Ray's, not a's run
    assert c["submitted"] >= b["returned"] and d["submitted"] >= b["returned"]  # c, d did not jump ahead of b
    assert c["submitted"] < d["returned"] and d["submitted"] < c["returned"]  # then two at a time
    # the same queue without the CPU count: b is submitted beside a and its wait for a shows as overhead
    assert old["b"]["submitted"] < old["a"]["returned"] and old["b"]["started"] >= old["a"]["ended"]


def test_speedup_anatomy_splits_the_wall_time():
    def task(start, end, **kw):
        return dict(status="finished", cell="c", seed=0, started=start, ended=end, **kw)

    # local: two 10-s tasks one after the other, 2 s of set-up / report around them
    local = {"wall_s": 21.0, "demos": {}, "cells": [task(100.5, 110.5), task(110.5, 120.5)]}
    # ray: 4 s of start-up, then both at once, each 12 s (imports again, shared cores); 1 s after
    ray = {"wall_s": 18.0, "ray_init_s": 3.0, "ray_shutdown_s": 0.5, "demos": {},
           "cells": [task(205.0, 217.0, submitted=204.0), task(205.5, 217.5, submitted=204.0),
                     {"status": "failed", "cell": "x", "seed": 0, "error": "e"}]}
    a = speedup_anatomy(local, ray, 22.0, 20.0, 2)
    assert a["local_task_s"] == 20.0 and a["local_outside_tasks_s"] == 2.0
    assert a["ray_task_s"] == 24.0 and a["ray_busy_span_s"] == 12.5 and a["ray_outside_tasks_s"] == 7.5
    assert a["ray_first_worker_start_s"] == 1.0 and a["setup_and_report_ray_s"] == 2.0
    assert a["speedup_bound_serial"] == pytest.approx(22.0 / (2.0 + 10.0))
    assert a["speedup_bound_ray_costs"] == pytest.approx(22.0 / (7.5 + 12.0))


def test_local_backend_gives_the_same_figures_filters_and_resumes(quick_ray, tmp_path):
    ray_out, _ = quick_ray
    local = tmp_path / "local"
    cfg = BenchmarkConfig(quick=True, out=str(local), only=CHEAP, progress=False)
    r = run(cfg)
    ran = [row["name"] for row in r["cells"] if row["aggregate"]]
    assert ran and not any(n.startswith(("act", "diffusion", "analytic-two", "analytic-eye")) for n in ran)
    skipped = [row for row in r["cells"] if not row["aggregate"]]  # --only filtered; the table lists them
    assert {row["name"] for row in skipped} == {"act-iorbis-state", "diffusion-iorbis-state", "analytic-two-arm-reach",
                                                "analytic-eye-rotation", "analytic-tool-change"}
    assert all(e["status"] == "not run" for row in skipped for e in row["seeds"].values())
    assert r["failed"] == 0 and not (local / "cells" / "act-iorbis-state").exists()
    assert same_figures(local, ray_out) == []  # every figure of every episode, local == Ray
    # ... and the comparison does see a difference
    m = local / "cells" / "bc-iorbis" / "seed-1" / "eval" / "metrics.json"
    text = m.read_text()
    d = json.loads(text)
    d["per_episode"][0]["final_tip_error_mm"] += 1e-9
    m.write_text(json.dumps(d))
    assert same_figures(local, ray_out) == ["cells/bc-iorbis/seed-1"]
    m.write_text(text)
    # a second invocation runs nothing again
    marks = {p: p.stat().st_mtime_ns for p in local.glob(f"cells/*/seed-*/{DONE}")}
    assert len(marks) == r["finished"]
    r2 = run(cfg)
    assert r2["cells_run"] == 0 and r2["cells_cached"] == r["finished"]
    assert {p: p.stat().st_mtime_ns for p in local.glob(f"cells/*/seed-*/{DONE}")} == marks
    assert json.loads((local / "benchmark.json").read_text())["finished"] == r["finished"]


# one seed, one short evaluation episode per cell
TINY_DEFAULTS = """
[defaults]
seeds = [0]
eval = { episodes = 1, max_episode_steps = 60 }
"""

SUITE_WITH_A_FAILURE = TINY_DEFAULTS + """
[[cells]]
name = "analytic-first"
env = "vitreo/RetinalReach-iORBIS-v0"
family = "analytic"

[[cells]]
name = "ppo-broken"
env = "vitreo/RetinalReach-iORBIS-v0"
family = "ppo"
train = { steps = 64, n_envs = 1, save_every = 0 }   # refused by vitreo train ppo when it runs

[[cells]]
name = "analytic-after"
env = "vitreo/RetinalReach-TUM-v0"
family = "analytic"
"""


def test_a_failed_cell_is_recorded_and_the_others_go_on(tmp_path, capsys):
    suite = tmp_path / "suite.toml"
    suite.write_text(SUITE_WITH_A_FAILURE)
    out = tmp_path / "out"
    cfg = BenchmarkConfig(suite=str(suite), out=str(out), progress=False)
    r = run(cfg)
    assert (r["finished"], r["failed"]) == (2, 1)
    bad = out / "cells" / "ppo-broken" / "seed-0"
    text = (bad / "error.txt").read_text()
    assert "save-every must be at least 1" in text.splitlines()[0] and "Traceback" in text
    assert not (bad / DONE).exists()
    assert (out / "cells" / "analytic-after" / "seed-0" / DONE).is_file()
    row = next(row for row in r["cells"] if row["name"] == "ppo-broken")
    assert row["seeds"]["0"]["status"] == "failed" and "save-every" in row["seeds"]["0"]["error"]
    md = (out / "benchmark.md").read_text()
    assert "Failed:" in md and "ppo-broken" in md.split("Failed:")[1]
    # each finished run records the code it ran, and the table names it
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                          cwd=Path(__file__).parent).stdout.strip()
    prov = json.loads((out / "cells" / "analytic-after" / "seed-0" / DONE).read_text())["provenance"]
    assert prov["commit"] == (head or None) and prov["versions"]["mujoco"] and prov["cpus"] == os.cpu_count()
    import torch

    assert prov["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert f"at vitreo commit `{(head or 'unknown')[:12]}" in md
    assert f"torch's {prov['torch_cpu_capability']} kernels" in md and (prov["cpu"] or "") in md
    # again: the failed cell is tried again, the finished ones are not
    marks = {p: p.stat().st_mtime_ns for p in out.glob(f"cells/*/seed-*/{DONE}")}
    err_before = (bad / "error.json").stat().st_mtime_ns
    r2 = run(cfg)
    assert r2["cells_run"] == 1 and (r2["finished"], r2["failed"]) == (2, 1)
    assert {p: p.stat().st_mtime_ns for p in out.glob(f"cells/*/seed-*/{DONE}")} == marks
    assert (bad / "error.json").stat().st_mtime_ns != err_before
    # a cell whose entry in the suite changed is run again, with its new spec
    suite.write_text(SUITE_WITH_A_FAILURE.replace('env = "vitreo/RetinalReach-TUM-v0"\nfamily = "analytic"',
                                                  'env = "vitreo/RetinalReach-TUM-v0"\nfamily = "analytic"\n'
                                                  'eval = { episodes = 2 }'))
    capsys.readouterr()
    r3 = run(cfg)
    assert r3["cells_run"] == 2  # ppo-broken again, analytic-after with 2 episodes
    # the finished run it replaces is named (the failed one had nothing to lose)
    assert "1 finished run(s) of changed cells are run afresh, their earlier results replaced: analytic-after/0" \
        in capsys.readouterr().err
    after = out / "cells" / "analytic-after" / "seed-0"
    assert json.loads((after / "eval" / "metrics.json").read_text())["episodes"] == 2
    first = out / "cells" / "analytic-first" / "seed-0" / DONE
    assert first.stat().st_mtime_ns == marks[first]
    # a run computed at another commit is told apart in the table
    done = json.loads(first.read_text())
    done["provenance"]["commit"] = "0123456789abcdef"
    first.write_text(json.dumps(done))
    run(cfg)
    md = (out / "benchmark.md").read_text()
    assert "more than one commit" in md and "- vitreo `0123456789ab`" in md and "analytic-first/0" in md


SUITE_TO_KILL = """
[defaults]
seeds = [0]

[[cells]]
name = "short"
env = "vitreo/RetinalReach-iORBIS-v0"
family = "analytic"
eval = { episodes = 1, max_episode_steps = 40 }

[[cells]]
name = "long"
env = "vitreo/EyeRotation-TwoArm-v0"
family = "analytic"
eval = { episodes = 6 }
"""


def _kill_benchmark_when(tmp_path: Path, suite_text: str, ready, what: str, limit_s: float, poll_s: float):
    """Start `vitreo benchmark --suite` (the text) as a process, SIGKILL it once ``ready(out)`` holds (within
    ``limit_s``, or fail naming ``what`` it did not reach); return the suite's path and the --out folder."""
    suite = tmp_path / "suite.toml"
    suite.write_text(suite_text)
    out = tmp_path / "out"
    env = dict(os.environ, HF_HUB_OFFLINE="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "vitreo.cli", "benchmark", "--suite", str(suite), "--out",
                             str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    t0 = time.monotonic()
    while not ready(out):
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.monotonic() - t0 < limit_s, f"the benchmark did not reach {what}"
        time.sleep(poll_s)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    return suite, out


def test_killed_benchmark_resumes_without_rerunning_finished_cells(tmp_path):
    suite, out = _kill_benchmark_when(tmp_path, SUITE_TO_KILL,
                                      lambda out: (out / "cells" / "long" / "seed-0" / ".eval.lock.json").is_file(),
                                      "its second cell's evaluation", 120, 0.05)
    # killed once the long cell's evaluation holds its folder lock (its side file is written atomically right
    # after the lock is taken; cell.json comes earlier, and a kill between the two left no side file on CI)
    short, long_ = out / "cells" / "short" / "seed-0", out / "cells" / "long" / "seed-0"
    assert (short / DONE).is_file() and not (long_ / DONE).exists()  # killed mid-cell
    mark = (short / DONE).stat().st_mtime_ns
    # --status reads the folder as it stands (the suite's copy in it), without running or writing anything
    before = sorted((p, p.stat().st_mtime_ns) for p in out.rglob("*"))
    st = status(BenchmarkConfig(out=str(out), status=True, progress=False))
    assert st["counts"] == {"finished": 1, "failed": 0, "running": 0, "interrupted": 1, "stale": 0, "not run": 0}
    assert sorted((p, p.stat().st_mtime_ns) for p in out.rglob("*")) == before
    assert "1 (cell, seed) runs finished, 0 failed, 0 running, 1 interrupted, 0 pending" in st["markdown"]
    assert "| short |" in st["markdown"] and "seed 0: interrupted" in st["markdown"]
    assert "- **long** seed 0: interrupted (a rerun starts it afresh)" in st["markdown"]  # analytic: no checkpoint
    # a side file from another host (a copied folder, a renamed container) is not checked, and says so
    side = long_ / ".eval.lock.json"
    rec = json.loads(side.read_text())
    side.write_text(json.dumps(dict(rec, host="elsewhere")))
    e = status(BenchmarkConfig(out=str(out), status=True, progress=False))["cells"][1]["seeds"]["0"]
    assert e["status"] == "running" and "on host elsewhere, not this one, so not checked" in e["detail"]
    side.write_text(json.dumps(rec))
    # an attempts file of the wrong shape: what the run does with it (start afresh), no traceback
    (long_ / "attempts.json").write_text('{"attempts": 5}')
    e = status(BenchmarkConfig(out=str(out), status=True, progress=False))["cells"][1]["seeds"]["0"]
    assert (e["status"], e["detail"]) == ("interrupted", "a rerun starts it afresh")
    r = run(BenchmarkConfig(suite=str(suite), out=str(out), progress=False))
    assert r["cells_run"] == 1 and (r["finished"], r["failed"]) == (2, 0)
    assert (short / DONE).stat().st_mtime_ns == mark
    assert json.loads((long_ / "eval" / "metrics.json").read_text())["episodes"] == 6


_IORBIS_CELL = '[[cells]]\nname = "{}"\nenv = "vitreo/RetinalReach-iORBIS-v0"\nfamily = "{}"\n'
_DAGGER_D = _IORBIS_CELL.format("d", "dagger")


@pytest.mark.parametrize("body, message", [
    ('[[cells]]\nname = "a"\nenv = "vitreo/Nope-v0"\nfamily = "bc"\n', "unknown environment id"),
    ('[[cells]]\nname = "a"\nenv = "vitreo/RetinalReach-iORBIS-v0"\nfamily = "dqn"\n', "unknown policy family"),
    ('[[cells]]\nname = "a"\nfamily = "analytic"\n', "missing field 'env'"),
    ('[[cells]]\nname = "a"\nenv = "vitreo/RetinalReach-iORBIS-v0"\nfamily = "bc"\n', "give a demos table"),
    ('[[cells]]\nname = "a"\nenv = "vitreo/RetinalReach-iORBIS-v0"\nfamily = "ppo"\ntrain = { stepz = 3 }\n',
     "unknown train field(s) ['stepz']"),
    ('[[cells]]\nname = "a"\nenv = "vitreo/ToolChange-iORBIS-v0"\nfamily = "analytic"\neval = { targets = "grid" }\n',
     "no task on the grid"),
    ('[[cells]]\nname = "a"\nenv = "vitreo/RetinalReach-TUM-v0"\nfamily = "dagger"\naction_mode = "joint_stage"\n',
     "has no action mode 'joint_stage'"),
    ('[[cells]]\nname = "a"\nenv = "vitreo/RetinalReach-iORBIS-v0"\nfamily = "ppo"\ntrain = { obs_set = "truth" }\n',
     "train obs-set must be one of privileged, sensors"),
    ('[[cells]]\nname = "a"\nenv = "vitreo/RetinalReach-iORBIS-v0"\nfamily = "analytic"\ntarget = { succes_min = 1 }\n',
     "unknown target(s)"),
    ('[[cells]]\nname = "a"\nenv = "vitreo/RetinalReach-iORBIS-v0"\nfamily = "ppo"\ntrain = { steps = "many" }\n',
     "train steps must be of type int"),
    ('[[cells]]\nname = "a"\nenv = "vitreo/RetinalReach-iORBIS-v0"\nfamily = "dagger"\ntrain = { rounds = -1 }\n',
     "train rounds must be at least 0"),
    (_IORBIS_CELL.format("a", "bc") + 'data_from = "d"\n', "data_from 'd' is not a cell earlier in the suite"),
    (_IORBIS_CELL.format("b", "bc") + "demos = { episodes = 2 }\n" + _IORBIS_CELL.format("a", "act")
     + 'data_from = "b"\n', "only a dagger cell's aggregate can be trained on"),
    ('[[cells]]\nname = "d"\nenv = "vitreo/RetinalReach-TUM-v0"\nfamily = "dagger"\n' + _IORBIS_CELL.format("a", "bc")
     + 'data_from = "d"\n', "train and evaluate on the environment the data came from"),
    (_DAGGER_D + _IORBIS_CELL.format("a", "bc") + 'data_from = "d"\ndemos = { episodes = 2 }\n',
     "give a demos table or data_from, not both"),
    (_DAGGER_D + _IORBIS_CELL.format("a", "ppo") + 'data_from = "d"\n', "ppo takes no data_from"),
    (_DAGGER_D + "seeds = [0]\n" + _IORBIS_CELL.format("a", "bc") + 'data_from = "d"\nseeds = [0, 1]\n',
     "has no training seed(s) [1]"),
    (_IORBIS_CELL.format("a", "bc") + 'demos = { episodes = 2, obs_set = "truth" }\n',
     "demos obs_set must be 'privileged' or 'sensors'"),
    (_IORBIS_CELL.format("a", "bc") + 'demos = { episodes = 2, action_noise = nan }\n',
     "demos action-noise must be a finite number, got nan"),
    (_IORBIS_CELL.format("a", "bc") + 'demos = { episodes = 2, commit_every = 0 }\n',
     "demos commit-every must be at least 1"),
    ('[[cells]]\nname = "a"\nenv = "vitreo/ToolChange-iORBIS-v0"\nfamily = "bc"\n'
     'demos = { episodes = 2, obs_set = "sensors" }\n', "has no sensors observation set"),
    (_IORBIS_CELL.format("a", "bc") + 'demos = { episodes = 2 }\ntrain = { action_std_floor = nan }\n',
     "action-std-floor must be a finite number, got nan"),
    ("[[cells]\n", "not valid TOML"),
])
def test_bad_suites_are_one_line_errors(tmp_path, body, message):
    p = tmp_path / "s.toml"
    p.write_text(body)
    with pytest.raises(SuiteError) as exc:
        load_suite(p)
    assert message in str(exc.value) and "\n" not in str(exc.value) and str(p) in str(exc.value)


SUITE_DATA_FROM = TINY_DEFAULTS + """
[[cells]]
name = "dagger-src"
env = "vitreo/RetinalReach-iORBIS-v0"
family = "dagger"
train = { rounds = 1, initial_episodes = 2, episodes_per_round = 1, bc_steps = 10, eval_episodes = 0, coverage_spacing_deg = 0.0, max_episode_steps = 60 }

[[cells]]
name = "analytic-between"
env = "vitreo/RetinalReach-iORBIS-v0"
family = "analytic"

[[cells]]
name = "bc-from"
env = "vitreo/RetinalReach-iORBIS-v0"
family = "bc"
data_from = "dagger-src"
train = { steps = 10, batch_size = 16, save_every = 10 }
"""


def test_a_cell_trains_on_a_dagger_cells_aggregate(tmp_path, monkeypatch):
    from vitreo.datasets.store import read_sidecar

    suite = tmp_path / "suite.toml"
    suite.write_text(SUITE_DATA_FROM)
    out = tmp_path / "out"
    src, dst = out / "cells" / "dagger-src" / "seed-0", out / "cells" / "bc-from" / "seed-0"
    monkeypatch.chdir(tmp_path)  # a relative --out: the paths the markers record are absolute all the same
    cfg = BenchmarkConfig(suite=str(suite), out="out", only="bc-*", progress=False)
    r = run(cfg)  # --only bc-* brings the cell it trains on, not the others
    assert (r["cells_run"], r["finished"], r["failed"]) == (2, 2, 0)
    assert json.loads((dst / DONE).read_text())["train_result"]["run"] == str(dst.resolve() / "run")
    assert not (out / "cells" / "analytic-between").exists()
    agg = (src / "run" / "data" / "round-01").resolve()
    assert json.loads((dst / "cell.json").read_text())["dataset"] == str(agg)
    assert json.loads((dst / "run" / "config.json").read_text())["dataset"] == str(agg)
    assert len(read_sidecar(agg)["episodes"]) == 3  # 2 expert episodes + 1 relabelled rollout
    assert not (out / "demos").exists()  # no demonstrations recorded for it
    # finished: not run again, also where a cell.json predates the data_from field (written without it)
    spec = json.loads((src / "cell.json").read_text())
    del spec["cell"]["data_from"]
    (src / "cell.json").write_text(json.dumps(spec))
    assert run(cfg)["cells_run"] == 0
    # the source runs again: the cell trained on its older aggregate is stale and runs again after it
    (src / DONE).unlink()
    r = run(cfg)
    assert r["cells_run"] == 2 and r["failed"] == 0
    assert json.loads((src / DONE).read_text())["ended"] <= json.loads((dst / DONE).read_text())["started"]

    def resumed(d):
        return [a["resumed"] for a in json.loads((d / "attempts.json").read_text())["attempts"]]

    # killed after its training (no marker yet): only evaluated again while its source is unchanged...
    (dst / DONE).unlink()
    assert run(cfg)["cells_run"] == 1 and resumed(dst) == [None, "eval"]
    # ...and trained afresh where the source ran again meanwhile (before: evaluated, on the older aggregate)
    (dst / DONE).unlink()
    (src / DONE).unlink()
    assert run(cfg)["cells_run"] == 2 and resumed(dst) == [None]
    # a source that fails: the cell is recorded as failed because of it, without running
    suite.write_text(SUITE_DATA_FROM.replace("rounds = 1,", "rounds = 1, beta = 2.0,"))
    r = run(cfg)
    assert (r["cells_run"], r["finished"], r["failed"]) == (2, 0, 2)
    err = (dst / "error.txt").read_text()
    assert err.startswith("its data_from cell dagger-src seed 0 failed: ValueError: --beta must be in [0, 1]")
    assert not (dst / "run").exists()


def test_demos_on_the_sensors_set_train_and_evaluate_on_it(tmp_path):
    suite = tmp_path / "suite.toml"
    suite.write_text(TINY_DEFAULTS + _IORBIS_CELL.format("bc-sensors", "bc")
                     + 'demos = { episodes = 2, obs_set = "sensors" }\ntrain = { steps = 10, batch_size = 16, save_every = 10 }\n')
    out = tmp_path / "out"
    r = run(BenchmarkConfig(suite=str(suite), out=str(out), progress=False))
    assert (r["finished"], r["failed"]) == (1, 0)
    (demos,) = (out / "demos").iterdir()
    assert "_state_sensors_" in demos.name
    metrics = json.loads((out / "cells" / "bc-sensors" / "seed-0" / "eval" / "metrics.json").read_text())
    assert metrics["obs_set"] == "sensors"  # evaluated on the set its demonstrations were recorded with


def test_shipped_default_suite_holds_the_readme_rows():
    suite = load_suite(shipped_suite("default"))
    by_name = {c.name: c for c in suite.cells}
    assert {c.family for c in suite.cells} == set(FAMILIES)
    import vitreo.envs as venvs

    assert {c.env for c in suite.cells if c.family == "analytic"} == set(venvs.ENV_IDS)  # every env's baseline
    assert all(c.seeds == [0, 1, 2] for c in suite.cells if c.family != "analytic")
    assert by_name["bc-iorbis-visible"].demos == {"episodes": 100, "target_region": "visible"}
    assert by_name["dagger-tum-joint"].target == {"coverage_min": 0.95, "rcm_p95_mm_max": 0.05, "rcm_max_mm_max": 0.2}
    # the ACT row that meets issue #14's target: the README's run, on dagger-iorbis's aggregate
    act = by_name["act-iorbis-dagger-data"]
    assert act.data_from == "dagger-iorbis" and not act.demos and act.target == {"success_min": 0.9}
    assert act.train["steps"] == 13000 and act.train["lr_schedule"] == "cosine"
    assert "chunk_size=1" in act.train["policy_options"] and act.eval == {"episodes": 200, "targets": "grid"}
    # the Diffusion row that meets it: the README's diffusion_dart10, on DART demos; the demos' folder key holds
    # the noise only where a cell sets it, so the other cells' demonstrations keep their folders
    from vitreo.eval.benchmark import demos_key, demos_spec

    diff = by_name["diffusion-iorbis-state"]
    assert diff.demos == {"episodes": 100, "target_region": "visible", "action_noise": 0.1}
    assert "drop_n_last_frames=0" in diff.train["policy_options"] and diff.train["steps"] == 6000
    noisy, plain = demos_spec(diff, 0), demos_spec(by_name["bc-iorbis-visible"], 0)
    assert noisy["action_noise"] == 0.1 and "action_noise" not in plain and noisy["seed"] == 100_000
    assert demos_key(noisy) != demos_key(plain) == "RetinalReach-iORBIS-v0_state_visible_100ep_seed100000_f85b33a7"
    # the pixel row: the hand-over policy on cross-hair zoom-view demos, on the grid
    px = by_name["bc-iorbis-pixels"]
    assert px.obs == "pixels" and px.train == {"image_feed": "handover", "steps": 20000}
    assert demos_spec(px, 0)["zoom_view"] is True and demos_spec(px, 0)["target_marker"] == "crosshair"
    assert px.eval == {"episodes": 200, "targets": "grid"} and px.target == {"success_min": 0.8}
    # issue #15's rows: the sensors set, the filter, the residual on miscalibrated robots
    assert by_name["ppo-iorbis-sensors"].train == {"obs_set": "sensors", "steps": 2_000_000}
    assert by_name["ppo-iorbis-sensors-fine"].train == {"obs_set": "sensors", "fine_inputs": "task",
                                                        "steps": 2_000_000}
    assert by_name["ppo-iorbis"].train == {"steps": 2_000_000}  # the README's PPO budget
    # one CPU per RL cell: a second env process does not pay (default.toml), two cells share two cores
    assert all(c.cpus == 1 for c in suite.cells if c.family in ("ppo", "sac", "residual"))
    res = by_name["residual-iorbis-miscalibrated"]
    assert res.action_mode == "joint_stage" and res.train == {"obs_set": "sensors", "assembly_errors": "3,3",
                                                              "steps": 2_000_000, "log_std_init": 0.0}
    assert by_name["residual-iorbis"].train == {}  # the command's defaults (a residual PPO's log std: -2)


def test_a_dagger_cells_final_aggregate_follows_its_tasks_default_rounds(tmp_path):
    """A cell that reads another's DAgger aggregate (data_from) finds its last round: the rounds the cell gives,
    else its task's default (the tool change has its own, vitreo.train.config.DAGGER_TASK_DEFAULTS)."""
    from vitreo.eval.benchmark import Cell, aggregate_dir
    from vitreo.train.config import DAGGER_GENERAL_DEFAULTS, DAGGER_TASK_DEFAULTS

    tc_id = "vitreo/ToolChange-iORBIS-v0"
    cases = [(Cell("d", "vitreo/RetinalReach-iORBIS-v0", "dagger"), DAGGER_GENERAL_DEFAULTS["rounds"]),
             (Cell("d", tc_id, "dagger"), DAGGER_TASK_DEFAULTS[tc_id]["rounds"]),
             (Cell("d", tc_id, "dagger", train={"rounds": 3}), 3)]
    for cell, rounds in cases:
        assert aggregate_dir(tmp_path, cell, 0).name == f"round-{rounds:02d}"


def test_the_table_names_the_observation_set_and_assembly_errors_of_a_cell():
    from vitreo.eval.benchmark_report import _env_label

    cells = {c.name: c for c in load_suite(shipped_suite("default")).cells}

    def label(name):
        c = cells[name]
        return _env_label({"env": c.env, "action_mode": c.action_mode, "obs": c.obs,
                           "spec": {"train": c.train, "demos": c.demos}})

    assert label("ppo-iorbis") == "`RetinalReach-iORBIS-v0` (default, state)"
    assert label("ppo-iorbis-sensors") == "`RetinalReach-iORBIS-v0` (default, state, sensors)"
    assert label("residual-iorbis-miscalibrated") == (
        "`RetinalReach-iORBIS-v0` (joint_stage, state, sensors, assembly errors ≤ 3° / 3 mm)")


SUITE_TO_RESUME = """
[[cells]]
name = "bc"
env = "vitreo/RetinalReach-iORBIS-v0"
family = "bc"
seeds = [0]
demos = { episodes = 2 }
train = { steps = 1500, save_every = 100 }
eval = { episodes = 2 }
"""


def _figures(seed_folder: Path) -> dict:
    m = json.loads((seed_folder / "eval" / "metrics.json").read_text())
    return {k: m[k] for k in ("success_rate", "rcm_error_mm", "scleral_force_mN", "per_episode")}


def test_a_cell_killed_mid_training_resumes_from_its_checkpoint_to_the_uninterrupted_result(tmp_path):
    """Before: a killed cell started afresh, so a cell longer than the machine's sessions (the default suite's
    pixel BC, its 2M-step PPO) could never finish. Now its training goes on from the latest checkpoint."""
    from vitreo.eval.benchmark import ATTEMPTS, TRAINED

    seen = []

    def third_checkpoint(out):
        last = out / "cells" / "bc" / "seed-0" / "run" / "checkpoints" / "last"
        if last.is_file() and last.read_text().strip() >= "step-000000300":
            seen.append(status(BenchmarkConfig(out=str(out), status=True, progress=False)))  # while it runs
            return True
        return False

    suite, out = _kill_benchmark_when(tmp_path, SUITE_TO_RESUME, third_checkpoint, "its third checkpoint", 300, 0.02)
    d = out / "cells" / "bc" / "seed-0"
    last = d / "run" / "checkpoints" / "last"
    assert not (d / DONE).exists() and not (d / TRAINED).exists()  # killed mid-training
    kept = last.read_text().strip()
    # --status told the running training from the killed one (its lock's holder is gone), and what comes next
    running = seen[0]["cells"][0]["seeds"]["0"]
    assert seen[0]["counts"]["running"] == 1 and running["status"] == "running"
    assert running["detail"].startswith("training, latest checkpoint step-") and "of 1,500 steps" in running["detail"]
    st = status(BenchmarkConfig(out=str(out), status=True, progress=False))
    assert (st["counts"]["running"], st["counts"]["interrupted"]) == (0, 1)
    assert (f"- **bc** seed 0: interrupted (a rerun resumes its training from checkpoint {kept} of 1,500 steps)"
            in st["markdown"])
    kept_mtime = (d / "run" / "checkpoints" / kept).stat().st_mtime_ns
    r = run(BenchmarkConfig(suite=str(suite), out=str(out), progress=False))
    assert (r["finished"], r["failed"]) == (1, 0)
    attempts = json.loads((d / ATTEMPTS).read_text())["attempts"]
    assert [a["resumed"] for a in attempts] == [None, "train"]
    assert attempts[0]["train_s_kept"] > 0  # the first attempt's training up to its checkpoint is counted
    assert (d / "run" / "checkpoints" / kept).stat().st_mtime_ns == kept_mtime  # not trained again
    steps = [int(row.split(",")[0]) for row in (d / "run" / "log.csv").read_text().splitlines()[1:]]
    assert steps == sorted(set(steps)) and steps[-1] == 1500  # every logged step once
    done = json.loads((d / DONE).read_text())
    assert done["attempts"] == 2 and done["train_s"] >= attempts[0]["train_s_kept"]
    md = (out / "benchmark.md").read_text()
    assert "Training resumed after a kill" in md and "bc/0 (1 time(s))" in md
    # the same suite run without a kill: the same evaluation
    ref = tmp_path / "ref"
    run(BenchmarkConfig(suite=str(suite), out=str(ref), progress=False))
    ref_d = ref / "cells" / "bc" / "seed-0"
    assert _figures(d) == _figures(ref_d)
    # killed after its training finished (the marker and the evaluation not yet written): evaluated again,
    # the training not run again
    (ref_d / DONE).unlink()
    st = status(BenchmarkConfig(out=str(ref), status=True, progress=False))["cells"][0]["seeds"]["0"]
    assert (st["status"], st["detail"]) == ("interrupted", "its training finished: a rerun evaluates it again")
    before = {p: p.stat().st_mtime_ns for p in (ref_d / "run").rglob("*")}
    figures = _figures(ref_d)
    run(BenchmarkConfig(suite=str(suite), out=str(ref), progress=False))
    assert {p: p.stat().st_mtime_ns for p in (ref_d / "run").rglob("*")} == before
    assert [a["resumed"] for a in json.loads((ref_d / ATTEMPTS).read_text())["attempts"]] == [None, "eval"]
    assert _figures(ref_d) == figures and (ref_d / DONE).is_file()
    # a cell whose spec changed since (here its seed list's data) starts afresh
    suite.write_text(SUITE_TO_RESUME.replace("episodes = 2 }\ntrain", "episodes = 3 }\ntrain"))
    (ref_d / DONE).unlink()
    run(BenchmarkConfig(suite=str(suite), out=str(ref), progress=False))
    assert [a["resumed"] for a in json.loads((ref_d / ATTEMPTS).read_text())["attempts"]] == [None]
