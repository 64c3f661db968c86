"""Every command with bad arguments: exit status 2, one line on stderr, no traceback, nothing written.

The cases run as real processes (forked from one that has imported vitreo's dependencies, see
``fork_cli.py``); the test prints them as a table and asserts on all of them together."""

from __future__ import annotations

import time
from pathlib import Path

from faultkit import lines


def _cases(ds: Path, bc: Path, tmp: Path) -> list[tuple[str, list[str], str]]:
    afile = tmp / "a_file.txt"
    afile.write_text("not a folder\n")
    new = str(tmp / "new")  # must stay absent: a refused command writes nothing
    unwritable = "/proc/vitreo-cannot-write-here"
    return [
        # (expected text in the error line, argv)
        ("unknown environment id", ["demos", "--env", "vitreo/Nope-v0", "--root", new]),
        ("at least 1", ["demos", "--episodes", "-3", "--root", new]),
        ("required", ["demos"]),
        ("must be at least 1", ["demos", "--workers", "0", "--root", new]),
        ("at least 1", ["demos", "--commit-every", "0", "--root", new]),
        ("not a LeRobotDataset", ["demos", "--root", str(bc), "--episodes", "1"]),
        ("in the way", ["demos", "--root", str(afile / "ds"), "--episodes", "1"]),
        ("/proc", ["demos", "--root", unwritable, "--episodes", "1"]),
        ("no such dataset folder", ["dataset", "check", str(tmp / "missing")]),
        ("is a file, not a dataset folder", ["dataset", "check", str(afile)]),
        ("required", ["dataset", "check"]),
        ("pass --dataset", ["train", "bc", "--out", new]),
        ("--dataset " + str(tmp / "missing") + ": no such dataset folder", ["train", "bc", "--dataset",
                                                                        str(tmp / "missing"), "--out", new]),
        ("is a folder, not a recording", ["view", str(ds)]),
        ("not a LeRobotDataset", ["train", "bc", "--dataset", str(bc), "--out", new]),  # a run, not a dataset
        ("at least 1", ["train", "bc", "--dataset", str(ds), "--out", new, "--steps", "-5"]),
        ("already holds a run", ["train", "bc", "--dataset", str(ds), "--out", str(bc)]),
        ("no checkpoint", ["train", "bc", "--dataset", str(ds), "--out", new, "--resume"]),
        ("/proc", ["train", "bc", "--dataset", str(ds), "--out", unwritable, "--steps", "5"]),
        ("unknown environment id", ["train", "ppo", "--env", "vitreo/Nope-v0", "--out", new]),
        ("learns from the environment", ["train", "ppo", "--dataset", str(ds), "--out", new]),
        ("at least 1", ["train", "sac", "--out", new, "--steps", "0"]),
        ("must be at least 1", ["train", "ppo", "--out", new, "--save-every", "0"]),
        ("workers must be at least 1", ["train", "ppo", "--out", new, "--workers", "0"]),
        ("between 1 and the number of environments (4)", ["train", "sac", "--out", new, "--workers", "5"]),
        ("only for ppo and sac", ["train", "bc", "--dataset", str(ds), "--out", new, "--workers", "2"]),
        ("only for act and diffusion", ["train", "bc", "--dataset", str(ds), "--out", new, "--policy-option",
                                        "dim_model=128"]),
        ("expected NAME=VALUE", ["train", "act", "--dataset", str(ds), "--out", new, "--policy-option", "128"]),
        ("--input-features: only for act and diffusion", ["train", "bc", "--dataset", str(ds), "--out", new,
                                                          "--input-features", "environment_state"]),
        ("--input-features environment_state: only for act", ["train", "diffusion", "--dataset", str(ds), "--out",
                                                              new, "--input-features", "environment_state"]),
        ("--batch-size: only for bc, act and diffusion", ["train", "ppo", "--out", new, "--batch-size", "8"]),
        ("--action-std-floor: only for bc and dagger", ["train", "ppo", "--out", new, "--action-std-floor", "0.1"]),
        ("--safety-filter: only for ppo, sac and dagger", ["train", "bc", "--dataset", str(ds), "--out", new,
                                                           "--safety-filter"]),
        ("--safety-penalty: only with --safety-filter", ["train", "ppo", "--out", new, "--safety-penalty", "0.1"]),
        ("--safety-penalty must be finite and >= 0", ["train", "ppo", "--out", new, "--safety-filter",
                                                      "--safety-penalty", "-1"]),
        ("--safety-penalty: only for ppo and sac", ["train", "bc", "--dataset", str(ds), "--out", new,
                                                    "--safety-penalty", "0.1"]),
        ("incomplete", ["train", "ppo", "--out", str(bc), "--resume", "--steps", "10"]),  # a BC run as PPO's
        ("needs --dataset", ["train", "act", "--dataset", str(tmp / "missing"), "--out", new]),
        ("invalid choice", ["train", "dqn", "--out", new]),
        ("rounds must be at least 0", ["train", "dagger", "--out", new, "--rounds", "-1"]),
        ("does not draw retinal targets", ["train", "dagger", "--env", "vitreo/ToolChange-iORBIS-v0",
                                           "--target-region", "visible", "--out", new]),
        ("unknown environment id", ["eval", "--env", "vitreo/Nope-v0", "--out", new]),
        ("neither 'analytic' nor", ["eval", "--policy", str(tmp / "missing"), "--out", new]),
        ("not a LeRobot checkpoint", ["eval", "--policy", str(ds), "--out", new]),  # a dataset given as a policy
        ("at least 1", ["eval", "--episodes", "-1", "--out", new]),
        ("--episodes: --targets grid runs one episode per grid target", ["eval", "--targets", "grid", "--episodes",
                                                                         "5", "--out", new]),
        ("--rerun-tab: no tab 'episode 9'", ["eval", "--episodes", "3", "--rerun", str(tmp / "x.rrd"), "--rerun-tab",
                                             "episode 9", "--out", new]),
        ("--rerun-tab: only with --rerun", ["eval", "--episodes", "1", "--rerun-tab", "summary", "--out", new]),
        ("was trained on vitreo/RetinalReach-iORBIS-v0, not vitreo/RetinalReach-TUM-v0",
         ["eval", "--env", "vitreo/RetinalReach-TUM-v0", "--policy", str(bc), "--out", new]),
        ("must be at least 1", ["eval", "--workers", "0", "--out", new]),
        ("/proc", ["eval", "--episodes", "1", "--out", unwritable]),
        ("in the way", ["eval", "--episodes", "1", "--out", str(afile / "eval")]),
        ("no such recording", ["view", str(tmp / "missing.rrd")]),
        ("required", ["analyze"]),
        ("invalid choice", ["analyze", "coverage", "--robot", "nope", "--out", new]),
        ("invalid choice", ["analyze", "coverage", "--microscope", "telescope", "--out", new]),
        ("/proc", ["analyze", "rcm-sensitivity", "--out", unwritable]),
        ("n_levels must be odd", ["analyze", "rcm-sensitivity", "--n-levels", "4", "--out", new]),
        ("unknown environment id", ["bench", "env", "--env", "vitreo/Nope-v0"]),
        ("at least 1", ["bench", "env", "--steps", "-1"]),
        ("at least 1", ["bench", "demos", "--episodes", "0"]),
        ("at least 1", ["quickstart", "--episodes", "0", "--out", new]),
        ("invalid choice", ["frobnicate"]),
        # a run or a dataset given as another command's --out (its config.json would be replaced, the run lost)
        ("is a training run", ["eval", "--policy", str(bc), "--episodes", "1", "--out", str(bc)]),
        ("is a LeRobotDataset", ["eval", "--episodes", "1", "--out", str(ds)]),
        ("is a training run", ["analyze", "rcm-sensitivity", "--out", str(bc)]),
        ("is a training run", ["benchmark", "--quick", "--out", str(bc)]),
        ("is a LeRobotDataset, not a run folder", ["train", "bc", "--dataset", str(ds), "--out", str(ds)]),
        # a file output that would overwrite part of a dataset or a run
        ("part of a LeRobotDataset", ["dataset", "view", str(ds), "--no-open", "--out",
                                      str(ds / "meta" / "info.json")]),
        ("part of a training run", ["eval", "--episodes", "1", "--out", new, "--rerun", str(bc / "config.json")]),
        ("part of a LeRobotDataset", ["bench", "env", "--steps", "5", "--json", str(ds / "meta" / "info.json")]),
        # an output file where no file can be made (as root os.access says yes even in /proc): before the run
        ("no file can be made in /proc", ["eval", "--episodes", "1", "--out", new, "--rerun", "/proc/x.rrd"]),
        ("no file can be made in /proc", ["bench", "env", "--steps", "5", "--json", "/proc/x.json"]),
        ("set the web viewer's ports: add --web", ["view", str(tmp / "missing.rrd"), "--port", "9191"]),
        ("action-noise must be a finite number, got nan", ["demos", "--action-noise", "nan", "--root", new]),
        ("--ray-address needs --backend ray", ["demos", "--ray-address", "10.0.0.1:6379", "--root", new]),
        ("--image-encoder keypoints: the dataset has no microscope images", ["train", "bc", "--dataset", str(ds),
                                                                              "--out", new, "--image-encoder",
                                                                              "keypoints"]),
        ("declares no fine inputs", ["train", "bc", "--dataset", str(ds), "--out", new, "--fine-inputs", "task"]),
        ("action-std-floor must be a finite number, got inf", ["train", "bc", "--dataset", str(ds), "--out", new,
                                                               "--action-std-floor", "inf"]),
        ("has no assembly-error model", ["train", "ppo", "--env", "vitreo/RetinalReach-TUM-v0", "--assembly-errors",
                                         "1,1", "--out", new]),
    ]


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_bad_arguments_exit_2_with_one_line(fault_ds, bc_run, launcher, tmp_path):
    table = _cases(fault_ds, bc_run, tmp_path)
    before = _files(fault_ds), _files(bc_run)
    rows, bad = [], []
    for expect, argv in table:
        t0 = time.perf_counter()
        child = launcher.run(argv, cwd=tmp_path)
        rc = child.wait(timeout=60)
        err = lines(child.stderr)
        ok = rc == 2 and len(err) == 1 and "Traceback" not in child.stderr + child.stdout and expect in err[0]
        rows.append(f"{'ok ' if ok else 'BAD'} rc={rc!s:>3} {time.perf_counter() - t0:5.1f}s  vitreo {' '.join(argv)}\n"
                    f"      stderr: {' | '.join(err)[:300]}")
        if not ok:
            bad.append(rows[-1])
    print("\n".join(rows))
    assert not bad, "commands that did not exit 2 with one line naming the problem:\n" + "\n".join(bad)
    assert not (tmp_path / "new").exists(), "a refused command wrote its output folder"
    leftovers = sorted(p.name for p in tmp_path.iterdir())
    assert leftovers == ["a_file.txt"], leftovers
    assert (_files(fault_ds), _files(bc_run)) == before, "a refused command changed the dataset or the run"


def test_bad_benchmark_arguments_exit_2_with_one_line(launcher, tmp_path):
    """`vitreo benchmark` with a bad suite file or bad options: one line, no traceback, no --out written."""
    suites = tmp_path / "suites"
    suites.mkdir()
    cell = '[[cells]]\nname = "a"\nenv = "{env}"\nfamily = "{family}"\n'
    files = {"env": cell.format(env="vitreo/Nope-v0", family="analytic"),
             "family": cell.format(env="vitreo/RetinalReach-iORBIS-v0", family="dqn"),
             "missing": '[[cells]]\nname = "a"\nfamily = "analytic"\n',
             "ok": cell.format(env="vitreo/RetinalReach-iORBIS-v0", family="analytic")}
    for name, text in files.items():
        (suites / f"{name}.toml").write_text(text)
    new = str(tmp_path / "new")
    table = [
        ("unknown environment id 'vitreo/Nope-v0'", ["benchmark", "--suite", suites / "env.toml", "--out", new]),
        ("unknown policy family 'dqn'", ["benchmark", "--suite", suites / "family.toml", "--out", new]),
        ("missing field 'env'", ["benchmark", "--suite", suites / "missing.toml", "--out", new]),
        ("cannot read it", ["benchmark", "--suite", suites / "absent.toml", "--out", new]),
        ("--only 'nope*' matches no cell", ["benchmark", "--quick", "--only", "nope*", "--out", new]),
        ("--ray-address needs --backend ray", ["benchmark", "--quick", "--ray-address", "10.0.0.1:6379",
                                               "--out", new]),
        ("not both", ["benchmark", "--quick", "--suite", suites / "ok.toml", "--out", new]),
        ("needs --backend ray", ["benchmark", "--quick", "--workers", "2", "--out", new]),
        ("workers must be at least 1", ["benchmark", "--quick", "--backend", "ray", "--workers", "0", "--out", new]),
        ("invalid choice", ["benchmark", "--quick", "--backend", "slurm", "--out", new]),
        ("required", ["benchmark", "--quick"]),
        ("does not hold a benchmark", ["benchmark", "--suite", suites / "ok.toml", "--out", suites]),
        ("holds no benchmark (no config.json): nothing to report", ["benchmark", "--status", "--out", new]),
    ]
    bad = []
    for expect, argv in table:
        child = launcher.run(argv, cwd=tmp_path)
        rc = child.wait(timeout=60)
        err = lines(child.stderr)
        if not (rc == 2 and len(err) == 1 and "Traceback" not in child.stderr + child.stdout and expect in err[0]):
            bad.append(f"rc={rc} vitreo {' '.join(map(str, argv))}\n      stderr: {' | '.join(err)[:400]}")
    assert not bad, "benchmark commands that did not exit 2 with one line naming the problem:\n" + "\n".join(bad)
    assert not (tmp_path / "new").exists(), "a refused benchmark wrote its output folder"
    assert sorted(p.name for p in suites.iterdir()) == sorted(f"{n}.toml" for n in files)
