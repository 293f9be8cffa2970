"""Radius neighbours equal a brute-force search exactly: same indices, same order, same shadow padding."""

from __future__ import annotations

import pytest
import torch

from sogm.core.errors import SogmError
from sogm.model.kpconv import radius_neighbors

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(autouse=True, params=["cells", "cells in slices", "all pairs"])
def search_path(request, monkeypatch, one_torch_thread):
    """Every test runs on every way of searching: the cell lists, the cell lists on two slices of the queries in
    parallel (big searches take it), and every pair (small searches take it)."""
    import sogm.model.kpconv.neighbors as module

    monkeypatch.setattr(module, "_ALL_PAIRS", 1 << 40 if request.param == "all pairs" else 0)
    if request.param == "cells in slices":
        monkeypatch.setattr(module, "_SPLIT_QUERIES", 1)
        threads = torch.get_num_threads()
        torch.set_num_threads(2)
        yield request.param
        torch.set_num_threads(threads)
    else:
        yield request.param


def brute_force(queries, supports, q_lengths, s_lengths, radius, limit):
    """Full distance matrix per batch element; same float arithmetic (per-axis fused multiply-adds)."""
    n = len(supports)
    rows = []
    q_start = s_start = 0
    for mq, ns in zip(q_lengths.tolist(), s_lengths.tolist()):
        q, s = queries[q_start:q_start + mq], supports[s_start:s_start + ns]
        d2 = torch.zeros(mq, ns)
        for axis in range(3):
            diff = s[None, :, axis] - q[:, None, axis]
            d2.addcmul_(diff, diff)
        d2 = torch.where(d2 < radius * radius, d2, torch.full_like(d2, float("inf")))
        d2, order = torch.sort(d2, dim=1, stable=True)
        idx = torch.where(torch.isinf(d2), torch.full_like(order, n), order + s_start)
        rows.append(idx)
        q_start, s_start = q_start + mq, s_start + ns
    width = max(int((r < n).sum(1).max()) if r.numel() else 0 for r in rows) if limit is None else limit
    out = torch.full((len(queries), width), n, dtype=torch.long)
    start = 0
    for r in rows:
        w = min(width, r.shape[1])
        out[start:start + len(r), :w] = r[:, :w]
        start += len(r)
    return out


@pytest.mark.parametrize("seed,radius,limit", [(0, 0.15, 12), (1, 0.3, 40), (2, 0.07, None), (3, 0.5, 5)])
def test_matches_brute_force_on_batched_random_clouds(seed, radius, limit):
    gen = torch.Generator().manual_seed(seed)
    s_lengths = torch.tensor([700, 0, 450, 300])
    q_lengths = torch.tensor([200, 50, 0, 300])
    # Clouds of different extents and offsets, so cells of different batch elements overlap in space.
    supports = torch.rand(int(s_lengths.sum()), 3, generator=gen) * torch.tensor([2.0, 1.0, 0.5])
    queries = torch.rand(int(q_lengths.sum()), 3, generator=gen) * torch.tensor([2.2, 1.1, 0.6]) - 0.05
    got = radius_neighbors(queries, supports, q_lengths, s_lengths, radius, limit)
    want = brute_force(queries, supports, q_lengths, s_lengths, radius, limit)
    assert got.shape == want.shape
    assert torch.equal(got, want)
    assert (got < len(supports)).any() and (got == len(supports)).any()  # both real and shadow entries


@pytest.mark.parametrize("limit", [30, None])
def test_self_neighbours_match_brute_force_put_each_point_first_and_respect_batches(limit):
    gen = torch.Generator().manual_seed(4)
    pts = torch.rand(500, 3, generator=gen)
    lengths = torch.tensor([260, 240])
    nb = radius_neighbors(pts, pts, lengths, lengths, 0.2, limit)
    assert torch.equal(nb, brute_force(pts, pts, lengths, lengths, 0.2, limit))
    assert torch.equal(radius_neighbors(pts, pts.clone(), lengths, lengths, 0.2, limit), nb)
    assert torch.equal(nb[:, 0], torch.arange(500))
    real = nb < 500
    first = (nb < 260) & real
    assert bool((first[:260] == real[:260]).all()) and not bool(first[260:].any())


def test_small_chunks_give_the_same_result(monkeypatch, search_path):
    import sogm.model.kpconv.neighbors as module

    if search_path != "cells":
        pytest.skip("chunks and threads are the cell lists'")
    gen = torch.Generator().manual_seed(5)
    pts = torch.rand(800, 3, generator=gen)
    lengths = torch.tensor([800])
    whole = radius_neighbors(pts, pts, lengths, lengths, 0.2, 25)
    monkeypatch.setattr(module, "_PAIRS_PER_CHUNK", 1000)
    assert torch.equal(radius_neighbors(pts, pts, lengths, lengths, 0.2, 25), whole)


@pytest.mark.parametrize("limit", [1, 30])
def test_two_threads_give_the_same_result(limit, monkeypatch, search_path):
    import sogm.model.kpconv.neighbors as module

    if search_path != "cells":
        pytest.skip("chunks and threads are the cell lists'")
    gen = torch.Generator().manual_seed(6)
    pts = torch.rand(6000, 3, generator=gen)
    lengths = torch.tensor([3500, 2500])
    monkeypatch.setattr(module, "_PAIRS_PER_CHUNK", 1 << 14)  # many chunks, on both threads
    monkeypatch.setattr(module, "_PARALLEL_MIN_PAIRS", 0)
    one = radius_neighbors(pts, pts, lengths, lengths, 0.1, limit)
    torch.set_num_threads(2)  # the fixture restores the count
    assert torch.equal(radius_neighbors(pts, pts, lengths, lengths, 0.1, limit), one)
    if limit > 1:
        assert torch.equal(one, brute_force(pts, pts, lengths, lengths, 0.1, limit))
    assert torch.get_num_threads() == 2


@pytest.mark.parametrize("path", ["table", "binary search", "one sort"])
def test_every_lookup_and_ordering_path_matches_brute_force(path, monkeypatch):
    import sogm.model.kpconv.neighbors as module

    gen = torch.Generator().manual_seed(7)
    # a crowded clump among scattered points: rows of very different lengths
    pts = torch.cat([torch.rand(1500, 3, generator=gen), 0.5 + 0.01 * torch.rand(500, 3, generator=gen)])
    lengths = torch.tensor([1200, 800])
    if path == "binary search":
        monkeypatch.setattr(module, "_DENSE_CELLS", 0)
        monkeypatch.setattr(module, "_DENSE_CELLS_PER_POINT", 0)
    if path == "table":
        monkeypatch.setattr(module, "_TABLE_SLACK", 10**9)
    if path == "one sort":
        monkeypatch.setattr(module, "_TABLE_SLACK", 0)
        monkeypatch.setattr(module, "_TABLE_MIN", 0)
    q = pts[::3].contiguous()
    q_lengths = torch.tensor([400, 267])
    for limit in (None, 5):
        assert torch.equal(radius_neighbors(pts, pts, lengths, lengths, 0.08, limit),
                           brute_force(pts, pts, lengths, lengths, 0.08, limit))
        assert torch.equal(radius_neighbors(q, pts, q_lengths, lengths, 0.08, limit),
                           brute_force(q, pts, q_lengths, lengths, 0.08, limit))


def test_far_clouds_and_empty_inputs():
    pts = torch.tensor([[0.0, 0, 0], [1000.0, 1000, 1000]])
    lengths = torch.tensor([2])
    nb = radius_neighbors(pts, pts, lengths, lengths, 0.5, 3)
    assert nb.tolist() == [[0, 2, 2], [1, 2, 2]]
    empty = radius_neighbors(pts[:0], pts, torch.tensor([0]), lengths, 0.5, 3)
    assert empty.shape == (0, 3)


@pytest.mark.parametrize("kwargs", [dict(radius=0.0), dict(limit=0), dict(q_lengths=torch.tensor([1])),
                                    dict(queries=torch.tensor([[0.0, float("nan"), 0.0]] * 4))])
def test_bad_input_raises(kwargs):
    pts = torch.rand(4, 3)
    args = dict(queries=pts, supports=pts, q_lengths=torch.tensor([4]), s_lengths=torch.tensor([4]),
                radius=0.3, limit=2)
    args.update(kwargs)
    with pytest.raises(SogmError):
        radius_neighbors(**args)


def test_nearest_only_matches_brute_force():
    gen = torch.Generator().manual_seed(8)
    supports = torch.rand(300, 3, generator=gen)
    queries = torch.rand(400, 3, generator=gen) * 1.3
    q_lengths, s_lengths = torch.tensor([150, 250]), torch.tensor([120, 180])
    got = radius_neighbors(queries, supports, q_lengths, s_lengths, 0.1, 1)
    assert torch.equal(got, brute_force(queries, supports, q_lengths, s_lengths, 0.1, 1))
    assert (got == 300).any() and (got < 300).any()


@pytest.mark.parametrize("limit", [4, 1])
def test_exact_ties_are_ordered_by_index_like_a_stable_brute_force(limit):
    # Lattice supports and queries at cell centres / edge midpoints: many exactly equal distances.
    axis = torch.arange(6, dtype=torch.float32) * 0.25
    supports = torch.cartesian_prod(axis, axis, axis)
    supports = supports[torch.randperm(len(supports), generator=torch.Generator().manual_seed(9))]
    queries = torch.cartesian_prod(axis[:-1] + 0.125, axis[:-1] + 0.125, axis[:-1])
    q_lengths, s_lengths = torch.tensor([len(queries)]), torch.tensor([len(supports)])
    got = radius_neighbors(queries, supports, q_lengths, s_lengths, 0.3, limit)
    assert torch.equal(got, brute_force(queries, supports, q_lengths, s_lengths, 0.3, limit))
    sym = radius_neighbors(supports, supports, s_lengths, s_lengths, 0.3, 7)
    assert torch.equal(sym, brute_force(supports, supports, s_lengths, s_lengths, 0.3, 7))


def test_argsort_keys_is_a_stable_argsort_for_every_key_range():
    from sogm.model.kpconv.neighbors import argsort_keys

    gen = torch.Generator().manual_seed(8)
    small = torch.randint(0, 50, (5000,), generator=gen)  # many ties: packed path
    big = torch.randint(0, 2**40, (5000,), generator=gen)  # beyond 31 bits: numpy's argsort
    negative = torch.randint(-100, 100, (5000,), generator=gen)
    for keys in (small, big, negative):
        assert torch.equal(argsort_keys(keys, stable=True), torch.sort(keys, stable=True).indices)
    assert len(argsort_keys(torch.zeros(0, dtype=torch.long))) == 0
