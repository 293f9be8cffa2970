"""Shared fixtures: tiny simulated logs, generated once per test run."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="session")
def tiny_log(tmp_path_factory):
    """A 2-session simulated log (a mapping session and one run), 20 frames each, MEDIUM crowd.
    Treat it as read-only; copy it (shutil.copytree) before writing into it."""
    from sogm.simulator import simulate

    out = tmp_path_factory.mktemp("tiny_log")
    return simulate(out, sessions=2, frames=20, seed=0, preset="vlp32", crowd="MEDIUM")


@pytest.fixture
def one_torch_thread():
    """Tiny tensors run faster on one thread than on two contended cores (and sums stay bitwise stable)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
