import atexit
import importlib.util
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

# Every LeRobot dataset load goes through datasets.Dataset.from_parquet, which writes an Arrow copy of the
# parquet files into HF_DATASETS_CACHE (~/.cache/huggingface/datasets unless set) and never removes it: the
# suite's few hundred loads per run had left 10,121 such copies, 7.7 GB, in the home folder by 24 December
# 2026. The tests get their own cache, removed when the run ends. The first process to import this file
# (pytest's controller, before it starts the xdist workers, which inherit the variable) creates it.
if not os.environ.get("VITREO_TEST_DATASETS_CACHE"):
    _cache = tempfile.mkdtemp(prefix="vitreo-test-hf-datasets-")
    os.environ["VITREO_TEST_DATASETS_CACHE"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
os.environ["HF_DATASETS_CACHE"] = os.environ["VITREO_TEST_DATASETS_CACHE"]
if "datasets" in sys.modules:  # imported already (by a plugin): it read the variable at import
    sys.modules["datasets"].config.HF_DATASETS_CACHE = Path(os.environ["HF_DATASETS_CACHE"])

# The suite runs on two pytest-xdist workers (pyproject's addopts: -n 2 --dist loadfile), one test file
# per worker at a time, handed out in the order below (--no-loadscope-reorder: by default xdist hands out the
# files with the most tests first, which on 25 December 2026 started the single-test DAgger files of the tool
# change, the TUM reach and the two-arm reach, 155, 102 and ~110 s, at 517, 570 and ~672 s of a 783 s run, the
# last of them with the other worker idle). These
# files take the longest (seconds, fresh clone on the 2-core development machine, 25 December 2026: 198, 169,
# 155, ~110, 102, 72, 58, 52, 37, 31, 31, 28); started first, they no longer leave one worker running the last
# of them while the other idles. Only the order of files changes, never their tests'.
LONGEST_FIRST = (
    "train/test_lerobot_policies.py", "eval/test_benchmark.py", "train/test_dagger_tool_change.py",
    "train/test_dagger_two_arm.py", "train/test_dagger_tum.py", "datasets/test_demos.py", "eval/test_eval_cli.py",
    "train/test_bc.py", "train/test_dagger.py", "train/test_lerobot_entry.py", "datasets/test_lerobot_training.py",
    "train/test_sb3.py",
)


def pytest_collection_modifyitems(config, items):
    def rank(item):
        path = item.path.as_posix()
        for i, name in enumerate(LONGEST_FIRST):
            if path.endswith("tests/" + name):
                return i
        return len(LONGEST_FIRST)

    items[:] = sorted(items, key=rank)  # stable: the rest keep their order


SCRIPTS = Path(__file__).parents[1] / "scripts"


@pytest.fixture(scope="session")
def load_script():
    """Import one of ``scripts/*.py`` (not a package) as a module: ``load_script("name")``."""

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return load
