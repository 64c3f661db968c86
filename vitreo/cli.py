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
    raise ValueError(f"unknown benchmark {args.what!r}")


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
    e.add_argument("--policy", default="analytic", help="'analytic' (the environment's expert)")
    e.add_argument("--episodes", type=int, default=50)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out", default="outputs/eval")
    e.add_argument("--action-mode", choices=["joint", "tip"], default=None,
                   help="the environment's action mode (default: the environment's own)")
    e.set_defaults(func=_cmd_eval)

    b = sub.add_parser("bench", help="benchmarks (ratios measured side by side in one run)")
    b.add_argument("what", choices=["env"])
    b.add_argument("--env", default=DEFAULT_ENV)
    b.add_argument("--steps", type=int, default=4000, help="control steps to time")
    b.add_argument("--json", default=None, help="also write the figures to this JSON file")
    b.set_defaults(func=_cmd_bench)

    v = sub.add_parser("envs", help="list the registered environment ids")
    v.set_defaults(func=_cmd_envs)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"vitreo {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
