"""Pure-torch KPConv (CPU and CUDA): grid subsampling, radius neighbours, kernel points, the KPConv operator
and blocks, the multi-scale Pyramid and the KP-FCNN encoder-decoder. Batches are stacked: points (N, 3),
features (N, C), lengths (B,); neighbour matrices are padded with the shadow index N."""

from sogm.kpconv.blocks import (NearestUpsampleBlock, ResnetBottleneckBlock, SimpleBlock, UnaryBlock,
                                UpsampleUnaryBlock)
from sogm.kpconv.kernel_dispositions import kernel_points
from sogm.kpconv.neighbors import batch_index, radius_neighbors
from sogm.kpconv.network import KPFCNN
from sogm.kpconv.ops import DeformableKPConv, KPConv, max_pool, nearest_upsample
from sogm.kpconv.pyramid import Pyramid, build_pyramid, neighbor_limits_from_data
from sogm.kpconv.subsampling import grid_subsample

__all__ = [
    "KPFCNN", "KPConv", "DeformableKPConv", "UnaryBlock", "SimpleBlock", "ResnetBottleneckBlock",
    "NearestUpsampleBlock", "UpsampleUnaryBlock", "Pyramid", "build_pyramid", "neighbor_limits_from_data", "grid_subsample",
    "radius_neighbors", "batch_index", "kernel_points", "max_pool", "nearest_upsample",
]
