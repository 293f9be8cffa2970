"""A run's calibration: its forecast mapped, per horizon step and channel, onto the risk maps' scale.

Fitted by sogm.evaluation.calibrate (`sogm calibrate`), read here by the Predictor. The mapping, with tau the
threshold fitted for a step and `anchor` the probability it lands on:

    p' = p * anchor / tau                                  for p < tau
    p' = anchor + (p - tau) * (1 - anchor) / (1 - tau)     for p >= tau

The file RUN/calibration.json records the checkpoint step it was fitted for; a Predictor ignores a stale one.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError

logger = logging.getLogger(__name__)

CALIBRATION_FILE = "calibration.json"
SMOOTHING = ("median", "pooled")


@dataclass(frozen=True)
class Calibration:
    """thresholds (T, C): the score mapped to `anchor` per step and channel (NaN: that step is left as is)."""

    thresholds: np.ndarray
    anchor: float = 0.5
    beta: float = 1.0
    checkpoint_step: int | None = None

    def apply(self, sogm: np.ndarray) -> np.ndarray:
        """(T, C, H, W) or (B, T, C, H, W) probabilities -> calibrated probabilities, same shape, float32."""
        p = np.asarray(sogm, np.float32)
        t, c = self.thresholds.shape
        if p.shape[-4:-2] != (t, c):
            raise SogmError(f"calibration is for {t} steps x {c} channels; the SOGM has shape {p.shape}")
        tau = np.nan_to_num(self.thresholds, nan=self.anchor).clip(1e-3, 1 - 1e-3).astype(np.float32)[..., None, None]
        a = np.float32(self.anchor)
        below = p * (a / tau)
        above = a + (p - tau) * ((1 - a) / (1 - tau))
        return np.where(p < tau, below, above).clip(0.0, 1.0).astype(np.float32)

    def to_dict(self) -> dict:
        return {"thresholds": [[None if v != v else float(v) for v in row] for row in self.thresholds],
                "anchor": self.anchor, "beta": self.beta, "checkpoint_step": self.checkpoint_step}

    @classmethod
    def from_dict(cls, d: dict, where=None) -> "Calibration":
        try:
            th = np.array([[np.nan if v is None else float(v) for v in row] for row in d["thresholds"]], float)
            anchor = float(d.get("anchor", 0.5))
        except (KeyError, TypeError, ValueError) as e:
            raise SogmError(f"not a calibration file ({e})", where) from None
        # a threshold of 0 is fine: at that step the best F called every cell occupied (apply clips it)
        if th.ndim != 2 or not 0 < anchor < 1 or (np.isfinite(th) & ((th < 0) | (th > 1))).any():
            raise SogmError("calibration needs (steps, channels) thresholds in [0, 1] and 0 < anchor < 1", where)
        step = d.get("checkpoint_step")
        return cls(th, anchor, float(d.get("beta", 1.0)), None if step is None else int(step))


def load_calibration(run: str | Path, checkpoint_step: int | None = None) -> Calibration | None:
    """RUN/calibration.json, or None where there is none or it was fitted for another checkpoint step."""
    path = Path(run) / CALIBRATION_FILE
    if not path.exists():
        return None
    try:
        cal = Calibration.from_dict(json.loads(path.read_text()), path)
    except json.JSONDecodeError as e:
        raise SogmError(f"cannot parse calibration: {e}", path) from None
    if checkpoint_step is not None and cal.checkpoint_step is not None and cal.checkpoint_step != checkpoint_step:
        logger.warning(f"calibration: {path} was fitted for step {cal.checkpoint_step}, the checkpoint is at step "
                       f"{checkpoint_step}; ignored (rerun `sogm calibrate`)")
        return None
    return cal


