"""net2d.tracker_prior: the tracker's forecast inside the network, and the blend that starts from it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_unet2d import GRID, PointMLP, random_batch, tiny_config

from sogm.core.errors import SogmError
from sogm.model import SOGMConfig, SOGMLoss, SOGMNet
from sogm.model.tracker_prior import tracker_forecast

pytestmark = pytest.mark.usefixtures("one_torch_thread")
TRACKED = dataclasses.replace(GRID, track_velocity=True)


def tracked_config(**net2d) -> SOGMConfig:
    n2 = tiny_config().net2d
    return SOGMConfig(preset="test", grid=TRACKED,
                      net2d=dataclasses.replace(n2, occupancy_input=True, tracker_prior=True, **net2d))


def walker_velocity(h: int, row: int, col: int, vx: float, vy: float = 0.0) -> torch.Tensor:
    v = torch.zeros(1, 2, h, h)
    v[0, :, row, col] = torch.tensor([vx, vy])
    return v


def test_the_tracker_forecast_carries_the_present_on_at_its_tracked_velocity():
    h, dl, dt = 21, 0.12, 0.1
    present = torch.zeros(1, 1, h, h)
    present[0, 0, 10, 5] = 0.8  # a walker's tracked cell ...
    present[0, 0, 10, 4] = 0.3  # ... and its edge, where the network's present spreads beyond the tracked points
    present[0, 0, 3, 3] = 0.6  # someone standing: no tracked velocity
    v = walker_velocity(h, 10, 5, 1.2)  # 1.2 m/s = one cell per step along +x (columns)
    f = tracker_forecast(present, v, 6, dt, dl)[0]
    assert f.shape == (6, h, h) and torch.equal(f[0], present[0, 0])
    for k in range(6):
        assert abs(float(f[k, 10, 5 + k]) - 0.8) < 1e-5 and abs(float(f[k, 10, 4 + k]) - 0.3) < 1e-5
        assert abs(float(f[k, 3, 3]) - 0.6) < 1e-6  # stays where it is
    down = tracker_forecast(present, walker_velocity(h, 10, 5, 0.0, 0.6), 5, dt, dl)[0]  # half a cell a step, +y
    assert abs(float(down[4, 12, 5]) - 0.8) < 1e-5


def test_an_untrained_blend_is_the_trackers_forecast_and_its_loss_trains_the_blend_alone():
    cfg = tracked_config(advect=True, keep_present=True)
    torch.manual_seed(0)
    net = SOGMNet(cfg, backbone=PointMLP())
    feats, pyr = random_batch()
    h = GRID.size
    occupancy = torch.rand(2, cfg.grid.n_occupancy, h, h)
    occupancy[:, -2:] = 0
    occupancy[0, -2:, 5, 2] = torch.tensor([1.2, 0.0])  # one walker in sample 0
    out = net(feats, pyr, occupancy)
    present = torch.sigmoid(out.own[:, :1, -1])
    want = tracker_forecast(present, occupancy[:, -2:], GRID.n_steps, GRID.dt, GRID.dl)
    assert torch.allclose(torch.sigmoid(out.sogm[:, :, -1]), want.clamp(1e-5, 1 - 1e-5), atol=1e-5)
    assert not torch.allclose(out.sogm[0, 1:, -1], out.sogm[0, :1, -1])  # the walker's present moves on
    assert torch.equal(out.sogm[:, :, :-1], out.own[:, :, :-1])  # the static channels are the network's own
    # the blend's loss reaches the blend's 3 numbers per step, not the network (its inputs are detached)
    labels = torch.randint(0, 5, (len(feats),))
    target = (torch.rand(2, GRID.n_steps, 3, h, h) > 0.9).float()
    valid = torch.ones(2, GRID.n_steps, dtype=torch.bool)
    def grads(w_blend):
        net.zero_grad()
        loss = SOGMLoss(dataclasses.replace(cfg.loss, w_blend=w_blend))(out, labels, target, valid)
        loss["total"].backward(retain_graph=True)
        return loss, {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}

    terms, with_blend = grads(1.0)
    _, without = grads(0.0)
    assert terms["blend"] > 0
    for name, g in with_blend.items():
        if name.startswith("blend."):
            assert g.abs().sum() > 0 and (name not in without or not without[name].any())
        else:
            assert torch.allclose(g, without[name])
    # and the network's own terms are scored on its own forecast, as without the blend
    plain = SOGMLoss(cfg.loss)(dataclasses.replace(out, sogm=out.own, own=None), labels, target, valid)
    assert torch.allclose(plain["bce_prop"], terms["bce_prop"]) and plain["blend"] == 0


def test_the_blend_needs_tracked_velocities():
    with pytest.raises(ValueError, match="track_velocity"):
        tiny_config(occupancy_input=True, tracker_prior=True)
    with pytest.raises(SogmError, match="track_velocity"):
        SOGMConfig.from_dict({"net2d": {"occupancy_input": True, "tracker_prior": True}})


@pytest.mark.parametrize("trace", [False, True])
def test_the_predictor_blends_as_the_network_does(trace):
    from sogm.inference.predict import Predictor
    from sogm.model.kpconv.pyramid import build_pyramid

    cfg = tracked_config(advect=True, keep_present=True)
    torch.manual_seed(1)
    net = SOGMNet(cfg).eval()
    with torch.no_grad():  # a blend that has learnt something, so that both of its inputs count
        net.blend.own.fill_(0.5)
        net.blend.bias.fill_(-0.3)
    g = torch.Generator().manual_seed(2)
    points = (torch.rand(60, 3, generator=g) - 0.5) * 2 * GRID.half_extent
    features = torch.nn.functional.one_hot(torch.randint(0, 3, (60,), generator=g), 3).float()
    occupancy = torch.zeros(cfg.grid.n_occupancy, GRID.size, GRID.size)
    occupancy[-2:, 4, 3] = torch.tensor([0.0, 1.2])
    probs = Predictor(net, "cpu", trace=trace).predict_points(points, features, occupancy)
    b = cfg.backbone
    pyramid = build_pyramid(points, torch.tensor([60]), b.num_layers, b.first_dl, b.conv_radius, b.neighbor_limits)
    with torch.no_grad():
        want = torch.sigmoid(net(features, pyramid, occupancy[None]).sogm[0])
    assert torch.allclose(probs, want, atol=1e-5)


def test_network_tracks_follow_what_the_network_calls_off_the_map():
    from sogm.core.classes import Label
    from sogm.inference.network_tracks import NetworkTracks

    tracks = NetworkTracks()
    rng = np.random.default_rng(0)
    wall = np.column_stack([np.full(40, 3.0), np.linspace(-2, 2, 40), np.full(40, 1.0)])
    for i in range(8):
        walker = np.array([-2.0 + 0.12 * i, 1.0, 1.0]) + rng.normal(0, 0.05, (30, 3))
        points = np.concatenate([walker, wall])
        labels = np.r_[np.full(30, Label.DYNAMIC), np.full(40, Label.PERMANENT)]
        xy, v = tracks.update(points, labels, np.eye(4), 10.0 + 0.1 * i)
    assert len(xy) == 30  # the walker alone: the wall is the map's
    assert np.allclose(v.mean(0), [1.2, 0.0], atol=0.25)
    again = tracks.update(points, labels, np.eye(4), 10.7)  # the same sweep: the same tracks, no second step
    assert again[1] is v
    with pytest.raises(SogmError, match="older"):
        tracks.update(points, labels, np.eye(4), 10.5)


def test_a_tracked_run_predicts_live_sweeps_with_the_tracker_fed_by_its_own_classes():
    from sogm.data.log import Frame
    from sogm.inference.network_tracks import NetworkTracks
    from sogm.inference.predict import Predictor

    cfg = tracked_config(advect=True, keep_present=True)
    torch.manual_seed(0)
    net = SOGMNet(cfg)
    with torch.no_grad():  # a 3D head that calls every point dynamic, so that everything in the band is tracked
        head = [m for m in net.backbone.modules() if isinstance(m, torch.nn.Linear)][-1]
        head.bias.copy_(torch.tensor([-50.0, -50.0, -50.0, 50.0]))
    predictor = Predictor(net, "cpu", trace=False)
    rng = np.random.default_rng(1)
    poses = np.repeat(np.eye(4)[None], 3, 0)
    poses[:, 2, 3] = 0.5  # the sensor 0.5 m above the floor; the walker's points 0.1-0.9 m above the sensor
    tracks, seen = NetworkTracks(), []
    for i in range(6):
        frames = [Frame(10.0 + 0.1 * (i + k), (np.array([-0.6 + 0.12 * (i + k), 0.2, 0.5])
                                                + rng.normal(0, 0.04, (40, 3))).astype(np.float32))
                  for k in range(3)]
        probs = predictor.predict_frames(frames, poses, tracker=tracks)
        seen.append(tracks.last[0])
    assert seen == pytest.approx([10.2 + 0.1 * i for i in range(6)])  # stepped once per newest sweep
    assert np.abs(tracks.last[2]).max() > 0.5  # the walker is tracked moving
    # the same velocities handed over as tracks give the same forecast
    assert torch.allclose(predictor.predict_frames(frames, poses, tracks=tracks.last[1:]), probs, atol=1e-6)
