"""SOGM viewer: cells -> (x, y, t) points and images, and logging into a rerun recording."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sogm.core.grid import GridConfig
from sogm.viz.sogm_view import log_sogm_sequence, sogm_images, sogm_to_xyt

GRID = GridConfig()


def one_sogm():
    s = np.zeros((41, 3, 95, 95), np.float32)
    s[:, 0, 47, 50] = 0.8  # permanent cell at x = 3 cells
    for k in range(41):
        s[k, 2, 47 + k // 4, 47] = 0.5  # a walker moving in +y
    return s


def test_cells_become_xyt_points():
    xyz, colours, values = sogm_to_xyt(one_sogm(), GRID, threshold=0.1)
    assert len(xyz) == 41 + 1 and colours.shape == (42, 3) and colours.dtype == np.uint8
    dyn = xyz[:41]
    assert np.allclose(dyn[:, 2], np.arange(41) * 0.1)  # z is time
    assert np.allclose(dyn[:, 1], (np.arange(41) // 4) * GRID.dl) and np.allclose(dyn[:, 0], 0)
    assert np.allclose(xyz[41], [3 * GRID.dl, 0, 0]) and values[41] == pytest.approx(0.8)
    assert tuple(colours[0]) != tuple(colours[40])  # coloured by time


def test_images_put_plus_y_up():
    now, future = sogm_images(one_sogm())
    assert now.shape == (95, 95, 3) and now.dtype == np.uint8
    assert now[47, 50].max() > 0 and future[47 - 10, 47].max() > 0  # row 57 (y > 0) is drawn above the centre


def test_log_sequence_into_a_recording():
    import rerun as rr

    rec = rr.RecordingStream("sogm-test")
    mem = rec.memory_recording()
    before = mem.num_msgs()
    pred = torch.from_numpy(np.stack([one_sogm(), one_sogm()]))
    shown = log_sogm_sequence(rec, pred, pred.numpy() * 0, GRID, frames=[5, 6], stamps=[0.5, 0.6])
    assert shown == {"frames": 2, "points": {"predicted": 84, "target": 0}}
    rec.flush()
    assert mem.num_msgs() > before
    with pytest.raises(ValueError):
        log_sogm_sequence(rec, np.zeros((2, 41, 3, 9, 9)), np.zeros((3, 41, 3, 9, 9)))


def test_a_method_on_a_session_rides_with_the_robot(tmp_path):
    import rerun as rr
    from synthetic_sogm_log import make_log

    from sogm.evaluation.baselines import StaticWorld
    from sogm.labels.samples import SOGMDataset
    from sogm.viz.sogm_view import log_method_on_session

    ds = SOGMDataset([make_log(tmp_path / "log", sessions=1, frames=8)], source="gt")
    rec = rr.RecordingStream("sogm-test")
    rec.memory_recording()
    shown = log_method_on_session(rec, ds, StaticWorld(GRID), "s00", max_frames=3, images=False)
    assert shown["frames"] == 3 and shown["points"]["predicted"] > 0 and shown["points"]["target"] > 0
