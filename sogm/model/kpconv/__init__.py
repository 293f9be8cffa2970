"""Pure-torch KPConv (CPU and CUDA): grid subsampling, radius neighbours, kernel points, the KPConv operator
and blocks, the multi-scale Pyramid and the KP-FCNN encoder-decoder. Batches are stacked: points (N, 3),
features (N, C), lengths (B,); neighbour matrices are padded with the shadow index N.

Typical use (the pyramid is built in the DataLoader's collate, on CPU workers, or on the device):

    pts, lengths, feats, labels = grid_subsample(points, lengths, 0.12, feats, labels)
    limits = neighbor_limits_from_data([(pts, lengths)])          # once, from a few batches
    pyramid = build_pyramid(pts, lengths, neighbor_limits=limits)  # in collate
    point_features, logits = KPFCNN(in_channels=3, num_classes=3)(feats, pyramid.to(device))

Where this differs from the original KPConv-PyTorch on purpose:
- no compiled extension: neighbours by cell lists with sort-based bucketing, grid subsampling by a key sort;
- neighbour limits come from a percentile of counts on sample batches (no batch-limit calibration loop);
- kernel points are one deterministic disposition (shipped .npy), not re-rotated at random per layer;
- rigid linear KPConv aggregates through a sparse influence matrix; the influences come from the
  |a|^2 + |b|^2 - 2ab expansion; the paper's sum (no division by the neighbour count);
- max pooling pads with -inf (a row without any neighbour gives 0); the decoder's unary on
  concat(upsampled, skip) is computed as two linear maps, the coarse one before upsampling (same function);
- the deformable variant has no fitting/repulsion regularisers.
"""

from sogm.model.kpconv.blocks import (
                                NearestUpsampleBlock,
                                ResnetBottleneckBlock,
                                SimpleBlock,
                                UnaryBlock,
                                UpsampleUnaryBlock,
)
from sogm.model.kpconv.kernel_dispositions import kernel_points
from sogm.model.kpconv.neighbors import batch_index, radius_neighbors
from sogm.model.kpconv.network import KPFCNN
from sogm.model.kpconv.ops import DeformableKPConv, KPConv, max_pool, nearest_upsample
from sogm.model.kpconv.pyramid import Pyramid, build_pyramid, neighbor_limits_from_data
from sogm.model.kpconv.subsampling import grid_subsample

__all__ = [
    "KPFCNN", "KPConv", "DeformableKPConv", "UnaryBlock", "SimpleBlock", "ResnetBottleneckBlock",
    "NearestUpsampleBlock", "UpsampleUnaryBlock", "Pyramid", "build_pyramid", "neighbor_limits_from_data",
    "grid_subsample", "radius_neighbors", "batch_index", "kernel_points", "max_pool", "nearest_upsample",
]
