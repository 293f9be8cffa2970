"""SOGM metrics: AP and best F1 agree with scikit-learn, soft-IoU / MSE by hand, summaries and JSON safety; block
bootstrap intervals of AP differences."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from sklearn.metrics import average_precision_score, precision_recall_curve

from sogm.evaluation.metrics import BlockHistograms, SOGMMetrics, summarise, to_json_safe, with_summaries

CH = ("permanent", "movable", "dynamic")


def random_batch(rng, b=3, t=5, h=8, quantise=None):
    target = (rng.random((b, t, 3, h, h)) < 0.2) * rng.uniform(0.05, 1.0, (b, t, 3, h, h))
    noisy = np.clip(0.5 * (target > 0) + 0.6 * rng.random(target.shape), 0, 1)
    if quantise:
        noisy = (np.floor(noisy * quantise).clip(max=quantise - 1) + 0.5) / quantise
    return torch.tensor(noisy, dtype=torch.float32), torch.tensor(target, dtype=torch.float32)


def test_ap_and_best_f1_equal_sklearn_on_binned_scores():
    rng = np.random.default_rng(0)
    m = SOGMMetrics(n_steps=5, channels=CH, n_bins=100)
    preds, targets, valids = [], [], []
    for _ in range(3):
        p, y = random_batch(rng, quantise=100)
        valid = torch.tensor(rng.random((3, 5)) < 0.7)
        valid[:, 0] = True
        m.update(p, y, valid)
        preds.append(p), targets.append(y), valids.append(valid)
    p, y, v = torch.cat(preds), torch.cat(targets), torch.cat(valids)
    out = m.compute()
    for t in range(5):
        for c, name in enumerate(CH):
            scores = p[v[:, t], t, c].reshape(-1).numpy()
            truth = (y[v[:, t], t, c].reshape(-1) > 0.01).numpy()
            assert out[name]["ap"][t] == pytest.approx(average_precision_score(truth, scores), abs=1e-9)
            prec, rec, _ = precision_recall_curve(truth, scores)
            f1 = np.max(np.where(prec + rec > 0, 2 * prec * rec / np.maximum(prec + rec, 1e-12), 0))
            assert out[name]["best_f1"][t] == pytest.approx(f1, abs=1e-9)
            # calling the pixels at or above the threshold positive reaches that F1
            called = scores >= out[name]["best_f1_threshold"][t] - 1e-9
            tp = (called & truth).sum()
            assert 2 * tp / (called.sum() + truth.sum()) == pytest.approx(f1, abs=1e-9)
            assert out[name]["n_positive"][t] == truth.sum()


def test_ap_close_to_sklearn_on_continuous_scores():
    rng = np.random.default_rng(1)
    p, y = random_batch(rng, b=4, t=2, h=16)
    m = SOGMMetrics(n_steps=2, channels=CH)
    m.update(p, y, torch.ones(4, 2, dtype=torch.bool))
    ap = m.compute()["dynamic"]["ap"][1]
    ref = average_precision_score((y[:, 1, 2] > 0.01).reshape(-1).numpy(), p[:, 1, 2].reshape(-1).numpy())
    assert abs(ap - ref) < 0.005 and 0.3 < ref < 0.99


def test_soft_iou_and_mse_by_hand():
    y = torch.zeros(2, 2, 3, 4, 4)
    y[0, :, 2, 1, 1] = 0.5  # frame 0: one positive cell per step in the dynamic channel; frame 1 empty
    p = torch.zeros_like(y)
    p[0, :, 2, 1, 1] = 0.5
    p[0, :, 2, 2, 2] = 0.5  # half the mass on a negative cell
    p[1, :, 2, 0, 0] = 1.0  # frame 1 has no positives: skipped by soft-IoU, counted by MSE
    m = SOGMMetrics(n_steps=2, channels=CH)
    m.update(p, y, torch.ones(2, 2, dtype=torch.bool))
    out = m.compute()["dynamic"]
    # inter = 0.5, sum p = 1.0, sum y (positive mask) = 1 -> 0.5 / (1 + 1 - 0.5)
    assert out["soft_iou"] == pytest.approx([1 / 3, 1 / 3])
    assert out["mse"][0] == pytest.approx((0.25 + 1.0) / (2 * 16))
    assert math.isnan(m.compute()["permanent"]["soft_iou"][0])  # no positives anywhere
    assert math.isnan(m.compute()["permanent"]["ap"][0])


def test_invalid_steps_do_not_count():
    y = torch.zeros(1, 3, 3, 4, 4)
    y[0, 2, 2, 0, 0] = 1.0
    m = SOGMMetrics(n_steps=3, channels=CH)
    m.update(torch.zeros_like(y), y, torch.tensor([[True, True, False]]))
    out = m.compute()["dynamic"]
    assert out["n_positive"] == [0, 0, 0] and math.isnan(out["mse"][2])
    with pytest.raises(ValueError):
        m.update(torch.zeros(1, 2, 3, 4, 4), y, torch.ones(1, 3, dtype=torch.bool))


def test_pooled_accumulators_equal_one_fed_every_batch():
    rng = np.random.default_rng(3)
    whole, parts = SOGMMetrics(n_steps=5, channels=CH), [SOGMMetrics(n_steps=5, channels=CH) for _ in range(2)]
    for part in parts:
        pred, target = random_batch(rng)
        valid = torch.tensor(rng.random((3, 5)) < 0.8)
        whole.update(pred, target, valid)
        part.update(pred, target, valid)
    pooled = parts[0].add(parts[1])
    assert pooled.n_frames == 6 and np.array_equal(pooled.hist, whole.hist)  # AP and best F1: the same counts
    for ch, metrics in whole.compute().items():
        for name, values in metrics.items():  # MSE and soft-IoU: the same sums, added in another order
            np.testing.assert_allclose(pooled.compute()[ch][name], values, rtol=1e-12, err_msg=f"{ch} {name}")
    with pytest.raises(ValueError):
        pooled.add(SOGMMetrics(n_steps=4, channels=CH))


def test_summaries_and_json():
    per_step = [float(k) for k in range(41)]
    s = summarise(per_step)
    assert s == {"1s": 10.0, "2s": 20.0, "3s": 30.0, "4s": 40.0, "mean": pytest.approx(20.5)}
    full = with_summaries({"dynamic": {"ap": per_step, "soft_iou": [math.nan] * 41, "best_f1": per_step,
                                       "mse": per_step, "n_positive": [1] * 41}})
    safe = to_json_safe(full)
    assert safe["dynamic"]["summary"]["soft_iou"]["mean"] is None
    json.dumps(safe, allow_nan=False)  # raises if a NaN survived


def _blocks_of(rng, n_blocks, better_in):
    """A model and a baseline over n_blocks blocks of 2 frames: the same noisy scores but in the blocks of
    `better_in`, where the model's scores are the truth."""
    blocks = BlockHistograms(n_steps=3, channel=2)
    per_method = {"model": SOGMMetrics(3, CH), "base": SOGMMetrics(3, CH)}
    for k in range(n_blocks):
        p, y = random_batch(rng, b=2, t=3)
        valid = torch.ones(2, 3, dtype=torch.bool)
        for name, pred in (("model", (y > 0.01).float() if k in better_in else p), ("base", p)):
            blocks.update(name, [k, k], pred, y, valid)
            per_method[name].update(pred, y, valid)
    return blocks, {name: np.array(m.compute()["dynamic"]["ap"]) for name, m in per_method.items()}


def test_block_bootstrap_calls_a_lead_sure_only_when_many_blocks_carry_it():
    rng = np.random.default_rng(3)
    blocks, ap = _blocks_of(rng, 20, better_in=range(20))
    estimate, low, high = blocks.ap_difference_interval("model", ["base"])
    assert estimate == pytest.approx(ap["model"] - ap["base"], abs=1e-12)  # the same AP as SOGMMetrics'
    assert (low > 0).all() and (low <= estimate).all() and (estimate <= high).all()
    # the same lead carried by one block of twenty: resamples without it show none, so it is not sure
    blocks, ap = _blocks_of(rng, 20, better_in={7})
    estimate, low, high = blocks.ap_difference_interval("model", ["base"])
    assert (estimate > 0).all() and (low <= 1e-12).all()
    # identical methods: no difference in any resample
    estimate, low, high = blocks.ap_difference_interval("base", ["base"])
    assert np.allclose([estimate, low, high], 0)
    with pytest.raises(ValueError, match="other"):
        blocks.ap_difference_interval("model", ["other"])


def test_block_bootstrap_gives_no_interval_from_few_blocks_or_rare_positives():
    rng = np.random.default_rng(4)
    blocks, _ = _blocks_of(rng, 5, better_in=range(5))  # a lead in every block, but only 5 blocks
    estimate, low, high = blocks.ap_difference_interval("model", ["base"])
    assert (estimate > 0).all() and np.isnan(low).all() and np.isnan(high).all()
    # positives in 1 block of 20 at the last step: most resamples hold none there
    blocks = BlockHistograms(n_steps=2, channel=2)
    for k in range(20):
        p, y = random_batch(rng, b=1, t=2)
        if k != 3:
            y[:, 1] = 0
        for name, pred in (("model", (y > 0.01).float()), ("base", p)):
            blocks.update(name, [k], pred, y, torch.ones(1, 2, dtype=torch.bool))
    estimate, low, high = blocks.ap_difference_interval("model", ["base"])
    assert low[0] > 0 and estimate[1] > 0 and np.isnan(low[1]) and np.isnan(high[1])
