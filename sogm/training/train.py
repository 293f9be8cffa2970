"""`sogm train`: train a SOGM network on annotated (or simulator-truth) logs.

    sogm train LOG... --preset small --out RUN [--epochs E --steps-per-epoch S --max-minutes M ...]
    sogm train LOG... --out RUN --processes 2                        (DistributedDataParallel on this machine)
    torchrun --nproc_per_node 2 -m sogm.training.train LOG... --out RUN      (the same, or across nodes; gloo on CPU)

A run directory holds config.json, checkpoints/{last,best}.pt, metrics.jsonl and tb/ (TensorBoard).
Training is deterministic for a seed, and `--resume` continues exactly where the last checkpoint stopped:
the checkpoint holds the model, optimiser, scheduler, AMP scaler, every RNG state and the position in the
epoch; the sampler draws each epoch's frames from (seed, epoch) alone, and the loss draws its random
negatives from (seed, step, rank), so an interrupted run and an uninterrupted one end with the same weights.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import random
import signal
import sys
import threading
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Sampler
from tqdm import tqdm

from sogm.core.allocator import retain_freed_memory
from sogm.data.log import Log
from sogm.core.errors import SogmError
from sogm.core.io import atomic_path, write_json, write_text
from sogm.model.config import PRESETS, SOGMConfig, preset
from sogm.model.losses import SOGMLoss
from sogm.model.network import SOGMNet


# ---- sampling -------------------------------------------------------------------------------------------------
class WeightedEpochSampler(Sampler):
    """Weighted sampling with replacement that is DistributedSampler-compatible and resumable.

    Each epoch draws one global sequence of `num_samples * world_size` indices from `weights`, seeded by
    (seed, epoch) only; rank r takes every world_size-th index starting at r, so ranks never share a draw.
    `set_epoch(epoch, start)` skips the first `start` indices of this rank's share (resuming mid-epoch).
    """

    def __init__(self, weights, num_samples: int, seed: int = 0, rank: int = 0, world_size: int = 1):
        self.weights = torch.as_tensor(weights, dtype=torch.float64)
        if len(self.weights) == 0 or not (self.weights >= 0).all() or self.weights.sum() <= 0:
            raise SogmError("sampler weights must be non-negative with a positive sum (is the dataset empty?)")
        self.num_samples, self.seed, self.rank, self.world_size = num_samples, seed, rank, world_size
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def indices(self) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        drawn = torch.multinomial(self.weights, self.num_samples * self.world_size, replacement=True, generator=g)
        return drawn[self.rank::self.world_size].tolist()

    def __iter__(self):
        return iter(self.indices()[self.start:])

    def __len__(self) -> int:
        return self.num_samples - self.start


def sample_weights(dataset, dynamic_weight: float) -> torch.Tensor:
    """Per-item weights over-weighting frames with dynamic points (the dataset module's sampler decides which)."""
    from sogm.labels.samples import dynamic_weighted_sampler

    sampler = dynamic_weighted_sampler(dataset, weight=dynamic_weight)
    return torch.as_tensor(getattr(sampler, "weights", sampler), dtype=torch.float64)


# ---- distributed ----------------------------------------------------------------------------------------------
@dataclass
class Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_arg: str | None) -> tuple[Dist, torch.device]:
    """Join the torchrun process group if there is one (nccl on CUDA, gloo on CPU) and pick the device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    d = Dist(int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0")))
    if device_arg:
        device = torch.device(device_arg)
    elif torch.cuda.is_available():
        device = torch.device("cuda", d.local_rank)
    else:
        device = torch.device("cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if d.enabled and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return d, device


def all_reduce_sum(values: torch.Tensor, d: Dist) -> torch.Tensor:
    if d.enabled:
        values = values.clone()
        dist.all_reduce(values)
    return values


# ---- checkpoints ----------------------------------------------------------------------------------------------
def rng_states() -> dict:
    s = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        s["cuda"] = torch.cuda.get_rng_state_all()
    return s


def set_rng_states(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])
    if "cuda" in s and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def save_checkpoint(path: Path, **state) -> None:
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path, device: torch.device) -> dict:
    if not path.exists():
        raise SogmError("no checkpoint to resume from", path)
    try:
        return torch.load(path, map_location=device, weights_only=False)
    except Exception as e:  # a torn or foreign file
        raise SogmError(f"cannot read checkpoint: {e}", path) from None


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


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


# ---- data ----------------------------------------------------------------------------------------------------
def split_sessions(logs: list[Log], val_sessions: list[str] | None) -> tuple[list[str], list[str]]:
    """(training sessions, validation sessions), as Log.select reads them. val_sessions: "ID" holds out that
    session of every log, "LOG/ID" one log's; default: the last session of the last log, and of no other log."""
    keys = [lg.session_key(s) for lg in logs for s in lg.session_ids()]
    if not keys:
        raise SogmError("the logs hold no sessions", logs[0].root / "sessions")
    if val_sessions is None:
        val_sessions = [logs[-1].session_key(logs[-1].session_ids()[-1])] if len(keys) > 1 else []
    unknown = [v for v in val_sessions if not any(lg.select([v]) for lg in logs)]
    if unknown:
        have = sorted({s for lg in logs for s in lg.session_ids()})
        raise SogmError(f"unknown validation session(s) {unknown} (have: {', '.join(have)})", logs[0].root)
    held = {lg.session_key(s) for lg in logs for s in lg.select(val_sessions)}
    train = [k for k in keys if k not in held]
    if not train:
        raise SogmError("every session is held out for validation; nothing left to train on", logs[0].root)
    return train, list(val_sessions)


def make_collate(config: SOGMConfig):
    from sogm.labels.samples import collate_sogm

    b = config.backbone
    return partial(collate_sogm, num_layers=b.num_layers, first_dl=b.first_dl, conv_radius=b.conv_radius,
                   neighbor_limits=b.neighbor_limits)


def calibrate_neighbor_limits(config: SOGMConfig, dataset, n_samples: int = 8) -> SOGMConfig:
    """Fill config.backbone.neighbor_limits from a few evenly spaced samples (uncapped matrices cost memory and
    time: the widest row sets the width of the whole matrix). A no-op when set already or disabled."""
    from sogm.model.kpconv import neighbor_limits_from_data

    b = config.backbone
    if b.neighbor_limits is not None or b.neighbor_percentile is None:
        return config
    picks = np.linspace(0, len(dataset) - 1, min(n_samples, len(dataset))).round().astype(int)
    samples = []
    for k in picks:
        pts = dataset[int(k)]["points"]
        samples.append((pts, torch.tensor([len(pts)])))
    limits = neighbor_limits_from_data(samples, b.num_layers, b.first_dl, b.conv_radius, b.neighbor_percentile)
    return config.replace(backbone={"neighbor_limits": tuple(int(x) for x in limits)})


def to_device(batch: dict, device: torch.device) -> dict:
    out = dict(batch)
    for k in ("features", "labels3d", "occupancy", "sogm", "future_valid", "points", "lengths"):
        if k in out:
            out[k] = out[k].to(device, non_blocking=True)
    out["pyramid"] = batch["pyramid"].to(device)
    return out


# ---- the loop ------------------------------------------------------------------------------------------------
class StopFlag:
    """SIGINT / SIGTERM set a flag instead of raising, so training stops between steps with a consistent
    checkpoint (weights, optimiser and step counter of the same step) that --resume continues exactly."""

    def __init__(self):
        self.set = False
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        if self.set:  # a second Ctrl-C: stop now
            raise KeyboardInterrupt
        self.set = True
        print("\nsogm train: stopping after this step (again to abort)", file=sys.stderr)

    def restore(self) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old = {}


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


LOSS_KEYS = ("total", "ce3d", "bce_init", "bce_merged", "bce_prop", "flow")


def checkpoint_score(values: dict) -> float:
    """Lower is better: minus the mean validation dynamic AP at 1-4 s (what the model is for; the masked loss
    with its random negatives is a noisy guide), or the validation loss where no AP could be computed."""
    aps = [v for k, v in values.items() if k.startswith("val/dyn_ap_")]
    if aps:
        return -float(np.mean(aps))
    return values.get("val/total", math.inf)


@torch.no_grad()
def validate(model, loss_fn, dataset, collate, config: SOGMConfig, d: Dist, device, amp, seed: int) -> dict:
    """Mean loss terms and dynamic-channel AP / soft-IoU at 1, 2, 3, 4 s over (at most val_batches) batches."""
    from sogm.training.validation import StreamingSOGMMetrics

    model = unwrap(model)  # no gradient sync needed, and ranks may run different numbers of batches
    model.eval()
    bs = config.train.batch_size
    n_batches = min(config.train.val_batches, math.ceil(len(dataset) / bs))
    # an even spread of frames over the validation sessions, split between ranks
    picks = np.linspace(0, len(dataset) - 1, min(len(dataset), n_batches * bs)).round().astype(int)
    mine = picks[d.rank::d.world_size].tolist()
    loader = DataLoader(dataset, batch_sampler=[mine[i:i + bs] for i in range(0, len(mine), bs)], collate_fn=collate)
    sums, count = None, 0
    metrics = StreamingSOGMMetrics(config.grid, device=device)
    for i, batch in enumerate(loader):
        batch = to_device(batch, device)
        terms = forward_loss(model, loss_fn, batch, amp, loss_generator(seed, -1 - i, d.rank, device))
        values = torch.stack([terms[k].detach().float() for k in LOSS_KEYS])
        sums = values if sums is None else sums + values
        count += 1
        metrics.update(torch.sigmoid(terms["logits"].float()), batch["sogm"], batch["future_valid"])
    model.train()
    keys = LOSS_KEYS
    if sums is None:
        sums = torch.zeros(len(keys), device=device)
    totals = all_reduce_sum(torch.cat([sums, torch.tensor([float(count)], device=device)]), d)
    result = {f"val/{k}": (totals[j] / totals[-1].clamp(min=1)).item() for j, k in enumerate(keys)}
    result.update({f"val/{k}": v for k, v in metrics.compute(d).items()})
    return result


class MetricsLog:
    """metrics.jsonl + TensorBoard, on the main process only. On resume, lines after the checkpoint are dropped."""

    def __init__(self, run: Path, enabled: bool, resume_step: int | None):
        self.enabled = enabled
        self.path = run / "metrics.jsonl"
        self.writer = None
        if not enabled:
            return
        if resume_step is not None and self.path.exists():
            kept = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("step", 0) <= resume_step]
            write_text(self.path, "".join(k + "\n" for k in kept))
        elif self.path.exists():
            self.path.unlink()
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(run / "tb"), purge_step=resume_step)

    def log(self, step: int, epoch: int, values: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps({"step": step, "epoch": epoch, **values}) + "\n")
        for k, v in values.items():
            if isinstance(v, (int, float)):
                self.writer.add_scalar(k, v, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def train(logs: list[str | Path], out: str | Path, config: SOGMConfig | None = None, *, val_sessions=None,
          source: str = "annotation", seed: int = 0, resume: bool = False, device: str | None = None,
          max_minutes: float | None = None, max_steps: int | None = None, workers: int = 0,
          progress: bool = True, epochs: int | None = None, val_target: str = "auto",
          val_logs: list[str | Path] | None = None) -> dict:
    """Train (or resume) a run in `out`; returns a summary dict. See the module docstring.

    val_target: labels of the validation SOGMs, which pick best.pt: "auto" takes simulator truth where every
    validation session has it (as `sogm eval` does), else `source`.
    val_logs: validate on these logs (val_sessions of them, default all) and train on every session of `logs`.
    A world never trained on judges checkpoints as other unseen worlds will; a held-out session of a training
    world shares its walls and furniture with the training sessions, and rewards fitting them."""
    from sogm.labels.samples import AugmentConfig, SOGMDataset

    run = Path(out)
    d, dev = setup_distributed(device)
    retain_freed_memory()  # pyramids (in forked workers too) and steps reuse their memory instead of faulting it in
    config_path = run / "config.json"
    if resume:
        if not config_path.exists():
            raise SogmError("cannot resume: the run has no config.json", run)
        config = SOGMConfig.from_dict(json.loads(config_path.read_text()), config_path)
        info_path = run / "run.json"
        if info_path.exists():  # continue with the run's own seed, labels and split, whatever the command line says
            info = json.loads(info_path.read_text())
            seed, source, val_sessions = info["seed"], info["source"], info["val_sessions"]
            val_logs = info.get("val_logs")
            val_target = info.get("val_target", source)  # runs from before the option validated on their source
    elif config is None:
        config = preset("small")
    if epochs is not None and epochs != config.train.epochs:  # extending a run does not change its past
        config = config.replace(train={"epochs": epochs})
        if resume and d.main:
            write_json(config_path, config.to_dict())
    if not resume and (run / "checkpoints" / "last.pt").exists():
        raise SogmError("run already has checkpoints; pass --resume to continue it or choose a new --out", run)
    t = config.train
    log_objs = [Log(p) for p in logs]
    separate_val = bool(val_logs)  # a validation world of its own
    if separate_val:
        val_objs = [Log(p) for p in val_logs]
        shared = sorted({str(v.root.resolve()) for v in val_objs} & {str(v.root.resolve()) for v in log_objs})
        if shared:
            raise SogmError(f"validation log(s) {shared} are also training logs", run)
        train_ids, _ = split_sessions(log_objs, [])
        have = sorted({sid for v in val_objs for sid in v.session_ids()})
        val_ids = list(val_sessions or have)
        if not val_ids or any(not any(v.select([s]) for v in val_objs) for s in val_ids):
            raise SogmError(f"validation sessions {val_ids} not all in the validation logs (have: {have})",
                            val_objs[0].root)
    else:
        val_objs, val_logs = log_objs, logs
        train_ids, val_ids = split_sessions(log_objs, val_sessions)
    val_target = validation_target(val_objs, val_ids, source, val_target)

    # the model's initial weights depend on the seed only (DDP also broadcasts rank 0's)
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)
    # the inputs are subsampled at the backbone's first cell, so they are the pyramid's level 0
    data_kw = dict(source=source, grid=config.grid, seed=seed, input_dl=config.backbone.first_dl)
    if d.enabled and not d.main:
        dist.barrier()  # rank 0 builds the SOGM label and track caches first, so processes never race on them
    train_ds = SOGMDataset(logs, augment=t.augment, sessions=train_ids,
                           augment_config=AugmentConfig(track_dropout=t.track_dropout), **data_kw)
    val_ds = (SOGMDataset(val_logs, augment=False, sessions=val_ids, target_source=val_target, **data_kw)
              if val_ids else None)
    if d.enabled and d.main:
        dist.barrier()
    config = calibrate_neighbor_limits(config, train_ds)  # the same on every rank (same samples)

    if d.main and not resume:
        write_json(config_path, config.to_dict())
        write_json(run / "run.json", {"logs": [str(Path(p).resolve()) for p in logs], "source": source,
                                      "seed": seed, "train_sessions": train_ids, "val_sessions": val_ids,
                                      "val_logs": ([str(Path(p).resolve()) for p in val_logs]
                                                   if separate_val else None),
                                      "val_target": val_target,
                                      "world_size": d.world_size})
    collate = make_collate(config)
    sampler = WeightedEpochSampler(sample_weights(train_ds, t.dynamic_weight), t.steps_per_epoch * t.batch_size,
                                   seed, d.rank, d.world_size)

    model = SOGMNet(config).to(dev)
    if d.enabled and dev.type == "cuda":
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    optimizer = make_optimizer(model, config)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=t.lr_decay)
    amp = amp_settings(dev, t.amp)
    scaler = torch.amp.GradScaler(dev.type, enabled=amp[0] and amp[1] == torch.float16)
    loss_fn = SOGMLoss(config.loss)
    average = WeightAverage(model, t.ema_decay) if t.ema_decay > 0 else None

    epoch, step_in_epoch, global_step, best, elapsed_before = 0, 0, 0, math.inf, 0.0
    if resume:
        ck = load_checkpoint(run / "checkpoints" / "last.pt", dev)
        model.load_state_dict(ck["model"])
        if average is not None:
            average.model.load_state_dict(ck["ema"])
        optimizer.load_state_dict(ck["optimizer"])
        scheduler.load_state_dict(ck["scheduler"])
        scaler.load_state_dict(ck["scaler"])
        epoch, step_in_epoch, global_step, best = ck["epoch"], ck["step_in_epoch"], ck["global_step"], ck["best"]
        elapsed_before = ck.get("elapsed_s", 0.0)
        set_rng_states(ck["rng"][d.rank] if d.rank < len(ck["rng"]) else ck["rng"][0])
        if ck.get("world_size", 1) != d.world_size:
            raise SogmError(f"checkpoint was written by {ck.get('world_size', 1)} processes, resuming with "
                            f"{d.world_size} would not continue exactly", run / "checkpoints" / "last.pt")
    if d.enabled:
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    model.train()

    metrics_log = MetricsLog(run, d.main, global_step if resume else None)
    deadline = time.monotonic() + 60 * max_minutes if max_minutes else None
    stopped = "finished"
    interrupt = StopFlag()

    def checkpoint(name: str = "last.pt") -> None:
        rngs = [None] * d.world_size
        if d.enabled:
            dist.all_gather_object(rngs, rng_states())
        else:
            rngs = [rng_states()]
        if d.main:
            save_checkpoint(run / "checkpoints" / name, model=unwrap(model).state_dict(),
                            ema=None if average is None else average.model.state_dict(),
                            optimizer=optimizer.state_dict(), scheduler=scheduler.state_dict(),
                            scaler=scaler.state_dict(), epoch=epoch, step_in_epoch=step_in_epoch,
                            global_step=global_step, best=best, rng=rngs, world_size=d.world_size,
                            elapsed_s=elapsed_before + time.monotonic() - t0,
                            config=config.to_dict())

    if d.main:
        names = lambda keys: ", ".join(map(Log.short_name, keys)) or "none"  # noqa: E731
        print(f"sogm train: {len(train_ds)} training frames ({names(train_ids)}), "
              f"{len(val_ds) if val_ds else 0} validation frames ({names(val_ids)}), "
              f"preset {config.preset}, device {dev}, {d.world_size} process(es); writing {run}", file=sys.stderr)
    t0 = time.monotonic()
    if max_steps is not None and global_step >= max_steps:
        stopped = "max_steps"
    try:
        while epoch < t.epochs and stopped == "finished":
            sampler.set_epoch(epoch, step_in_epoch * t.batch_size)
            train_ds.set_epoch(epoch)  # augmentations are drawn from (seed, epoch, index)
            loader = DataLoader(train_ds, batch_size=t.batch_size, sampler=sampler, collate_fn=collate,
                                num_workers=workers, drop_last=True,
                                generator=torch.Generator().manual_seed(seed * 7919 + epoch))
            bar = tqdm(loader, total=t.steps_per_epoch, initial=step_in_epoch,
                       desc=f"epoch {epoch + 1}/{t.epochs}", disable=not (progress and d.main), leave=False,
                       dynamic_ncols=True)
            for batch in bar:
                batch = to_device(batch, dev)
                terms = forward_loss(model, loss_fn, batch, amp, loss_generator(seed, global_step, d.rank, dev))
                optimizer.zero_grad(set_to_none=True)
                scaler.scale(terms["total"]).backward()
                scaler.unscale_(optimizer)
                grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
                scaler.step(optimizer)
                scaler.update()
                if average is not None:
                    average.update(model, global_step)
                global_step += 1
                step_in_epoch += 1
                if not torch.isfinite(terms["total"]):
                    raise SogmError(f"loss is not finite at step {global_step}; lower the learning rate", run)
                bar.set_postfix(loss=f"{terms['total'].item():.3f}")
                if global_step % t.log_every == 0 or step_in_epoch == t.steps_per_epoch:
                    metrics_log.log(global_step, epoch, {**{f"train/{k}": terms[k].item() for k in LOSS_KEYS},
                                                         "train/grad_norm": float(grad_norm),
                                                         "train/lr": optimizer.param_groups[0]["lr"],
                                                         "time_s": elapsed_before + time.monotonic() - t0})
                # 1: out of time, 2: interrupted (Ctrl-C / SIGTERM), summed over ranks so that all stop at this step
                late = deadline is not None and time.monotonic() > deadline
                flags = torch.tensor([float(late), float(interrupt.set)])
                if d.enabled:
                    flags = all_reduce_sum(flags.to(dev), d).cpu()
                if flags[1] > 0:
                    stopped = "interrupted"
                elif flags[0] > 0:
                    stopped = "max_minutes"
                elif max_steps is not None and global_step >= max_steps:
                    stopped = "max_steps"
                if stopped != "finished":
                    break
            bar.close()
            if stopped != "finished" and step_in_epoch < t.steps_per_epoch:
                checkpoint()  # mid-epoch: resume picks up at step_in_epoch
                break
            values = {"time_s": elapsed_before + time.monotonic() - t0}
            if val_ds is not None:
                judged = model if average is None else average.model  # what best.pt and prediction will use
                values.update(validate(judged, loss_fn, val_ds, collate, config, d, dev, amp, seed))
            scheduler.step()
            epoch, step_in_epoch = epoch + 1, 0
            metrics_log.log(global_step, epoch, values)
            score = checkpoint_score(values)
            if score < best:
                best = score
                checkpoint("best.pt")
            checkpoint()
            if d.main:
                shown = ", ".join(f"{k} {v:.4f}" for k, v in values.items() if k.startswith("val/") and
                                  ("total" in k or "ap" in k))
                print(f"epoch {epoch}/{t.epochs} step {global_step}: {shown or 'no validation sessions'}",
                      file=sys.stderr)
    finally:
        interrupt.restore()
    metrics_log.close()
    summary = {"run": str(run), "stopped": stopped, "epoch": epoch, "global_step": global_step,
               "best_score": best, "minutes": (elapsed_before + time.monotonic() - t0) / 60,
               "world_size": d.world_size}
    if d.enabled:  # DDP keeps replicas identical; record the evidence
        checksum = sum(p.detach().double().sum().item() for p in model.parameters())
        sums = [None] * d.world_size
        dist.all_gather_object(sums, checksum)
        summary["rank_checksums"] = sums
    if d.main:
        write_json(run / "summary.json", summary)
        print(f"sogm train: {stopped} at epoch {epoch}, step {global_step} after {60 * summary['minutes']:.0f} s; "
              f"checkpoints in {run / 'checkpoints'}", file=sys.stderr)
    if d.enabled:
        dist.barrier()
        dist.destroy_process_group()
    return summary


def validation_target(logs: list[Log], val_ids: list[str], source: str, choice: str) -> str:
    """The label source of the validation targets ("auto": gt where every validation session has it)."""
    from sogm.labels.sogm_labels import source_available

    if choice != "auto":
        return choice
    sessions = [(log, s) for log in logs for s in log.select(val_ids)]
    return "gt" if sessions and all(source_available(log, s, "gt") for log, s in sessions) else source


# ---- command line ------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", help="log folders (with annotation/ or gt/)")
    p.add_argument("--out", required=True, help="run folder (config.json, checkpoints/, metrics.jsonl, tb/)")
    p.add_argument("--preset", default="small", choices=sorted(PRESETS))
    p.add_argument("--config", help="a config.json (e.g. from another run) instead of --preset")
    p.add_argument("--epochs", type=int)
    p.add_argument("--steps-per-epoch", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this long")
    p.add_argument("--max-steps", type=int, help="stop (with a checkpoint) after this many steps in total")
    p.add_argument("--val-sessions", help="comma-separated sessions held out for validation: ID (of every log) or "
                                          "LOG/ID (of one log); default: the last session of the last log; "
                                          "with --val-logs, all")
    p.add_argument("--val-logs", nargs="+", metavar="LOG",
                   help="validate on these logs (worlds never trained on) and train on every session of LOGS")
    p.add_argument("--source", default="annotation", choices=("annotation", "gt"), help="which labels to learn")
    p.add_argument("--val-target", default="auto", choices=("auto", "annotation", "gt"),
                   help="labels of the validation SOGMs that choose best.pt (auto: simulator truth where the "
                        "validation sessions have it, as sogm eval; else --source)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: cuda when available)")
    p.add_argument("--workers", type=int, default=0, help="data loader worker processes (per training process)")
    p.add_argument("--processes", type=int, default=1,
                   help="DistributedDataParallel processes on this machine, sharing its CPU threads (each with "
                        "its own batch, so the effective batch grows); 2 on a 2-core CPU trains ~1.6x the "
                        "samples per second of 1 (benchmarks/RESULTS.md)")
    p.add_argument("--no-progress", action="store_true")


def config_from_args(args) -> SOGMConfig:
    if args.config:
        path = Path(args.config)
        if not path.exists():
            raise SogmError("no such config file", path)
        config = SOGMConfig.from_dict(json.loads(path.read_text()), path)
    else:
        config = preset(args.preset)
    overrides = {k: v for k, v in (("steps_per_epoch", args.steps_per_epoch),
                                   ("batch_size", args.batch_size), ("lr", args.lr)) if v is not None}
    return config.replace(train=overrides) if overrides else config


def run(args) -> int:
    if args.processes < 1:
        raise SogmError(f"--processes must be >= 1, got {args.processes}")
    if args.processes > 1 and "WORLD_SIZE" not in os.environ:
        return run_local_processes(args)
    config = None if args.resume else config_from_args(args)
    val = None if args.val_sessions is None else [s for s in args.val_sessions.split(",") if s]
    train(args.logs, args.out, config, val_sessions=val, val_logs=args.val_logs, source=args.source,
          seed=args.seed, resume=args.resume, device=args.device, max_minutes=args.max_minutes,
          max_steps=args.max_steps, workers=args.workers, progress=not args.no_progress, epochs=args.epochs,
          val_target=args.val_target)
    return 0


def run_local_processes(args) -> int:
    """`--processes N`: what torchrun --standalone --nproc_per_node N does, without torchrun. Each process gets
    an equal share of the intra-op threads: the small network's ops are too small to keep several threads busy,
    so on a CPU several one-thread processes beat one many-thread process."""
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:  # a free port for the process group's rendezvous
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    threads = max(1, torch.get_num_threads() // args.processes)
    try:
        mp.start_processes(_local_process, args=(args, port, threads), nprocs=args.processes, start_method="spawn")
    except mp.ProcessExitedException as e:
        raise SogmError(f"training process {e.error_index} stopped with exit code {e.exit_code} (its message is "
                        f"above)", Path(args.out)) from None
    return 0


def _local_process(rank: int, args, port: int, threads: int) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(args.processes),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(threads)
    try:
        run(args)
    except SogmError as e:
        print(f"sogm train (process {rank}): {e}", file=sys.stderr)
        sys.exit(2)


def main(argv: list[str] | None = None) -> int:
    """Entry point for `python -m sogm.training.train` and scripts/train.py (e.g. under torchrun)."""
    from sogm.cli import main as cli_main

    return cli_main(["train", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
