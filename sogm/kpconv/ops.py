"""KPConv operator (rigid and deformable), max pooling and nearest upsampling on stacked neighbour matrices.

Neighbour matrices are (M, H) long indices into the N supports, padded with the shadow index N.

Kernel influences are computed from |r|^2 + |k|^2 - 2 r.k (a (M, H, 3) x (3, K) product), never from the
(M, H, K, 3) difference tensor. Rigid linear influences vanish beyond kp_extent, so only ~10-15 % of the
(query, neighbour, kernel point) triples are non-zero: the aggregation is then a sparse (M*K, N) x (N, C)
product, which never gathers the (M, H, C) neighbour features and whose backward is the transposed product
instead of a scatter-add. Gaussian influences and the deformable variant use the dense gather + bmm.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn

from sogm.errors import SogmError
from sogm.kpconv.kernel_dispositions import kernel_points
from sogm.kpconv.neighbors import argsort_keys, flat_nonzero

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


@torch.no_grad()
def sparse_linear_influence(q_pts, s_pts, neighbors, kpoints, kp_extent):
    """CSR parts (crow, col, val) of the (M*K, N) influence matrix of rigid linear kernel points."""
    m, h = neighbors.shape
    k = kpoints.shape[0]
    sq = squared_distances(relative_positions(q_pts, s_pts, neighbors), kpoints)  # (M, K, H)
    flat = flat_nonzero(sq.view(-1) < kp_extent * kp_extent)
    val = 1.0 - sq.view(-1).index_select(0, flat).sqrt_().div_(kp_extent)
    row = flat // h  # m * K + k, already sorted
    col = neighbors.reshape(-1).index_select(0, (row // k) * h + (flat - row * h))
    return _crow_from_sorted_rows(row, m * k), col, val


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
        """(M, K, C_in): per kernel point, the influence-weighted sum of neighbour features."""
        m, k = neighbors.shape[0], self.num_kernel_points
        kp = self.kernel_points.to(q_pts.dtype)
        if self.sparse:
            crow, col, val = sparse_linear_influence(q_pts, s_pts, neighbors, kp, self.kp_extent)
            # Sparse kernels want matching float32/float64 operands (also under bf16 autocast).
            dtype = x.dtype if x.dtype in (torch.float32, torch.float64) else torch.float32
            return _SparseAggregate.apply(crow, col, val.to(dtype), m * k, x.to(dtype)).view(m, k, -1)
        with torch.no_grad():
            w = influence(squared_distances(relative_positions(q_pts, s_pts, neighbors), kp),
                          self.kp_extent, self.influence)
        return dense_aggregate(w.to(x.dtype), neighbors, x)

    def forward(self, q_pts, s_pts, neighbors, x) -> torch.Tensor:
        if x.shape[0] != s_pts.shape[0] or neighbors.shape[0] != q_pts.shape[0]:
            raise SogmError(f"KPConv got {x.shape[0]} feature rows for {s_pts.shape[0]} supports and "
                            f"{neighbors.shape[0]} neighbour rows for {q_pts.shape[0]} queries")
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
    amax over a reversed column rank, because max/argmax along the middle dimension are ~10x slower on CPU.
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
            gathered = padded.index_select(0, rows.reshape(-1)).view(len(rows), h, c)
            best = torch.amax(gathered, 1, out=pooled[a:a + step])
            if want_winner:
                torch.amax((gathered == best[:, None, :]).to(rank.dtype).mul_(rank[None, :, None]), 1,
                           out=first[a:a + step])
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
