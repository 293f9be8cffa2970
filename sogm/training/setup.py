"""Everything a training process builds before its first step: the run's config and split, the datasets, the
network with its optimiser, and the DDP wrapper."""

from __future__ import annotations

import dataclasses
import json
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist

from sogm.core.allocator import retain_freed_memory
from sogm.core.errors import SogmError
from sogm.core.io import write_json
from sogm.data.log import Log
from sogm.labels.samples import AugmentConfig, SOGMDataset
from sogm.model.batch import collate_for
from sogm.model.config import SOGMConfig, preset
from sogm.model.losses import SOGMLoss
from sogm.model.network import SOGMNet
from sogm.training.data import calibrate_neighbor_limits, split_sessions, split_worlds, validation_target
from sogm.training.distributed import Dist, setup_distributed
from sogm.training.sampling import WeightedEpochSampler, sample_weights
from sogm.training.step import WeightAverage, amp_settings, make_optimizer


@dataclass(frozen=True)
class RunPlan:
    """What a run trains: its config, seed and labels, and which sessions validate (a resume reads these back)."""

    config: SOGMConfig
    seed: int
    source: str
    val_sessions: list[str] | None
    val_logs: list[str | Path] | None  # a validation world of its own; None: held-out sessions of the logs
    val_target: str | None  # None: the training labels
    test_sessions: list[str] | None = None  # never read: kept for reporting


@dataclass
class Trainer:
    """One training process's run folder, data, network, optimiser and settings (built by `setup`)."""

    run: Path
    d: Dist
    dev: torch.device
    config: SOGMConfig
    seed: int
    train_ids: list[str]
    val_ids: list[str]
    train_ds: SOGMDataset
    val_ds: SOGMDataset | None
    collate: Callable
    sampler: WeightedEpochSampler
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    amp: tuple[bool, torch.dtype]
    scaler: torch.amp.GradScaler
    loss_fn: SOGMLoss
    average: WeightAverage | None
    workers: int
    show_progress: bool


def plan_run(run: Path, config: SOGMConfig | None, d: Dist, *, resume: bool, seed: int, source: str,
             val_sessions, val_logs, val_target: str | None, epochs: int | None,
             test_sessions: list[str] | None = None) -> RunPlan:
    """The plan from the arguments, or on resume from the run's config.json and run.json; `epochs` extends it."""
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
            val_target = info.get("val_target", source)  # a run.json without val_target validated on its source
            test_sessions = info.get("test_sessions")
    elif config is None:
        config = preset("small")
    if epochs is not None and epochs != config.train.epochs:  # extending a run does not change its past
        config = config.replace(train={"epochs": epochs})
        if resume and d.main:
            write_json(config_path, config.to_dict())
    if not resume and (run / "checkpoints" / "last.pt").exists():
        raise SogmError("run already has checkpoints; pass --resume to continue it or choose a new --out", run)
    return RunPlan(config, seed, source, val_sessions, val_logs, val_target, test_sessions)


def choose_sessions(logs: list, plan: RunPlan, run: Path) -> tuple[RunPlan, list[str], list[str], list]:
    """(the plan with its validation labels resolved, training sessions, validation sessions, validation logs)."""
    log_objs = [Log(p) for p in logs]
    if plan.val_logs:
        val_paths = plan.val_logs
        val_objs = [Log(p) for p in val_paths]
        train_ids, val_ids = split_worlds(log_objs, val_objs, plan.val_sessions, run)
        if plan.test_sessions:
            train_ids = split_sessions(log_objs, [], plan.test_sessions)[0]
    else:
        val_objs, val_paths = log_objs, logs
        train_ids, val_ids = split_sessions(log_objs, plan.val_sessions, plan.test_sessions)
    val_target = validation_target(val_objs, val_ids, plan.source, plan.val_target)
    return dataclasses.replace(plan, val_target=val_target), train_ids, val_ids, val_paths


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def build_datasets(logs: list, val_paths: list, train_ids: list[str], val_ids: list[str], plan: RunPlan,
                   d: Dist) -> tuple[SOGMDataset, SOGMDataset | None]:
    config, t = plan.config, plan.config.train
    # the inputs are subsampled at the backbone's first cell, so they are the pyramid's level 0
    data_kw = dict(source=plan.source, grid=config.grid, seed=plan.seed, input_dl=config.backbone.first_dl)
    if d.enabled and not d.main:
        dist.barrier()  # rank 0 builds the SOGM label and track caches first, so processes never race on them
    train_ds = SOGMDataset(logs, augment=t.augment, sessions=train_ids,
                           augment_config=AugmentConfig(track_dropout=t.track_dropout), **data_kw)
    val_ds = (SOGMDataset(val_paths, augment=False, sessions=val_ids, target_source=plan.val_target, **data_kw)
              if val_ids else None)
    if d.enabled and d.main:
        dist.barrier()
    return train_ds, val_ds


def write_run_files(run: Path, config: SOGMConfig, logs: list, plan: RunPlan, train_ids: list[str],
                    val_ids: list[str], world_size: int, init_from: dict | None = None) -> None:
    """config.json (the whole config, neighbour limits included) and run.json (data, seed, split, and the
    weights it started from)."""
    write_json(run / "config.json", config.to_dict())
    write_json(run / "run.json", {"logs": [str(Path(p).resolve()) for p in logs], "source": plan.source,
                                  "seed": plan.seed, "train_sessions": train_ids, "val_sessions": val_ids,
                                  "val_logs": [str(Path(p).resolve()) for p in plan.val_logs] if plan.val_logs
                                  else None,
                                  "val_target": plan.val_target, "test_sessions": plan.test_sessions or [],
                                  "world_size": world_size, "init": init_from})


def build_model(config: SOGMConfig, dev: torch.device, d: Dist) -> dict:
    """The network, its optimiser, scheduler, AMP settings and scaler, loss and weight average (Trainer fields)."""
    t = config.train
    model = SOGMNet(config).to(dev)
    if d.enabled and dev.type == "cuda":
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    optimizer = make_optimizer(model, config)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=t.lr_decay)
    amp = amp_settings(dev, t.amp)
    scaler = torch.amp.GradScaler(dev.type, enabled=amp[0] and amp[1] == torch.float16)
    return dict(model=model, optimizer=optimizer, scheduler=scheduler, amp=amp, scaler=scaler,
                loss_fn=SOGMLoss(config.loss), average=WeightAverage(model, t.ema_decay) if t.ema_decay > 0 else None)


def setup(logs: list, out, config: SOGMConfig | None, *, val_sessions, source: str, seed: int, resume: bool,
          device: str | None, workers: int, progress: bool, epochs: int | None, val_target: str | None,
          val_logs, test_sessions: list[str] | None = None, init_from: dict | None = None) -> Trainer:
    """Join the process group, settle the run's plan, write config.json / run.json (new runs), build the data
    and the network. The arguments are train()'s."""
    run = Path(out)
    d, dev = setup_distributed(device)
    retain_freed_memory()  # pyramids (in forked workers too) and steps reuse their memory instead of faulting it in
    plan = plan_run(run, config, d, resume=resume, seed=seed, source=source, val_sessions=val_sessions,
                    val_logs=val_logs, val_target=val_target, epochs=epochs, test_sessions=test_sessions)
    plan, train_ids, val_ids, val_paths = choose_sessions(logs, plan, run)
    seed_everything(plan.seed)  # the model's initial weights depend on the seed only (DDP also broadcasts rank 0's)
    train_ds, val_ds = build_datasets(logs, val_paths, train_ids, val_ids, plan, d)
    config = calibrate_neighbor_limits(plan.config, train_ds)  # the same on every rank (same samples)
    if d.main and not resume:
        write_run_files(run, config, logs, plan, train_ids, val_ids, d.world_size, init_from)
    t = config.train
    collate = collate_for(config)
    sampler = WeightedEpochSampler(sample_weights(train_ds, t.dynamic_weight), t.steps_per_epoch * t.batch_size,
                                   plan.seed, d.rank, d.world_size)
    return Trainer(run=run, d=d, dev=dev, config=config, seed=plan.seed, train_ids=train_ids, val_ids=val_ids,
                   train_ds=train_ds, val_ds=val_ds, collate=collate, sampler=sampler, workers=workers,
                   show_progress=progress, **build_model(config, dev, d))


def distribute(tr: Trainer) -> None:
    """Wrap the network for DistributedDataParallel (after a resume has loaded its weights) and set train mode."""
    if tr.d.enabled:
        tr.model = torch.nn.parallel.DistributedDataParallel(
            tr.model, device_ids=[tr.dev.index] if tr.dev.type == "cuda" else None)
    tr.model.train()
