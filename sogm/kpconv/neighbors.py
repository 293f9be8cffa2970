"""Batch-aware radius neighbour search in pure torch (CPU and CUDA), by cell lists.

Why cell lists and not a tree: everything stays vectorised tensor ops (sort, searchsorted, gathers), so the
same code runs on any device without a compiled extension. Supports are bucketed by a sort on their cell key
(cell edge = radius, batch index in the key so batch elements never mix); each occupied query cell looks up its
27 neighbouring cells once, and every query of that cell tests the same candidate list. When queries are the
supports, only 14 of the 27 cell offsets are tested and the hits mirrored. The in-radius pairs are
then ordered by one sort on an exact integer key (query rank, float bits of the squared distance); exactly
equal distances are ordered by support index. On the CPU the 1-D key sorts go through numpy (no compiled code
of ours, and ~4x faster than torch's CPU sort); nearest-only searches (limit 1) use a segmented min instead.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import numpy as np
import torch

from sogm.errors import SogmError

# Pairs (query, candidate) processed at once; bounds the peak memory of one search (~40 bytes per pair).
_PAIRS_PER_CHUNK = 1 << 22
# Fewer in-radius pairs than this are sorted on one thread (splitting costs more than it saves).
_PARALLEL_SORT_MIN = 1 << 18


def _check_stacked(points: torch.Tensor, lengths: torch.Tensor, name: str) -> None:
    if points.dim() != 2 or points.shape[1] != 3:
        raise SogmError(f"{name} must have shape (N, 3), got {tuple(points.shape)}")
    if lengths.dim() != 1 or lengths.dtype not in (torch.int64, torch.int32):
        raise SogmError(f"{name} lengths must be a 1-D integer tensor, got {lengths.dtype} {tuple(lengths.shape)}")
    if int(lengths.sum()) != points.shape[0]:
        raise SogmError(f"{name} lengths sum to {int(lengths.sum())} but there are {points.shape[0]} points")
    if not bool(torch.isfinite(points).all()):
        raise SogmError(f"{name} contain NaN or infinite coordinates")


@contextmanager
def cpu_single_thread(device: torch.device):
    """Run the enclosed CPU tensor code on one intra-op thread (restored afterwards).

    Why: the geometry code is a chain of short memory-bound ops. On the shared 2-core machine (load 6-15)
    each two-thread parallel region waits for a descheduled thread, and a conv-layer search took 0.79 s of
    CPU instead of 0.10 s. In DataLoader workers torch already runs one thread, so this changes nothing there."""
    if device.type != "cpu" or torch.get_num_threads() == 1:
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def argsort_keys(keys: torch.Tensor, stable: bool = False) -> torch.Tensor:
    """argsort of a 1-D integer tensor. On the CPU through numpy, whose int64 sort is ~4x faster than
    torch's (measured on 0.5 M pair keys); on other devices torch.argsort."""
    if keys.device.type == "cpu":
        order = np.argsort(keys.numpy(), kind="stable" if stable else "quicksort")
        return torch.from_numpy(order.astype(np.int64, copy=False))
    return torch.argsort(keys, stable=stable)


def batch_index(lengths: torch.Tensor, device: torch.device | None = None) -> torch.Tensor:
    """(N,) long: the batch element of every stacked point, from lengths (B,)."""
    lengths = lengths.to(device if device is not None else lengths.device, torch.long)
    return torch.repeat_interleave(torch.arange(len(lengths), device=lengths.device), lengths)


def ragged_arange(starts: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Concatenation of arange(starts[i], starts[i] + counts[i]) for all i, without a Python loop."""
    total = int(counts.sum())
    offsets = torch.cumsum(counts, 0) - counts  # exclusive cumsum
    # repeat_interleave(counts) (row ids) has a much faster kernel than repeat_interleave(values, counts).
    rows = torch.repeat_interleave(counts, output_size=total)
    return (starts - offsets).index_select(0, rows).add_(torch.arange(total, device=starts.device))


def _cell_keys(points: torch.Tensor, batch: torch.Tensor, origin: torch.Tensor, cell: float, dims: torch.Tensor):
    """Integer cell key per point; cell coordinates are offset by 1 so the 27 neighbours never go negative."""
    ijk = torch.floor((points - origin) / cell).long() + 1
    return ((batch * dims[0] + ijk[:, 0]) * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]


def _chunks(per_item: torch.Tensor, budget: int) -> list[tuple[int, int]]:
    """Split items 0..len-1 into consecutive runs whose summed per_item stays within budget (>= 1 item each)."""
    ends = torch.cumsum(per_item, 0)
    marks = torch.arange(budget, int(ends[-1]) + budget, budget, device=per_item.device)
    cuts = torch.searchsorted(ends, marks, right=True).clamp_(1, len(per_item)).unique().tolist()
    spans, q0 = [], 0
    for q1 in cuts + [len(per_item)]:
        if q1 > q0:
            spans.append((q0, q1))
            q0 = q1
    return spans


def _break_ties_by_index(key: torch.Tensor, value: torch.Tensor, n: int) -> torch.Tensor:
    """Within runs of equal sorted keys (exactly equal distances, e.g. a barycentre between two points),
    order the values (support indices) increasingly, as a stable brute-force sort would. Ties are rare,
    so only the tied entries are re-sorted."""
    same = key[1:] == key[:-1]
    if not bool(same.any()):
        return value
    tied = torch.zeros(len(key), dtype=torch.bool, device=key.device)
    tied[1:] |= same
    tied[:-1] |= same
    pos = torch.nonzero(tied).squeeze(1)
    run_start = tied.clone()
    run_start[1:] &= ~same
    run = torch.cumsum(run_start.long(), 0).index_select(0, pos)  # run id of every tied entry
    tied_values = value.index_select(0, pos)
    order = argsort_keys(run * (n + 1) + tied_values)  # runs are contiguous, so entries stay in their run
    value = value.clone()
    value[pos] = tied_values.index_select(0, order)
    return value


def _parallel_argsort(key: torch.Tensor, pair_q: torch.Tensor, m: int, threads: int) -> torch.Tensor:
    """argsort of the pair keys, whose high bits are the query rank: split by query rank, sort the parts on
    separate threads, concatenate (the parts are already in order of each other)."""
    if threads <= 1 or len(key) < _PARALLEL_SORT_MIN:
        return argsort_keys(key)
    bounds = [m * t // threads for t in range(threads + 1)]
    part = torch.bucketize(pair_q, torch.tensor(bounds[1:-1], device=pair_q.device), right=True)
    members = [torch.nonzero(part == t).squeeze(1) for t in range(threads)]
    orders = _parallel(lambda idx: idx.index_select(0, argsort_keys(key.index_select(0, idx))),
                       [(idx,) for idx in members], threads)
    return torch.cat(orders)


@torch.no_grad()
def radius_neighbors(
    queries: torch.Tensor,
    supports: torch.Tensor,
    q_lengths: torch.Tensor,
    s_lengths: torch.Tensor,
    radius: float,
    limit: int | None,
) -> torch.Tensor:
    """Neighbours of each query among the supports of the same batch element, nearer than `radius` (strict).

    queries (M, 3), supports (N, 3) float; q_lengths, s_lengths (B,) long.
    Returns (M, limit) long: support indices sorted by increasing distance (equal distances: smaller index
    first), the nearest `limit` kept, the rest padded with the shadow index N. limit=None keeps all
    (the width is then the largest count).
    """
    _check_stacked(queries, q_lengths, "queries")
    _check_stacked(supports, s_lengths, "supports")
    if len(q_lengths) != len(s_lengths):
        raise SogmError(f"queries have {len(q_lengths)} batch elements but supports have {len(s_lengths)}")
    if not radius > 0:
        raise SogmError(f"radius must be positive, got {radius}")
    if limit is not None and limit < 1:
        raise SogmError(f"limit must be >= 1 or None, got {limit}")
    if queries.shape[0] == 0 or supports.shape[0] == 0:
        return torch.full((queries.shape[0], limit or 0), supports.shape[0], dtype=torch.long, device=queries.device)
    supports = supports.to(queries.dtype)
    threads = torch.get_num_threads() if queries.device.type == "cpu" else 1
    with cpu_single_thread(queries.device):
        if limit == 1:
            return _nearest(queries, supports, q_lengths, s_lengths, radius, threads)
        return _search(queries, supports, q_lengths, s_lengths, radius, limit, threads)


def _parallel(fn, args: list, threads: int) -> list:
    """[fn(*a) for a in args], on up to `threads` Python threads. Why threads over big slices and not torch's
    intra-op pool: torch (and numpy's sort) release the GIL inside each op, so slices run on separate cores
    with one join at the end, instead of a barrier in every one of the many short ops (see cpu_single_thread)."""
    if threads <= 1 or len(args) <= 1:
        return [fn(*a) for a in args]
    with ThreadPoolExecutor(min(threads, len(args))) as pool:
        return list(pool.map(lambda a: fn(*a), args))


# Nearest-only searches try these fractions of the radius in turn: a hit within a smaller radius is already the
# nearest, and a small radius means small cells and few candidates (most queries stop at the first step).
_NEAREST_STEPS = (0.25, 0.5, 1.0)


def _nearest(queries, supports, q_lengths, s_lengths, radius, threads: int = 1) -> torch.Tensor:
    n = supports.shape[0]
    out = torch.full((queries.shape[0], 1), n, dtype=torch.long, device=queries.device)
    todo = torch.arange(queries.shape[0], device=queries.device)
    q_batch = batch_index(q_lengths, queries.device)
    for fraction in _NEAREST_STEPS:
        sub_lengths = torch.bincount(q_batch.index_select(0, todo), minlength=len(q_lengths))
        found = _search(queries.index_select(0, todo), supports, sub_lengths, s_lengths, radius * fraction, 1,
                        threads)[:, 0]
        hit = found < n
        out[todo[hit], 0] = found[hit]
        todo = todo[~hit]
        if len(todo) == 0:
            break
    return out


def _search(queries, supports, q_lengths, s_lengths, radius, limit, threads: int = 1) -> torch.Tensor:
    """radius_neighbors on validated, non-empty input."""
    device = queries.device
    m, n = queries.shape[0], supports.shape[0]
    # Queries = supports (conv neighbours): test each pair of distinct cells once and mirror the hits.
    symmetric = queries is supports or (m == n and torch.equal(q_lengths.cpu(), s_lengths.cpu())
                                        and torch.equal(queries, supports))
    q_batch = batch_index(q_lengths, device)
    s_batch = batch_index(s_lengths, device)

    # One grid for the whole batch; the batch index is the most significant part of the key.
    lo = torch.minimum(queries.min(0).values, supports.min(0).values)
    hi = torch.maximum(queries.max(0).values, supports.max(0).values)
    dims = (torch.floor((hi - lo) / radius).long() + 3).cpu()
    if float(dims.double().prod()) * len(q_lengths) > 2**62:
        raise SogmError(f"radius {radius} is too small for a cloud spanning {(hi - lo).tolist()} m")
    s_key = _cell_keys(supports, s_batch, lo, radius, dims)
    q_key = _cell_keys(queries, q_batch, lo, radius, dims)

    # Bucket supports by cell: sorted copy of their coordinates, one (start, count) per occupied cell.
    s_order = argsort_keys(s_key, stable=True)
    s_key = s_key.index_select(0, s_order)
    s_xyz = supports[s_order].T.contiguous()  # (3, N) so each coordinate gathers as a fast 1-D index_select
    cell_key, cell_count = torch.unique_consecutive(s_key, return_counts=True)
    cell_start = torch.cumsum(cell_count, 0) - cell_count

    # Group queries by cell; each occupied query cell gathers its 27 neighbouring cells once.
    q_order = argsort_keys(q_key, stable=True)
    q_key = q_key.index_select(0, q_order)
    q_xyz = queries[q_order].T.contiguous()
    qcell_key, qcell_inverse, qcell_count = torch.unique_consecutive(q_key, return_inverse=True, return_counts=True)
    d = torch.arange(-1, 2, device=device)
    offsets = ((d[:, None, None] * int(dims[1]) + d[None, :, None]) * int(dims[2]) + d[None, None, :]).reshape(-1)
    if symmetric:
        offsets = offsets[offsets >= 0]  # own cell + the 13 "forward" neighbours
    nb_key = qcell_key[:, None] + offsets[None, :]  # (Uq, 27 or 14), ascending along dim 1
    pos = torch.searchsorted(cell_key, nb_key).clamp_(max=len(cell_key) - 1)
    found = cell_key[pos] == nb_key
    nb_start = cell_start[pos]
    nb_count = torch.where(found, cell_count[pos], torch.zeros_like(pos))
    cand = ragged_arange(nb_start.reshape(-1), nb_count.reshape(-1))  # positions in s_sorted, per query cell
    cand_len = nb_count.sum(1)  # (Uq,)
    cand_off = torch.cumsum(cand_len, 0) - cand_len

    # Every query tests its cell's candidates; in chunks of queries to bound memory (and one per thread).
    per_query = cand_len[qcell_inverse]  # (M,)
    r2 = radius * radius

    def test_pairs(q0: int, q1: int):
        counts = per_query[q0:q1]
        pair_q = torch.repeat_interleave(counts, output_size=int(counts.sum())).add_(q0)
        pair_s = cand.index_select(0, ragged_arange(cand_off[qcell_inverse[q0:q1]], counts))
        d2 = None
        for axis in range(3):  # per-axis 1-D gathers: a (T, 3) gather and a sum over dim 1 are several times slower
            diff = s_xyz[axis].index_select(0, pair_s).sub_(q_xyz[axis].index_select(0, pair_q))
            d2 = diff.square_() if d2 is None else d2.addcmul_(diff, diff)
        inside = torch.nonzero(d2 < r2).squeeze(1)
        return pair_q.index_select(0, inside), pair_s.index_select(0, inside), d2.index_select(0, inside)

    # threads chunks are in flight at once: together they stay within _PAIRS_PER_CHUNK
    budget = max(1, min(_PAIRS_PER_CHUNK, int(per_query.sum())) // max(threads, 1) + 1)
    kept = _parallel(test_pairs, _chunks(per_query, budget), threads)
    pair_q, pair_s, d2 = (torch.cat([k[j] for k in kept]) for j in range(3))
    if symmetric:  # sorted positions of queries and supports coincide; (a - b)^2 == (b - a)^2 exactly
        cross = torch.nonzero(s_key.index_select(0, pair_s) != q_key.index_select(0, pair_q)).squeeze(1)
        pair_q, pair_s = torch.cat([pair_q, pair_s.index_select(0, cross)]), torch.cat([pair_s, pair_q.index_select(0, cross)])
        d2 = torch.cat([d2, d2.index_select(0, cross)])

    dist_bits = d2.float().view(torch.int32).long()  # non-negative float32 bits are monotone in the value
    if limit == 1:  # nearest only (upsampling): a segmented min of (distance, support) keys, no sort
        best = torch.full((m,), torch.iinfo(torch.long).max, dtype=torch.long, device=device)
        best.scatter_reduce_(0, pair_q, (dist_bits << 32) | s_order.index_select(0, pair_s), reduce="amin")
        found = best != torch.iinfo(torch.long).max
        out_sorted = torch.where(found, best & 0xFFFFFFFF, torch.full_like(best, n))
        out = torch.empty((m, 1), dtype=torch.long, device=device)
        out[q_order, 0] = out_sorted
        return out

    # Sort pairs by (query rank, distance) with one exact integer key.
    key = (pair_q << 31) | dist_bits
    order = _parallel_argsort(key, pair_q, m, threads)
    key, pair_q = key.index_select(0, order), pair_q.index_select(0, order)
    pair_s = s_order.index_select(0, pair_s.index_select(0, order))  # now original support indices
    pair_s = _break_ties_by_index(key, pair_s, n)
    count = torch.bincount(pair_q, minlength=m)
    width = int(count.max()) if limit is None else limit
    rank = torch.arange(len(pair_q), device=device) - (torch.cumsum(count, 0) - count).index_select(0, pair_q)
    kept = rank < width
    kept = torch.nonzero(kept).squeeze(1)
    flat = pair_q.index_select(0, kept).mul_(width).add_(rank.index_select(0, kept))
    out_sorted = torch.full((m * width,), n, dtype=torch.long, device=device)
    out_sorted.scatter_(0, flat, pair_s.index_select(0, kept))
    out = torch.empty((m, width), dtype=torch.long, device=device)
    out[q_order] = out_sorted.view(m, width)  # rows back to the callers' query order
    return out
