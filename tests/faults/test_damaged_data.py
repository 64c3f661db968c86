"""A damaged dataset (truncated parquet file, missing video file, a wrong count in meta/info.json, a NaN in
the stats) given to `vitreo dataset check`, `vitreo train bc|act` and `lerobot-train`: our commands name
the damage and write nothing; the dataset itself is never modified by any of them."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from faultkit import ENV, lines

from vitreo.datasets.demos import DemosConfig
from vitreo.datasets.demos import run as run_demos


@pytest.fixture(scope="module")
def pixels_ds(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("faults") / "pix"
    run_demos(DemosConfig(root=str(root), episodes=1, obs="pixels", image_size=64, progress=False))
    return root


def _truncate_parquet(root: Path) -> None:
    p = next((root / "data").rglob("*.parquet"))
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _drop_video(root: Path) -> None:
    next((root / "videos").rglob("*.mp4")).unlink()


def _wrong_count(root: Path) -> None:
    info = json.loads((root / "meta" / "info.json").read_text())
    info["total_episodes"] += 1
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))


def _nan_stats(root: Path) -> None:
    stats = json.loads((root / "meta" / "stats.json").read_text())
    stats["action"]["mean"][0] = float("nan")
    (root / "meta" / "stats.json").write_text(json.dumps(stats))  # json writes NaN as the bare token NaN


DAMAGES = {  # name: (damage, which dataset, what the error line must say)
    "truncated parquet": (_truncate_parquet, "state", "is not a readable parquet file"),
    "missing video": (_drop_video, "pixels", "is missing"),
    "wrong count in info.json": (_wrong_count, "state", "total_episodes="),
    "NaN in stats.json": (_nan_stats, "state", "are not finite"),
}


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_damaged_datasets_are_named_and_nothing_is_written(fault_ds, pixels_ds, launcher, tmp_path):
    rows, bad = [], []
    for name, (damage, kind, expect) in DAMAGES.items():
        case = tmp_path / name.replace(" ", "_").replace(".", "_")
        case.mkdir()
        ds = case / "ds"
        shutil.copytree(fault_ds if kind == "state" else pixels_ds, ds)
        damage(ds)
        before = _digest(ds)
        check = launcher.run(["dataset", "check", ds])
        bc = launcher.run(["train", "bc", "--dataset", ds, "--out", case / "bc", "--steps", "5"])
        act = launcher.run(["train", "act", "--dataset", ds, "--out", case / "act", "--steps", "1"])
        rc_check, rc_bc, rc_act = check.wait(120), bc.wait(120), act.wait(120)
        problems = [ln for ln in lines(check.stderr) if ln.startswith("  - ")]
        ok_check = rc_check == 1 and any(expect in p for p in problems) and "Traceback" not in check.stderr
        ok = ok_check
        for rc, child in ((rc_bc, bc), (rc_act, act)):
            err = lines(child.stderr)
            ok &= rc == 2 and len(err) == 1 and expect in err[0] and "damaged" in err[0]
        written = sorted(p.name for p in case.iterdir() if p.name != "ds")
        ok &= written == [] and _digest(ds) == before
        rows.append(f"{'ok ' if ok else 'BAD'} {name:26s} check rc={rc_check} {problems[:1]}\n"
                    f"    train bc rc={rc_bc}: {lines(bc.stderr)[-1:]}\n    train act rc={rc_act}: "
                    f"{lines(act.stderr)[-1:]}\n    written beside the dataset: {written}")
        if not ok:
            bad.append(rows[-1])
    print("\n".join(rows))
    assert not bad, "\n".join(bad)


def test_lerobot_train_on_a_truncated_parquet_fails_and_leaves_the_dataset_alone(fault_ds, tmp_path):
    """LeRobot's own trainer is a reader: it may fail in its own words, but it must not modify the data."""
    ds = tmp_path / "ds"
    shutil.copytree(fault_ds, ds)
    _truncate_parquet(ds)
    before = _digest(ds)
    exe = str(Path(sys.executable).with_name("lerobot-train"))
    r = subprocess.run([exe, "--dataset.repo_id=vitreo/ds", f"--dataset.root={ds}", "--policy.type=act",
                        "--policy.device=cpu", "--policy.push_to_hub=false", "--steps=1", "--batch_size=2",
                        f"--output_dir={tmp_path / 'out'}", "--wandb.enable=false", "--num_workers=0",
                        "--dataset.video_backend=pyav"], capture_output=True, text=True, env=ENV, timeout=300)
    assert r.returncode != 0, r.stdout[-2000:]
    assert _digest(ds) == before
