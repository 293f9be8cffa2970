"""Calibration of a forecast to the risk maps' scale: the map itself, its smoothing, and its file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sogm.core.errors import SogmError
from sogm.evaluation.calibrate import pooled_over_steps, smooth_thresholds
from sogm.evaluation.metrics import SOGMMetrics
from sogm.inference.calibration import Calibration, load_calibration


def test_the_validation_threshold_lands_on_the_anchor_and_order_is_kept():
    th = np.array([[0.8, 0.5, 0.2], [np.nan, 0.5, 0.25]])  # (T = 2, C = 3); NaN: step left as is
    cal = Calibration(th, anchor=0.5)
    p = np.linspace(0, 1, 101, dtype=np.float32)
    sogm = np.broadcast_to(p, (2, 3, 1, 101)).copy()
    out = cal.apply(sogm)
    assert out.shape == sogm.shape and out.dtype == np.float32
    for t in range(2):
        for c in range(3):
            row = out[t, c, 0]
            assert row[0] == 0 and row[-1] == pytest.approx(1)
            assert (np.diff(row) > 0).all()  # strictly monotone: rankings (AP, best F1) are unchanged
            tau = th[t, c] if np.isfinite(th[t, c]) else 0.5
            assert np.interp(tau, p, row) == pytest.approx(0.5, abs=1e-5)
    assert np.allclose(out[1, 0, 0], p)  # NaN threshold: identity
    assert np.interp(0.2, p, out[0, 2, 0]) == pytest.approx(0.5)  # a timid forecast at 0.2 reads 0.5
    assert out[0, 0, 0, 60] < 0.6  # an over-confident channel is turned down
    batched = cal.apply(np.stack([sogm, sogm]))  # (B, T, C, H, W) too
    assert np.allclose(batched[1], out)
    with pytest.raises(SogmError, match="2 steps x 3 channels"):
        cal.apply(np.zeros((3, 3, 4, 4)))


def test_smoothing_is_a_running_median_over_future_steps_that_keeps_the_present():
    th = np.array([[0.9], [0.3], [0.3], [0.8], [0.3], [np.nan], [np.nan], [np.nan]])
    out = smooth_thresholds(th, 3)
    assert out[0, 0] == 0.9  # the present is its own
    assert out[3, 0] == pytest.approx(0.3)  # the outlier is voted down by its neighbours
    assert out[5, 0] == pytest.approx(0.3) and np.isnan(out[6, 0])  # all-NaN windows stay NaN
    assert np.array_equal(smooth_thresholds(th, 1), th, equal_nan=True)


def test_pooled_thresholds_are_the_best_f_of_the_window_and_keep_the_present():
    rng = np.random.default_rng(1)
    steps = 6
    y = (rng.random((8, steps, 3, 12, 12)) < 0.2).astype(np.float32)
    p = np.clip(0.3 * y + 0.6 * rng.random(y.shape), 0, 1).astype(np.float32)
    m = SOGMMetrics(n_steps=steps, n_bins=100)
    m.update(p, y, np.ones((8, steps), bool))
    before = m.hist.copy()
    pooled = pooled_over_steps(m, 3)
    _, own = m.best_fbeta(1.0)
    _, th = pooled.best_fbeta(1.0)
    assert th[0, 2] == own[0, 2]  # the present is its own
    # step 2's threshold is the best F of steps 1-3 scored as one set, counted directly on the same binned scores
    s, t = np.floor(p[:, 1:4, 2] * 100), y[:, 1:4, 2] > 0.01
    f = [2 * (c := s >= b)[t].sum() / (c.sum() + t.sum()) for b in range(100)]
    assert th[2, 2] == pytest.approx(np.argmax(f) / 100)
    assert pooled.hist.sum() > m.hist.sum() and np.array_equal(m.hist, before)  # the original is untouched
    assert np.array_equal(pooled_over_steps(m, 1).hist, m.hist)


def test_fbeta_thresholds_follow_the_metrics_and_weigh_recall_with_beta():
    rng = np.random.default_rng(0)
    y = (rng.random((4, 1, 3, 16, 16)) < 0.2).astype(np.float32)
    p = np.clip(0.35 * y + 0.6 * rng.random(y.shape), 0, 1).astype(np.float32)
    m = SOGMMetrics(n_steps=1, n_bins=100)
    m.update(p, y, np.ones((4, 1), bool))
    f1, t1 = m.best_fbeta(1.0)
    assert f1[0, 2] == pytest.approx(m.compute()["dynamic"]["best_f1"][0])
    _, t3 = m.best_fbeta(3.0)
    assert (t3 <= t1).all() and (t3 < t1).any()  # recall-weighted: calls more cells occupied
    # what a threshold calls occupied, counted directly on the binned scores
    precision, recall = m.at_thresholds(t1)
    called, pos = np.floor(p[:, 0, 2] * 100) >= round(t1[0, 2] * 100), y[:, 0, 2] > 0.01
    assert recall[0, 2] == pytest.approx((called & pos).sum() / pos.sum())
    assert precision[0, 2] == pytest.approx((called & pos).sum() / called.sum())
    assert 2 * precision[0, 2] * recall[0, 2] / (precision[0, 2] + recall[0, 2]) == pytest.approx(f1[0, 2])
    assert np.isnan(m.at_thresholds(np.full((1, 3), np.nan))[1]).all()


def test_the_precision_floor_is_the_lowest_score_whose_called_cells_are_that_often_occupied():
    rng = np.random.default_rng(2)
    y = (rng.random((4, 2, 3, 16, 16)) < 0.1).astype(np.float32)
    p = rng.random(y.shape).astype(np.float32)
    p[:, 0] = np.clip(p[:, 0] * 0.5 + 0.5 * y[:, 0], 0, 1)  # step 0 informative; step 1 noise (about 10 % precise)
    m = SOGMMetrics(n_steps=2, n_bins=100)
    m.update(p, y, np.ones((4, 2), bool))
    th = m.lowest_threshold_with_precision(0.3)
    s, t = np.floor(p[:, 0, 2] * 100), y[:, 0, 2] > 0.01
    ok = [b for b in range(100) if (c := s >= b).any() and (c & t).sum() / c.sum() >= 0.3]
    assert th[0, 2] == pytest.approx(min(ok) / 100)  # counted directly on the binned scores
    assert m.at_thresholds(th)[0][0, 2] >= 0.3
    assert (m.lowest_threshold_with_precision(0.0) == 0).all()  # no floor: every cell may be called
    assert m.lowest_threshold_with_precision(0.99)[1, 2] == 1.0  # noise reaches no such precision: nothing is


def test_the_file_round_trips_and_a_stale_or_broken_one_is_handled(tmp_path, caplog):
    cal = Calibration(np.array([[0.4, np.nan, 0.0]]), anchor=0.5, beta=2.0, checkpoint_step=7)  # 0: all occupied
    (tmp_path / "calibration.json").write_text(json.dumps(cal.to_dict()))
    back = load_calibration(tmp_path, checkpoint_step=7)
    assert back.beta == 2.0 and np.array_equal(back.thresholds, cal.thresholds, equal_nan=True)
    assert np.isfinite(back.apply(np.full((1, 3, 2, 2), 0.2))).all()
    assert load_calibration(tmp_path, checkpoint_step=9) is None
    assert "fitted for step 7" in caplog.text
    assert load_calibration(tmp_path / "nothing") is None
    (tmp_path / "calibration.json").write_text(json.dumps({"thresholds": [[1.5]]}))
    with pytest.raises(SogmError, match="calibration.json"):
        load_calibration(tmp_path)
    (tmp_path / "calibration.json").write_text("{")
    with pytest.raises(SogmError, match="cannot parse"):
        load_calibration(tmp_path)
