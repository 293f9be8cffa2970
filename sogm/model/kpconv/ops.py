"""KPConv operator (rigid and deformable), max pooling and nearest upsampling on stacked neighbour matrices.

Neighbour matrices are (M, H) long indices into the N supports, padded with the shadow index N.

Kernel influences are computed from |r|^2 + |k|^2 - 2 r.k (products of relative positions and kernel
points), never from the (M, H, K, 3) difference tensor. Rigid linear influences vanish beyond kp_extent, so
only ~10-15 % of the (query, neighbour, kernel point) triples are non-zero: the aggregation is then a sparse
(R, N) x (N, C) product, which never gathers the (M, H, C) neighbour features and whose backward is the
transposed product instead of a scatter-add. Its R rows are only the (kernel point, query) pairs with a
neighbour in reach: in lidar scans ~40 % of pairs have none (kernel points off the scanned surface), and the
weight product skips them too, one (R_k, C_in) x (C_in, C_out) product per kernel point. Gaussian influences
and the deformable variant use the dense gather + bmm.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn

from sogm.core.errors import SogmError
from sogm.model.kpconv.kernel_dispositions import kernel_points
from sogm.model.kpconv.neighbors import argsort_keys, flat_nonzero

INFLUENCES = ("linear", "gaussian")
_FAR = 1e6  # where the shadow support sits: outside every kernel point's reach


def _csr(crow, col, val, shape):
    """CSR tensor without torch's "beta" warning: only construction and CSR @ dense are used, both stable."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, val, shape, check_invariants=False)


def relative_positions(q_pts: torch.Tensor, s_pts: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """(M, H, 3) neighbour minus query positions; shadow neighbours land _FAR away."""
    shadow = torch.full((1, 3), _FAR, dtype=s_pts.dtype, device=s_pts.device)
    padded = torch.cat([s_pts, shadow])
    m, h = neighbors.shape
    return padded.index_select(0, neighbors.reshape(-1)).view(m, h, 3) - q_pts[:, None, :]


def squared_distances(rel: torch.Tensor, kpoints: torch.Tensor) -> torch.Tensor:
    """(M, K, H) squared distances between kernel points and relative neighbour positions.

    rel (M, H, 3); kpoints (K, 3) shared, or (M, K, 3) per query (deformable). Gradients flow to both inputs.
    Shared kernel points: a product of augmented vectors [-2k, 1, |k|^2] . [r, |r|^2, 1] gives the whole expansion
    at once (no separate passes for the squares and the sums). Why a (K, 5) x (M, 5, H) batched product: it writes
    (M, K, H) directly, where one (M*H, 5) x (5, K) product then a transposing copy took 1.8x the time."""
    if kpoints.dim() == 2:
        ones = torch.ones_like(rel[..., :1])
        rel_aug = torch.cat([rel, rel.square().sum(-1, keepdim=True), ones], -1)  # (M, H, 5)
        kp_aug = torch.cat([-2.0 * kpoints, torch.ones_like(kpoints[:, :1]), kpoints.square().sum(-1, keepdim=True)], 1)
        return torch.matmul(kp_aug, rel_aug.transpose(1, 2)).clamp_min_(0.0)  # in place: one allocation fewer
    rel_sq = rel.square().sum(-1)[:, None, :]  # (M, 1, H)
    cross = torch.bmm(kpoints, rel.transpose(1, 2))
    kp_sq = kpoints.square().sum(-1)[:, :, None]
    return (rel_sq + kp_sq - 2.0 * cross).clamp_min(0.0)


def influence(sq_dist: torch.Tensor, kp_extent: float, kind: str) -> torch.Tensor:
    """Kernel point influence from squared distances: linear max(0, 1 - d / extent) or gaussian
    exp(-d^2 / (2 extent^2)). The tiny floor keeps the sqrt gradient finite where d = 0."""
    if kind == "linear":
        return (1.0 - sq_dist.clamp_min(1e-20).sqrt() / kp_extent).clamp_min(0.0)
    if kind == "gaussian":
        return torch.exp(sq_dist / (-2.0 * kp_extent * kp_extent))
    raise SogmError(f"unknown kernel influence {kind!r}; expected one of {INFLUENCES}")


class _SparseAggregate(torch.autograd.Function):
    """y = S x for a constant CSR matrix S (M*K, N); the backward builds S^T only when x needs a gradient."""

    @staticmethod
    def forward(ctx, crow, col, val, num_rows, x):
        s = _csr(crow, col, val, (num_rows, x.shape[0]))
        ctx.save_for_backward(col, val, crow)
        ctx.num_rows = num_rows
        ctx.num_cols = x.shape[0]
        with torch.autocast(x.device.type, enabled=False):  # sparse kernels have no bf16/fp16 versions
            return s @ x

    @staticmethod
    def backward(ctx, grad):
        col, val, crow = ctx.saved_tensors
        row = torch.repeat_interleave(crow.diff(), output_size=len(col))
        order = argsort_keys(col, stable=True)
        t_crow = _crow_from_sorted_rows(col, ctx.num_cols)
        s_t = _csr(t_crow, row.index_select(0, order), val.index_select(0, order), (ctx.num_cols, ctx.num_rows))
        with torch.autocast(grad.device.type, enabled=False):
            return None, None, None, None, s_t @ grad.to(val.dtype).contiguous()


# On the CPU the reach test below works on blocks of about this many (kernel point, neighbour) pairs, whole kernel
# points at a time. Why blocks: one (K, 3) x (3, M * H) product for all pairs at once writes far out of cache and
# took 2x the time on the 38k-point layer 0; a small layer still fits in one block, one product.
_REACH_BLOCK = 1 << 20


@torch.no_grad()
def sparse_linear_influence(q_pts, s_pts, neighbors, kpoints, kp_extent, skip_empty: bool = True):
    """The non-zero influences of rigid linear kernel points as CSR parts (crow, col, val) of an (R, N) matrix
    whose rows are (kernel point, query) pairs k * M + m in increasing order, and pair (R,): those pairs.

    skip_empty: only pairs with at least one neighbour in the kernel point's reach get a row (in lidar scans ~40 %
    have none); otherwise every one of the K * M pairs does (pair is then None). Relative positions are laid out
    coordinate-major, so that each kernel point's test |r|^2 - 2 r.k + |k|^2 < extent^2 is one product."""
    m, h = neighbors.shape
    num_kp = kpoints.shape[0]
    shadow = torch.full((3, 1), _FAR, dtype=s_pts.dtype, device=s_pts.device)
    rel = torch.cat([s_pts.T, shadow], 1).index_select(1, neighbors.reshape(-1)).view(3, m, h)
    rel = rel.sub_(q_pts.T[:, :, None]).view(3, m * h)
    rel_sq = rel.square().sum(0)
    kp_sq = kpoints.square().sum(1, keepdim=True)
    step = max(1, min(num_kp, _REACH_BLOCK // max(m * h, 1))) if rel.device.type == "cpu" else num_kp
    flat, sq = [], []
    for k in range(0, num_kp, step):
        part = torch.addmm(rel_sq, -2.0 * kpoints[k:k + step], rel).add_(kp_sq[k:k + step]).view(-1)
        found = flat_nonzero(part < kp_extent * kp_extent)
        sq.append(part.index_select(0, found))
        flat.append(found.add_(k * m * h))
    flat = torch.cat(flat)  # k * M * H + m * H + j, sorted
    val = 1.0 - torch.cat(sq).clamp_min_(0.0).sqrt_() / kp_extent
    col = neighbors.reshape(-1).index_select(0, flat % (m * h))
    counts = torch.bincount(flat // h, minlength=num_kp * m)  # entries per pair k * M + m
    pair = flat_nonzero(counts > 0) if skip_empty else None
    crow = torch.zeros(num_kp * m + 1 if pair is None else len(pair) + 1, dtype=torch.long, device=flat.device)
    torch.cumsum(counts if pair is None else counts.index_select(0, pair), 0, out=crow[1:])
    return crow, col, val, pair


class _KernelPointProduct(torch.autograd.Function):
    """out (M, C_out): every row r of rows (R, C_in) times weight[k_r] (C_in, C_out), added to out[m_r].
    The rows are sorted by kernel point (bounds[k]:bounds[k + 1] are kernel point k's), so this is one dense
    product per kernel point; its backward gathers the output gradient of each row's query."""

    @staticmethod
    def forward(ctx, rows, weight, query, bounds, num_queries):
        dtype = torch.get_autocast_dtype(rows.device.type) if torch.is_autocast_enabled(rows.device.type) \
            else rows.dtype
        rows_d, weight_d = rows.to(dtype), weight.to(dtype)
        out = rows_d.new_zeros((num_queries, weight.shape[2]))
        for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            if b > a:
                out.index_add_(0, query[a:b], rows_d[a:b] @ weight_d[k])
        ctx.save_for_backward(rows_d, weight_d, query)
        ctx.bounds, ctx.dtypes = bounds, (rows.dtype, weight.dtype)
        return out

    @staticmethod
    def backward(ctx, grad):
        rows, weight, query = ctx.saved_tensors
        grad = grad.to(rows.dtype)
        grad_rows = torch.empty_like(rows) if ctx.needs_input_grad[0] else None
        grad_weight = torch.zeros_like(weight)
        for k, (a, b) in enumerate(zip(ctx.bounds[:-1], ctx.bounds[1:])):
            if b > a:
                g = grad.index_select(0, query[a:b])
                torch.mm(rows[a:b].T, g, out=grad_weight[k])
                if grad_rows is not None:
                    torch.mm(g, weight[k].T, out=grad_rows[a:b])
        grad_rows = None if grad_rows is None else grad_rows.to(ctx.dtypes[0])
        return grad_rows, grad_weight.to(ctx.dtypes[1]), None, None, None


# Below this many input channels the sparse path keeps every pair's row and makes one wide (M, K * C_in) weight
# product: K products with so short an inner dimension, and their scatter, cost more than the empty rows save.
# Measured forward+backward per kernel point against one wide product, on the 38k-point layer 0: C_in = 8 even,
# 16 1.1-1.3x faster, 32 1.3-2.4x; C_in = 3 with no input gradient (the first layer) 3x slower.
_PER_KERNEL_POINT_MIN_CHANNELS = 16


def _crow_from_sorted_rows(row: torch.Tensor, num_rows: int) -> torch.Tensor:
    """CSR row pointers (num_rows + 1,) from the row index of every entry (a bincount, not a search)."""
    crow = torch.zeros(num_rows + 1, dtype=torch.long, device=row.device)
    torch.cumsum(torch.bincount(row, minlength=num_rows), 0, out=crow[1:])
    return crow


class KPConv(nn.Module):
    """Rigid kernel point convolution (Thomas et al. 2019), sum aggregation.

    out[i] = sum_{j in N(i)} sum_k h(|x_j - x_i - r * kp_k|) W_k f_j, with h linear or gaussian of reach
    kp_extent. radius (m) scales the unit kernel disposition (its shell lies at 0.66 radius).
    forward(q_pts (M, 3), s_pts (N, 3), neighbors (M, H) long with shadow N, x (N, C_in)) -> (M, C_out).
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, kp_extent: float,
                 num_kernel_points: int = 15, influence: str = "linear", dimension: int = 3,
                 sparse: bool | None = None):
        super().__init__()
        if influence not in INFLUENCES:
            raise SogmError(f"unknown kernel influence {influence!r}; expected one of {INFLUENCES}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.radius, self.kp_extent, self.influence = float(radius), float(kp_extent), influence
        self.num_kernel_points = num_kernel_points
        # sparse=None: the sparse path wherever influences are compactly supported (linear).
        self.sparse = (influence == "linear") if sparse is None else bool(sparse)
        if self.sparse and influence != "linear":
            raise SogmError("the sparse aggregation needs the compactly supported linear influence")
        self.register_buffer("kernel_points", kernel_points(num_kernel_points, dimension) * self.radius)
        self.weight = nn.Parameter(torch.empty(num_kernel_points, in_channels, out_channels))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.in_channels * self.num_kernel_points)
        nn.init.uniform_(self.weight, -bound, bound)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, K={self.num_kernel_points}, radius={self.radius:.3g}, "
                f"extent={self.kp_extent:.3g}, influence={self.influence}, sparse={self.sparse}")

    def aggregate(self, q_pts, s_pts, neighbors, x) -> torch.Tensor:
        """(M, K, C_in): per kernel point, the influence-weighted sum of neighbour features (dense path)."""
        with torch.no_grad():
            w = influence(squared_distances(relative_positions(q_pts, s_pts, neighbors),
                                            self.kernel_points.to(q_pts.dtype)), self.kp_extent, self.influence)
        return dense_aggregate(w.to(x.dtype), neighbors, x)

    def sparse_forward(self, q_pts, s_pts, neighbors, x) -> torch.Tensor:
        m, k = neighbors.shape[0], self.num_kernel_points
        per_kernel_point = self.in_channels >= _PER_KERNEL_POINT_MIN_CHANNELS
        crow, col, val, pair = sparse_linear_influence(q_pts, s_pts, neighbors, self.kernel_points.to(q_pts.dtype),
                                                       self.kp_extent, skip_empty=per_kernel_point)
        # Sparse kernels want matching float32/float64 operands (also under bf16 autocast).
        dtype = x.dtype if x.dtype in (torch.float32, torch.float64) else torch.float32
        rows = _SparseAggregate.apply(crow, col, val.to(dtype), len(crow) - 1, x.to(dtype))  # (R, C_in)
        if not per_kernel_point:  # rows is (K, M, C_in): one wide product
            dense = rows.view(k, m, self.in_channels).transpose(0, 1).reshape(m, k * self.in_channels)
            return dense @ self.weight.view(-1, self.out_channels)
        bounds = torch.cumsum(torch.bincount(pair // m, minlength=k), 0).tolist()
        return _KernelPointProduct.apply(rows, self.weight, pair % m, [0] + bounds, m)

    def forward(self, q_pts, s_pts, neighbors, x) -> torch.Tensor:
        if x.shape[0] != s_pts.shape[0] or neighbors.shape[0] != q_pts.shape[0]:
            raise SogmError(f"KPConv got {x.shape[0]} feature rows for {s_pts.shape[0]} supports and "
                            f"{neighbors.shape[0]} neighbour rows for {q_pts.shape[0]} queries")
        if self.sparse:
            return self.sparse_forward(q_pts, s_pts, neighbors, x)
        weighted = self.aggregate(q_pts, s_pts, neighbors, x)
        return weighted.reshape(len(q_pts), -1) @ self.weight.view(-1, self.out_channels)


def dense_aggregate(w: torch.Tensor, neighbors: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(M, K, C) = w (M, K, H) @ x[neighbors] (M, H, C), the shadow row reading zeros."""
    m, h = neighbors.shape
    padded = torch.cat([x, x.new_zeros((1,) + x.shape[1:])])
    gathered = padded.index_select(0, neighbors.reshape(-1)).view(m, h, -1)
    return torch.bmm(w, gathered)


class DeformableKPConv(KPConv):
    """KPConv whose kernel points move per query by offsets a rigid KPConv predicts (in units of kp_extent).

    The offset convolution starts at zero, so an untrained deformable layer equals the rigid one. (The original's
    fitting and repulsion regularisers on the offsets are not included.)"""

    def __init__(self, in_channels: int, out_channels: int, radius: float, kp_extent: float,
                 num_kernel_points: int = 15, influence: str = "linear", dimension: int = 3):
        super().__init__(in_channels, out_channels, radius, kp_extent, num_kernel_points, influence, dimension,
                         sparse=False)
        self.offset_conv = KPConv(in_channels, num_kernel_points * dimension, radius, kp_extent,
                                  num_kernel_points, influence, dimension)
        self.offset_bias = nn.Parameter(torch.zeros(num_kernel_points * dimension))
        nn.init.zeros_(self.offset_conv.weight)

    def aggregate(self, q_pts, s_pts, neighbors, x) -> torch.Tensor:
        m, k = neighbors.shape[0], self.num_kernel_points
        offsets = (self.offset_conv(q_pts, s_pts, neighbors, x) + self.offset_bias).view(m, k, -1)
        kp = self.kernel_points.to(q_pts.dtype)[None] + offsets * self.kp_extent  # (M, K, 3)
        with torch.no_grad():
            rel = relative_positions(q_pts, s_pts, neighbors)
        w = influence(squared_distances(rel, kp), self.kp_extent, self.influence)
        return dense_aggregate(w.to(x.dtype), neighbors, x)


# Max pooling gathers this many (row, neighbour, channel) values at a time. Why chunks: the whole (M, H, C) block
# is 30-80 MB at the default widths, fresh pages on every call and out of cache for the passes that follow; blocks
# of 4 MB halved the pooling time of the default KP-FCNN.
_POOL_CHUNK = 1 << 20


class _MaxPool(torch.autograd.Function):
    """Max over neighbour rows. amax finds the values; the winner (first maximal column) is found with another
    amax over a reversed column rank, because max/argmax along a reduced dimension are ~10x slower on CPU.
    The neighbours are gathered column-major, (H, rows, C), so both reductions run over the outermost dimension
    (elementwise maxima of contiguous (rows, C) slices): 1.3x faster than reducing the middle dimension of
    (rows, H, C) on the default network's layer 0 (C = 64), level on its wider layers.
    The backward scatters only the (M, C) winners instead of the (M, H, C) gathered block."""

    @staticmethod
    def forward(ctx, x, neighbors):
        m, h = neighbors.shape
        c = x.shape[1]
        padded = torch.cat([x, torch.full_like(x[:1], float("-inf"))])
        pooled = x.new_empty((m, c))
        want_winner = ctx.needs_input_grad[0]
        rank = torch.arange(h, 0, -1, dtype=torch.uint8 if h < 256 else torch.int32, device=x.device)
        first = torch.empty((m, c), dtype=rank.dtype, device=x.device)  # h - column of the winner
        step = max(1, _POOL_CHUNK // max(h * c, 1))
        for a in range(0, m, step):
            rows = neighbors[a:a + step]
            gathered = padded.index_select(0, rows.T.reshape(-1)).view(h, len(rows), c)
            best = torch.amax(gathered, 0, out=pooled[a:a + step])
            if want_winner:
                torch.amax((gathered == best).to(rank.dtype).mul_(rank[:, None, None]), 0, out=first[a:a + step])
        if want_winner:
            winner = neighbors.gather(1, (h - first.long()).clamp_(0, h - 1))  # (M, C) rows of x
            ctx.save_for_backward(winner)
            ctx.num_rows = x.shape[0]
        return pooled

    @staticmethod
    def backward(ctx, grad):
        (winner,) = ctx.saved_tensors
        c = grad.shape[1]
        flat = winner * c + torch.arange(c, device=grad.device)[None, :]
        grad_x = grad.new_zeros((ctx.num_rows + 1) * c)
        grad_x.index_add_(0, flat.reshape(-1), grad.reshape(-1))
        return grad_x.view(ctx.num_rows + 1, c)[:-1], None


def max_pool(x: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """(M, C): max of x (N, C) over each row of neighbors (M, H); shadow entries are -inf, so they never win
    (a row with no real neighbour at all gives 0)."""
    pooled = _MaxPool.apply(x, neighbors)
    return torch.where(torch.isneginf(pooled), torch.zeros_like(pooled), pooled)


def nearest_upsample(x: torch.Tensor, upsamples: torch.Tensor) -> torch.Tensor:
    """(M, C): features of the nearest coarse point (column 0 of upsamples (M, >=1)); shadow gives zeros."""
    padded = torch.cat([x, x.new_zeros((1,) + x.shape[1:])])
    return padded.index_select(0, upsamples[:, 0])
