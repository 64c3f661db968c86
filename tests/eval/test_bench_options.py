"""`vitreo bench WHAT`: an option of another bench is refused by name (it was silently ignored), --env is
refused with --all (it was dropped), and the errors name the flags given (`--steps`, not the field
`control-steps`; `--scaling-only` alone, not `--workers` that was not given)."""

import argparse
import time

import pytest

from vitreo.cli import build_parser, main

FAST = ["--steps", "5", "--expert-episodes", "1"]  # were an option ignored, the bench would run this short


def _bench_flags() -> dict[str, str]:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {a.dest: a.option_strings[-1] for a in sub.choices["bench"]._actions if a.option_strings}


def test_every_option_of_bench_is_in_the_table_or_common():
    from vitreo.cli import BENCH_OPTION_WHATS

    assert set(_bench_flags()) - {"help", "json"} == set(BENCH_OPTION_WHATS)


@pytest.mark.parametrize(("argv", "expect"), [
    (["env", "--episodes", "5", *FAST], "--episodes: only for `vitreo bench demos`"),
    (["demos", "--steps", "5", "--episodes", "1"], "--steps: only for `vitreo bench env`"),
    (["demos", "--expert-episodes", "1", "--episodes", "1"], "--expert-episodes: only for `vitreo bench env`"),
    (["env", "--scaling-only", *FAST], "--scaling-only: only for `vitreo bench train`"),
    (["env", "--workers", "2", *FAST], "--workers: only for `vitreo bench train`"),
    (["env", "--substeps-sweep", "10", *FAST], "--substeps-sweep: only for `vitreo bench train`"),
    (["train", "--all", "--scaling-only", "--workers", "1"], "--all: only for `vitreo bench env`"),
    (["benchmark", "--env", "vitreo/RetinalReach-TUM-v0"], "--env: only for `vitreo bench env / demos / train`"),
    (["env", "--all", "--env", "vitreo/RetinalReach-TUM-v0", *FAST], "--env: not with --all"),
    (["env", "--steps", "0"], "steps must be at least 1, got 0"),
    (["demos", "--episodes", "0"], "episodes must be at least 1, got 0"),
])
def test_an_option_the_bench_does_not_use_is_refused_by_name(argv, expect, capsys):
    t0 = time.perf_counter()
    assert main(["bench", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0], err
    assert "control-steps" not in err[0] and "speedup" not in err[0]
    if "--scaling-only" in argv and "--workers" not in argv:
        assert "--workers" not in err[0]
    assert time.perf_counter() - t0 < 5.0  # refused before anything is measured
