"""Training a SOGM network on annotated (or simulator-truth) logs: `train()`, which `sogm train` calls.

A run directory holds config.json, run.json, checkpoints/{last,best}.pt, metrics.jsonl, summary.json and tb/
(TensorBoard). Under torchrun (`torchrun --nproc_per_node 2 -m sogm.cli train ...`) or `sogm train --processes N`
it trains with DistributedDataParallel (nccl on CUDA, gloo on CPU), rank 0 writing the files.
Training is deterministic for a seed, and `resume` continues exactly where the last checkpoint stopped:
the checkpoint holds the model, optimiser, scheduler, AMP scaler, every RNG state and the position in the
epoch; the sampler draws each epoch's frames from (seed, epoch) alone, and the loss draws its random
negatives from (seed, step, rank), so an interrupted run and an uninterrupted one end with the same weights.

The pieces: setup.py builds a process's Trainer (config, data, network, optimiser), checkpoint.py writes and
restores checkpoints, epoch.py runs an epoch's steps and closes it with validation (validation.py).
"""

from __future__ import annotations

import gc
import logging
import time
from pathlib import Path

import torch.distributed as dist

from sogm.core.io import write_json
from sogm.data.log import Log
from sogm.model.config import SOGMConfig
from sogm.training.checkpoint import Progress, initial_weights, restore, start_from
from sogm.training.distributed import unwrap
from sogm.training.epoch import FINISHED, Limits, StopFlag, run_epoch
from sogm.training.metrics_log import MetricsLog
from sogm.training.setup import Trainer, distribute, setup

logger = logging.getLogger(__name__)


def train(logs: list[str | Path], out: str | Path, config: SOGMConfig | None = None, *, val_sessions=None,
          source: str = "annotation", seed: int = 0, resume: bool = False, device: str | None = None,
          max_minutes: float | None = None, max_steps: int | None = None, workers: int = 0,
          progress: bool = True, epochs: int | None = None, val_target: str | None = None,
          val_logs: list[str | Path] | None = None, test_sessions: list[str] | None = None,
          init: str | Path | None = None) -> dict:
    """Train (or resume) a run in `out`; returns a summary dict. See the module docstring.

    val_target: labels of the validation SOGMs, which pick best.pt: None takes `source` (the labels a user's
    own logs have); "gt" (simulator truth) is a research option, named wherever a result uses it.
    test_sessions: sessions neither trained nor validated on, kept for reporting (recorded in run.json).
    val_logs: validate on these logs (val_sessions of them, default all) and train on every session of `logs`.
    A world never trained on judges checkpoints as other unseen worlds will; a held-out session of a training
    world shares its walls and furniture with the training sessions, and rewards fitting them.
    init: start from these weights (a run folder or a weights file of `sogm export`) and, where `config` is None,
    their config: a model of a building's past sessions learning its new ones. A resume ignores it (the run's
    checkpoint has the weights)."""
    state = None
    if init is not None and not resume:
        state, init_config, init_step = initial_weights(init)
        config = config or SOGMConfig.from_dict(init_config)
    tr = setup(logs, out, config, val_sessions=val_sessions, source=source, seed=seed, resume=resume,
               device=device, workers=workers, progress=progress, epochs=epochs, val_target=val_target,
               val_logs=val_logs, test_sessions=test_sessions,
               init_from=None if state is None else {"from": str(Path(init).resolve()), "step": init_step})
    if state is not None:
        start_from(tr, state, Path(init))
    p = restore(tr) if resume else Progress()
    distribute(tr)
    metrics_log = MetricsLog(tr.run, tr.d.main, p.global_step if resume else None)
    limits = Limits(time.monotonic() + 60 * max_minutes if max_minutes else None, max_steps, StopFlag())
    try:
        announce(tr)
        p.t0 = time.monotonic()
        stopped = "max_steps" if max_steps is not None and p.global_step >= max_steps else FINISHED
        while p.epoch < tr.config.train.epochs and stopped == FINISHED:
            stopped = run_epoch(tr, p, limits, metrics_log)
    finally:
        limits.interrupt.restore()
    metrics_log.close()
    return finish(tr, p, stopped)


def announce(tr: Trainer) -> None:
    if tr.d.main:
        names = lambda keys: ", ".join(map(Log.short_name, keys)) or "none"  # noqa: E731
        logger.info(f"sogm train: {len(tr.train_ds)} training frames ({names(tr.train_ids)}), "
                    f"{len(tr.val_ds) if tr.val_ds else 0} validation frames ({names(tr.val_ids)}), "
                    f"preset {tr.config.preset}, device {tr.dev}, {tr.d.world_size} process(es); writing {tr.run}")


def finish(tr: Trainer, p: Progress, stopped: str) -> dict:
    """summary.json (main process) and the summary; leaves the process group."""
    d = tr.d
    summary = {"run": str(tr.run), "stopped": stopped, "epoch": p.epoch, "global_step": p.global_step,
               "best_score": p.best, "minutes": p.elapsed() / 60, "world_size": d.world_size}
    if d.enabled:  # DDP keeps replicas identical; record the evidence
        checksum = sum(q.detach().double().sum().item() for q in tr.model.parameters())
        sums = [None] * d.world_size
        dist.all_gather_object(sums, checksum)
        summary["rank_checksums"] = sums
    if d.main:
        write_json(tr.run / "summary.json", summary)
        logger.info(f"sogm train: {stopped} at epoch {p.epoch}, step {p.global_step} after "
                    f"{60 * summary['minutes']:.0f} s; checkpoints in {tr.run / 'checkpoints'}")
    if d.enabled:
        dist.barrier()
        # the DDP wrapper holds the gloo group and its threads: freed now, not at interpreter exit, where a
        # still-joinable thread aborts the process ("terminate called without an active exception")
        tr.model = unwrap(tr.model)
        gc.collect()
        dist.destroy_process_group()
    return summary
