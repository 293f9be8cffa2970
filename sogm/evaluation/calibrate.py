"""Fit a run's forecast to the risk maps' probability scale, on validation data.

The risk maps (sogm.costmap.risk) read an SOGM through fixed probabilities taken from the original system:
hysteresis at 0.15-0.2, the high dynamic term above 0.4, lethal cells at 0.5. They suit a sharp forecast. Ours
spreads its mass as it grows uncertain, so half a second ahead the cells a person will occupy often stay under
0.4 and cost the planner little. A calibration maps each horizon step and channel monotonically so that the
score that best separates occupied from free cells on the run's validation sessions (the best F-beta threshold
tau) lands on `anchor` (0.5, the lethal probability):

    p' = p * anchor / tau                                  for p < tau
    p' = anchor + (p - tau) * (1 - anchor) / (1 - tau)     for p >= tau

It is fitted on the run's own validation sessions (run.json), never on the frames or episodes it is judged on.
Being monotone per step, it leaves AP and best F1 unchanged; `sogm eval` scores the raw forecast.
One step's F is noisy where it is low, so the future steps' thresholds are smoothed over `smooth_steps` steps:
by a running median of the per-step thresholds (`smooth="median"`, the default, which every navigation table was
measured with), or as the best F-beta of the window's histograms pooled (`smooth="pooled"`). Where F has two
near-equal peaks the median can land between them, in a valley of F; the pooled threshold is always an optimum.
Where the forecast is weak (far ahead), the best F is reached by calling nearly everything near a person occupied:
at a threshold of 0.02 with 1 % of its cells occupied, which would make most of the room lethal. `min_precision`
raises any threshold whose cells would be less than that share occupied on the validation sessions; at a step
where no threshold reaches it, the threshold goes above every validation score there (nothing lethal).
The file RUN/calibration.json records the checkpoint step it was fitted for; a Predictor ignores a stale one.
"""

from __future__ import annotations

import copy
import json
import warnings
from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError
from sogm.evaluation.evaluate import ModelMethod, accumulate, held_out_dataset
from sogm.inference.calibration import SMOOTHING, Calibration


def smooth_thresholds(thresholds: np.ndarray, window: int) -> np.ndarray:
    """Running median over the future steps (1 ..) of (T, C) thresholds, NaNs ignored; step 0 is kept."""
    out = thresholds.copy()
    if window <= 1 or len(thresholds) < 3:
        return out
    future = thresholds[1:]
    h = window // 2
    with warnings.catch_warnings():  # an all-NaN window (no positives nearby) stays NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        for k in range(len(future)):
            out[1 + k] = np.nanmedian(future[max(0, k - h):k + h + 1], 0)
    return out


def pooled_over_steps(metrics, window: int):
    """A copy of SOGMMetrics `metrics` whose histogram at each future step (1 ..) is the sum over the future steps
    within window // 2 of it; step 0 keeps its own."""
    out = copy.copy(metrics)
    hist = metrics.hist.reshape(metrics.n_steps, -1)
    pooled = hist.copy()
    h = window // 2
    for k in range(1, metrics.n_steps):
        pooled[k] = hist[max(1, k - h):k + h + 1].sum(0)
    out.hist = pooled.reshape(metrics.hist.shape)
    return out


def _validation_data(run: Path, logs, sessions, target: str | None) -> tuple[list, list, str, str]:
    """(logs, sessions, input labels, target labels) to fit on: by default the run's validation sessions, read
    with the run's training labels and scored against the labels that chose its checkpoint (run.json)."""
    info_path = run / "run.json"
    info = json.loads(info_path.read_text()) if info_path.exists() else {}
    if (logs is None or sessions is None) and not info:
        raise SogmError("run has no run.json; pass LOG... and --sessions", run)
    logs = logs or info.get("val_logs") or info["logs"]
    sessions = sessions or info.get("val_sessions")
    if not sessions:
        raise SogmError("the run has no validation sessions; pass --sessions", run)
    source = info.get("source", "annotation")
    return logs, sessions, source, target or info.get("val_target") or source


def fit_calibration(run: str | Path, logs=None, sessions=None, *, checkpoint: str = "best", beta: float = 1.0,
                    anchor: float = 0.5, smooth_steps: int = 5, smooth: str = "median", min_precision: float = 0.0,
                    target: str | None = None, device: str | None = None, batch_size: int = 4,
                    progress: bool = True) -> tuple[Calibration, dict]:
    """Fit on `sessions` of `logs` (default: the run's validation sessions and logs, from run.json), against
    `target` labels (default: those that chose the run's checkpoint, its training labels unless it was trained
    with --val-target gt; "gt", simulator truth, is a research option).

    -> (the calibration, a summary {"sessions", "target", "n_frames", "best_f", "thresholds_raw", ...})."""
    run = Path(run)
    if beta <= 0 or not 0 < anchor < 1 or not 0 <= min_precision < 1:
        raise SogmError(f"need beta > 0, 0 < anchor < 1 and 0 <= min_precision < 1, got {beta}, {anchor}, "
                        f"{min_precision}")
    if smooth not in SMOOTHING:
        raise SogmError(f"smooth must be one of {SMOOTHING}, got {smooth!r}")
    logs, sessions, source, target = _validation_data(run, logs, sessions, target)
    model = ModelMethod(run, device=device, checkpoint=checkpoint)
    grid = model.grid
    dataset, _, _ = held_out_dataset(logs, sessions, grid, model.predictor.config.backbone.first_dl, source, target)
    acc, _, n, _ = accumulate({"model": model}, dataset, batch_size=batch_size, progress=progress, grid=grid)
    metrics = acc["model"]
    best, raw = metrics.best_fbeta(beta)
    if smooth == "pooled":
        thresholds = pooled_over_steps(metrics, smooth_steps).best_fbeta(beta)[1]
    else:
        thresholds = smooth_thresholds(raw, smooth_steps)
    if min_precision > 0:
        thresholds = np.fmax(thresholds, metrics.lowest_threshold_with_precision(min_precision))
    cal = Calibration(thresholds, anchor, beta, model.predictor.checkpoint_step)
    # what the calibrated forecast calls occupied (>= anchor, lethal in the nav2 layers): how much of the true
    # future it covers (recall) and how much of it is right (precision)
    precision, recall = metrics.at_thresholds(cal.thresholds)
    return cal, {"sessions": list(sessions), "target": target, "n_frames": n, "smooth": smooth,
                 "smooth_steps": smooth_steps, "min_precision": min_precision,
                 "best_f": best.tolist(), "thresholds_raw": raw.tolist(),
                 "precision": precision.tolist(), "recall": recall.tolist()}

