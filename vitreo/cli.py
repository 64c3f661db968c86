"""The ``vitreo`` command line: thin wrappers over importable ``run(config)`` functions."""

from __future__ import annotations

import argparse
import sys

DEFAULT_ENV = "vitreo/RetinalReach-iORBIS-v0"


def _cmd_quickstart(args: argparse.Namespace) -> int:
    """The whole loop on built-in defaults: expert demos -> BC -> evaluation against the analytic baseline."""
    from pathlib import Path

    from vitreo.locks import folder_lock

    out = Path(args.out)
    if args.episodes < 1 or args.bc_steps < 1:
        raise ValueError("--episodes and --bc-steps must be at least 1")
    with folder_lock(out, "vitreo quickstart"):
        return _quickstart(args, out)


def _quickstart(args: argparse.Namespace, out) -> int:
    from vitreo.datasets.demos import DemosConfig
    from vitreo.datasets.demos import run as run_demos
    from vitreo.eval.run import EvalConfig
    from vitreo.eval.run import run as run_eval
    from vitreo.train.bc import BCConfig
    from vitreo.train.bc import train as train_bc

    print(f"vitreo quickstart -> {out}/  ({DEFAULT_ENV})")
    print(f"[1/3] {args.episodes} analytic-expert demonstrations -> {out}/demos (LeRobotDataset)")
    run_demos(DemosConfig(env_id=DEFAULT_ENV, episodes=args.episodes, root=str(out / "demos"), workers=2,
                          seed=args.seed))
    bc_dir = out / "bc"
    print(f"[2/3] behaviour cloning, {args.bc_steps} steps -> {bc_dir}")
    if (bc_dir / "checkpoints" / "last").exists():
        print("      (already trained; delete the folder to train again)")
    else:
        train_bc(BCConfig(dataset=str(out / "demos"), out=str(bc_dir), steps=args.bc_steps, seed=args.seed,
                          save_every=args.bc_steps))
    print(f"[3/3] BC vs the analytic baseline on the grid of visible retinal targets -> {out}/eval")
    m = run_eval(EvalConfig(env_id=DEFAULT_ENV, policy=str(bc_dir), baseline="analytic", targets="grid",
                            seed=args.seed, out=str(out / "eval"), workers=2))
    print(open(out / "eval" / "report.md").read())
    print(f"outputs: dataset {out}/demos, BC run {bc_dir}, metrics {out}/eval/metrics.json, "
          f"report {out}/eval/report.md, coverage map {out}/eval/coverage_map.png")
    return 0 if m["baseline_summary"]["success_rate"] > 0 else 1


def _cmd_eval(args: argparse.Namespace) -> int:
    from vitreo.eval.run import EvalConfig, run

    kwargs = {"action_mode": args.action_mode} if args.action_mode else {}
    baseline = args.baseline if args.baseline != "none" else None
    run(EvalConfig(env_id=args.env, policy=args.policy, baseline=baseline, episodes=args.episodes, seed=args.seed,
                   targets=args.targets, out=args.out, env_kwargs=kwargs, workers=args.workers, rerun=args.rerun,
                   rerun_episodes=args.rerun_episodes))
    if args.rerun:
        print(f"wrote the rerun dashboard {args.rerun} (open it with `vitreo view {args.rerun}`)")
    print(open(f"{args.out}/report.md").read())
    print(f"wrote {args.out}/metrics.json and {args.out}/report.md")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from vitreo import fileio
    from vitreo.eval import bench

    benches = {
        "env": lambda: (bench.run(bench.BenchEnvConfig(env_id=args.env, control_steps=args.steps)),
                        bench.format_result),
        "demos": lambda: (bench.run_demos(bench.BenchDemosConfig(env_id=args.env, speedup_episodes=args.episodes)),
                          bench.format_demos),
        "train": lambda: (bench.run_train(bench.BenchTrainConfig(env_id=args.env,
                                                                 substeps_sweep=list(args.substeps_sweep or []))),
                          bench.format_train),
    }
    if args.what not in benches:
        raise ValueError(f"unknown benchmark {args.what!r}")
    if args.steps < 1 or args.episodes < 1:
        raise ValueError("--steps and --episodes must be at least 1")
    if args.json:
        from vitreo.locks import folder_lock

        with folder_lock(args.json, f"vitreo bench {args.what}"):  # one writer of the --json file
            return _bench(args, benches, fileio)
    return _bench(args, benches, fileio)


def _bench(args: argparse.Namespace, benches: dict, fileio) -> int:
    result, fmt = benches[args.what]()
    print(fmt(result))
    if args.json:
        fileio.write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0


def _cmd_demos(args: argparse.Namespace) -> int:
    from vitreo.datasets.demos import DemosConfig, Interrupted, run

    envs = args.env or [DEFAULT_ENV]
    if len(envs) > 1:  # a combined dataset: --episodes of each environment, one common feature layout
        from vitreo.datasets.combined import CombinedDemosConfig
        from vitreo.datasets.combined import run as run_combined

        if args.workers != 1 or args.backend != "local":
            raise ValueError("a combined dataset (several --env) is written by one local worker")
        s = run_combined(CombinedDemosConfig(env_ids=envs, episodes=args.episodes, root=args.root, obs=args.obs,
                                             seed=args.seed, keep_failures=args.keep_failures,
                                             commit_every=args.commit_every))
        print(f"{s['root']}: {s['episodes']} episodes, {s['frames']} frames, tasks: {', '.join(s['tasks'])} "
              f"({s['written_now']} written now in {s['seconds']:.1f} s)")
        return 0
    cfg = DemosConfig(env_id=envs[0], episodes=args.episodes, root=args.root, obs=args.obs, workers=args.workers,
                      seed=args.seed, keep_failures=args.keep_failures, backend=args.backend,
                      ray_address=args.ray_address, commit_every=args.commit_every)
    try:
        s = run(cfg)
    except Interrupted as exc:
        print(f"vitreo demos: {exc}", file=sys.stderr)
        return 130
    print(f"{s['root']}: {s['episodes']} episodes, {s['frames']} frames "
          f"({s['written_now']} written now in {s['seconds']:.1f} s)")
    return 0


def _cmd_dataset(args: argparse.Namespace) -> int:
    from pathlib import Path

    from vitreo.datasets.check import check_dataset

    if not Path(args.dir).is_dir():
        raise FileNotFoundError(f"no such dataset folder: {args.dir}")
    problems, summary = check_dataset(args.dir)
    for line in summary:
        print(line)
    if problems:
        print(f"{len(problems)} problem(s):", file=sys.stderr)
        for p in problems:
            print(f"  - {p}", file=sys.stderr)
        return 1
    print("dataset OK")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    algo = args.algo
    common = {"out": args.out, "seed": args.seed, "progress": True,
              **({"save_every": args.save_every} if args.save_every is not None else {})}
    if algo == "bc":
        from vitreo.train.bc import BCConfig, train

        if not args.dataset:
            raise ValueError("bc trains from demonstrations: pass --dataset DIR")
        cfg = BCConfig(dataset=args.dataset, **common, **({"steps": args.steps} if args.steps is not None else {}))
        r = train(cfg, resume=args.resume)
    elif algo in ("act", "diffusion"):
        from vitreo.train.lerobot_train import LeRobotTrainConfig, train

        if not args.dataset:
            raise ValueError(f"{algo} trains from demonstrations: pass --dataset DIR")
        cfg = LeRobotTrainConfig(policy=algo, dataset=args.dataset, **common,
                                 **({"steps": args.steps} if args.steps is not None else {}))
        r = train(cfg, resume=args.resume)
    else:
        from vitreo.train.sb3 import SB3Config, train

        if args.dataset:
            raise ValueError(f"{algo} learns from the environment: pass --env ID, not --dataset")
        cfg = SB3Config(algo=algo, env_id=args.env or DEFAULT_ENV, residual=args.residual,
                        safety_filter=args.safety_filter, **common,
                        **({"steps": args.steps} if args.steps is not None else {}))
        r = train(cfg, resume=args.resume)
    for k, v in r.items():
        print(f"{k}: {v}")
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    import os
    import shutil
    from pathlib import Path

    if not Path(args.file).is_file():
        raise FileNotFoundError(f"no such recording: {args.file}")
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).is_file():
        raise FileNotFoundError(f"the rerun viewer executable was not found ({exe}); is rerun-sdk installed?")
    if args.web:
        # serve the web viewer and the recording on localhost, and say which URL opens the recording
        cmd = [exe, args.file, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(args.port),
               "--port", str(args.grpc_port)]
        print(f"open http://127.0.0.1:{args.port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{args.grpc_port}%2Fproxy"
              " in a browser (Ctrl-C stops the server)", flush=True)
    else:
        cmd = [exe, args.file]
    print("running:", " ".join(cmd), flush=True)
    # become the viewer: a signal to `vitreo view` (Ctrl-C, kill) then reaches rerun itself, and no viewer
    # or web server is left running after `vitreo view` has gone
    os.execv(exe, cmd)
    return 0  # not reached


def _cmd_analyze(args: argparse.Namespace) -> int:
    from vitreo.eval import analyses

    from vitreo.locks import folder_lock

    mod = analyses.load(args.analysis)
    cfg = mod.config_from_args(args)
    with folder_lock(args.out, f"vitreo analyze {args.analysis}"):  # one writer per --out
        mod.run(cfg)
    print(f"wrote {args.out}/{args.analysis}.json, {args.analysis}.md and plots")
    return 0


def _cmd_envs(args: argparse.Namespace) -> int:
    from vitreo.envs import ENV_IDS

    for env_id in sorted(ENV_IDS):
        print(env_id)
    return 0


def _positive_int(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (exit status 2), naming where ``--help`` is."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="vitreo", description="Robot learning for vitreoretinal micro-surgery.")
    sub = p.add_subparsers(dest="command", required=True)

    q = sub.add_parser("quickstart", help="run the built-in demo on its defaults")
    q.add_argument("--episodes", type=int, default=30, help="expert demonstrations to record")
    q.add_argument("--bc-steps", type=int, default=2000, help="behaviour-cloning training steps")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--out", default="outputs/quickstart")
    q.set_defaults(func=_cmd_quickstart)

    e = sub.add_parser("eval", help="evaluate a policy on seeded episodes")
    e.add_argument("--env", default=DEFAULT_ENV, help="environment id (see `vitreo envs`)")
    e.add_argument("--policy", default="analytic",
                   help="'analytic' (the environment's expert), a `vitreo train` run folder or a LeRobot checkpoint")
    e.add_argument("--baseline", default="none", choices=["analytic", "none"],
                   help="also evaluate the analytic expert on the same seeds and targets")
    e.add_argument("--targets", choices=["random", "grid"], default="random",
                   help="random: seeded targets; grid: the fixed grid of visible retinal points (coverage)")
    e.add_argument("--workers", type=_positive_int, default=1, help="worker processes")
    e.add_argument("--rerun", default=None, metavar="FILE.rrd", help="record a rerun dashboard of the episodes")
    e.add_argument("--rerun-episodes", type=int, default=20, help="episodes per policy in the dashboard")
    e.add_argument("--episodes", type=int, default=50, help="episodes (random targets)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out", default="outputs/eval")
    e.add_argument("--action-mode", choices=["joint", "tip", "task", "joint_stage"], default=None,
                   help="the environment's action mode (default: the environment's own; which modes an "
                        "environment has: its class docstring)")
    e.set_defaults(func=_cmd_eval)

    b = sub.add_parser("bench", help="benchmarks (ratios measured side by side in one run)")
    b.add_argument("what", choices=["env", "demos", "train"])
    b.add_argument("--env", default=DEFAULT_ENV)
    b.add_argument("--steps", type=int, default=4000, help="control steps to time")
    b.add_argument("--episodes", type=int, default=100, help="demos: episodes of the 1- vs 2-worker runs")
    b.add_argument("--json", default=None, help="also write the figures to this JSON file")
    b.add_argument("--substeps-sweep", type=int, nargs="+", default=None, metavar="N",
                   help="train: also time PPO on our task with N physics substeps per control step (a "
                        "diagnostic of the physics cost, not the shipped task)")
    b.set_defaults(func=_cmd_bench)

    d = sub.add_parser("demos", help="write analytic-expert demonstrations as a LeRobotDataset")
    d.add_argument("--env", action="append", default=None,
                   help=f"environment id (default {DEFAULT_ENV}); repeat it for one combined dataset of several "
                        "environments (--episodes of each, a common state/action layout; see README)")
    d.add_argument("--episodes", type=int, default=50)
    d.add_argument("--root", required=True, help="dataset folder (created, or resumed when it exists)")
    d.add_argument("--obs", choices=["state", "pixels"], default="state")
    d.add_argument("--workers", type=_positive_int, default=1)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--keep-failures", action="store_true", help="also keep failed expert episodes (flagged)")
    d.add_argument("--backend", choices=["local", "ray"], default="local")
    d.add_argument("--ray-address", default=None, help="address of a running Ray cluster (default: local)")
    d.add_argument("--commit-every", type=int, default=10,
                   help="episodes per atomic commit (Ctrl-C/SIGTERM always commit what is complete)")
    d.set_defaults(func=_cmd_demos)

    ds = sub.add_parser("dataset", help="dataset tools")
    ds_sub = ds.add_subparsers(dest="dataset_command", required=True)
    chk = ds_sub.add_parser("check", help="verify a LeRobotDataset folder")
    chk.add_argument("dir")
    chk.set_defaults(func=_cmd_dataset)

    t = sub.add_parser("train", help="train a policy (bc, act, diffusion from a dataset; ppo, sac on an env)")
    t.add_argument("algo", choices=["bc", "act", "diffusion", "ppo", "sac"])
    src = t.add_mutually_exclusive_group()
    src.add_argument("--dataset", default=None, help="LeRobotDataset folder (bc, act, diffusion)")
    src.add_argument("--env", default=None, help="environment id (ppo, sac)")
    t.add_argument("--out", required=True, help="run folder, e.g. runs/NAME")
    t.add_argument("--steps", type=int, default=None, help="training steps (env steps for ppo/sac)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    t.add_argument("--save-every", type=_positive_int, default=None, metavar="N",
                   help="checkpoint every N training steps (env steps for ppo/sac; default: the algorithm's)")
    t.add_argument("--residual", action="store_true", help="ppo/sac: learn a residual on the analytic expert")
    t.add_argument("--safety-filter", action="store_true",
                   help="ppo/sac: project commands so the tool keeps the RCM and clears the retina")
    t.set_defaults(func=_cmd_train)

    vw = sub.add_parser("view", help="open a rerun recording in the rerun viewer")
    vw.add_argument("file")
    vw.add_argument("--web", action="store_true", help="serve the web viewer on localhost instead")
    vw.add_argument("--port", type=int, default=9090, help="web viewer port (with --web)")
    vw.add_argument("--grpc-port", type=int, default=9876, help="port the recording is streamed from (with --web)")
    vw.set_defaults(func=_cmd_view)

    an = sub.add_parser("analyze", help="reproduce a paper's analysis (writes JSON, Markdown tables, PNG plots)")
    an_sub = an.add_subparsers(dest="analysis", required=True)
    from vitreo.eval.analyses import ANALYSES

    for name, (module, help_text) in ANALYSES.items():
        import importlib
        import importlib.util

        if importlib.util.find_spec(module) is None:  # an analysis not written yet
            continue
        a = an_sub.add_parser(name, help=help_text)
        a.add_argument("--out", required=True, help="output folder")
        importlib.import_module(module).add_arguments(a)  # modules keep their heavy imports inside run()
        a.set_defaults(func=_cmd_analyze)
    v = sub.add_parser("envs", help="list the registered environment ids")
    v.set_defaults(func=_cmd_envs)
    return p


def _close_progress_bars() -> None:
    if "tqdm" in sys.modules:
        from tqdm import tqdm

        for bar in list(getattr(tqdm, "_instances", ())):
            bar.close()


def main(argv: list[str] | None = None) -> int:
    from vitreo.logs import quieten_torchcodec

    quieten_torchcodec()
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError, RuntimeError) as exc:  # OSError: unreadable input, unwritable --out, ...
        _close_progress_bars()  # so that the error is the last line, not a progress bar redrawn at exit
        print(f"vitreo {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
