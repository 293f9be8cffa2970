"""`sogm eval RUN LOG... --json FILE`: score a run's forecast and the baselines on held-out sessions."""

from __future__ import annotations

import argparse
from pathlib import Path

from sogm.core.io import write_json
from sogm.evaluation.evaluate import evaluate_run, format_table, plot_ap


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help='a training run folder, or "none" for the baselines only')
    parser.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    parser.add_argument("--json", type=Path, required=True, help="write the metrics here")
    parser.add_argument("--png", type=Path, default=None, help="plot AP vs horizon per method here")
    parser.add_argument("--sessions", nargs="*", default=None, help="held-out session ids (default: all)")
    parser.add_argument("--methods", nargs="*", default=None,
                        help="subset of: model model_present model_own model_tracked static constant_velocity "
                             "tracked_velocity annotation_ceiling")
    parser.add_argument("--input-source", choices=("auto", "annotation", "gt"), default="auto")
    parser.add_argument("--target-source", choices=("auto", "annotation", "gt"), default="auto")
    parser.add_argument("--baselines", type=Path, default=None, metavar="EARLIER.json",
                        help="take the methods this evaluation lacks (static, constant_velocity, ...) from an "
                             "earlier evaluation JSON of the same frames, e.g. with --methods model")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--max-frames", type=int, default=None, help="evenly spaced subset of the frames")
    parser.add_argument("--block-s", type=float, default=4.0,
                        help="seconds of a session per bootstrap block for the interval of the model's lead over "
                             "the baselines (default: the 4 s horizon, over which frames share their future; "
                             "0: no interval)")
    parser.add_argument("--device", default=None)
    parser.add_argument("--checkpoint", default="best", choices=("best", "last"),
                        help="which checkpoint of the run (best = highest validation dynamic AP)")
    parser.add_argument("--weights", default="auto", choices=("auto", "ema", "live"),
                        help="the checkpoint's moving average of the weights (auto: where it has one) or the "
                             "live weights")


def run(args: argparse.Namespace) -> int:
    run_dir = None if str(args.run).lower() == "none" else args.run
    results = evaluate_run(run_dir, args.logs, args.sessions, methods=args.methods, input_source=args.input_source,
                           target_source=args.target_source, baselines=args.baselines,
                           batch_size=args.batch_size, max_frames=args.max_frames, block_s=args.block_s,
                           device=args.device, checkpoint=args.checkpoint, weights=args.weights)
    write_json(args.json, results)
    print(format_table(results))
    print(f"eval: {results['n_frames']} frames, metrics -> {args.json}")
    if args.png:
        plot_ap(results, args.png, title=f"AP vs horizon ({results['n_frames']} frames)")
        print(f"eval: plot -> {args.png}")
    return 0
