"""SOGM labels, samples and baselines on the simulator's tiny log (conftest `tiny_log`), checked against its truth."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from sogm.core.grid import GridConfig
from sogm.data.log import Log
from sogm.evaluation.baselines import ConstantVelocity, StaticWorld
from sogm.evaluation.evaluate import evaluate
from sogm.labels.samples import SOGMDataset
from sogm.labels.sogm_labels import build_sogm_labels, load_sogm

GRID = GridConfig(radius=16.0)  # 189 x 189 cells (22.7 m): the tiny log's people walk 6-10 m from the robot


@pytest.fixture(scope="module")
def sim(tiny_log, tmp_path_factory):
    root = tmp_path_factory.mktemp("sim") / "log"
    shutil.copytree(tiny_log.root, root)  # tiny_log is shared and read-only
    log = Log(root)
    run = [s for s in log.session_ids() if log.session(s).role == "run"][0]
    build_sogm_labels(log, run, source="gt", grid=GRID, progress=False)
    return log, run


def test_dynamic_cells_lie_on_the_simulated_people(sim):
    log, run = sim
    session = log.session(run)
    agents = np.load(session.root / "gt" / "agents.npz")
    poses, stamps = session.gt_poses(), session.stamps
    checked = 0
    for i in range(0, 20, 3):
        sogm, valid = load_sogm(log, run, i, "gt", GRID, return_valid=True)
        inv = np.linalg.inv(poses[i])
        for k in np.flatnonzero(valid):
            ti = int(np.argmin(np.abs(agents["t"] - (stamps[i] + k * GRID.dt))))
            xy = agents["xy"][ti][agents["present"][ti]]
            local = xy @ inv[:2, :2].T + inv[:2, 3]
            r, c = np.nonzero(sogm[k, 2])
            cells = np.column_stack([(c - GRID.size // 2) * GRID.dl, (r - GRID.size // 2) * GRID.dl])
            if len(cells) and len(local):
                d = np.linalg.norm(cells[:, None] - local[None], axis=2).min(1)
                # slack: the body's swinging limbs, the motion during a 0.1 s sweep, the cell size
                assert (d < agents["radius"].max() + 0.4).all(), (i, k, d.max())
                assert np.median(d) < agents["radius"].max() + GRID.dl
                checked += len(cells)
            assert len(cells) == 0 or len(local) > 0
    assert checked > 0


def test_baselines_see_the_present_on_the_simulator(sim):
    log, run = sim
    ds = SOGMDataset([log], source="gt", sessions=[run], grid=GRID)
    res = evaluate({"static": StaticWorld(GRID), "cv": ConstantVelocity(GRID)}, ds, progress=False,
                   indices=range(0, len(ds), 6))
    for m in ("static", "cv"):
        d = res["methods"][m]["dynamic"]
        assert d["n_positive"][0] > 0 and d["ap"][0] > 0.5
        assert res["methods"][m]["permanent"]["ap"][0] > 0.2
