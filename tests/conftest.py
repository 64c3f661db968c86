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
# per worker at a time. xdist hands the files out with the most tests first (its --loadscope-reorder default), so
# the order below only decides among files with as many tests. Handing them out in this order instead
# (--no-loadscope-reorder) was measured slower on 25 December 2026: 779 s under .ci/run, with 22.3 min of CPU
# time, against 735 s (21.4 min of CPU) in xdist's own order half an hour later, 696 s earlier that day, and 689 s
# (16.5 min, the browser test skipped) in the working tree that morning (the long training tests then ran side
# by side, their torch threads more than the 2 cores). These files take the longest (seconds on the 2-core development machine,
# December 2026: 213, 172, 140, 115, 113, 97, 89, 77; the two small DAgger runs added later, the tool
# change's and the two-arm reach's, 180 and 145 s while a benchmark held both cores); started first, they no
# longer leave one worker running the last of them while the other idles. Only the order of files changes,
# never their tests'.
LONGEST_FIRST = (
    "eval/test_benchmark.py", "train/test_lerobot_policies.py", "train/test_dagger_tool_change.py",
    "train/test_dagger_two_arm.py", "datasets/test_demos.py", "train/test_bc.py",
    "eval/test_eval_cli.py", "train/test_dagger.py", "datasets/test_lerobot_training.py",
    "faults/test_interrupts.py",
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
