"""`vitreo train ALGO --help` lists the options ALGO takes, and each other algorithm refuses them by name."""

import re

import pytest

from vitreo.cli import TRAIN_ALGOS, TRAIN_OPTION_ALGOS, build_parser, main

# a value each option accepts on the command line (None: a flag without a value)
VALUES = {
    "dataset": "data/x", "env_id": "vitreo/RetinalReach-iORBIS-v0", "residual": None, "safety_filter": None,
    "safety_penalty": "0.1", "workers": "2", "log_std_init": "-2", "lr_schedule": "constant", "obs_set": "sensors",
    "action_mode": "joint", "assembly_errors": "1,1", "drop_velocities": None, "action_std_floor": "0.05",
    "loss": "huber", "state_input": "robot", "image_encoder": "keypoints", "image_aux": "goal", "image_feed": "estimate",
    "batch_size": "8", "fine_inputs": "task", "fine_outputs": "0.002",
    "policy_options": "dim_model=64", "input_features": "environment_state", "data_workers": "0",
    "data_reader": "cached", "rounds": "2", "episodes_per_round": "2", "initial_episodes": "2", "beta": "0.5",
    "target_region": "visible", "eval_episodes": "1", "coverage_spacing_deg": "9", "final_loss": "mse",
}


def _train_flags() -> dict[str, str]:
    import argparse

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {a.dest: a.option_strings[-1] for a in sub.choices["train"]._actions if a.option_strings}


def test_every_option_of_train_is_in_the_table_or_common():
    flags = _train_flags()
    common = {"help", "out", "steps", "seed", "resume", "save_every"}
    assert set(flags) - common == set(TRAIN_OPTION_ALGOS) == set(VALUES)


@pytest.mark.parametrize("algo", TRAIN_ALGOS)
def test_help_of_one_algorithm_lists_its_options_only(algo, capsys):
    assert main(["train", algo, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: vitreo train {algo} ")
    shown = set(re.findall(r"^  (--[a-z-]+)", out, flags=re.M))
    flags = _train_flags()
    want = {flags[d] for d in flags if d != "help" and algo in TRAIN_OPTION_ALGOS.get(d, TRAIN_ALGOS)}
    assert shown == want, (shown ^ want)


@pytest.mark.parametrize("algo", TRAIN_ALGOS)
def test_another_algorithms_option_is_refused_by_name(algo, tmp_path, capsys):
    flags = _train_flags()
    for dest, algos in TRAIN_OPTION_ALGOS.items():
        if algo in algos:
            continue
        out = tmp_path / f"{dest}"
        argv = ["train", algo, "--out", str(out), flags[dest]] + ([VALUES[dest]] if VALUES[dest] else [])
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and flags[dest] in err, (argv, err)
        assert not out.exists()
