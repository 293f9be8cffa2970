"""The parts of one training step: autocast, the optimiser, the loss and its random negatives, the weight average."""

from __future__ import annotations

import copy

import torch

from sogm.core.errors import SogmError
from sogm.model.config import SOGMConfig
from sogm.training.distributed import unwrap

LOSS_KEYS = ("total", "ce3d", "bce_init", "bce_merged", "bce_prop", "flow", "blend")


def amp_settings(device: torch.device, enabled: bool) -> tuple[bool, torch.dtype]:
    """(use autocast, dtype) - bf16 where the GPU has it (no loss scaling needed), else fp16 with a scaler."""
    if device.type != "cuda" or not enabled:
        return False, torch.float32
    return True, torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def make_optimizer(model: torch.nn.Module, config: SOGMConfig) -> torch.optim.Optimizer:
    t = config.train
    if t.optimizer == "sgd":
        return torch.optim.SGD(model.parameters(), lr=t.lr, momentum=t.momentum, weight_decay=t.weight_decay)
    if t.optimizer == "adamw":
        return torch.optim.AdamW(model.parameters(), lr=t.lr, weight_decay=t.weight_decay)
    raise SogmError(f"unknown optimizer {t.optimizer!r} (have: sgd, adamw)")


def loss_generator(seed: int, step: int, rank: int, device: torch.device) -> torch.Generator:
    """The random negatives of one step, independent of everything that ran before (exact resume)."""
    return torch.Generator(device).manual_seed(((seed * 1_000_003 + step) * 101 + rank) % (2**63))


def forward_loss(model, loss_fn, batch, amp: tuple[bool, torch.dtype], generator) -> dict:
    device = batch["features"].device
    with torch.autocast(device.type, dtype=amp[1], enabled=amp[0]):
        out = model(batch["features"], batch["pyramid"], batch["occupancy"])
    terms = loss_fn(out, batch["labels3d"], batch["sogm"], batch["future_valid"], generator)
    terms["logits"] = out.sogm.detach()  # for validation metrics; not a loss term
    return terms


class WeightAverage:
    """An exponential moving average of a model's weights (train.ema_decay), kept beside the live model.

    With batches of a few frames and a clipped gradient the live weights wander from step to step; their
    average over the last few hundred steps is a steadier model. Buffers (BatchNorm statistics) are copied, not
    averaged. The decay ramps up as (1 + step) / (10 + step), so the random initial weights fade out quickly."""

    def __init__(self, model: torch.nn.Module, decay: float):
        if not 0 < decay < 1:
            raise SogmError(f"train.ema_decay must be in (0, 1) (0 turns it off), got {decay}")
        self.decay = decay
        self.model = copy.deepcopy(unwrap(model))
        self.model.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        keep = min(self.decay, (1 + step) / (10 + step))
        live = unwrap(model)
        for avg, p in zip(self.model.parameters(), live.parameters()):
            avg.lerp_(p.detach(), 1 - keep)
        for avg, b in zip(self.model.buffers(), live.buffers()):
            avg.copy_(b)
