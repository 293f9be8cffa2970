"""SOGMNet: KP-FCNN -> max-pool projection -> 2D U-Net -> initial/merged heads -> 40 propagation steps
(-> with net2d.tracker_prior, a blend of the dynamic forecast with the tracker's)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from sogm.model.config import SOGMConfig
from sogm.model.kpconv import KPFCNN
from sogm.model.projection import project_max
from sogm.model.propagation import Propagation, flow_cells
from sogm.model.tracker_prior import TrackerBlend
from sogm.model.unet import UNet2D, conv_bn


@dataclass
class SOGMOutput:
    """What SOGMNet returns. All are logits (apply sigmoid / softmax for probabilities)."""

    logits3d: torch.Tensor  # (N0, num_classes): classes ground, permanent, movable, dynamic (labels 1..4)
    sogm: torch.Tensor  # (B, 41, 3, H, W): step 0 from the initial head, 1..40 from propagation
    merged: torch.Tensor  # (B, 3, H, W): static channels + max over the future of the dynamic one
    flow: torch.Tensor | None = None  # (B, 2, H, W) with advect: the t = 0 motion field, cells per step (x, y)
    # with tracker_prior: the network's own forecast before the blend (what its loss terms train); `sogm` is blended
    own: torch.Tensor | None = None


def build_backbone(config: SOGMConfig) -> nn.Module:
    """The KP-FCNN of the config (sogm.model.kpconv)."""
    b = config.backbone
    return KPFCNN(config.grid.n_input_frames, b.num_classes, first_features=b.first_features, num_layers=b.num_layers,
                  first_dl=b.first_dl, conv_radius=b.conv_radius, kp_extent=b.kp_extent,
                  num_kernel_points=b.num_kernel_points, influence=b.influence, bn_momentum=b.bn_momentum)


class SOGMNet(nn.Module):
    """The full SOGM network.

    forward(features (N0, 3) one-hot frame index, pyramid, occupancy) -> SOGMOutput, where the pyramid's level 0
    (`pyramid.points[0]` (N0, 3) in the current sensor frame, `pyramid.lengths[0]` (B,)) holds the points
    the features belong to, and occupancy (B, grid.n_occupancy, H, W) is the batch's 2D input grids (collate_sogm).
    `backbone` defaults to the config's KP-FCNN; any module with the same
    forward(features, pyramid) -> (point_features (N0, out_channels), logits3d) and `.out_channels` fits.
    """

    def __init__(self, config: SOGMConfig, backbone: nn.Module | None = None):
        super().__init__()
        self.config = config
        n2 = config.net2d
        self.backbone = build_backbone(config) if backbone is None else backbone
        c_in = self.backbone.out_channels + (config.grid.n_occupancy if n2.occupancy_input else 0)
        self.unet = UNet2D(c_in, n2.channels, n2.blocks_per_level, n2.bottleneck_ratio, n2.bn_momentum, n2.norm)
        c0, n_ch = self.unet.out_channels, len(config.grid.channels)
        self.init_head = nn.Conv2d(c0, n_ch, 1)
        self.merged_head = nn.Conv2d(c0, n_ch, 1)
        self.to_state = conv_bn(c0, n2.prop_channels, 1, bn_momentum=n2.bn_momentum, norm=n2.norm)
        # what the propagation moves by (advect): a motion field (2, no activation, starts at rest) and the share
        # of each cell's probability that moves (1; starts at sigmoid(MOVE_BIAS), most of it stays)
        self.flow_head = nn.Conv2d(c0, 3, 1) if n2.advect else None
        if self.flow_head is not None:
            nn.init.zeros_(self.flow_head.weight)
            nn.init.zeros_(self.flow_head.bias)
        self.propagation = Propagation(n2.prop_channels, config.grid.n_future, n2.prop_blocks, n_ch,
                                       n2.shared_propagation, n2.bottleneck_ratio, n2.bn_momentum, n2.per_step_norm,
                                       n2.norm, n2.advect, n2.prop_stride, n2.keep_present,
                                       n2.keep_by_speed)
        self.blend = TrackerBlend(config.grid.n_steps) if n2.tracker_prior else None

    # The three stages are separate so that inference can time them one by one.
    def encode3d(self, features: torch.Tensor, pyramid) -> tuple[torch.Tensor, torch.Tensor]:
        """(N0, C_in) -> point features (N0, C), 3D logits (N0, num_classes)."""
        return self.backbone(features, pyramid)

    def decode2d(self, point_features: torch.Tensor, pyramid,
                 occupancy: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Projection + U-Net + heads -> state (B, C_prop (+2 flow channels first with advect), H, W), initial logits
        (B, 3, H, W), merged (B, 3, H, W).

        occupancy (B, grid.n_occupancy, H, W): the samples' per-frame occupancy grids, input frames then history,
        then the tracked velocity (needed with occupancy_input)."""
        return self.decode_grid(self.grid_input(point_features, pyramid, occupancy))

    def grid_input(self, point_features: torch.Tensor, pyramid, occupancy: torch.Tensor | None = None) -> torch.Tensor:
        """The U-Net's input (B, C, H, W): the point features max-pooled into the grid (and the occupancy grids)."""
        grid2d = project_max(point_features, pyramid.points[0], pyramid.lengths[0], self.config.grid)
        if self.config.net2d.occupancy_input:
            if occupancy is None:
                raise ValueError("this network reads occupancy grids (net2d.occupancy_input); pass the batch's")
            grid2d = torch.cat([grid2d, occupancy.to(grid2d)], dim=1)
        return grid2d

    def decode_grid(self, grid2d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """U-Net + heads on grid_input's output: decode2d after the projection (fixed shapes: traceable)."""
        x = self.unet(grid2d)
        state = self.to_state(x)
        if self.flow_head is not None:
            state = torch.cat([self.flow_head(x), state], dim=1)
        return state, self.init_head(x), self.merged_head(x)

    def propagate(self, state: torch.Tensor, init_logits: torch.Tensor) -> torch.Tensor:
        """-> (B, 41, 3, H, W): the initial logits followed by the 40 propagated steps."""
        return torch.cat([init_logits[:, None], self.propagation(state, init_logits)], dim=1)

    def with_tracker(self, sogm: torch.Tensor, occupancy: torch.Tensor | None) -> torch.Tensor:
        """propagate's (B, 41, 3, H, W) logits with the dynamic channel blended with the tracker's forecast
        (net2d.tracker_prior; the velocity grids are occupancy's last two); unchanged without it."""
        if self.blend is None:
            return sogm
        g = self.config.grid
        dynamic = self.blend(sogm[:, :, -1], occupancy[:, -2:].to(sogm.device), g.dt, g.dl).to(sogm.dtype)
        return torch.cat([sogm[:, :, :-1], dynamic[:, :, None]], 2)

    def forward(self, features: torch.Tensor, pyramid, occupancy: torch.Tensor | None = None) -> SOGMOutput:
        point_features, logits3d = self.encode3d(features, pyramid)
        state, init_logits, merged = self.decode2d(point_features, pyramid, occupancy)
        flow = flow_cells(state[:, :2]) if self.flow_head is not None else None
        own = self.propagate(state, init_logits)
        if self.blend is None:
            return SOGMOutput(logits3d, own, merged, flow)
        return SOGMOutput(logits3d, self.with_tracker(own, occupancy), merged, flow, own)
