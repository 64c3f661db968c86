"""An output path with the wrong kind of thing in the way is refused at once, naming the option: a file given
as the --out folder of any command (not after every episode has run, with ``[Errno 17] File exists``), a
folder given as `dataset view --out FILE.rrd` or `bench --json FILE`."""

import time

import pytest

from vitreo.cli import main

COMMANDS = {
    "eval": ["eval", "--episodes", "1"],
    "train bc": ["train", "bc", "--dataset", "DS", "--steps", "5"],
    "train ppo": ["train", "ppo", "--steps", "5"],
    "train act": ["train", "act", "--dataset", "DS", "--steps", "5"],
    "quickstart": ["quickstart", "--episodes", "1", "--bc-steps", "5"],
    "benchmark": ["benchmark", "--status"],
    "analyze": ["analyze", "kci"],
}


@pytest.mark.parametrize("name", COMMANDS)
def test_a_file_as_the_out_folder_is_refused_at_once(name, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    afile = tmp_path / "afile"
    afile.write_text("not a folder\n")
    argv = [str(tmp_path / "ds") if a == "DS" else a for a in COMMANDS[name]] + ["--out", str(afile)]
    t0 = time.perf_counter()
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert f"--out {afile}: a file is there, not a folder" in err[0], err
    assert time.perf_counter() - t0 < 5.0  # refused before anything runs
    assert afile.read_text() == "not a folder\n" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_a_folder_as_a_file_output_is_refused(tmp_path, capsys):
    (tmp_path / "ds").mkdir()
    (tmp_path / "x.rrd").mkdir()
    assert main(["dataset", "view", str(tmp_path / "ds"), "--no-open", "--out", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and "a folder is there, not a recording file" in err[0], err
    assert main(["bench", "env", "--steps", "5", "--expert-episodes", "1", "--json", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--json {tmp_path / 'ds'}: a folder is there, not a file" in err[0], err
