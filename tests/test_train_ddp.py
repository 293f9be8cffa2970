"""DistributedDataParallel under torchrun: 2 gloo processes on the CPU train a tiny run in step."""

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
    cmd = [str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "sogm.train", str(log.root), "--config",
           str(cfg), "--out", str(run), "--source", "gt", "--seed", "3", "--max-steps", "3", "--no-progress",
           "--device", "cpu"]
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
