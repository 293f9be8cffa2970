"""Grid subsampling properties (hypothesis): barycentres, means, majority labels, batches, order, translation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sogm.core.errors import SogmError
from sogm.model.kpconv import grid_subsample

pytestmark = pytest.mark.usefixtures("one_torch_thread")



@st.composite
def stacked_clouds(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    sizes = draw(st.lists(st.integers(0, 60), min_size=1, max_size=4))
    dl = draw(st.sampled_from([0.05, 0.2, 0.5]))
    rng = np.random.default_rng(seed)
    # Dyadic coordinates (multiples of 1/64) make voxel boundaries and sums exact, so the reference is exact too.
    pts = np.concatenate([rng.integers(-64, 64, (n, 3)) / 64.0 + 3 * b for b, n in enumerate(sizes)])
    labels = rng.integers(-1, 3, len(pts))
    feats = rng.normal(size=(len(pts), 2))
    return pts.astype(np.float32).reshape(-1, 3), np.array(sizes), dl, labels, feats.astype(np.float32)


def reference(pts, sizes, dl, labels, feats):
    """Per batch element, np.unique over voxel coordinates from the element's minimum corner."""
    out = []
    start = 0
    for b, n in enumerate(sizes):
        p, lab, f = pts[start:start + n], labels[start:start + n], feats[start:start + n]
        start += n
        if n == 0:
            continue
        ijk = np.floor((p - p.min(0)) / np.float32(dl)).astype(np.int64)
        _, inv = np.unique(ijk, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        for v in range(inv.max() + 1):
            members = inv == v
            values, counts = np.unique(lab[members], return_counts=True)
            out.append((b, p[members].mean(0), f[members].mean(0), values[np.argmax(counts)]))
    return out


@settings(max_examples=40, deadline=None)
@given(stacked_clouds())
def test_barycentres_means_and_majority_labels_match_a_per_voxel_reference(cloud):
    pts, sizes, dl, labels, feats = cloud
    got_p, got_len, got_f, got_l = grid_subsample(torch.from_numpy(pts), torch.from_numpy(sizes), dl,
                                                 torch.from_numpy(feats), torch.from_numpy(labels))
    want = reference(pts, sizes, dl, labels, feats)
    assert got_len.sum() == len(want) == len(got_p)
    # Per batch element, the set of (barycentre, mean feature, label) rows is the same (argmax: smallest tie).
    start = 0
    # Rows are matched by their barycentre (one voxel each), not by rounded values: rounding can split two
    # float32 values a ulp apart.
    for b, n_out in enumerate(got_len.tolist()):
        rows = [(p, f, int(label)) for e, p, f, label in want if e == b]
        mine_p = got_p[start:start + n_out].numpy()
        assert len(rows) == n_out
        for p, f, label in rows:
            k = int(np.argmin(np.abs(mine_p - p).max(1)))
            assert np.allclose(mine_p[k], p, atol=1e-5)
            assert np.allclose(got_f[start + k].numpy(), f, atol=1e-4) and int(got_l[start + k]) == label
        start += n_out


@settings(max_examples=30, deadline=None)
@given(stacked_clouds(), st.integers(0, 2**31 - 1))
def test_output_does_not_depend_on_point_order_within_elements(cloud, perm_seed):
    pts, sizes, dl, labels, _ = cloud
    rng = np.random.default_rng(perm_seed)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    perm = np.concatenate([s + rng.permutation(n) for s, n in zip(starts, sizes)]).astype(np.int64)
    a = grid_subsample(torch.from_numpy(pts), torch.from_numpy(sizes), dl, labels=torch.from_numpy(labels))
    b = grid_subsample(torch.from_numpy(pts[perm]), torch.from_numpy(sizes), dl,
                       labels=torch.from_numpy(labels[perm]))
    assert torch.equal(a[1], b[1]) and torch.equal(a[3], b[3])
    torch.testing.assert_close(a[0], b[0], rtol=0, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(stacked_clouds(), st.integers(-8, 8), st.integers(-8, 8))
def test_translating_an_element_translates_its_voxels(cloud, tx, tz):
    pts, sizes, dl, _, _ = cloud
    shift = np.array([tx, 0.5, tz], dtype=np.float32)  # exact in float32 with the dyadic coordinates
    a = grid_subsample(torch.from_numpy(pts), torch.from_numpy(sizes), dl)
    b = grid_subsample(torch.from_numpy(pts + shift), torch.from_numpy(sizes), dl)
    assert torch.equal(a[1], b[1])
    torch.testing.assert_close(b[0], a[0] + torch.from_numpy(shift), rtol=0, atol=1e-5)


@settings(max_examples=30, deadline=None)
@given(stacked_clouds())
def test_one_barycentre_per_occupied_voxel_inside_the_element(cloud):
    pts, sizes, dl, _, _ = cloud
    out, lengths, _, _ = grid_subsample(torch.from_numpy(pts), torch.from_numpy(sizes), dl)
    assert bool((lengths <= torch.from_numpy(sizes)).all())
    assert bool(((lengths > 0) == (torch.from_numpy(sizes) > 0)).all())
    start = out_start = 0
    for n, m in zip(sizes.tolist(), lengths.tolist()):
        p, c = pts[start:start + n], out[out_start:out_start + m].numpy()
        start, out_start = start + n, out_start + m
        if n == 0:
            continue
        cells = np.floor((p - p.min(0)) / np.float32(dl))
        assert len(np.unique(cells, axis=0)) == m  # one barycentre per occupied voxel
        # Each barycentre lies in the box of the element's points (it is a convex combination of them).
        assert bool((c >= p.min(0) - 1e-6).all() and (c <= p.max(0) + 1e-6).all())


def test_bad_input_raises():
    with pytest.raises(SogmError):
        grid_subsample(torch.rand(5, 3), torch.tensor([4]), 0.1)
    with pytest.raises(SogmError):
        grid_subsample(torch.rand(5, 3), torch.tensor([5]), 0.0)
    with pytest.raises(SogmError):
        grid_subsample(torch.rand(5, 2), torch.tensor([5]), 0.1)
