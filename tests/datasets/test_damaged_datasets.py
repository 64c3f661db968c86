"""A damaged dataset (truncated or missing data parquet, no meta/episodes/, a wrong total_episodes) is named by
`vitreo dataset check` from its own reading of the files (LeRobot, finding local files missing, asks the Hub
for them: never), and every command that reads or extends a dataset runs that check first: `vitreo demos`
resuming it, `vitreo train dagger|bc|diffusion` and `vitreo dataset view` exit 2 with one line naming the damage
and the folder the user gave, and write nothing (the dataset is left as it was)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from vitreo.cli import main
from vitreo.datasets.check import check_dataset


def _truncate_data(root: Path) -> None:
    p = root / "data" / "chunk-000" / "file-000.parquet"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _drop_data(root: Path) -> None:
    (root / "data" / "chunk-000" / "file-000.parquet").unlink()


def _wrong_total(root: Path) -> None:
    info = json.loads((root / "meta" / "info.json").read_text())
    info["total_episodes"] += 2
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))


def _drop_episodes(root: Path) -> None:
    shutil.rmtree(root / "meta" / "episodes")


def _cut_sidecar(root: Path) -> None:
    p = root / "meta" / "vitreo.json"
    p.write_text(p.read_text()[:40])  # a write cut short


def _binary_info(root: Path) -> None:
    (root / "meta" / "info.json").write_bytes(b"\x89PNG\r\n\x1a\n\xad\x00")


DAMAGES = {  # name: (damage, what the problem line says)
    "truncated data parquet": (_truncate_data, "data/chunk-000/file-000.parquet is not a readable parquet file"),
    "missing data parquet": (_drop_data, "data file data/chunk-000/file-000.parquet (episodes 0, 1, 2, 3) is missing"),
    "wrong total_episodes": (_wrong_total, "info.json total_episodes=6 but meta/episodes has 4 rows"),
    "no meta/episodes": (_drop_episodes, "meta/episodes/ holds no episode table"),
    "truncated meta/vitreo.json": (_cut_sidecar, "meta/vitreo.json is not valid JSON"),
    "binary meta/info.json": (_binary_info, "meta/info.json is not a JSON file (not UTF-8 text"),
}


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def damaged(request, state_dataset, tmp_path):
    """A damaged copy of the 4-episode state dataset, alone in its folder: (path, expected problem text)."""
    damage, expect = DAMAGES[request.param]
    ds = tmp_path / "place" / "ds"
    shutil.copytree(state_dataset, ds)
    damage(ds)
    return ds, expect


@pytest.fixture
def no_hub(monkeypatch):
    """Record every call of LeRobot's way to the Hub (``get_safe_version``, before any download)."""
    from lerobot.datasets import dataset_metadata, lerobot_dataset

    calls = []

    def refuse(repo_id, *a, **k):
        calls.append(repo_id)
        raise AssertionError(f"LeRobot asked the Hub about {repo_id}")

    for mod in (dataset_metadata, lerobot_dataset):
        monkeypatch.setattr(mod, "get_safe_version", refuse)
    return calls


def _one_error_line(capsys, rc: int) -> str:
    err = [ln for ln in capsys.readouterr().err.replace("\r", "\n").splitlines() if ln.strip()]
    assert rc == 2 and len(err) == 1, (rc, err)
    return err[0]


ALL = pytest.mark.parametrize("damaged", list(DAMAGES), indirect=True)


@ALL
def test_check_names_the_damage_without_the_hub(damaged, no_hub, capsys):
    ds, expect = damaged
    problems, _ = check_dataset(ds)
    assert any(expect in p for p in problems), problems
    assert main(["dataset", "check", str(ds)]) == 1
    err = capsys.readouterr().err
    assert f"  - {expect}" in err and "huggingface" not in err.lower() and "Cannot reach" not in err, err
    assert no_hub == []


@ALL
def test_demos_refuses_to_resume_a_damaged_root(damaged, no_hub, capsys):
    ds, expect = damaged
    before = _digest(ds)
    rc = main(["demos", "--episodes", "5", "--obs", "state", "--root", str(ds)])
    line = _one_error_line(capsys, rc)
    assert f"--root {ds} is damaged" in line and expect in line, line
    assert _digest(ds) == before and sorted(p.name for p in ds.parent.iterdir()) == ["ds"]
    assert no_hub == []


@ALL
def test_dataset_view_runs_the_check_first(damaged, no_hub, capsys, tmp_path):
    ds, expect = damaged
    before = _digest(ds)
    rrd = tmp_path / "out" / "dv.rrd"
    rc = main(["dataset", "view", str(ds), "--no-open", "--out", str(rrd)])
    line = _one_error_line(capsys, rc)
    assert f"{ds} is damaged" in line and expect in line, line
    assert not rrd.parent.exists() and _digest(ds) == before
    assert no_hub == []


@pytest.mark.parametrize("damaged", ["truncated data parquet"], indirect=True)
def test_dagger_names_the_users_dataset_and_makes_no_run_folder(damaged, capsys, tmp_path):
    ds, expect = damaged
    out = tmp_path / "runs" / "dg"
    rc = main(["train", "dagger", "--dataset", str(ds), "--out", str(out), "--rounds", "1"])
    line = _one_error_line(capsys, rc)
    assert f"--dataset {ds} is damaged" in line and expect in line, line
    assert not out.exists()


@pytest.mark.parametrize("damaged", ["no meta/episodes"], indirect=True)
@pytest.mark.parametrize("algo", ["bc", "diffusion"])
def test_train_names_a_dataset_without_its_episode_table(damaged, algo, capsys, tmp_path):
    ds, expect = damaged
    out = tmp_path / "runs" / algo
    rc = main(["train", algo, "--dataset", str(ds), "--out", str(out), "--steps", "1"])
    line = _one_error_line(capsys, rc)
    assert f"--dataset {ds} is damaged" in line and expect in line, line
    assert not out.exists()


def test_local_only_puts_the_hub_client_offline_for_the_block(monkeypatch):
    from huggingface_hub import constants

    from vitreo.datasets.check import local_only

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    with local_only():
        assert constants.is_offline_mode()
    assert not constants.is_offline_mode()
