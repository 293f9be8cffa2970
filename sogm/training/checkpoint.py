"""Checkpoints: where a run stands, every RNG state, writing last.pt / best.pt, resuming from last.pt and
starting a new run from another's weights.

A checkpoint holds the model, the weight average, optimiser, scheduler, AMP scaler, every process's RNG states
and the position in the epoch, so that a resumed run continues exactly where the checkpoint stopped.
"""

from __future__ import annotations

import json
import math
import random
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from sogm.core.errors import SogmError
from sogm.core.io import atomic_path
from sogm.training.distributed import unwrap
from sogm.training.setup import Trainer


@dataclass
class Progress:
    """Where a run stands: what a checkpoint records beside the weights and the optimiser."""

    epoch: int = 0  # epochs completed
    step_in_epoch: int = 0  # steps of the current epoch completed
    global_step: int = 0
    best: float = math.inf  # best.pt's checkpoint_score
    elapsed_before: float = 0.0  # seconds trained before this process began (by the invocations it resumes)
    t0: float = 0.0  # time.monotonic() when this process began training

    def elapsed(self) -> float:
        return self.elapsed_before + time.monotonic() - self.t0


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


def checkpoint_score(values: dict) -> float:
    """Lower is better: minus the mean validation dynamic AP at 1-4 s (what the model is for; the masked loss
    with its random negatives is a noisy guide), or the validation loss where no AP could be computed."""
    aps = [v for k, v in values.items() if k.startswith("val/dyn_ap_")]
    if aps:
        return -float(np.mean(aps))
    return values.get("val/total", math.inf)


def save_state(tr: Trainer, p: Progress, name: str = "last.pt") -> None:
    """Write checkpoints/NAME (main process) with every process's RNG states; every process must call it."""
    d = tr.d
    rngs = [None] * d.world_size
    if d.enabled:
        dist.all_gather_object(rngs, rng_states())
    else:
        rngs = [rng_states()]
    if d.main:
        save_checkpoint(tr.run / "checkpoints" / name, model=unwrap(tr.model).state_dict(),
                        ema=None if tr.average is None else tr.average.model.state_dict(),
                        optimizer=tr.optimizer.state_dict(), scheduler=tr.scheduler.state_dict(),
                        scaler=tr.scaler.state_dict(), epoch=p.epoch, step_in_epoch=p.step_in_epoch,
                        global_step=p.global_step, best=p.best, rng=rngs, world_size=d.world_size,
                        elapsed_s=p.elapsed(), config=tr.config.to_dict())


def restore(tr: Trainer) -> Progress:
    """Load checkpoints/last.pt into the (not yet DDP-wrapped) trainer; this process's RNG states included."""
    path = tr.run / "checkpoints" / "last.pt"
    ck = load_checkpoint(path, tr.dev)
    tr.model.load_state_dict(ck["model"])
    if tr.average is not None:
        tr.average.model.load_state_dict(ck["ema"])
    tr.optimizer.load_state_dict(ck["optimizer"])
    tr.scheduler.load_state_dict(ck["scheduler"])
    tr.scaler.load_state_dict(ck["scaler"])
    p = Progress(ck["epoch"], ck["step_in_epoch"], ck["global_step"], ck["best"], ck.get("elapsed_s", 0.0))
    d = tr.d
    set_rng_states(ck["rng"][d.rank] if d.rank < len(ck["rng"]) else ck["rng"][0])
    if ck.get("world_size", 1) != d.world_size:
        raise SogmError(f"checkpoint was written by {ck.get('world_size', 1)} processes, resuming with "
                        f"{d.world_size} would not continue exactly", path)
    return p


def best_weights(run_dir: Path) -> tuple[Path, dict, dict, int]:
    """(checkpoint file, weights, config dict, step) of a run's best.pt (else last.pt): the weight average where
    the run kept one, else the live weights."""
    run_dir = Path(run_dir)
    src = next((run_dir / "checkpoints" / n for n in ("best.pt", "last.pt") if (run_dir / "checkpoints" / n).is_file()),
               None)
    if src is None or not (run_dir / "config.json").is_file():
        raise SogmError("not a run folder with config.json and checkpoints/best.pt or last.pt", run_dir)
    ck = load_checkpoint(src, torch.device("cpu"))
    config = json.loads((run_dir / "config.json").read_text())
    return src, ck.get("ema") or ck["model"], config, int(ck.get("global_step") or 0)


def initial_weights(path: str | Path) -> tuple[dict, dict, int]:
    """(weights, config dict, step) to start a run from: a run folder's best weights or a weights file of
    `sogm export` (what `sogm train --init` takes)."""
    path = Path(path)
    if path.is_dir():
        return best_weights(path)[1:]
    if not path.is_file():
        raise SogmError("no such run folder or weights file", path)
    ck = load_checkpoint(path, torch.device("cpu"))
    if not isinstance(ck, dict) or not {"model", "config"} <= ck.keys():
        raise SogmError("not a weights file (it needs the keys model and config: see sogm export)", path)
    return ck["model"], ck["config"], int(ck.get("global_step") or 0)


def start_from(tr: Trainer, state: dict, source: Path) -> None:
    """Load `state` into a new run's network and its weight average (the optimiser starts afresh)."""
    try:
        tr.model.load_state_dict(state)
    except RuntimeError as e:  # another network shape: the message lists the tensors that differ
        raise SogmError(f"these weights do not fit the run's network: {str(e).splitlines()[0]}", source) from None
    if tr.average is not None:
        tr.average.model.load_state_dict(state)


def export_weights(run_dir: Path, out: Path, about: dict | None = None) -> dict:
    """A run's best weights as a file to share (what `sogm run --weights` and `sogm export` take): the weight
    average where the run kept one, else the live weights, the run's config, its step and `about` (where the
    weights come from and how they score). Only tensors, numbers and strings, so that
    torch.load(path, weights_only=True) reads it: no optimiser, no RNG states, nothing to unpickle."""
    src, state, config, step = best_weights(run_dir)
    slim = {"model": {k: v.detach().clone() for k, v in state.items()}, "config": config,
            "global_step": step, "about": json.loads(json.dumps(about or {}))}
    save_checkpoint(Path(out), **slim)
    return {"from": str(src), "global_step": slim["global_step"], "tensors": len(slim["model"])}
