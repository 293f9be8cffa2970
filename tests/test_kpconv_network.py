"""KP-FCNN end to end: pyramid shapes, invariances, and learning a toy 3D segmentation on the CPU."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sogm.core.errors import SogmError
from sogm.model.kpconv import KPFCNN, build_pyramid, grid_subsample, neighbor_limits_from_data

pytestmark = pytest.mark.usefixtures("one_torch_thread")


FIRST_DL = 0.08


def toy_scene(seed: int, dyadic: bool = False):
    """Floor (class 0), vertical poles (class 1) and boxes (class 2), surfaces sampled at random."""
    rng = np.random.default_rng(seed)
    parts, labels = [], []
    floor = np.c_[rng.uniform(0, 4, (1500, 2)), np.zeros(1500)]
    parts.append(floor), labels.append(np.zeros(1500))
    for _ in range(3):
        cx, cy = rng.uniform(0.4, 3.6, 2)
        ang, h = rng.uniform(0, 2 * np.pi, 250), rng.uniform(0, 1.5, 250)
        parts.append(np.c_[cx + 0.08 * np.cos(ang), cy + 0.08 * np.sin(ang), h]), labels.append(np.ones(250))
    for _ in range(2):
        c = rng.uniform(0.5, 3.5, 2)
        u = rng.uniform(-0.3, 0.3, (500, 3))
        face = rng.integers(0, 5, 500)  # four sides and the top
        axis, sign = np.where(face < 4, face % 2, 2), np.where(face % 4 < 2, -1.0, 1.0)
        u[np.arange(500), axis] = 0.3 * np.where(face == 4, 1.0, sign)
        parts.append(np.c_[c + u[:, :2], u[:, 2] + 0.3]), labels.append(np.full(500, 2))
    pts = np.concatenate(parts).astype(np.float32)
    if dyadic:
        pts = np.round(pts * 256) / 256
    return torch.from_numpy(pts), torch.from_numpy(np.concatenate(labels).astype(np.int64))


def batch(seeds):
    pts, labels, lengths = [], [], []
    for s in seeds:
        p, lab = toy_scene(s)
        p, n, _, lab = grid_subsample(p, torch.tensor([len(p)]), FIRST_DL, labels=lab)
        pts.append(p), labels.append(lab), lengths.append(n)
    return torch.cat(pts), torch.cat(lengths), torch.cat(labels)


def features(pts):
    return torch.cat([torch.ones(len(pts), 1), pts[:, 2:]], 1)


def small_net(**kw):
    torch.manual_seed(0)
    return KPFCNN(2, 3, first_features=16, num_layers=3, first_dl=FIRST_DL, **kw)


def test_pyramid_layers_are_consistent():
    pts, lengths, _ = batch([0, 1])
    limits = neighbor_limits_from_data([(pts, lengths)], num_layers=3, first_dl=FIRST_DL)
    pyr = build_pyramid(pts, lengths, 3, FIRST_DL, 2.5, limits)
    assert [nb.shape[1] for nb in pyr.neighbors] == limits
    for layer in range(3):
        n = len(pyr.points[layer])
        assert pyr.lengths[layer].sum() == n and len(pyr.lengths[layer]) == 2
        assert torch.equal(pyr.neighbors[layer][:, 0], torch.arange(n))  # each point is its own nearest
    for layer in range(2):
        n, n_coarse = len(pyr.points[layer]), len(pyr.points[layer + 1])
        assert pyr.pools[layer].shape[0] == n_coarse and bool((pyr.pools[layer][:, 0] < n).all())
        assert pyr.upsamples[layer].shape == (n, 1) and bool((pyr.upsamples[layer] < n_coarse).all())
    moved = pyr.to("cpu")
    assert all(torch.equal(a, b) for a, b in zip(moved.neighbors, pyr.neighbors))


def test_network_shapes_and_bad_input():
    pts, lengths, _ = batch([2])
    pyr = build_pyramid(pts, lengths, 3, FIRST_DL)
    net = small_net()
    feats, logits = net(features(pts), pyr)
    assert feats.shape == (len(pts), net.out_channels) == (len(pts), 16) and logits.shape == (len(pts), 3)
    with pytest.raises(SogmError):
        net(features(pts)[:-1], pyr)
    with pytest.raises(SogmError):
        net(features(pts), build_pyramid(pts, lengths, 2, FIRST_DL))


def test_network_is_invariant_to_point_order_and_translation():
    pts, _ = toy_scene(3, dyadic=True)
    lengths = torch.tensor([len(pts)])
    net = small_net().eval()
    with torch.no_grad():
        ref, _ = net(features(pts), build_pyramid(pts, lengths, 3, FIRST_DL))
        perm = torch.randperm(len(pts), generator=torch.Generator().manual_seed(0))
        got, _ = net(features(pts)[perm], build_pyramid(pts[perm], lengths, 3, FIRST_DL))
        torch.testing.assert_close(got, ref[perm], rtol=1e-4, atol=1e-4)
        shift = torch.tensor([16.0, -8.0, 0.0])  # exact in float32; z kept since height is a feature
        moved, _ = net(features(pts), build_pyramid(pts + shift, lengths, 3, FIRST_DL))
        torch.testing.assert_close(moved, ref, rtol=1e-4, atol=1e-4)
    assert ref.abs().max() > 0.1


def test_kpfcnn_learns_a_toy_segmentation():
    net = small_net(bn_momentum=0.1)  # running statistics settle within the short run (eval uses them)
    opt = torch.optim.Adam(net.parameters(), lr=0.02)
    train = [batch([10 + 2 * i, 11 + 2 * i]) for i in range(4)]
    pyramids = [build_pyramid(p, n, 3, FIRST_DL, 2.5, [24, 24, 24]) for p, n, _ in train]
    for step in range(40):
        (pts, _, labels), pyr = train[step % 4], pyramids[step % 4]
        _, logits = net(features(pts), pyr)
        loss = torch.nn.functional.cross_entropy(logits, labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
    pts, lengths, labels = batch([99])
    net.eval()
    with torch.no_grad():
        _, logits = net(features(pts), build_pyramid(pts, lengths, 3, FIRST_DL, 2.5, [24, 24, 24]))
    accuracy = (logits.argmax(1) == labels).float().mean().item()
    per_class = [(logits.argmax(1)[labels == c] == c).float().mean().item() for c in range(3)]
    assert accuracy > 0.93 and min(per_class) > 0.8, (accuracy, per_class)
