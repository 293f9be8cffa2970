"""One epoch of training: its steps, the reasons to stop early, then validation and the epoch's checkpoints."""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass

import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from sogm.core.errors import SogmError
from sogm.training.checkpoint import Progress, checkpoint_score, save_state
from sogm.training.data import to_device
from sogm.training.distributed import all_reduce_sum
from sogm.training.metrics_log import MetricsLog
from sogm.training.setup import Trainer
from sogm.training.step import LOSS_KEYS, forward_loss, loss_generator
from sogm.training.validation import validate

logger = logging.getLogger(__name__)

FINISHED = "finished"  # why a run stopped that nothing stopped early; while it is the reason, training goes on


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
        # print, not logging: this runs in a signal handler, where logging's locks could deadlock
        print("\nsogm train: stopping after this step (again to abort)", file=sys.stderr)

    def restore(self) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old = {}


@dataclass
class Limits:
    """What stops a run before its last epoch: a deadline, a step count, Ctrl-C / SIGTERM."""

    deadline: float | None  # time.monotonic() after which to stop
    max_steps: int | None
    interrupt: StopFlag


def stop_reason(tr: Trainer, p: Progress, limits: Limits) -> str:
    """Why to stop after this step (FINISHED: go on); the same on every process, which all stop at this step."""
    late = limits.deadline is not None and time.monotonic() > limits.deadline
    flags = torch.tensor([float(late), float(limits.interrupt.set)])
    if tr.d.enabled:  # summed over processes
        flags = all_reduce_sum(flags.to(tr.dev), tr.d).cpu()
    if flags[1] > 0:
        return "interrupted"
    if flags[0] > 0:
        return "max_minutes"
    if limits.max_steps is not None and p.global_step >= limits.max_steps:
        return "max_steps"
    return FINISHED


def train_step(tr: Trainer, batch: dict, step: int) -> tuple[dict, torch.Tensor]:
    """Forward, backward, clip, optimiser and weight-average update of global step `step`: (loss terms, grad norm)."""
    terms = forward_loss(tr.model, tr.loss_fn, batch, tr.amp, loss_generator(tr.seed, step, tr.d.rank, tr.dev))
    tr.optimizer.zero_grad(set_to_none=True)
    tr.scaler.scale(terms["total"]).backward()
    tr.scaler.unscale_(tr.optimizer)
    grad_norm = torch.nn.utils.clip_grad_norm_(tr.model.parameters(), tr.config.train.grad_clip)
    tr.scaler.step(tr.optimizer)
    tr.scaler.update()
    if tr.average is not None:
        tr.average.update(tr.model, step)
    return terms, grad_norm


def train_steps(tr: Trainer, p: Progress, limits: Limits, metrics_log: MetricsLog) -> str:
    """The steps of epoch p.epoch from p.step_in_epoch on, until its end or a stop; returns why it stopped."""
    t = tr.config.train
    tr.sampler.set_epoch(p.epoch, p.step_in_epoch * t.batch_size)
    tr.train_ds.set_epoch(p.epoch)  # augmentations are drawn from (seed, epoch, index)
    loader = DataLoader(tr.train_ds, batch_size=t.batch_size, sampler=tr.sampler, collate_fn=tr.collate,
                        num_workers=tr.workers, drop_last=True,
                        generator=torch.Generator().manual_seed(tr.seed * 7919 + p.epoch))
    bar = tqdm(loader, total=t.steps_per_epoch, initial=p.step_in_epoch, desc=f"epoch {p.epoch + 1}/{t.epochs}",
               disable=not (tr.show_progress and tr.d.main), leave=False, dynamic_ncols=True)
    stopped = FINISHED
    for batch in bar:
        terms, grad_norm = train_step(tr, to_device(batch, tr.dev), p.global_step)
        p.global_step += 1
        p.step_in_epoch += 1
        if not torch.isfinite(terms["total"]):
            raise SogmError(f"loss is not finite at step {p.global_step}; lower the learning rate", tr.run)
        bar.set_postfix(loss=f"{terms['total'].item():.3f}")
        if p.global_step % t.log_every == 0 or p.step_in_epoch == t.steps_per_epoch:
            metrics_log.log(p.global_step, p.epoch, {**{f"train/{k}": terms[k].item() for k in LOSS_KEYS},
                                                     "train/grad_norm": float(grad_norm),
                                                     "train/lr": tr.optimizer.param_groups[0]["lr"],
                                                     "time_s": p.elapsed()})
        stopped = stop_reason(tr, p, limits)
        if stopped != FINISHED:
            break
    bar.close()
    return stopped


def end_epoch(tr: Trainer, p: Progress, metrics_log: MetricsLog) -> None:
    """Validate, step the learning rate, log, and write best.pt (if it scored best) and last.pt."""
    values = {"time_s": p.elapsed()}
    if tr.val_ds is not None:
        judged = tr.model if tr.average is None else tr.average.model  # what best.pt and prediction will use
        values.update(validate(judged, tr.loss_fn, tr.val_ds, tr.collate, tr.config, tr.d, tr.dev, tr.amp, tr.seed))
    tr.scheduler.step()
    p.epoch, p.step_in_epoch = p.epoch + 1, 0
    metrics_log.log(p.global_step, p.epoch, values)
    score = checkpoint_score(values)
    if score < p.best:
        p.best = score
        save_state(tr, p, "best.pt")
    save_state(tr, p)
    if tr.d.main:
        shown = ", ".join(f"{k} {v:.4f}" for k, v in values.items() if k.startswith("val/") and
                          ("total" in k or "ap" in k))
        logger.info(f"epoch {p.epoch}/{tr.config.train.epochs} step {p.global_step}: "
                    f"{shown or 'no validation sessions'}")


def run_epoch(tr: Trainer, p: Progress, limits: Limits, metrics_log: MetricsLog) -> str:
    """Train the rest of epoch p.epoch and, if it got to its end, close it; returns why training stopped
    (FINISHED: nothing stopped it). A stop mid-epoch writes last.pt, from which a resume picks up at p.step_in_epoch."""
    stopped = train_steps(tr, p, limits, metrics_log)
    if stopped != FINISHED and p.step_in_epoch < tr.config.train.steps_per_epoch:
        save_state(tr, p)
        return stopped
    end_epoch(tr, p, metrics_log)
    return stopped
