"""Batch-aware radius neighbour search in pure torch (CPU and CUDA), by cell lists.

Why cell lists and not a tree: everything stays vectorised tensor ops (sort, gathers), so the same code runs on
any device without a compiled extension. Supports are bucketed by a sort on their cell key (cell edge = radius,
batch index in the key so batch elements never mix); each occupied query cell looks up its 27 neighbouring cells
once (in a table of all cells of the bounding grid, or by binary search when that grid is huge and sparse),
drops the candidates too far from the box around its own queries, and every query of the cell tests what is
left. Each hit becomes one exact integer key (float bits of the squared distance, support index), so exactly
equal distances are ordered by support index. The keys of each chunk of queries are ordered in a padded
(queries, longest row) table sorted along its rows (numpy's vectorised row sort on the CPU); nearest-only
searches (limit 1) take a segmented min instead. Chunks run on Python threads (see run_parallel), and big
searches run whole on slices of the queries side by side (_split_queries). Small searches
(the coarse layers) skip the cells and test every pair of a batch element in one table (_all_pairs).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import numpy as np
import torch

from sogm.core.errors import SogmError

# Pairs (query, candidate) processed at once; bounds the peak memory of one search (~40 bytes per pair).
_PAIRS_PER_CHUNK = 1 << 22
# Searches with fewer candidate pairs than this run on the calling thread alone.
_PARALLEL_MIN_PAIRS = 1 << 18
# Cell lookups go through a table of every cell of the bounding grid up to this many cells (8 bytes each), or
# this many per point, whichever is more; beyond, a binary search among the occupied cells.
_DENSE_CELLS, _DENSE_CELLS_PER_POINT = 1 << 22, 16
# Hits are ordered in a padded (rows, longest row) table unless it would hold more than this many slots per hit
# (and more than _TABLE_MIN slots); then by one sort of all hits.
_TABLE_SLACK, _TABLE_MIN = 4, 1 << 16
# Candidates are pruned against each query cell's bounding box when cells hold at least this many queries on average.
_SHARED_CELL = 2
# Searches whose (queries, largest batch element's supports) table is at most this big test every pair instead.
_ALL_PAIRS = 200_000  # the crossover is at ~0.2-0.3 M on a 2-core AVX2 VM (benchmarks/RESULTS.md)
# Searches with at least this many queries per thread run as one whole search per slice of queries, in parallel.
_SPLIT_QUERIES = 10_000


def _check_stacked(points: torch.Tensor, lengths: torch.Tensor, name: str) -> None:
    if points.dim() != 2 or points.shape[1] != 3:
        raise SogmError(f"{name} must have shape (N, 3), got {tuple(points.shape)}")
    if lengths.dim() != 1 or lengths.dtype not in (torch.int64, torch.int32):
        raise SogmError(f"{name} lengths must be a 1-D integer tensor, got {lengths.dtype} {tuple(lengths.shape)}")
    if int(lengths.sum()) != points.shape[0]:
        raise SogmError(f"{name} lengths sum to {int(lengths.sum())} but there are {points.shape[0]} points")
    # a finite sum means every term is finite (~8x cheaper than isfinite().all(), which runs only otherwise)
    if len(points) and not bool(torch.isfinite(points.sum())) and not bool(torch.isfinite(points).all()):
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
    """argsort of a 1-D integer tensor (always stable where the keys fit 31 bits). On the CPU through numpy:
    keys in [0, 2^31) are packed with their position into one int64 and sorted by value (ties fall in index
    order), ~8x faster than numpy's stable argsort and ~2x than its quicksort argsort on 0.4-1.5 M keys; other
    keys go through numpy's argsort (its int64 argsort is ~4x faster than torch's). On other devices torch.argsort."""
    if keys.device.type != "cpu":
        return torch.argsort(keys, stable=stable)
    k = keys.numpy()
    if 0 < len(k) < 2**32 and k.min() >= 0 and k.max() < 2**31:
        packed = (k.astype(np.int64) << 32) | np.arange(len(k), dtype=np.int64)
        packed.sort()
        return torch.from_numpy(packed & 0xFFFFFFFF)
    order = np.argsort(k, kind="stable" if stable else "quicksort")
    return torch.from_numpy(order.astype(np.int64, copy=False))


def flat_nonzero(mask: torch.Tensor) -> torch.Tensor:
    """Indices (long) of the True entries of a 1-D bool tensor. On the CPU through numpy's flatnonzero, ~5x faster
    than torch.nonzero on millions of candidate pairs (and the pair tests' largest single cost after the gathers)."""
    if mask.device.type != "cpu":
        return torch.nonzero(mask).squeeze(1)
    return torch.from_numpy(np.flatnonzero(mask.numpy()).astype(np.int64, copy=False))


def batch_index(lengths: torch.Tensor, device: torch.device | None = None) -> torch.Tensor:
    """(N,) long: the batch element of every stacked point, from lengths (B,)."""
    lengths = lengths.to(device if device is not None else lengths.device, torch.long)
    return torch.repeat_interleave(torch.arange(len(lengths), device=lengths.device), lengths)


def ragged_arange(starts: torch.Tensor, counts: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
    """Concatenation of arange(starts[i], starts[i] + counts[i]) for all i, without a Python loop.
    rows: repeat_interleave(counts), when the caller has it already."""
    total = int(counts.sum()) if rows is None else len(rows)
    offsets = torch.cumsum(counts, 0) - counts  # exclusive cumsum
    # repeat_interleave(counts) (row ids) has a much faster kernel than repeat_interleave(values, counts).
    if rows is None:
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
    threads = torch.get_num_threads() if queries.device.type == "cpu" else 1
    # Why the checks run on one thread too: after a two-thread op, torch's idle OpenMP thread spins on a core for a
    # while, and a search split across Python threads right after it ran 1.5x slower.
    with cpu_single_thread(queries.device):
        return _radius_neighbors(queries, supports, q_lengths, s_lengths, radius, limit, threads)


def _radius_neighbors(queries, supports, q_lengths, s_lengths, radius, limit, threads: int) -> torch.Tensor:
    _check_stacked(queries, q_lengths, "queries")
    _check_stacked(supports, s_lengths, "supports")
    if len(q_lengths) != len(s_lengths):
        raise SogmError(f"queries have {len(q_lengths)} batch elements but supports have {len(s_lengths)}")
    if not radius > 0:
        raise SogmError(f"radius must be positive, got {radius}")
    if limit is not None and limit < 1:
        raise SogmError(f"limit must be >= 1 or None, got {limit}")
    if supports.shape[0] >= 2**32:  # support indices share an int64 key with the distance bits
        raise SogmError(f"at most 2**32 - 1 supports per search, got {supports.shape[0]}")
    if queries.shape[0] == 0 or supports.shape[0] == 0:
        return torch.full((queries.shape[0], limit or 0), supports.shape[0], dtype=torch.long, device=queries.device)
    supports = supports.to(queries.dtype)
    if queries.shape[0] * int(s_lengths.max()) <= _ALL_PAIRS:
        return _all_pairs(queries, supports, q_lengths, s_lengths, radius, limit)
    if threads > 1 and queries.shape[0] >= _SPLIT_QUERIES * threads:
        return _split_queries(queries, supports, q_lengths, s_lengths, radius, limit, threads)
    return _cells(queries, supports, q_lengths, s_lengths, radius, limit, threads)


def _cells(queries, supports, q_lengths, s_lengths, radius, limit, threads: int = 1,
           chunk_pairs: int = _PAIRS_PER_CHUNK) -> torch.Tensor:
    if limit == 1:
        return _nearest(queries, supports, q_lengths, s_lengths, radius, threads, chunk_pairs)
    return _search(queries, supports, q_lengths, s_lengths, radius, limit, threads, chunk_pairs)


def _split_queries(queries, supports, q_lengths, s_lengths, radius, limit, threads: int) -> torch.Tensor:
    """The whole search for `threads` consecutive slices of the queries, one slice per thread. Why: on a big
    search the steps before the pair tests (bucketing, cell lookups) are a third of the time and run on one thread
    in _search; here they run in parallel too (nearest-only at 38k queries: 14 -> 10 ms on 2 cores)."""
    m = queries.shape[0]
    q_batch = batch_index(q_lengths, queries.device)
    bounds = [m * i // threads for i in range(threads + 1)]
    args = [(queries[a:b], supports, torch.bincount(q_batch[a:b], minlength=len(q_lengths)), s_lengths, radius,
             limit, 1, _PAIRS_PER_CHUNK // threads) for a, b in zip(bounds, bounds[1:]) if b > a]
    parts = run_parallel(_cells, args, threads)
    width = max(part.shape[1] for part in parts)  # limit=None: each slice is as wide as its own longest row
    return torch.cat([_pad_columns(part, width, supports.shape[0]) for part in parts])


def run_parallel(fn, args: list, threads: int) -> list:
    """[fn(*a) for a in args], on up to `threads` Python threads. Why threads over big slices and not torch's
    intra-op pool: torch (and numpy's sort) release the GIL inside each op, so slices run on separate cores
    with one join at the end, instead of a barrier in every one of the many short ops (see cpu_single_thread)."""
    if threads <= 1 or len(args) <= 1:
        return [fn(*a) for a in args]
    with ThreadPoolExecutor(min(threads, len(args))) as pool:
        return list(pool.map(lambda a: fn(*a), args))


# Nearest-only searches try these fractions of the radius in turn: a hit within a smaller radius is already the
# nearest, and a small radius means small cells and few candidates (most queries stop at the first step).
_NEAREST_STEPS = (0.4, 1.0)


def _nearest(queries, supports, q_lengths, s_lengths, radius, threads: int = 1,
             chunk_pairs: int = _PAIRS_PER_CHUNK) -> torch.Tensor:
    n = supports.shape[0]
    out = torch.full((queries.shape[0], 1), n, dtype=torch.long, device=queries.device)
    todo = torch.arange(queries.shape[0], device=queries.device)
    q_batch = batch_index(q_lengths, queries.device)
    for fraction in _NEAREST_STEPS:
        sub_lengths = torch.bincount(q_batch.index_select(0, todo), minlength=len(q_lengths))
        found = _search(queries.index_select(0, todo), supports, sub_lengths, s_lengths, radius * fraction, 1,
                        threads, chunk_pairs)[:, 0]
        hit = found < n
        hit_at = flat_nonzero(hit)
        out.index_copy_(0, todo.index_select(0, hit_at), found.index_select(0, hit_at)[:, None])
        todo = todo.index_select(0, flat_nonzero(~hit))
        if len(todo) == 0:
            break
    return out


def _search(queries, supports, q_lengths, s_lengths, radius, limit, threads: int = 1,
            chunk_pairs: int = _PAIRS_PER_CHUNK) -> torch.Tensor:
    """radius_neighbors on validated, non-empty input."""
    device = queries.device
    m, n = queries.shape[0], supports.shape[0]
    s_batch = batch_index(s_lengths, device)

    # One grid for the whole batch; the batch index is the most significant part of the key.
    lo = torch.minimum(queries.min(0).values, supports.min(0).values)
    hi = torch.maximum(queries.max(0).values, supports.max(0).values)
    dims = (torch.floor((hi - lo) / radius).long() + 3).cpu()
    if float(dims.double().prod()) * len(q_lengths) > 2**62:
        raise SogmError(f"radius {radius} is too small for a cloud spanning {(hi - lo).tolist()} m")
    s_key = _cell_keys(supports, s_batch, lo, radius, dims)

    # Bucket supports by cell: their indices in cell order, one (start, count) per occupied cell.
    s_order = argsort_keys(s_key, stable=True)
    s_key = s_key.index_select(0, s_order)
    s_xyz = supports.T.contiguous()  # (3, N) so each coordinate gathers as a fast 1-D index_select
    cell_key, cell_inverse, cell_count = torch.unique_consecutive(s_key, return_inverse=True, return_counts=True)
    cell_start = torch.cumsum(cell_count, 0) - cell_count

    # Group queries by cell; each occupied query cell gathers its 27 neighbouring cells once.
    if queries is supports:  # conv neighbours: the queries' cells are the supports'
        q_order, qcell_key, qcell_inverse = s_order, cell_key, cell_inverse
    else:
        q_key = _cell_keys(queries, batch_index(q_lengths, device), lo, radius, dims)
        q_order = argsort_keys(q_key, stable=True)
        qcell_key, qcell_inverse = torch.unique_consecutive(q_key.index_select(0, q_order), return_inverse=True)
    q_xyz = queries.T.contiguous().index_select(1, q_order)
    d = torch.arange(-1, 2, device=device)
    offsets = ((d[:, None, None] * int(dims[1]) + d[None, :, None]) * int(dims[2]) + d[None, None, :]).reshape(-1)
    nb_key = qcell_key[:, None] + offsets[None, :]  # (Uq, 27), ascending along dim 1
    n_keys = int(dims.prod()) * len(q_lengths)
    if n_keys <= max(_DENSE_CELLS, _DENSE_CELLS_PER_POINT * (m + n)):  # a table of every cell: one gather per lookup
        slot = torch.full((n_keys,), len(cell_key), dtype=torch.long, device=device)
        slot.index_copy_(0, cell_key, torch.arange(len(cell_key), device=device))
        pos = slot.index_select(0, nb_key.view(-1))
    else:  # a sparse cloud over a big volume: binary search among the occupied cells
        flat = nb_key.view(-1)
        pos = torch.searchsorted(cell_key, flat).clamp_(max=len(cell_key) - 1)
        pos.masked_fill_(cell_key.index_select(0, pos) != flat, len(cell_key))
    # an empty cell reads the slot after the last: no supports (1-D index_select: advanced indexing is ~3x slower)
    nb_start = torch.cat([cell_start, cell_start.new_zeros(1)]).index_select(0, pos).view(nb_key.shape)
    nb_count = torch.cat([cell_count, cell_count.new_zeros(1)]).index_select(0, pos).view(nb_key.shape)
    cand = s_order.index_select(0, ragged_arange(nb_start.reshape(-1), nb_count.reshape(-1)))  # per query cell
    cand_len = nb_count.sum(1)  # (Uq,)
    if m >= _SHARED_CELL * len(qcell_key):  # cells whose candidate list serves several queries
        cand, cand_len = _near_query_boxes(cand, cand_len, s_xyz, q_xyz, qcell_inverse, radius)
    cand_off = torch.cumsum(cand_len, 0) - cand_len
    per_query = cand_len.index_select(0, qcell_inverse)  # (M,)
    r2 = radius * radius

    def rows(q0: int, q1: int) -> torch.Tensor:
        """The finished rows of sorted queries q0..q1: test their candidates, order the hits."""
        counts = per_query[q0:q1]
        row = torch.repeat_interleave(counts, output_size=int(counts.sum()))  # rows stay grouped and ascending
        pair_s = cand.index_select(0, ragged_arange(cand_off.index_select(0, qcell_inverse[q0:q1]), counts, row))
        d2 = None
        for axis in range(3):  # per-axis 1-D gathers: a (T, 3) gather and a sum over dim 1 are several times slower
            diff = s_xyz[axis].index_select(0, pair_s).sub_(q_xyz[axis, q0:q1].index_select(0, row))
            d2 = diff.square_() if d2 is None else d2.addcmul_(diff, diff)
        inside = flat_nonzero(d2 < r2)
        # one exact integer key per hit: (float bits of the squared distance, original support index); non-negative
        # float32 bits are monotone in the value, so sorting keys sorts by distance, then by index on exact ties
        key = (d2.index_select(0, inside).float().view(torch.int32).long() << 32) | pair_s.index_select(0, inside)
        return _ordered_rows(row.index_select(0, inside), key, q1 - q0, limit, n)

    # chunks of queries bound the memory; `threads` chunks are in flight at once, together within _PAIRS_PER_CHUNK
    total = int(per_query.sum())
    threads = threads if total >= _PARALLEL_MIN_PAIRS else 1  # a thread pool costs more than a small search
    budget = max(1, min(chunk_pairs, total) // max(threads, 1) + 1)
    parts = run_parallel(rows, _chunks(per_query, budget), threads)
    width = limit if limit is not None else max(part.shape[1] for part in parts)
    out_sorted = torch.cat([_pad_columns(part, width, n) for part in parts]) if len(parts) > 1 else \
        _pad_columns(parts[0], width, n)
    back = torch.empty_like(q_order).index_copy_(0, q_order, torch.arange(m, device=device))
    return out_sorted.index_select(0, back)  # rows back to the callers' query order


def _all_pairs(queries, supports, q_lengths, s_lengths, radius, limit) -> torch.Tensor:
    """radius_neighbors by testing every (query, support) pair of each batch element, in one (M, widest batch
    element) table. Why: a small layer's search is dominated by the fixed cost of the cell lists' ~60 small ops
    (1-1.5 ms whatever the size); a few passes over a small table cost less. Same distances (the same float
    operations), keys and order as _search."""
    device, n = queries.device, supports.shape[0]
    if len(q_lengths) == 1:  # one batch element (inference): every query pairs with every support, as they lie
        pair_s = torch.arange(n, device=device)[None, :]
        s_xyz = supports.T.contiguous()[:, None, :]  # (3, 1, N); broadcasting a strided row is ~3x slower
    else:  # (M, W): the supports of each query's batch element, then the shadow
        q_batch = batch_index(q_lengths, device)
        s_lengths = s_lengths.to(device, torch.long)
        col = torch.arange(int(s_lengths.max()), device=device)
        pair_s = (torch.cumsum(s_lengths, 0) - s_lengths).index_select(0, q_batch)[:, None] + col
        pair_s = torch.where(col < s_lengths.index_select(0, q_batch)[:, None], pair_s, n)
        s_xyz = torch.cat([supports, supports.new_full((1, 3), float("inf"))]).T  # the shadow never hits
        s_xyz = s_xyz.index_select(1, pair_s.view(-1)).view(3, *pair_s.shape)
    q_xyz = queries.T[:, :, None]  # (3, M, 1)
    d2 = None
    for axis in range(3):
        diff = s_xyz[axis] - q_xyz[axis]
        d2 = diff.square_() if d2 is None else d2.addcmul_(diff, diff)
    inside = d2 < radius * radius
    if limit == 1:  # the first smallest distance is the smallest index among exact ties, as in the keys' order
        d2 = d2.float().masked_fill_(~inside, float("inf"))
        col = torch.from_numpy(d2.numpy().argmin(1)) if d2.device.type == "cpu" else d2.argmin(1)
        best = pair_s.expand_as(d2).gather(1, col[:, None])
        return best.masked_fill_(~inside.gather(1, col[:, None]), n)
    key = ((d2.float().view(torch.int32).long() << 32) | pair_s).masked_fill_(~inside, _no_hit(n))
    width = int(inside.sum(1).max()) if limit is None else limit
    if key.device.type == "cpu":  # numpy's row partition then sort of the kept columns: ~3x faster than topk
        k = key.numpy()
        if width < k.shape[1]:
            k = np.partition(k, width - 1, axis=1)[:, :width]
        k.sort(axis=1)
        key = torch.from_numpy(k)
    elif width < key.shape[1]:
        key = torch.topk(key, width, dim=1, largest=False, sorted=True).values
    else:
        key = torch.sort(key, dim=1).values
    return _pad_columns(key.bitwise_and_(0xFFFFFFFF), width, n)


def _near_query_boxes(cand, cand_len, s_xyz, q_xyz, qcell_inverse, radius: float):
    """The candidates nearer than the radius to the bounding box of their cell's queries (and the new lengths): on
    lidar surfaces the queries of a cell fill a thin slab of it, and ~30 % of the per-query tests go."""
    n_cells, device = len(cand_len), cand.device
    cand_cell = torch.repeat_interleave(torch.arange(n_cells, device=device), cand_len, output_size=len(cand))
    gap2 = None
    for axis in range(3):
        coord = q_xyz[axis]
        box_lo = torch.full((n_cells,), float("inf"), device=device, dtype=coord.dtype)
        box_lo.scatter_reduce_(0, qcell_inverse, coord, reduce="amin")
        box_hi = torch.full((n_cells,), float("-inf"), device=device, dtype=coord.dtype)
        box_hi.scatter_reduce_(0, qcell_inverse, coord, reduce="amax")
        x = s_xyz[axis].index_select(0, cand)
        gap = torch.maximum(box_lo.index_select(0, cand_cell) - x, x - box_hi.index_select(0, cand_cell)).clamp_(min=0)
        gap2 = gap.square_() if gap2 is None else gap2.addcmul_(gap, gap)
    near = flat_nonzero(gap2 < radius * radius)
    return cand.index_select(0, near), torch.bincount(cand_cell.index_select(0, near), minlength=n_cells)


def _no_hit(n: int) -> int:
    """The key of an empty slot: above every hit's key (its distance bits are a NaN's, above any finite float's),
    and its low 32 bits are the shadow index n, so `key & 0xFFFFFFFF` turns keys into indices and padding alike."""
    return (0x7FFFFFFF << 32) | n


def _pad_columns(table: torch.Tensor, width: int, value: int) -> torch.Tensor:
    """(R, w) -> (R, width >= w), new columns filled with the integer `value` (exact; F.pad goes through a float)."""
    if table.shape[1] >= width:
        return table
    fill = torch.full((table.shape[0], width - table.shape[1]), value, dtype=table.dtype, device=table.device)
    return torch.cat([table, fill], 1)


def _ordered_rows(row: torch.Tensor, key: torch.Tensor, n_rows: int, limit: int | None, n: int) -> torch.Tensor:
    """(n_rows, width) support indices from hits grouped by ascending row: each row's keys in increasing order
    (distance, then index), the first `limit` kept (all with None), padded with the shadow index n."""
    if limit == 1:  # nearest only (upsampling): a segmented min, no sort
        best = torch.full((n_rows,), _no_hit(n), dtype=torch.long, device=key.device)
        best.scatter_reduce_(0, row, key, reduce="amin")
        return best.bitwise_and_(0xFFFFFFFF)[:, None]
    count = torch.bincount(row, minlength=n_rows)
    most = int(count.max()) if len(row) else 0
    width = most if limit is None else limit
    if n_rows * most > max(_TABLE_SLACK * len(row), _TABLE_MIN):  # a few crowded rows: the table would be padding
        return _ordered_rows_by_one_sort(row, key, count, width, n)
    # a padded (rows, most) table of keys, sorted along its rows (numpy's row sort is vectorised and fast)
    rank = torch.arange(len(row), device=key.device) - (torch.cumsum(count, 0) - count).index_select(0, row)
    table = torch.full((n_rows * most,), _no_hit(n), dtype=torch.long, device=key.device)
    table.index_copy_(0, row * most + rank, key)
    table = table.view(n_rows, most)
    if table.device.type == "cpu":
        table.numpy().sort(axis=1)
    else:
        table = torch.sort(table, dim=1).values
    return _pad_columns(table[:, :width] & 0xFFFFFFFF, width, n)


def _ordered_rows_by_one_sort(row, key, count, width: int, n: int) -> torch.Tensor:
    """_ordered_rows for rows of very different lengths: one sort of all hits on (row, key) instead of a table.
    Two stable argsorts (by key, then by row) order by row first and key within a row."""
    order = argsort_keys(key, stable=True)
    order = order.index_select(0, argsort_keys(row.index_select(0, order), stable=True))
    row, key = row.index_select(0, order), key.index_select(0, order)
    rank = torch.arange(len(row), device=key.device) - (torch.cumsum(count, 0) - count).index_select(0, row)
    kept = flat_nonzero(rank < width)
    out = torch.full((len(count) * width,), n, dtype=torch.long, device=key.device)
    out.index_copy_(0, row.index_select(0, kept) * width + rank.index_select(0, kept),
                    key.index_select(0, kept) & 0xFFFFFFFF)
    return out.view(len(count), width)
