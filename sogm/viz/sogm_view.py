"""Predicted and true SOGMs over time in rerun.

Per frame (timelines "frame" and "stamp", as sogm.viz.log_view) and per SOGM (e.g. "predicted", "target"):
    <entity>/<name>/xyt      Points3D: every cell above `threshold` as a point at (x, y, t * z_per_second) in the
                             sensor frame: dynamic cells of every step coloured by their time (red now -> yellow
                             at 4 s), static cells (permanent blue, movable green) at t = 0 only
    <entity>/<name>/now      Image: the t = 0 grid, channels in the label colours (+y up, +x right)
    <entity>/<name>/future   Image: the dynamic channel's max over the horizon, coloured by the time of the max
`log_run` puts them under world/<session>/robot/sogm, so that they ride along with the robot pose that
sogm.viz.log_view logs for the same frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sogm.core.classes import LABEL_COLORS, Label
from sogm.core.grid import GridConfig
from sogm.data.log import Log
from sogm.evaluation.evaluate import ModelMethod
from sogm.labels.samples import SOGMDataset
from sogm.labels.sogm_labels import source_available
from sogm.learch.cost import LearnedCost
from sogm.viz.cost_view import log_costs

STATIC_COLORS = np.array([LABEL_COLORS[Label.PERMANENT], LABEL_COLORS[Label.MOVABLE]], np.float32)
DYNAMIC_COLOR = np.array(LABEL_COLORS[Label.DYNAMIC], np.float32)


def time_colors(t_frac: np.ndarray) -> np.ndarray:
    """(M,) in [0, 1] -> (M, 3) uint8, red (now) through orange to yellow (end of the horizon)."""
    t = np.clip(t_frac, 0, 1)[:, None]
    return (np.array([230, 40, 40]) * (1 - t) + np.array([250, 230, 60]) * t).astype(np.uint8)


def _as_numpy(a) -> np.ndarray:
    try:
        import torch

        if torch.is_tensor(a):
            a = a.detach().float().cpu().numpy()
    except ImportError:
        pass
    return np.asarray(a, np.float32)


def sogm_to_xyt(sogm: np.ndarray, grid: GridConfig = GridConfig(), threshold: float = 0.1,
                z_per_second: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One SOGM (T, 3, H, W) -> points (M, 3) float32 (x, y, t * z_per_second), colours (M, 3) uint8, and the
    value of each point (M,) float32 (for radii or filtering). Cell (r, c) sits at x = (c - H//2) dl,
    y = (r - H//2) dl."""
    sogm = _as_numpy(sogm)
    n_steps, half = sogm.shape[0], sogm.shape[-1] // 2
    k, r, c = np.nonzero(sogm[:, 2] > threshold)
    dyn_xyz = np.column_stack([(c - half) * grid.dl, (r - half) * grid.dl, k * grid.dt * z_per_second])
    dyn_col = time_colors(k / max(n_steps - 1, 1))
    ch, rs, cs = np.nonzero(sogm[0, :2] > threshold)
    st_xyz = np.column_stack([(cs - half) * grid.dl, (rs - half) * grid.dl, np.zeros(len(cs))])
    st_col = STATIC_COLORS[ch].astype(np.uint8)
    values = np.concatenate([sogm[k, 2, r, c], sogm[0, ch, rs, cs]])
    return (np.concatenate([dyn_xyz, st_xyz]).astype(np.float32), np.concatenate([dyn_col, st_col]),
            values.astype(np.float32))


def sogm_images(sogm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One SOGM (T, 3, H, W) -> (now, future) RGB uint8 images (H, W, 3), flipped so that +y points up."""
    sogm = _as_numpy(sogm)
    now = np.zeros(sogm.shape[-2:] + (3,), np.float32)
    for ch, colour in enumerate([*STATIC_COLORS, DYNAMIC_COLOR]):
        now = np.maximum(now, sogm[0, ch][..., None] * colour)
    dyn = sogm[:, 2]
    when = dyn.argmax(0)
    peak = dyn.max(0)
    future = time_colors(when.ravel() / max(len(dyn) - 1, 1)).reshape(*peak.shape, 3) * peak[..., None]
    return np.flipud(now).astype(np.uint8), np.flipud(future).astype(np.uint8)


def _set_time(rec, frame: int, stamp: float | None) -> None:
    rec.set_time("frame", sequence=int(frame))
    if stamp is not None:  # the same convention as sogm.viz.log_view
        if stamp > 1e8:
            rec.set_time("stamp", timestamp=float(stamp))
        else:
            rec.set_time("stamp", duration=float(stamp))


def log_sogm_sequence(rec, predicted, target=None, grid: GridConfig = GridConfig(), frames=None, stamps=None,
                      entity: str = "sogm", threshold: float = 0.1, z_per_second: float = 1.0,
                      images: bool = True, points: bool = True, cost: LearnedCost | None = None) -> dict:
    """Log predicted (and true) SOGMs of a sequence of frames into a rerun RecordingStream.

    predicted, target: (F, T, 3, H, W) or a single (T, 3, H, W) (numpy or torch); frames: (F,) frame indices
    for the "frame" timeline (default 0..F-1); stamps: (F,) seconds for the "stamp" timeline. cost: a learned
    cost, whose cost of the predicted SOGM is shown beside the hand-set one (<entity>/cost/, sogm.viz.cost_view).
    -> {"frames": F, "points": {name: points logged}}.
    """
    import rerun as rr

    layers = {"predicted": _as_numpy(predicted)}
    if target is not None:
        layers["target"] = _as_numpy(target)
    for name, a in layers.items():
        if a.ndim == 4:
            layers[name] = a[None]
        if layers[name].ndim != 5 or layers[name].shape[2] != 3:
            raise ValueError(f"{name} SOGM must be (F, T, 3, H, W) or (T, 3, H, W), got {a.shape}")
    n = len(layers["predicted"])
    if any(len(a) != n for a in layers.values()):
        raise ValueError("predicted and target hold different numbers of frames")
    frames = np.arange(n) if frames is None else np.asarray(frames)
    counts = {name: 0 for name in layers}
    for f in range(n):
        _set_time(rec, int(frames[f]), None if stamps is None else float(stamps[f]))
        for name, a in layers.items():
            if points:
                xyz, colours, _ = sogm_to_xyt(a[f], grid, threshold, z_per_second)
                rec.log(f"{entity}/{name}/xyt", rr.Points3D(xyz, colors=colours, radii=grid.dl / 2))
                counts[name] += len(xyz)
            if images:
                now, future = sogm_images(a[f])
                rec.log(f"{entity}/{name}/now", rr.Image(now))
                rec.log(f"{entity}/{name}/future", rr.Image(future))
        if cost is not None:
            log_costs(rec, entity, layers["predicted"][f], cost, grid.dl)
    return {"frames": n, "points": counts}


def log_method_on_session(rec, dataset, method, session_id: str, max_frames: int | None = None,
                          entity: str | None = None, batch_size: int = 4, **kwargs) -> dict:
    """Run `method` (samples -> (B, T, 3, H, W)) on up to max_frames evenly spaced frames of one session of a
    SOGMDataset and log its predictions beside the dataset's targets."""
    ids = [k for k, (_, sid, _) in enumerate(dataset.frame_ids()) if sid == session_id]
    if max_frames and len(ids) > max_frames:
        ids = [ids[j] for j in np.unique(np.linspace(0, len(ids) - 1, max_frames).round().astype(int))]
    preds, targets, frames, stamps = [], [], [], []
    for start in range(0, len(ids), batch_size):
        samples = [dataset[k] for k in ids[start:start + batch_size]]
        preds.append(_as_numpy(method(samples)))
        targets.append(np.stack([_as_numpy(s["sogm"]) for s in samples]))
        frames += [s["meta"]["frame"] for s in samples]
        stamps += [s["meta"]["stamp"] for s in samples]
    if not ids:
        return {"frames": 0, "points": {}}
    return log_sogm_sequence(rec, np.concatenate(preds), np.concatenate(targets), dataset.grid, frames, stamps,
                             entity or f"world/{session_id}/robot/sogm", **kwargs)


def log_run(rec, log, run_dir: str | Path, session_ids=None, max_frames: int | None = None,
            cost: LearnedCost | None = None) -> list[dict]:
    """The SOGMs a trained run predicts for each session, beside the true ones (gt where the log has it, else the
    annotation), under world/<session>/robot/sogm (used by `sogm view --run`); with a learned cost, the hand-set
    and the learned cost of the predicted SOGMs beside them."""
    log = log if isinstance(log, Log) else Log(log)
    model = ModelMethod(run_dir)
    shown = []
    for sid in session_ids or log.session_ids():
        source = "annotation" if source_available(log, sid, "annotation") else "gt"
        target = "gt" if source_available(log, sid, "gt") else "annotation"
        ds = SOGMDataset([log], source=source, target_source=target, grid=model.grid, sessions=[sid],
                         input_dl=model.predictor.config.backbone.first_dl)
        shown.append({"session": sid, **log_method_on_session(rec, ds, model, sid, max_frames, cost=cost)})
    return shown
