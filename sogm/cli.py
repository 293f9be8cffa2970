"""The `sogm` command. Each subcommand lives in its own module, imported only when it runs.

A command module provides `add_arguments(parser)` and `run(args) -> int | None`.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from sogm.core.errors import SogmError

# name -> (module, one-line help). One place to see every command.
COMMANDS = {
    "simulate": ("sogm.commands.simulate", "simulate a world and write a log with ground truth"),
    "import": ("sogm.importers", "convert .ply/.pcd/.bin folders, UTIn3D runs or bags into a log"),
    "view": ("sogm.commands.view", "write a rerun recording of a log, its annotation and SOGMs"),
    "annotate": ("sogm.commands.annotate", "label every point of a log by ray tracing free space"),
    "sogm-labels": ("sogm.labels.sogm_labels", "build and cache SOGM labels from annotated logs"),
    "train": ("sogm.training.train", "train a SOGM network"),
    "eval": ("sogm.evaluation.evaluate", "evaluate a trained run against baselines"),
    "predict": ("sogm.inference.predict", "predict SOGMs for a frame window, with latency breakdown"),
    "calibrate": ("sogm.inference.calibration", "fit a run's forecast to the risk maps' scale on its validation sessions"),
    "costmap": ("sogm.commands.costmap", "turn SOGMs into static and dynamic risk costmaps"),
    "nav": ("sogm.navigation.nav", "closed-loop navigation among simulated crowds"),
    "demo": ("sogm.commands.demo", "the main job: simulate, annotate, train, evaluate, report"),
}


def _usage() -> str:
    lines = ["usage: sogm COMMAND [options]   (sogm COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name:<12} {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] == "--version":
        from sogm import __version__

        print(__version__)
        return 0
    name = argv[0]
    if name not in COMMANDS:
        print(f"sogm: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, help_ = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"sogm {name}", description=help_)
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except SogmError as e:
        print(f"sogm {name}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sogm {name}: interrupted; finished work is kept, rerun to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
