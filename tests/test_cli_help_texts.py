"""Help texts: every positional argument says what it is, and an option's default is stated where it has one
(`vitreo eval --baseline`: none)."""

import re

import pytest

from vitreo.cli import main


def _help(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    return re.sub(r"\s+", " ", capsys.readouterr().out)


def test_eval_says_the_baseline_defaults_to_none(capsys):
    assert re.search(r"--baseline \{analytic,none\} [^-]*\(default: none\)", _help(["eval"], capsys))


@pytest.mark.parametrize(("argv", "name", "says"), [
    (["dataset", "check"], "dir", "the dataset folder"),
    (["dataset", "view"], "dir", "the dataset folder"),
    (["view"], "file", "the recording (.rrd)"),
])
def test_positionals_have_help(argv, name, says, capsys):
    text = _help(argv, capsys)
    assert f"positional arguments: {name} {says}" in text, text
