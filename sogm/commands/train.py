"""`sogm train`: train a SOGM network on annotated (or simulator-truth) logs.

    sogm train LOG... --out RUN [--preset small | --config FILE] [--set section.field=value ...] [--epochs E ...]
    sogm train LOG... --out RUN --processes 2                        (DistributedDataParallel on this machine)
    torchrun --nproc_per_node 2 -m sogm.cli train LOG... --out RUN   (the same, or across nodes; gloo on CPU)
    sogm train LOG... --out RUN --resume [--epochs E]                (continue a run exactly; E extends it)
    sogm train LOG... --out RUN --init EARLIER_RUN                   (start from an earlier run's weights)

The config: --config FILE (configs/*.json, or a run's config.json; sogm.training.config_files), else
--preset; then the shortcuts --lr, --batch-size, --steps-per-epoch, --epochs; then every --set, in order.
A resumed run keeps its own config.json (only --epochs extends it).
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import threading
from pathlib import Path

import torch
import torch.multiprocessing as mp
from tqdm import tqdm

from sogm.core.errors import SogmError
from sogm.core.logs import console_logging
from sogm.model.config import PRESETS, SOGMConfig, preset
from sogm.training.checkpoint import initial_weights
from sogm.training.config_files import apply_sets, load_config
from sogm.training.train import train


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", help="log folders (with annotation/ or gt/)")
    p.add_argument("--out", required=True, help="run folder (config.json, checkpoints/, metrics.jsonl, tb/)")
    p.add_argument("--preset", default="small", choices=sorted(PRESETS),
                   help="the base config (default small); a --config file's \"preset\" key wins")
    p.add_argument("--config", metavar="FILE",
                   help="JSON settings: a preset with changes ({\"preset\": \"small\", \"train\": {\"epochs\": 3}}, "
                        "configs/*.json) or a whole config (a run's config.json)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="change one config field (value read as JSON where it parses), after --config and the "
                        "shortcuts below; repeatable, e.g. --set train.epochs=2 --set grid.dl=0.1")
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
    p.add_argument("--test-sessions", help="comma-separated sessions neither trained nor validated on (kept for "
                                           "reporting; ID or LOG/ID as --val-sessions)")
    p.add_argument("--val-target", default=None, choices=("annotation", "gt"),
                   help="labels of the validation SOGMs that choose best.pt (default: --source; gt, simulator "
                        "truth, is a research option that a user's own logs cannot have)")
    p.add_argument("--init", metavar="RUN_OR_WEIGHTS",
                   help="start from these weights (a run folder's best, or a weights file of sogm export) and, "
                        "without --config, their config: a model of a building's past sessions learning its "
                        "new ones (fresh optimiser and step count; recorded in run.json)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint, with its own config")
    p.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: cuda when available)")
    p.add_argument("--workers", type=int, default=0, help="data loader worker processes (per training process)")
    p.add_argument("--processes", type=int, default=1,
                   help="DistributedDataParallel processes on this machine, sharing its CPU threads (each with "
                        "its own batch, so the effective batch grows); 2 on a 2-core CPU trains ~1.6x the "
                        "samples per second of 1 (benchmarks/RESULTS.md)")
    p.add_argument("--no-progress", action="store_true")


def config_from_args(args) -> SOGMConfig:
    """--config FILE (else --init's config, else --preset), then the shortcuts (--lr, --batch-size,
    --steps-per-epoch, --epochs), then the --set overrides in order."""
    if args.config:
        config = load_config(args.config, args.preset)
    elif args.init:
        config = SOGMConfig.from_dict(initial_weights(args.init)[1], Path(args.init))
    else:
        config = preset(args.preset)
    shortcuts = {k: v for k, v in (("steps_per_epoch", args.steps_per_epoch), ("batch_size", args.batch_size),
                                   ("lr", args.lr), ("epochs", args.epochs)) if v is not None}
    if shortcuts:
        config = config.replace(train=shortcuts)
    return apply_sets(config, args.sets)


def run(args) -> int:
    if args.processes < 1:
        raise SogmError(f"--processes must be >= 1, got {args.processes}")
    if args.processes > 1 and "WORLD_SIZE" not in os.environ:
        if not args.resume:
            config_from_args(args)  # bad settings fail here, once, rather than in every process
        return run_local_processes(args)
    if args.resume:
        config, epochs = None, args.epochs  # the run's own config.json; --epochs extends it
        if (args.config or args.sets) and int(os.environ.get("RANK", "0")) == 0:
            print("sogm train: --resume continues with the run's config.json; --config and --set are not used",
                  file=sys.stderr)
    else:
        config, epochs = config_from_args(args), None  # --epochs is in the config
    val = None if args.val_sessions is None else [s for s in args.val_sessions.split(",") if s]
    test = [s for s in (args.test_sessions or "").split(",") if s]
    train(args.logs, args.out, config, val_sessions=val, val_logs=args.val_logs, source=args.source,
          seed=args.seed, resume=args.resume, device=args.device, max_minutes=args.max_minutes,
          max_steps=args.max_steps, workers=args.workers, progress=not args.no_progress, epochs=epochs,
          val_target=args.val_target, test_sessions=test, init=None if args.resume else args.init)
    return 0


def run_local_processes(args) -> int:
    """`--processes N`: what torchrun --standalone --nproc_per_node N does, without torchrun. Each process gets
    an equal share of the intra-op threads: the small network's ops are too small to keep several threads busy,
    so on a CPU several one-thread processes beat one many-thread process."""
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
    """One of run_local_processes' processes: rank `rank` of the process group, running this command's run."""
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(args.processes),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(threads)
    console_logging()  # a spawned process: the messages shown as in the parent
    tqdm.set_lock(threading.RLock())  # not tqdm's default multiprocessing lock, which os._exit below would leak
    try:
        run(args)
    except SogmError as e:
        print(f"sogm train (process {rank}): {e}", file=sys.stderr)
        sys.exit(2)
    # the run's files are written and closed: skip the interpreter's teardown, where library threads left
    # joinable (gloo's) can abort a process that has finished its work
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
