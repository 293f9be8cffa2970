"""Samples of sogm.labels.samples stacked into the network's batches, with the KPConv pyramid of their points."""

from __future__ import annotations

from functools import partial
from typing import Sequence

import torch

from sogm.model.config import SOGMConfig
from sogm.model.kpconv import build_pyramid


def collate_sogm(samples: list[dict], num_layers: int = 5, first_dl: float = 0.12, conv_radius: float = 2.5,
                 neighbor_limits: Sequence[int] | None = None, pyramid: bool = True) -> dict:
    """Stack samples into one batch: points (N, 3), features (N, C), labels3d (N,), lengths (B,) int64,
    occupancy (B, F, H, W), sogm (B, 41, 3, H, W), future_valid (B, 41), meta (list), and the KPConv pyramid of
    the points (build_pyramid; pyramid=False skips it, e.g. for methods that do not need it)."""
    batch = {"points": torch.cat([s["points"] for s in samples]),
             "features": torch.cat([s["features"] for s in samples]),
             "labels3d": torch.cat([s["labels3d"] for s in samples]),
             "occupancy": torch.stack([s["occupancy"] for s in samples]),
             "lengths": torch.tensor([len(s["points"]) for s in samples], dtype=torch.int64),
             "sogm": torch.stack([s["sogm"] for s in samples]),
             "future_valid": torch.stack([s["future_valid"] for s in samples]),
             "meta": [s["meta"] for s in samples]}
    if pyramid:
        with torch.no_grad():
            batch["pyramid"] = build_pyramid(batch["points"], batch["lengths"], num_layers, first_dl, conv_radius,
                                             neighbor_limits)
    return batch


def collate_for(config: SOGMConfig):
    """collate_sogm with the pyramid settings of `config`'s backbone: the batches a run of it reads."""
    b = config.backbone
    return partial(collate_sogm, num_layers=b.num_layers, first_dl=b.first_dl, conv_radius=b.conv_radius,
                   neighbor_limits=b.neighbor_limits)
