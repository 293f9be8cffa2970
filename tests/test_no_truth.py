"""A log as a user's robot records it, with no simulator truth, through every stage to the report.

An audit hook sees every file the process opens and every folder it lists: no stage may touch a gt/ path,
neither on a log without truth nor on one that has it (where only scoring may read it).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from sogm.cli import main

TOUCHED: list[str] = []
WATCHING = [False]


def _audit(event: str, args: tuple) -> None:
    if WATCHING[0] and event in ("open", "os.listdir", "os.scandir") and args and isinstance(args[0], (str, Path)):
        if "gt" in Path(args[0]).parts:
            TOUCHED.append(f"{event} {args[0]}")


sys.addaudithook(_audit)  # hooks cannot be removed: it records only while WATCHING


@pytest.fixture()
def watch():
    TOUCHED.clear()
    WATCHING[0] = True
    yield TOUCHED
    WATCHING[0] = False


def sogm(*argv) -> None:
    assert main([str(a) for a in argv]) == 0, f"sogm {argv[0]} failed"


TINY = {"backbone": {"first_features": 8, "num_layers": 2}, "net2d": {"channels": [8, 8, 8], "prop_channels": 8},
        "train": {"batch_size": 1, "steps_per_epoch": 2, "epochs": 1, "val_batches": 2}}


def annotate_and_train(log: Path, tmp_path: Path, steps: int) -> Path:
    """annotate -> sogm-labels -> a tiny run validated on s01_run, s02_run kept for testing -> its calibration."""
    sogm("annotate", log, "--workers", 1, "--quiet")
    sogm("sogm-labels", log)
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps({"preset": "small", **TINY}))
    run = tmp_path / "run"
    sogm("train", log, "--config", config, "--out", run, "--val-sessions", "s01_run", "--test-sessions", "s02_run",
         "--max-steps", steps, "--no-progress")
    sogm("calibrate", run)
    return run


def test_a_log_without_truth_goes_from_import_to_costmaps_and_a_report(tmp_path, watch):
    sim = tmp_path / "sim"
    sogm("simulate", "--out", sim, "--sessions", 3, "--frames", 24, "--seed", 2, "--crowd", "HIGH", "--no-gt",
         "--quiet")
    assert not list(sim.rglob("gt")), "--no-gt leaves no truth behind"
    watch.clear()  # (the simulator wrote its truth before removing it)
    log = tmp_path / "log"
    for s in sorted((sim / "sessions").iterdir()):  # a user's folders of frames
        sogm("import", s / "frames", log, "--session-id", s.name)
    run = annotate_and_train(log, tmp_path, steps=2)
    info = json.loads((run / "run.json").read_text())
    assert info["val_target"] == "annotation" and info["test_sessions"] == ["s02_run"]
    assert json.loads((run / "calibration.json").read_text())["fitted_on"]["target"] == "annotation"
    sogm("predict", run, log, "--session", "s02_run", "--frame", 10)
    sogm("costmap", run, log, "--session", "s02_run", "--poses", "annotation", "--index", 10, "--no-png",
         "--out", tmp_path / "costmaps")
    assert (tmp_path / "costmaps" / "costmap_000010.npz").exists()
    sogm("eval", run, log, "--sessions", "s02_run", "--json", tmp_path / "metrics.json", "--max-frames", 2)
    scored = json.loads((tmp_path / "metrics.json").read_text())
    assert scored["logs"][str(log.resolve())]["target"] == "annotation"  # no truth to score against: the labels
    assert not watch, "stages touched gt/ paths:\n" + "\n".join(watch[:20])


def test_with_truth_present_only_scoring_reads_it(tmp_path, watch):
    log = tmp_path / "log"
    sogm("simulate", "--out", log, "--sessions", 3, "--frames", 16, "--seed", 3, "--quiet")
    watch.clear()  # the simulator writes the truth; from here on nothing may read it but the scoring
    run = annotate_and_train(log, tmp_path, steps=1)
    assert not watch, "selection or calibration read simulator truth:\n" + "\n".join(watch[:20])
    sogm("eval", run, log, "--sessions", "s02_run", "--json", tmp_path / "metrics.json", "--max-frames", 2,
         "--methods", "model")
    assert watch, "scoring reads the truth it is asked to score against"
