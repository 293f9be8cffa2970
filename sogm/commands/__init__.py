"""The `sogm` commands: one module per command, each with `add_arguments(parser)` and `run(args) -> int | None`.

The library modules of the stages know nothing of the command line; a command reads its arguments, calls them
and prints. `run_command` is what `sogm` (sogm/cli.py) and the main job (demo.py) call.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from sogm import __version__
from sogm.core.errors import SogmError

# name -> (module, one-line help). One place to see every command; a module is imported only when it runs.
COMMANDS = {
    "simulate": ("sogm.commands.simulate", "simulate a world and write a log with ground truth"),
    "import": ("sogm.commands.import_log", "convert .ply/.pcd/.bin/.npy folders, UTIn3D runs or bags into a log"),
    "view": ("sogm.commands.view", "write a rerun recording of a log, its annotation and SOGMs"),
    "annotate": ("sogm.commands.annotate", "label every point of a log by ray tracing free space"),
    "sogm-labels": ("sogm.commands.sogm_labels", "build and cache SOGM labels from annotated logs"),
    "train": ("sogm.commands.train", "train a SOGM network"),
    "export": ("sogm.commands.export", "write a run's best weights as one small file to share (sogm run --weights)"),
    "eval": ("sogm.commands.eval", "evaluate a trained run against baselines"),
    "predict": ("sogm.commands.predict", "predict SOGMs for a frame window, with latency breakdown"),
    "calibrate": ("sogm.commands.calibrate", "fit a run's forecast to the risk maps' scale on its validation sessions"),
    "costmap": ("sogm.commands.costmap", "turn SOGMs into static and dynamic risk costmaps"),
    "nav": ("sogm.commands.nav", "closed-loop navigation among simulated crowds"),
    "nav-view": ("sogm.commands.nav_view", "replay a navigation episode's trace in rerun"),
    "learch": ("sogm.commands.learch", "learn a planner's cost from demonstrations (dynamic LEARCH)"),
    "rl": ("sogm.commands.rl", "learned navigation policies: PPO training, evaluation, reward search"),
    "demo": ("sogm.commands.demo", "the main job: simulate, annotate, train, evaluate, report"),
    "run": ("sogm.commands.run", "a recording (bags) to costmaps and a nav2 map for ROS tools, in one command"),
}


def add_settings_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    """--config FILE and --set section.field=value over a stage's settings (sogm.core.settings)."""
    parser.add_argument("--config", metavar="FILE", help=f"JSON settings file over the {what} defaults")
    parser.add_argument("--set", action="append", metavar="FIELD=VALUE", default=[],
                        help=f"override one {what} setting, e.g. section.field=value (repeatable; after --config)")


def usage() -> str:
    lines = ["usage: sogm COMMAND [options]   (sogm COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name:<12} {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def run_command(argv: list[str]) -> int:
    """Run `sogm ARGV...`; 2 on bad input (a SogmError, its message printed), 130 when interrupted."""
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0
    if argv[0] == "--version":
        print(__version__)
        return 0
    name = argv[0]
    if name not in COMMANDS:
        print(f"sogm: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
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
