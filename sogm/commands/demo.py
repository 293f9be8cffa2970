"""The main job: simulate -> annotate -> SOGM labels -> train `small` -> evaluate -> calibrate -> costmaps ->
navigation -> report.

Every stage writes a marker under OUT/.stages/ when it finishes, so a rerun resumes at the first
unfinished stage (stages that resume internally, like annotation and training, also pick up midway).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from sogm.commands import run_command
from sogm.commands.stages import Stages
from sogm.core.errors import SogmError
from sogm.core.io import write_json, write_text
from sogm.data.log import Log
from sogm.evaluation.metrics import MIN_BLOCKS
from sogm.simulator.crowd import BEHAVIOURS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sessions", type=int, default=4, help="simulated sessions (1 mapping + runs)")
    p.add_argument("--frames", type=int, default=150, help="frames per session")
    p.add_argument("--crowd", default="MEDIUM", choices=["LOW", "MEDIUM", "HIGH"])
    p.add_argument("--crowd-behaviour", default="intent", choices=BEHAVIOURS,
                   help="people with the building's routines (default), or random goals; in the log and the episodes")
    p.add_argument("--train-minutes", type=float, default=15.0, help="training time budget")
    p.add_argument("--nav-episodes", type=int, default=4, help="navigation episodes per predictor")
    p.add_argument("--fast", action="store_true", help="tiny end-to-end run for CI (a few minutes)")


def training_processes(run_dir: Path) -> int:
    """2 on a CPU with 2 threads or more, else 1: the `small` network's ops are too small to keep two threads
    busy, so two one-thread processes train 1.6x the samples per second of one two-thread process
    (benchmarks/training.py); a GPU trains in one. A run being resumed keeps the count it started with (an
    exact resume needs it)."""
    started = run_dir / "run.json"
    if started.exists():
        return int(json.loads(started.read_text()).get("world_size", 1))
    return 2 if not torch.cuda.is_available() and torch.get_num_threads() >= 2 else 1


def run(args) -> int:
    if args.sessions < 3:
        raise SogmError(f"--sessions must be >= 3 (training, validation and test sessions), got {args.sessions}")
    if args.fast:
        args.sessions, args.frames = min(args.sessions, 3), min(args.frames, 40)
        args.train_minutes, args.nav_episodes = min(args.train_minutes, 1.5), min(args.nav_episodes, 1)
    out: Path = args.out
    log_dir, run_dir, report = out / "log", out / "train", out / "report"
    report.mkdir(parents=True, exist_ok=True)
    summary: dict = {"args": {k: str(v) for k, v in vars(args).items()}}

    def sogm(*argv) -> None:
        rc = run_command([str(a) for a in argv])
        if rc != 0:
            raise SogmError(f"stage 'sogm {argv[0]}' failed with exit code {rc}", out)

    def simulate():
        sogm("simulate", "--out", log_dir, "--sessions", args.sessions, "--frames", args.frames,
             "--seed", args.seed, "--crowd", args.crowd, "--crowd-behaviour", args.crowd_behaviour)

    def sogm_labels():
        # annotation SOGMs are what the network learns; gt SOGMs (simulator only) are the evaluation target
        sogm("sogm-labels", log_dir, "--source", "annotation")
        if any(s.has_gt() for s in Log(log_dir).sessions()):
            sogm("sogm-labels", log_dir, "--source", "gt")

    def validation() -> str:
        # chooses best.pt and fits the calibration, on the annotation's labels: no simulator truth
        return Log(log_dir).session_ids()[-2]

    def test() -> str:
        # neither trained nor validated on: the session the report scores
        return Log(log_dir).session_ids()[-1]

    def train():
        resume = ["--resume"] if (run_dir / "config.json").exists() else []
        sogm("train", log_dir, "--preset", "small", "--out", run_dir, "--max-minutes", args.train_minutes,
             "--val-sessions", validation(), "--test-sessions", test(), "--seed", args.seed,
             "--processes", training_processes(run_dir), *resume)

    def evaluate():
        sogm("eval", run_dir, log_dir, "--sessions", test(), "--json", report / "metrics.json",
             "--png", report / "ap_vs_horizon.png", *(["--max-frames", 12] if args.fast else []))

    def costmaps():
        sid = test()
        n = len(Log(log_dir).session(sid))
        sogm("costmap", run_dir, log_dir, "--session", sid, "--poses", "annotation",
             "--index", n // 3, n // 2, "--out", report / "costmaps")

    def navigate():
        sogm("nav", "--episodes", args.nav_episodes, "--predictor", "nopreds", "linsogm", "deepsogm", "gtsogm",
             "--run", run_dir, "--out", report / "nav", "--seed", 1000 + args.seed,
             "--set", f"crowd_behaviour={args.crowd_behaviour}",
             *(["--time-limit", 12, "--crowd", "LOW"] if args.fast else []))

    def render():
        sogm("view", log_dir, "--out", report / "demo.rrd", "--run", run_dir, "--max-frames", 8 if args.fast else 40,
             "--png", report / "overview.png")

    stage_list = [("simulate", simulate), ("annotate", lambda: sogm("annotate", log_dir, "--workers", 2)),
                  ("sogm_labels", sogm_labels),
                  ("train", train), ("evaluate", evaluate),
                  ("calibrate", lambda: sogm("calibrate", run_dir)),  # on the run's validation session
                  ("costmaps", costmaps),
                  ("navigate", navigate), ("render", render)]
    stages = Stages(out, "demo", [name for name, _ in stage_list])
    for name, fn in stage_list:
        stages.run(name, fn)
        summary.setdefault("stages", {})[name] = (stages.dir / name).read_text().strip()

    summary["split"] = {"train": Log(log_dir).session_ids()[:-2], "validation": validation(), "test": test()}
    write_json(report / "summary.json", summary)
    write_text(report / "SUMMARY.md", _summary_markdown(report, summary["split"]))
    print(f"[demo] report in {report}")
    return 0


def _summary_markdown(report: Path, split: dict) -> str:
    lines = ["# sogm demo report", "",
             f"Trained on {', '.join(split['train'])}; best.pt chosen and the forecast calibrated on "
             f"{split['validation']} (against the annotation's labels, no simulator truth); scored on "
             f"{split['test']}, a session used for nothing else, against the simulator's truth.", ""]
    metrics = report / "metrics.json"
    if metrics.exists():
        m = json.loads(metrics.read_text())
        lines += [f"## Dynamic AP (test session {split['test']})", "",
                  "| method | 1 s | 2 s | 3 s | 4 s | mean 0.1-4 s |",
                  "|---|---|---|---|---|---|"]
        for method, chans in m.get("methods", {}).items():
            s = chans.get("dynamic", {}).get("summary", {}).get("ap", {})
            if s:
                cells = [s.get(k) for k in ("1s", "2s", "3s", "4s", "mean")]
                lines.append(f"| {method} | " + " | ".join("n/a" if v is None else f"{v:.3f}" for v in cells) + " |")
        lines.append("")
        if check := m.get("model_vs_baselines"):
            names = check["baselines"]
            names = " and ".join(names) if len(names) < 3 else ", ".join(names[:-1]) + " and " + names[-1]
            sure, i = "", check.get("interval")
            if i and i["blocks"] < MIN_BLOCKS:
                sure = (f" Too few blocks of {i['block_s']:g} s to say how sure ({i['blocks']}, {MIN_BLOCKS} "
                        "needed).")
            elif i:
                sure = (f" Its lead is sure (95 % interval above zero, {i['blocks']} blocks of {i['block_s']:g} s) at "
                        f"{len(check['surely_ahead_s'])} of them, and its deficit at {len(check['surely_behind_s'])}.")
            if check["ahead"] == 0:
                verdict = f"The model is behind at least one of {names} at every one of the {check['steps']} steps"
            else:
                verdict = f"The model is ahead of {names} at {check['ahead']} of the {check['steps']} steps"
            lines += [f"{verdict} from 1 to 4 s.{sure}", ""]
    nav = report / "nav" / "table.md"
    if nav.exists():
        lines += ["## Navigation", "", nav.read_text(), ""]
    lines += ["Files: overview.png, ap_vs_horizon.png, metrics.json, costmaps/, nav/, demo.rrd", ""]
    return "\n".join(lines)
