"""DistributedDataParallel under torchrun and `sogm train --processes`: 2 gloo processes on the CPU train a tiny run
in step, and both launchers train the same weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from synthetic_sogm_log import make_log
from test_train import tiny_config


def test_torchrun_two_gloo_processes(tmp_path):
    log = make_log(tmp_path / "log", sessions=2, frames=8)
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(tiny_config(batch_size=1).to_dict()))
    run = tmp_path / "run"
    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    args = [str(log.root), "--config", str(cfg), "--source", "gt", "--seed", "3", "--max-steps", "3", "--no-progress",
            "--device", "cpu"]
    cmd = [str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "sogm.cli", "train", *args, "--out", str(run)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["global_step"] == 3
    a, b = summary["rank_checksums"]
    assert a == b  # the replicas hold the same weights after 3 synchronised steps
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=False)
    assert ck["world_size"] == 2 and len(ck["rng"]) == 2
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if "train/total" in x] == [1, 2, 3]  # one writer: rank 0
    assert "2 process(es)" in res.stderr

    # the same run without torchrun: sogm train --processes 2 spawns the process group itself
    run2 = tmp_path / "run2"
    cmd = [sys.executable, "-m", "sogm.cli", "train", *args, "--out", str(run2), "--processes", "2"]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    summary2 = json.loads((run2 / "summary.json").read_text())
    assert summary2["world_size"] == 2 and summary2["rank_checksums"] == summary["rank_checksums"]
    # a failing process ends the command with its message, not a hang
    res = subprocess.run([sys.executable, "-m", "sogm.cli", "train", str(tmp_path / "missing"), "--config", str(cfg),
                          "--out", str(tmp_path / "run3"), "--processes", "2", "--no-progress"], env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode != 0 and "missing" in res.stderr
