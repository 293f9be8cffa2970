"""Baselines: static world, constant velocity (DBSCAN + Kalman), the label ceiling; hand-made and synthetic inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic_sogm_log import make_log

from sogm.core.classes import Label
from sogm.core.grid import GridConfig
from sogm.evaluation.baselines import ConstantVelocity, FutureSOGM, StaticWorld, TrackedVelocity
from sogm.evaluation.evaluate import evaluate
from sogm.labels.samples import SOGMDataset

GRID = GridConfig()


def disc(centre, rng, n=60, r=0.25):
    a, d = rng.uniform(0, 2 * np.pi, n), r * np.sqrt(rng.random(n))
    return np.column_stack([centre[0] + d * np.cos(a), centre[1] + d * np.sin(a), rng.uniform(0, 1.5, n)])


def hand_sample(rng, times=None):
    """Three input frames (at `times`, s before the current one; default 0.1 s apart): a walker at (1.5, 0) m/s,
    a standing person, a wall; a newcomer in the last frame."""
    pts, frames, labels = [], [], []
    for f in range(3):
        t = (f - 2) * GRID.dt if times is None else times[f]
        for centre in ([1.0 + 1.5 * t, 2.0], [-3.0, -1.0]):
            pts.append(disc(centre, rng))
            labels.append(np.full(60, Label.DYNAMIC))
        wall = np.column_stack([rng.uniform(-5, 5, 100), np.full(100, 5.0), rng.uniform(0, 2, 100)])
        pts.append(wall)
        labels.append(np.full(100, Label.PERMANENT))
        frames += [f] * 220
    pts.append(disc([3.0, -3.0], rng))
    labels.append(np.full(60, Label.DYNAMIC))
    frames += [2] * 60
    pts = np.concatenate(pts).astype(np.float32)
    return {"points": torch.from_numpy(pts), "features": torch.from_numpy(np.eye(3, dtype=np.float32)[frames]),
            "labels3d": torch.from_numpy(np.concatenate(labels).astype(np.int64))}


def test_constant_velocity_steps_by_the_input_frames_real_stamps():
    """A lidar's stamps jitter: a sweep 0.13 s before the next one, not 0.1, must not read as a faster walker."""
    from sogm.evaluation.baselines import _split

    times = [-0.23, -0.1, 0.0]
    sample = hand_sample(np.random.default_rng(2), times)
    cv = ConstantVelocity(GRID)
    walker = lambda tracks: next(tr for tr in tracks if 0 < tr[0][0] < 2)  # noqa: E731
    timed = walker(cv.tracks(*_split(sample), times))[0][2]
    nominal = walker(cv.tracks(*_split(sample)))[0][2]
    assert abs(timed - 1.5) < 0.1 < abs(nominal - 1.5)


def cell(x, y):
    half = GRID.size // 2
    return int(round(y / GRID.dl)) + half, int(round(x / GRID.dl)) + half


def test_static_world_repeats_the_present():
    out = StaticWorld(GRID)([hand_sample(np.random.default_rng(0))])
    assert out.shape == (1, 41, 3, 95, 95) and out.dtype == torch.float32
    assert torch.equal(out[0, 0], out[0, 40])
    assert out[0, 0, 2][cell(1.0, 2.0)] > 0.3 and out[0, 0, 0][cell(0.0, 5.0)] == 1.0
    assert out[0, 40, 2][cell(1.0 + 1.5 * 2, 2.0)] == 0


def test_constant_velocity_tracks_and_extrapolates():
    rng = np.random.default_rng(1)
    sample = hand_sample(rng)
    cv = ConstantVelocity(GRID)
    from sogm.evaluation.baselines import _split

    tracks = sorted(cv.tracks(*_split(sample)), key=lambda tr: tr[0][0])
    assert len(tracks) == 3
    standing, walker, newcomer = tracks
    assert np.allclose(walker[0][2:], [1.5, 0.0], atol=0.25)
    assert np.allclose(standing[0][2:], [0.0, 0.0], atol=0.25)
    assert np.allclose(newcomer[0][2:], [0.0, 0.0]) and newcomer[1][2, 2] > walker[1][2, 2]  # no velocity seen
    out = cv([sample])[0].numpy()
    assert out.shape == (41, 3, 95, 95) and 0 <= out.min() and out.max() <= 1
    for step in (10, 20):
        dyn = out[step, 2]
        # near the walker's extrapolated position, the mass is centred on it
        r0, c0 = cell(1.0 + 1.5 * step * GRID.dt, 2.0)
        win = dyn[r0 - 12:r0 + 13, c0 - 12:c0 + 13]
        rr, cc = np.unravel_index(win.argmax(), win.shape)
        assert abs(rr - 12) <= 2 and abs(cc - 12) <= 2, (step, rr, cc)
        assert dyn[cell(1.0, 2.0)] < win.max() / 3  # it left where it was
    assert out[30, 2][cell(-3.0, -1.0)] > out[30, 2][cell(-3.0 + 1.5, -1.0)]  # the standing one stays
    # ... and stays sharp (the "still" model), where the walker's uncertain future spreads out
    r, c = cell(-3.0, -1.0)
    standing_peak = out[30, 2, r - 5:r + 6, c - 5:c + 6].max()
    r, c = cell(1.0 + 1.5 * 3.0, 2.0)
    assert standing_peak > 3 * out[30, 2, r - 12:r + 13, c - 12:c + 13].max()
    assert np.array_equal(out[:, 0], np.broadcast_to(out[:1, 0], out[:, 0].shape))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    log = make_log(tmp_path_factory.mktemp("baselines") / "log", sessions=1, frames=34, seed=2)
    return SOGMDataset([log], source="gt")


def test_constant_velocity_beats_static_world_on_moving_people(dataset):
    res = evaluate({"static": StaticWorld(GRID), "cv": ConstantVelocity(GRID)}, dataset, progress=False,
                   indices=range(0, len(dataset), 3))
    ap = {m: np.array(res["methods"][m]["dynamic"]["ap"]) for m in res["methods"]}
    assert ap["static"][0] > 0.8 and ap["cv"][0] > 0.8  # both see the present
    assert (ap["cv"][3:11] > ap["static"][3:11] + 0.05).all()  # only one of them sees the motion
    assert ap["static"][10] < 0.5


def test_the_tracked_velocity_baseline_tracks_the_session_for_any_run(dataset):
    # a grid without track_velocity: the baseline runs the tracker over the sample's session itself
    res = evaluate({"static": StaticWorld(GRID), "tracked": TrackedVelocity(GRID)}, dataset, progress=False,
                   indices=range(9, len(dataset), 3))
    ap = {m: np.array(res["methods"][m]["dynamic"]["ap"]) for m in res["methods"]}
    assert ap["tracked"][0] == pytest.approx(ap["static"][0])  # the same present
    assert (ap["tracked"][3:11] > ap["static"][3:11] + 0.05).all()


def test_the_tracked_velocity_baseline_moves_each_person_at_its_tracked_velocity():
    import dataclasses

    grid = dataclasses.replace(GRID, track_velocity=True)
    sample = hand_sample(np.random.default_rng(0))
    velocity = np.zeros((2, 95, 95), np.float32)
    r, c = cell(1.0, 2.0)
    velocity[0, r - 3:r + 4, c - 3:c + 4] = 1.5  # the tracker has the walker at 1.5 m/s; nobody else moves
    sample["occupancy"] = torch.from_numpy(np.concatenate([np.zeros((3, 95, 95), np.float32), velocity]))
    out = TrackedVelocity(grid)([sample])[0].numpy()
    assert np.array_equal(out[0], StaticWorld(grid).predict_one(sample)[0])  # the present as static world's
    dyn = out[20, 2]  # 2 s on: the walker 3 m further, the standing person where she was
    assert dyn[cell(1.0 + 3.0, 2.0)] > 0.3 and dyn[cell(1.0, 2.0)] == 0 and dyn[cell(-3.0, -1.0)] > 0.3
    with pytest.raises(ValueError, match="meta"):  # no velocity grids and no session to track
        TrackedVelocity(GRID)([sample])


def test_label_ceiling_is_perfect_against_its_own_labels(dataset):
    res = evaluate({"ceiling": FutureSOGM(GRID, source="gt")}, dataset, progress=False, indices=[0, 5, 30])
    dyn = res["methods"]["ceiling"]["dynamic"]
    assert all(v == pytest.approx(1.0) for v, n in zip(dyn["ap"], dyn["n_positive"]) if n > 0)
    assert all(v == pytest.approx(0.0, abs=1e-12) for v in dyn["mse"] if v == v)


def test_present_repeated_keeps_the_static_channels_and_repeats_the_dynamic_one():
    from sogm.evaluation.evaluate import PresentRepeated

    pred = torch.rand(2, 5, 3, 4, 4)
    before = pred.clone()
    out = PresentRepeated(lambda samples: pred)([{}, {}])
    assert torch.equal(out[:, :, :2], pred[:, :, :2])
    assert torch.equal(out[:, :, 2], pred[:, :1, 2].expand(-1, 5, -1, -1))
    assert torch.equal(pred, before)  # the wrapped method's own output is left as it was


def test_model_tracked_takes_the_larger_dynamic_forecast_and_runs_each_method_once_per_batch():
    from sogm.evaluation.evaluate import LargerDynamic, Remembered

    calls = {"model": 0, "tracked": 0}
    model_pred, tracked_pred = torch.rand(2, 5, 3, 4, 4), torch.rand(2, 5, 3, 4, 4)

    def counted(name, pred):
        def method(samples):
            calls[name] += 1
            return pred
        return Remembered(method)

    model, tracked = counted("model", model_pred), counted("tracked", tracked_pred)
    samples = [{}, {}]
    out = LargerDynamic(model, tracked)(samples)
    assert torch.equal(out[:, :, :2], model_pred[:, :, :2])  # the model's static channels
    assert torch.equal(out[:, :, 2], torch.maximum(model_pred[:, :, 2], tracked_pred[:, :, 2]))
    assert torch.equal(model(samples), model_pred) and torch.equal(tracked(samples), tracked_pred)
    assert calls == {"model": 1, "tracked": 1}  # asked twice each, computed once
    model([{}])  # another batch is computed again
    assert calls["model"] == 2
