"""The ``vitreo`` command line: thin wrappers over importable ``run(config)`` functions."""

from __future__ import annotations

import argparse
import sys

DEFAULT_ENV = "vitreo/RetinalReach-iORBIS-v0"


def _cmd_quickstart(args: argparse.Namespace) -> int:
    from vitreo.eval.run import EvalConfig, run

    print(f"vitreo quickstart: the analytic iORBIS expert on {args.episodes} seeded retinal targets "
          f"({DEFAULT_ENV})")
    m = run(EvalConfig(env_id=DEFAULT_ENV, policy="analytic", episodes=args.episodes, seed=args.seed,
                       out=args.out))
    print(open(f"{args.out}/report.md").read())
    print(f"wrote {args.out}/metrics.json and {args.out}/report.md")
    return 0 if m["success_rate"] > 0 else 1


def _cmd_eval(args: argparse.Namespace) -> int:
    from vitreo.eval.run import EvalConfig, run

    kwargs = {"action_mode": args.action_mode} if args.action_mode else {}
    run(EvalConfig(env_id=args.env, policy=args.policy, episodes=args.episodes, seed=args.seed, out=args.out,
                   env_kwargs=kwargs))
    print(open(f"{args.out}/report.md").read())
    print(f"wrote {args.out}/metrics.json and {args.out}/report.md")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from vitreo.eval import bench

    if args.what == "env":
        r = bench.run(bench.BenchEnvConfig(env_id=args.env, control_steps=args.steps))
        print(bench.format_result(r))
        if args.json:
            bench.write_json(r, args.json)
            print(f"wrote {args.json}")
        return 0
    if args.what == "demos":
        r = bench.run_demos(bench.BenchDemosConfig(env_id=args.env, speedup_episodes=args.episodes))
        print(bench.format_demos(r))
        if args.json:
            bench.write_json(r, args.json)
            print(f"wrote {args.json}")
        return 0
    if args.what == "train":
        r = bench.run_train(bench.BenchTrainConfig(env_id=args.env))
        print(bench.format_train(r))
        if args.json:
            bench.write_json(r, args.json)
            print(f"wrote {args.json}")
        return 0
    raise ValueError(f"unknown benchmark {args.what!r}")


def _cmd_demos(args: argparse.Namespace) -> int:
    from vitreo.datasets.demos import DemosConfig, Interrupted, run

    cfg = DemosConfig(env_id=args.env, episodes=args.episodes, root=args.root, obs=args.obs, workers=args.workers,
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
    from vitreo.datasets.check import check_dataset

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
    common = {"out": args.out, "seed": args.seed, "progress": True}
    if algo == "bc":
        from vitreo.train.bc import BCConfig, train

        if not args.dataset:
            raise ValueError("bc trains from demonstrations: pass --dataset DIR")
        cfg = BCConfig(dataset=args.dataset, **common, **({"steps": args.steps} if args.steps else {}))
        r = train(cfg, resume=args.resume)
    elif algo in ("act", "diffusion"):
        from vitreo.train.lerobot_train import LeRobotTrainConfig, train

        if not args.dataset:
            raise ValueError(f"{algo} trains from demonstrations: pass --dataset DIR")
        cfg = LeRobotTrainConfig(policy=algo, dataset=args.dataset, **common,
                                 **({"steps": args.steps} if args.steps else {}))
        r = train(cfg, resume=args.resume)
    else:
        from vitreo.train.sb3 import SB3Config, train

        if args.dataset:
            raise ValueError(f"{algo} learns from the environment: pass --env ID, not --dataset")
        cfg = SB3Config(algo=algo, env_id=args.env or DEFAULT_ENV, residual=args.residual,
                        safety_filter=args.safety_filter, **common, **({"steps": args.steps} if args.steps else {}))
        r = train(cfg, resume=args.resume)
    for k, v in r.items():
        print(f"{k}: {v}")
    return 0


def _cmd_envs(args: argparse.Namespace) -> int:
    from vitreo.envs import ENV_IDS

    for env_id in sorted(ENV_IDS):
        print(env_id)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vitreo", description="Robot learning for vitreoretinal micro-surgery.")
    sub = p.add_subparsers(dest="command", required=True)

    q = sub.add_parser("quickstart", help="run the built-in demo on its defaults")
    q.add_argument("--episodes", type=int, default=10)
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--out", default="outputs/quickstart")
    q.set_defaults(func=_cmd_quickstart)

    e = sub.add_parser("eval", help="evaluate a policy on seeded episodes")
    e.add_argument("--env", default=DEFAULT_ENV, help="environment id (see `vitreo envs`)")
    e.add_argument("--policy", default="analytic",
                   help="'analytic' (the environment's expert), a `vitreo train` run folder or a LeRobot checkpoint")
    e.add_argument("--episodes", type=int, default=50)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out", default="outputs/eval")
    e.add_argument("--action-mode", choices=["joint", "tip"], default=None,
                   help="the environment's action mode (default: the environment's own)")
    e.set_defaults(func=_cmd_eval)

    b = sub.add_parser("bench", help="benchmarks (ratios measured side by side in one run)")
    b.add_argument("what", choices=["env", "demos", "train"])
    b.add_argument("--env", default=DEFAULT_ENV)
    b.add_argument("--steps", type=int, default=4000, help="control steps to time")
    b.add_argument("--episodes", type=int, default=100, help="demos: episodes of the 1- vs 2-worker runs")
    b.add_argument("--json", default=None, help="also write the figures to this JSON file")
    b.set_defaults(func=_cmd_bench)

    d = sub.add_parser("demos", help="write analytic-expert demonstrations as a LeRobotDataset")
    d.add_argument("--env", default=DEFAULT_ENV)
    d.add_argument("--episodes", type=int, default=50)
    d.add_argument("--root", required=True, help="dataset folder (created, or resumed when it exists)")
    d.add_argument("--obs", choices=["state", "pixels"], default="state")
    d.add_argument("--workers", type=int, default=1)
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
    t.add_argument("--residual", action="store_true", help="ppo/sac: learn a residual on the analytic expert")
    t.add_argument("--safety-filter", action="store_true",
                   help="ppo/sac: project commands so the tool keeps the RCM and clears the retina")
    t.set_defaults(func=_cmd_train)

    v = sub.add_parser("envs", help="list the registered environment ids")
    v.set_defaults(func=_cmd_envs)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"vitreo {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
