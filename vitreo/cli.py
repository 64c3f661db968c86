"""The ``vitreo`` command line: thin wrappers over importable ``run(config)`` functions."""

from __future__ import annotations

import argparse
import os
import sys

from vitreo.datasets.config import DemosConfig
from vitreo.envs import DEFAULT_ENV_ID as DEFAULT_ENV
from vitreo.eval.config import (BenchBenchmarkConfig, BenchDemosConfig, BenchEnvConfig, BenchmarkConfig, BenchTrainConfig,
                                DatasetViewConfig, EvalConfig)
from vitreo.options import add_options, from_args
from vitreo.quickstart import QuickstartConfig
from vitreo.train.config import (DAGGER_GENERAL_DEFAULTS, DAGGER_TASK_DEFAULTS, LOSS_HELP, PPO_ROLLOUT_STEPS, BCConfig,
                                 DAggerConfig, LeRobotTrainConfig, SB3Config)

# The subcommands import their (heavy: torch, LeRobot) modules when they run, so that `vitreo --help` and
# `vitreo envs` start in a moment; the options come from the light configuration modules above.


def _cmd_quickstart(args: argparse.Namespace) -> int:
    from vitreo.quickstart import run

    return run(from_args(QuickstartConfig, args))


def _cmd_eval(args: argparse.Namespace) -> int:
    from vitreo.eval.run import run

    kwargs = {"action_mode": args.action_mode} if args.action_mode else {}
    if args.obs_set:
        kwargs["obs_set"] = args.obs_set
    if args.assembly_errors is not None:
        from vitreo.options import float_pair

        kwargs["assembly_error_range"] = float_pair(args.assembly_errors, "--assembly-errors")
    if args.episodes is not None and args.targets == "grid":
        raise ValueError("--episodes: --targets grid runs one episode per grid target (338 on the default eye); "
                         "leave --episodes out, or use --targets random")
    if args.env_id is None:  # the policy's own environment, where its run or dataset tells
        from vitreo.eval.run import policy_env_id

        args.env_id = (policy_env_id(args.policy) if args.policy != "analytic" else None) or DEFAULT_ENV
    cfg = from_args(EvalConfig, args, env_kwargs=kwargs)
    if cfg.baseline == "none":
        cfg.baseline = None
    run(cfg)
    if cfg.rerun:
        print(f"wrote the rerun dashboard {cfg.rerun} (open it with `vitreo view {cfg.rerun}`)")
    print(open(f"{cfg.out}/report.md").read())
    print(f"wrote {cfg.out}/metrics.json and {cfg.out}/report.md")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from vitreo import fileio
    from vitreo.eval import bench

    benches = {"env": (BenchEnvConfig, bench.run_env, bench.format_env, {}),
               "demos": (BenchDemosConfig, bench.run_demos, bench.format_demos, {}),
               "benchmark": (BenchBenchmarkConfig, bench.run_benchmark, bench.format_benchmark, {}),
               "train": (BenchTrainConfig, bench.run_train, bench.format_train,
                         {"substeps_sweep": list(args.substeps_sweep or [])})}
    if args.what not in benches:
        raise ValueError(f"unknown benchmark {args.what!r}")
    wrong = [f"{_BENCH_FLAGS[n]}: only for `vitreo bench {' / '.join(whats)}`"
             for n, whats in BENCH_OPTION_WHATS.items()
             if args.what not in whats and getattr(args, n) not in (None, False)]
    if wrong:
        raise ValueError("; ".join(wrong))
    if args.all_envs and args.env_id is not None:
        raise ValueError("--env: not with --all (which benches every registered environment)")
    cls, fn, fmt, extra = benches[args.what]
    cfg = from_args(cls, args, **extra)  # checks the options before anything is written

    def measure() -> int:
        result = fn(cfg)
        print(fmt(result))
        if args.json:
            fileio.write_json(args.json, result)
            print(f"wrote {args.json}")
        return 0

    if args.json:
        from vitreo.locks import folder_lock

        with folder_lock(args.json, f"vitreo bench {args.what}"):  # one writer of the --json file
            return measure()
    return measure()


# Which `vitreo bench` options each bench takes (the others refuse them, by name, in _cmd_bench); --json: every
# bench. These options have no default on the command line (None), so that one given is told from one left out.
BENCH_OPTION_WHATS = {"env_id": ("env", "demos", "train"), "control_steps": ("env",), "expert_episodes": ("env",),
                      "all_envs": ("env",), "speedup_episodes": ("demos",), "scaling_only": ("train",),
                      "workers": ("train",), "substeps_sweep": ("train",)}
_BENCH_FLAGS = {"env_id": "--env", "control_steps": "--steps", "expert_episodes": "--expert-episodes",
                "all_envs": "--all", "speedup_episodes": "--episodes", "scaling_only": "--scaling-only",
                "workers": "--workers", "substeps_sweep": "--substeps-sweep"}


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from vitreo.eval.benchmark import run

    cfg = from_args(BenchmarkConfig, args)
    if cfg.status:
        from vitreo.eval.benchmark import status

        r = status(cfg)
        print(r["markdown"], end="")
        return 0
    r = run(cfg)
    out = args.out
    print(open(f"{out}/benchmark.md").read())
    print(f"wrote {out}/benchmark.json, {out}/benchmark.md and {out}/plots/ ({r['finished']} finished, "
          f"{r['failed']} failed, {r['not_run']} not run)")
    return 1 if r["failed_now"] else 0  # a cell of this invocation failed (its error.txt says why)


def _cmd_demos(args: argparse.Namespace) -> int:
    from vitreo.datasets.demos import Interrupted, run

    envs = args.env_id or [DEFAULT_ENV]
    if len(envs) > 1:  # a combined dataset: --episodes of each environment, one common feature layout
        from vitreo.datasets.combined import run as run_combined
        from vitreo.datasets.config import CombinedDemosConfig

        if args.workers != 1 or args.backend != "local":
            raise ValueError("a combined dataset (several --env) is written by one local worker")
        if args.target_region != DemosConfig.target_region:
            raise ValueError("--target-region applies to one reach env, not to a combined dataset (several --env)")
        if args.zoom_view:
            raise ValueError("--zoom-view applies to one reach env, not to a combined dataset (several --env)")
        s = run_combined(from_args(CombinedDemosConfig, args, env_ids=envs))
        print(f"{s['root']}: {s['episodes']} episodes, {s['frames']} frames, tasks: {', '.join(s['tasks'])} "
              f"({s['written_now']} written now in {s['seconds']:.1f} s)")
        return 0
    cfg = from_args(DemosConfig, args, env_id=envs[0])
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

    if Path(args.dir).exists() and not Path(args.dir).is_dir():
        raise NotADirectoryError(f"{args.dir} is a file, not a dataset folder")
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


def _cmd_dataset_view(args: argparse.Namespace) -> int:
    from vitreo.eval.dataset_view import run

    rrd = run(from_args(DatasetViewConfig, args))
    print(f"wrote the dataset dashboard {rrd}", flush=True)
    if args.no_open:
        return 0
    return _cmd_view(argparse.Namespace(file=str(rrd), web=args.web, port=args.port, grpc_port=args.grpc_port))


def _cmd_train(args: argparse.Namespace) -> int:
    algo = args.algo
    dagger_only = [f"--{n.replace('_', '-')}" for n in _DAGGER_OPTIONS if getattr(args, n) is not None]
    if algo != "dagger" and dagger_only:
        raise ValueError(f"{', '.join(dagger_only)}: only for dagger")
    if algo != "bc" and args.drop_velocities:
        raise ValueError("--drop-velocities: only for bc (dagger always leaves the velocities out)")
    bc_only = [f"--{n.replace('_', '-')}" for n, algos in TRAIN_OPTION_ALGOS.items()
               if algos == ("bc",) and n != "drop_velocities" and getattr(args, n) is not None]
    if algo != "bc" and bc_only:
        raise ValueError(f"{', '.join(bc_only)}: only for bc")
    if algo not in ("bc", "act", "diffusion") and args.batch_size is not None:
        raise ValueError("--batch-size: only for bc, act and diffusion")
    if algo not in ("act", "diffusion") and args.input_features is not None:
        raise ValueError("--input-features: only for act and diffusion (LeRobot's policy inputs)")
    if algo not in ("act", "diffusion") and args.policy_options:
        raise ValueError("--policy-option: only for act and diffusion (LeRobot's policy configuration)")
    if algo not in ("bc", "dagger") and args.loss is not None:
        raise ValueError("--loss: only for bc and dagger (act and diffusion take LeRobot's own losses)")
    if algo not in ("bc", "dagger") and args.action_std_floor is not None:
        raise ValueError("--action-std-floor: only for bc and dagger")
    if algo not in ("bc", "dagger", "ppo", "sac") and args.fine_inputs is not None:
        raise ValueError("--fine-inputs: only for bc, dagger, ppo and sac")
    if algo not in ("bc", "dagger") and args.fine_outputs is not None:
        raise ValueError("--fine-outputs: only for bc and dagger")
    if algo not in ("ppo", "sac") and args.residual:
        raise ValueError("--residual: only for ppo and sac (a residual on the analytic expert's action)")
    if algo not in ("ppo", "sac", "dagger") and args.safety_filter:
        raise ValueError("--safety-filter: only for ppo, sac and dagger (their rollouts run behind it)")
    if algo not in ("ppo", "sac") and args.safety_penalty is not None:
        raise ValueError("--safety-penalty: only for ppo and sac (with --safety-filter)")
    if algo not in ("ppo", "sac") and args.log_std_init is not None:
        raise ValueError("--log-std-init: only for ppo and sac (their Gaussian policies)")
    if algo not in ("ppo", "sac") and args.workers is not None:
        raise ValueError("--workers: only for ppo and sac (their environment processes)")
    if algo not in ("act", "diffusion") and args.data_workers is not None:
        raise ValueError("--data-workers: only for act and diffusion (lerobot-train's data loading)")
    if algo not in ("act", "diffusion") and args.data_reader is not None:
        raise ValueError("--data-reader: only for act and diffusion (lerobot-train's data loading)")
    if algo not in ("ppo", "sac") and args.assembly_errors is not None:
        raise ValueError("--assembly-errors: only for ppo and sac")
    allowed = {"ppo": ("constant", "linear"), "sac": ("constant", "linear"), "act": ("constant", "cosine")}
    if args.lr_schedule is not None and args.lr_schedule not in allowed.get(algo, ()):
        raise ValueError(f"--lr-schedule {args.lr_schedule}: " + (
            f"{algo} takes {' or '.join(allowed[algo])}" if algo in allowed else "only for ppo, sac and act"))
    env_only = [f"--{n.replace('_', '-')}" for n in ("obs_set", "action_mode") if getattr(args, n) is not None]
    if algo in ("bc", "act", "diffusion") and env_only:
        raise ValueError(f"{', '.join(env_only)}: only for ppo, sac and dagger ({algo} takes its dataset's; "
                         "record it with `vitreo demos --obs-set`)")
    if algo in ("bc", "act", "diffusion") and args.env_id:
        raise ValueError(f"{algo} trains from demonstrations: pass --dataset DIR, not --env")
    if algo == "bc":
        from vitreo.train.bc import train

        if not args.dataset:
            raise ValueError("bc trains from demonstrations: pass --dataset DIR")
        r = train(from_args(BCConfig, args), resume=args.resume)
    elif algo == "dagger":
        from vitreo.train.dagger import train

        fixed = {"bc_steps": args.steps} if args.steps is not None else {}
        # --safety-filter forces the filter on; without it, the task's default (on for the tool change's interlock)
        fixed["safety_filter"] = True if args.safety_filter else None
        r = train(from_args(DAggerConfig, args, dataset=args.dataset or "", **fixed), resume=args.resume)
    elif algo in ("act", "diffusion"):
        from vitreo.train.lerobot_train import train

        if not args.dataset:
            raise ValueError(f"{algo} trains from demonstrations: pass --dataset DIR")
        r = train(from_args(LeRobotTrainConfig, args, policy=algo), resume=args.resume)
    else:
        from vitreo.train.sb3 import train

        if args.dataset:
            raise ValueError(f"{algo} learns from the environment: pass --env ID, not --dataset")
        r = train(from_args(SB3Config, args, algo=algo), resume=args.resume)
    for k, v in r.items():
        print(f"{k}: {v}")
    return 0


_DAGGER_OPTIONS = ("rounds", "episodes_per_round", "initial_episodes", "beta", "target_region", "eval_episodes",
                   "coverage_spacing_deg", "final_loss")


TRAIN_ALGOS = ("bc", "dagger", "act", "diffusion", "ppo", "sac")
_LEROBOT = ("act", "diffusion")
DATASET_ALGOS = ("bc", *_LEROBOT)  # the algorithms that train on a dataset alone (DAgger: round 0's, optional)
# Which `vitreo train` options each algorithm takes (the others refuse them, by name, in _cmd_train; a test
# checks the two agree): `vitreo train ALGO --help` lists only ALGO's.
TRAIN_OPTION_ALGOS = {
    "dataset": ("bc", "dagger", *_LEROBOT), "env_id": ("dagger", "ppo", "sac"),
    "residual": ("ppo", "sac"), "safety_filter": ("dagger", "ppo", "sac"), "safety_penalty": ("ppo", "sac"),
    "workers": ("ppo", "sac"), "log_std_init": ("ppo", "sac"), "lr_schedule": ("act", "ppo", "sac"),
    "obs_set": ("dagger", "ppo", "sac"),
    "action_mode": ("dagger", "ppo", "sac"), "assembly_errors": ("ppo", "sac"), "drop_velocities": ("bc",),
    "action_std_floor": ("bc", "dagger"), "fine_inputs": ("bc", "dagger", "ppo", "sac"),
    "fine_outputs": ("bc", "dagger"),
    "loss": ("bc", "dagger"),
    "state_input": ("bc",), "image_encoder": ("bc",),
    "image_aux": ("bc",), "image_feed": ("bc",),
    "batch_size": ("bc", *_LEROBOT), "policy_options": _LEROBOT, "input_features": _LEROBOT,
    "data_workers": _LEROBOT, "data_reader": _LEROBOT,
    **{n: ("dagger",) for n in _DAGGER_OPTIONS},
}  # every other option (--out, --steps, --seed, --resume, --save-every): every algorithm


def _train_help(argv: list[str]) -> bool:
    """``vitreo train ALGO --help``: print the options ALGO takes (not every algorithm's); False if ``argv``
    asks for no such help."""
    if len(argv) < 2 or argv[0] != "train" or argv[1] not in TRAIN_ALGOS or not {"-h", "--help"} & set(argv[2:]):
        return False
    algo = argv[1]
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    t = sub.choices["train"]
    for a in t._actions:
        if algo not in TRAIN_OPTION_ALGOS.get(a.dest, TRAIN_ALGOS):
            a.help = argparse.SUPPRESS
        if a.dest == "algo":
            a.help = argparse.SUPPRESS
        if a.dest == "dataset" and algo in DATASET_ALGOS:  # the usage line shows it without brackets
            a.required = True
    t.prog = f"{t.prog} {algo}"
    t.usage = None
    t.description = (f"the options of `vitreo train {algo}` (another algorithm's: vitreo train ALGO --help, ALGO "
                     f"one of {', '.join(TRAIN_ALGOS)})")
    t.print_help()
    return True


WEB_VIEWER_PORT, RECORDING_PORT = 9090, 9876  # rerun's own defaults for --serve-web's two ports
RRD_MAGIC = b"RRF"  # the first bytes of a rerun recording file (rerun-sdk 0.41 writes "RRF2")


def _cmd_view(args: argparse.Namespace) -> int:
    import os
    import shutil
    from pathlib import Path

    if Path(args.file).is_dir():
        raise IsADirectoryError(f"{args.file} is a folder, not a recording (an .rrd file: `vitreo eval --rerun "
                                "FILE.rrd` or `vitreo dataset view DIR --out FILE.rrd` writes one)")
    if not Path(args.file).is_file():
        raise FileNotFoundError(f"no such recording: {args.file}")
    with open(args.file, "rb") as f:
        if not f.read(len(RRD_MAGIC)) == RRD_MAGIC:
            raise ValueError(f"{args.file} is not a rerun recording (an .rrd file starts with {RRD_MAGIC!r})")
    if not args.web and sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                                  or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError("no display to open the native viewer on (neither DISPLAY nor WAYLAND_DISPLAY is set); "
                         f"use `vitreo view {args.file} --web` and open the URL it prints in a browser")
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
    add_options(q, QuickstartConfig, ["episodes", "bc_steps", "seed", "target_region", "out"])
    q.set_defaults(func=_cmd_quickstart)

    e = sub.add_parser("eval", help="evaluate a policy on seeded episodes")
    add_options(e, EvalConfig, ["env_id", "policy", "baseline", "targets", "workers", "rerun", "rerun_episodes",
                                "rerun_tab", "episodes", "seed", "out"], rerun={"metavar": "FILE.rrd"},
                env_id={"default": None, "help": "environment id (see `vitreo envs`; default: the one the policy "
                        f"was trained on, else {DEFAULT_ENV})"},
                episodes={"default": None, "help": "episodes with random targets (default: "
                          f"{EvalConfig.episodes}; --targets grid: one per grid target)"})
    e.add_argument("--action-mode", choices=["joint", "tip", "task", "joint_stage"], default=None,
                   help="the environment's action mode (default: the environment's own; which modes an "
                        "environment has: its class docstring)")
    e.add_argument("--obs-set", choices=["privileged", "sensors"], default=None,
                   help="what the state holds (default: what the policy was trained on; the analytic expert: "
                        "privileged); a policy trained on the other set is refused")
    e.add_argument("--assembly-errors", default=None, metavar="PHI_MAX_DEG,OFFSET_MAX_MM",
                   help="iORBIS: assembly errors drawn per episode from its seed within these bounds, the same "
                        "robot for the policy and the baseline (default: the policy's training range, else "
                        "none; 0,0: none)")
    e.set_defaults(func=_cmd_eval)

    b = sub.add_parser("bench", help="benchmarks (ratios measured side by side in one run)")
    b.add_argument("what", choices=["env", "demos", "train", "benchmark"],
                   help="the benchmark (each option below says which it is for; the others refuse it)")
    # no default here (None): a bench given another's option refuses it (the defaults are the configs')
    add_options(b, BenchEnvConfig, ["env_id", "control_steps", "expert_episodes", "all_envs"],
                env_id={"default": None, "help": f"env, demos, train: environment id (see `vitreo envs`; default "
                                                 f"{DEFAULT_ENV})"},
                control_steps={"default": None}, expert_episodes={"default": None})
    add_options(b, BenchDemosConfig, ["speedup_episodes"], speedup_episodes={"default": None})
    add_options(b, BenchTrainConfig, ["scaling_only"])
    b.add_argument("--workers", type=int, default=None, metavar="K",
                   help="train: environment processes of the PPO scaling figure (default: one per core)")
    b.add_argument("--json", default=None, help="also write the figures to this JSON file")
    b.add_argument("--substeps-sweep", type=int, nargs="+", default=None, metavar="N",
                   help="train: also time PPO on our task with N physics substeps per control step (a "
                        "diagnostic of the physics cost, not the shipped task)")
    b.set_defaults(func=_cmd_bench)

    bm = sub.add_parser("benchmark", help="run a benchmark suite: demos -> train -> eval against the analytic "
                                          "baseline for every cell (resumable; see README)")
    add_options(bm, BenchmarkConfig, ["suite", "out", "backend", "ray_address", "workers", "only", "quick",
                                            "status"],
                out={"required": True}, suite={"metavar": "FILE"})
    bm.set_defaults(func=_cmd_benchmark)

    d = sub.add_parser("demos", help="write analytic-expert demonstrations as a LeRobotDataset")
    add_options(d, DemosConfig, ["env_id", "episodes", "root", "obs", "workers", "seed", "keep_failures", "backend",
                                 "ray_address", "commit_every", "commit_seconds", "target_region", "obs_set",
                                 "action_noise", "zoom_view", "target_marker"],
                env_id={"action": "append", "default": None, "type": str,
                        "help": f"environment id (default {DEFAULT_ENV}); repeat it for one combined dataset of "
                                "several environments (--episodes of each, a common state/action layout; see "
                                "README)"},
                root={"required": True})
    d.set_defaults(func=_cmd_demos)

    ds = sub.add_parser("dataset", help="dataset tools")
    ds_sub = ds.add_subparsers(dest="dataset_command", required=True)
    chk = ds_sub.add_parser("check", help="verify a LeRobotDataset folder")
    chk.add_argument("dir", help="the dataset folder (a `vitreo demos --root`)")
    chk.set_defaults(func=_cmd_dataset)
    dv = ds_sub.add_parser("view", help="open a dataset's episodes in the evaluation dashboard's layout (rerun)")
    dv.add_argument("dir", help="the dataset folder (a `vitreo demos --root`)")
    add_options(dv, DatasetViewConfig, ["episode", "max_episodes", "out"], out={"metavar": "FILE.rrd"})
    dv.add_argument("--no-open", action="store_true", help="only write the recording")
    dv.add_argument("--web", action="store_true", help="serve the web viewer on localhost instead")
    dv.add_argument("--port", type=_port, default=None, help=f"web viewer port (with --web; default {WEB_VIEWER_PORT})")
    dv.add_argument("--grpc-port", type=_port, default=None, help=f"port the recording is streamed from (with --web; default {RECORDING_PORT})")
    dv.set_defaults(func=_cmd_dataset_view)

    t = sub.add_parser("train", help="train a policy (bc, act, diffusion from a dataset; ppo, sac on an env; "
                                     "dagger on an env, from an optional dataset)")
    t.add_argument("algo", choices=list(TRAIN_ALGOS),
                   help="the algorithm (`vitreo train ALGO --help`: its options)")
    # the defaults of these options depend on the algorithm: each is its run configuration's
    t.add_argument("--dataset", default=None, help="LeRobotDataset folder (bc, act, diffusion; dagger: round 0's "
                                                   "demonstrations)")
    t.add_argument("--env", dest="env_id", default=None, help=f"environment id (ppo, sac, dagger; default {DEFAULT_ENV})")
    t.add_argument("--out", required=True, help="run folder, e.g. runs/NAME")
    t.add_argument("--steps", type=int, default=None,
                   help=f"training steps (bc {BCConfig.steps}, act/diffusion {LeRobotTrainConfig.steps}; "
                        f"environment steps for ppo/sac, {SB3Config.steps}, rounded up to whole rollouts (ppo: "
                        f"a multiple of {PPO_ROLLOUT_STEPS * SB3Config.n_envs}, {PPO_ROLLOUT_STEPS} steps x "
                        f"{SB3Config.n_envs} environments; sac: a multiple of {SB3Config.n_envs}; a note says so); "
                        f"dagger: BC steps per round, "
                        f"{DAGGER_GENERAL_DEFAULTS['bc_steps']}, on the tool change "
                        f"{DAGGER_TASK_DEFAULTS['vitreo/ToolChange-iORBIS-v0']['bc_steps']})")
    t.add_argument("--seed", type=int, default=None, help="seed of the run (default 0)")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    t.add_argument("--save-every", type=_positive_int, default=None, metavar="N",
                   help="checkpoint every N training steps (env steps for ppo/sac; default: the algorithm's)")
    add_options(t, SB3Config, ["residual", "safety_filter", "safety_penalty", "workers", "log_std_init"])
    # no default here (None): bc / act / diffusion take the observation set of their dataset
    add_options(t, SB3Config, ["lr_schedule"], lr_schedule={
        "choices": ["constant", "linear", "cosine"],
        "help": "learning rate: ppo/sac 3e-4 constant, or linear down to 0 at --steps (default: ppo linear, sac "
                "constant); act constant (LeRobot's preset) or cosine down to 1 %% at --steps (default: cosine); "
                "--resume: the run's own"})
    add_options(t, SB3Config, ["obs_set", "action_mode", "assembly_errors"], obs_set={"default": None},
                action_mode={"default": None}, assembly_errors={"metavar": "PHI_MAX_DEG,OFFSET_MAX_MM"})
    add_options(t, BCConfig, ["drop_velocities"], drop_velocities={
        "default": None, "help": "bc: leave the state's velocity entries out of the policy's input (dagger always "
                                 "does; see BCConfig)"})
    add_options(t, BCConfig, ["action_std_floor"], action_std_floor={
        "default": None, "help": f"bc, dagger: the smallest action standard deviation the loss normalizes by "
                                 f"(full-scale units; default {BCConfig.action_std_floor})"})
    add_options(t, BCConfig, ["loss"], loss={"default": None, "help": LOSS_HELP})
    add_options(t, BCConfig, ["fine_inputs"], fine_inputs={
        "default": None, "help": "bc, dagger, ppo, sac: fine inputs beside the state, none or task (the task's "
                                 "FINE_INPUTS, log-compressed: on the tool change the stage's offsets from its "
                                 "holders and home, on the TUM reach goal - tip and the RCM error; ppo/sac with "
                                 "--obs-set sensors: goal - the model's tip on the iORBIS and TUM reach; default: "
                                 "dagger task on the tool change and the TUM reach (privileged state), none "
                                 "elsewhere)"})
    add_options(t, BCConfig, ["fine_outputs"], fine_outputs={
        "default": None, "metavar": "S", "help": "bc, dagger: fit the actions log-compressed, sign(a) log(1 + |a| / S) "
                                 "(full-scale units; 0: the actions themselves; default: bc 0, dagger "
                                 "0.002 on the tool change and 0 elsewhere)"})
    add_options(t, BCConfig, ["state_input", "image_encoder", "batch_size"], batch_size={
        "default": None, "help": f"bc, act, diffusion: samples per gradient step (default: bc {BCConfig.batch_size}, "
                                 f"act/diffusion {LeRobotTrainConfig.batch_size})"}, state_input={
        "default": None, "help": "bc: the state entries the policy sees: all (default), or robot (no tip / goal "
                                 "/ RCM / eye entries: the target must come from the image; see BCConfig)"},
        image_encoder={"default": None, "help": "bc: the CNN over the microscope image: avgpool (default) or "
                                                "keypoints (spatial soft-argmax; see BCConfig)"})
    add_options(t, BCConfig, ["image_aux"], image_aux={
        "default": None, "help": "bc, with --state-input robot: what the image's auxiliary head predicts, hidden "
                                 "(default: every hidden state entry), goal (the goal_* entries) or view (tip_*, "
                                 "goal_*, tip_to_goal_*; see BCConfig)"})
    add_options(t, BCConfig, ["image_feed"], image_feed={
        "default": None, "help": "bc: how the image reaches the policy, features "
                                 "(default: the encoder's features beside the state), detached (the same, the "
                                 "encoder trained by the auxiliary loss alone), estimate (the auxiliary head's "
                                 "estimate of the hidden entries in their place) or handover (the modular "
                                 "hand-over policy: iORBIS reach, a --zoom-view dataset; --steps is its "
                                 "controller's, 20000 in README issue #14's pixel row; see BCConfig)"})
    add_options(t, LeRobotTrainConfig, ["policy_options"], policy_options={"metavar": "NAME=VALUE"})
    add_options(t, LeRobotTrainConfig, ["input_features"], input_features={"default": None})
    add_options(t, LeRobotTrainConfig, ["data_workers"])
    add_options(t, LeRobotTrainConfig, ["data_reader"], data_reader={
        "default": None, "help": f"act, diffusion: how lerobot-train reads training samples: cached (default; "
                                 "each column read once into memory, the same samples) or lerobot (its reader "
                                 "as it is)"})
    # dagger's own options: no default here (None), so that another algorithm given one is refused
    add_options(t, DAggerConfig, list(_DAGGER_OPTIONS), **{n: {"default": None} for n in _DAGGER_OPTIONS})
    t.set_defaults(func=_cmd_train)

    vw = sub.add_parser("view", help="open a rerun recording in the rerun viewer")
    vw.add_argument("file", help="the recording (.rrd), e.g. one of `vitreo eval --rerun` or `vitreo dataset view`")
    vw.add_argument("--web", action="store_true", help="serve the web viewer on localhost instead")
    vw.add_argument("--port", type=_port, default=None, help=f"web viewer port (with --web; default {WEB_VIEWER_PORT})")
    vw.add_argument("--grpc-port", type=_port, default=None, help=f"port the recording is streamed from (with --web; default {RECORDING_PORT})")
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


def _port(text: str) -> int:
    """A TCP port number (argparse type): 1-65535, or argparse's one-line error."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 1 <= n <= 65535:
        raise argparse.ArgumentTypeError(f"a port number is 1-65535, got {n}")
    return n


def _check_output_paths(args: argparse.Namespace) -> None:
    """Refuse at once an output path with the wrong kind of thing in the way: a file where a command writes
    its --out folder (every command's --out but `dataset view`'s, a recording file), a folder where
    `dataset view --out` or `bench --json` writes a file -- not after the run, with an OSError naming
    neither the path's option nor the problem."""
    from pathlib import Path

    from vitreo.runs import folder_kind

    out = getattr(args, "out", None)
    if out is not None:
        if args.command == "dataset":  # dataset view --out FILE.rrd
            _check_output_file("--out", out, ".rrd", "a recording file")
        elif Path(out).exists() and not Path(out).is_dir():
            raise NotADirectoryError(f"--out {out}: a file is there, not a folder; choose another --out or remove "
                                     "the file")
        elif args.command != "train" and (kind := folder_kind(out)) is not None:
            # eval / analyze / benchmark / quickstart write their config.json, reports and plots into --out:
            # into a run they would replace the run's config.json (the run could no longer be evaluated or
            # resumed), into a dataset they would add files LeRobot does not expect (train checks its own --out)
            raise ValueError(f"--out {out} is {kind}; `vitreo {args.command}` writes its own files there: choose "
                             "another --out")
    if getattr(args, "rerun", None):
        _check_output_file("--rerun", args.rerun, ".rrd", "a recording file")
    if getattr(args, "json", None):
        _check_output_file("--json", args.json, ".json", "a file")


def _check_viewer_ports(args: argparse.Namespace) -> None:
    """``--port`` / ``--grpc-port`` (`vitreo view`, `dataset view`) are the web viewer's: without ``--web`` the
    native viewer opens and they would be ignored without a word. Refused then; with --web, their defaults."""
    if not hasattr(args, "grpc_port"):
        return
    given = [name for name, value in (("--port", args.port), ("--grpc-port", args.grpc_port)) if value is not None]
    if given and not args.web:
        raise ValueError(f"{' and '.join(given)} set the web viewer's ports: add --web (the native viewer "
                         "takes none)")
    args.port = WEB_VIEWER_PORT if args.port is None else args.port
    args.grpc_port = RECORDING_PORT if args.grpc_port is None else args.grpc_port


def _check_output_file(option: str, path: str, suffix: str, what: str) -> None:
    """An output file's path (``what`` it is), before the command runs: not a folder; its nearest existing
    folder a writable folder; and an existing file there replaced only when it is one of the command's own kind
    (``suffix``) and not part of a dataset or a training run (``vitreo dataset view --out D/meta/info.json``
    would destroy the dataset)."""
    from pathlib import Path

    from vitreo.runs import enclosing_kind

    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"{option} {path}: a folder is there, not {what}; choose another {option}")
    if p.exists():
        inside = enclosing_kind(p)
        if inside is not None:
            raise ValueError(f"{option} {path}: the file is part of {inside[1]} ({inside[0]}); choose another "
                             f"{option}")
        if p.suffix != suffix:
            raise ValueError(f"{option} {path}: a file is there that is not a {suffix} file; choose another "
                             f"{option} or remove it")
    parent = p.absolute().parent
    for folder in (parent, *parent.parents):
        if folder.exists():
            if not folder.is_dir():
                raise NotADirectoryError(f"{option} {path}: {folder} is a file, not a folder")
            if not os.access(folder, os.W_OK):
                raise PermissionError(f"{option} {path}: {folder} is not writable")
            try:  # root passes os.access everywhere; a file made and removed at once is the real test
                import tempfile

                tempfile.TemporaryFile(dir=folder).close()
            except OSError as exc:
                raise PermissionError(f"{option} {path}: no file can be made in {folder} "
                                      f"({exc.strerror or exc})") from None
            break


def _close_progress_bars() -> None:
    if "tqdm" in sys.modules:
        from tqdm import tqdm

        for bar in list(getattr(tqdm, "_instances", ())):
            bar.close()


def main(argv: list[str] | None = None) -> int:
    from vitreo.logs import quieten_torchcodec

    quieten_torchcodec()
    if _train_help(list(sys.argv[1:] if argv is None else argv)):
        return 0
    args = build_parser().parse_args(argv)
    try:
        _check_output_paths(args)
        _check_viewer_ports(args)
        return args.func(args)
    except (ValueError, OSError, RuntimeError) as exc:  # OSError: unreadable input, unwritable --out, ...
        _close_progress_bars()  # so that the error is the last line, not a progress bar redrawn at exit
        print(f"vitreo {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C where no handler of the command's own caught it: one line, no traceback
        _close_progress_bars()
        again = ("the same command with --resume continues from the run's last checkpoint" if args.command == "train"
                 else "run the same command again to resume")
        print(f"vitreo {args.command}: interrupted; what was committed is kept ({again})", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
