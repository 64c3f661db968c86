"""Shared set-up of the fault-injection suite: one small dataset, one small BC run, and the warm launcher
of ``vitreo`` processes (``faultkit.py``, ``fork_cli.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest
from faultkit import Launcher

from vitreo.datasets.demos import DemosConfig
from vitreo.datasets.demos import run as run_demos


@pytest.fixture(scope="session")
def fault_ds(tmp_path_factory) -> Path:
    """3 expert episodes (state observations) of the default task, seeds 0-2."""
    root = tmp_path_factory.mktemp("faults") / "ds"
    run_demos(DemosConfig(root=str(root), episodes=3, obs="state", progress=False))
    return root


@pytest.fixture(scope="session")
def bc_run(fault_ds, tmp_path_factory) -> Path:
    from vitreo.train.bc import BCConfig, train

    out = tmp_path_factory.mktemp("faults") / "bc"
    train(BCConfig(dataset=str(fault_ds), out=str(out), steps=20, save_every=10, log_every=10, progress=False))
    return out


@pytest.fixture(scope="session")
def launcher():
    la = Launcher()
    yield la
    la.close()
