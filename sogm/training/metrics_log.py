"""metrics.jsonl and TensorBoard: what a run logs, written by the main process only."""

from __future__ import annotations

import json
from pathlib import Path

from sogm.core.io import write_text


class MetricsLog:
    """metrics.jsonl + TensorBoard, on the main process only. On resume, lines after the checkpoint are dropped."""

    def __init__(self, run: Path, enabled: bool, resume_step: int | None):
        self.enabled = enabled
        self.path = run / "metrics.jsonl"
        self.writer = None
        if not enabled:
            return
        if resume_step is not None and self.path.exists():
            kept = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("step", 0) <= resume_step]
            write_text(self.path, "".join(k + "\n" for k in kept))
        elif self.path.exists():
            self.path.unlink()
        from torch.utils.tensorboard import SummaryWriter  # tensorboard is slow to import: only where a run logs

        self.writer = SummaryWriter(str(run / "tb"), purge_step=resume_step)

    def log(self, step: int, epoch: int, values: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps({"step": step, "epoch": epoch, **values}) + "\n")
        for k, v in values.items():
            if isinstance(v, (int, float)):
                self.writer.add_scalar(k, v, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
