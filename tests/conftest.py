import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

# The suite runs on two pytest-xdist workers (pyproject's addopts: -n 2 --dist loadfile), one test file
# per worker at a time. These files take the longest (seconds on the 2-core development machine,
# December 2026: 213, 172, 140, 115, 113, 97, 89, 77); started first, they no longer leave one worker
# running the last of them while the other idles. Only the order of files changes, never their tests'.
LONGEST_FIRST = (
    "eval/test_benchmark.py", "train/test_lerobot_policies.py", "datasets/test_demos.py", "train/test_bc.py",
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
