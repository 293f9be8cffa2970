"""What a run trains and validates on: the session split, the validation labels, batches and their device."""

from __future__ import annotations

import numpy as np
import torch

from sogm.core.errors import SogmError
from sogm.data.log import Log
from sogm.labels.sogm_labels import source_available
from sogm.model.config import SOGMConfig
from sogm.model.kpconv import neighbor_limits_from_data


def split_sessions(logs: list[Log], val_sessions: list[str] | None,
                   test_sessions: list[str] | None = None) -> tuple[list[str], list[str]]:
    """(training sessions, validation sessions), as Log.select reads them. val_sessions: "ID" holds out that
    session of every log, "LOG/ID" one log's; default: the last session of the last log that is not a test
    session. test_sessions: read by neither (they are for reporting only)."""
    test = {lg.session_key(s) for lg in logs for s in lg.select(test_sessions or [])}
    unknown = [v for v in test_sessions or [] if not any(lg.select([v]) for lg in logs)]
    if unknown:
        raise SogmError(f"unknown test session(s) {unknown}", logs[0].root)
    keys = [lg.session_key(s) for lg in logs for s in lg.session_ids() if lg.session_key(s) not in test]
    if not keys:
        raise SogmError("the logs hold no sessions", logs[0].root / "sessions")
    if val_sessions is None:
        val_sessions = [keys[-1]] if len(keys) > 1 else []
    unknown = [v for v in val_sessions if not any(lg.select([v]) for lg in logs)]
    if unknown:
        have = sorted({s for lg in logs for s in lg.session_ids()})
        raise SogmError(f"unknown validation session(s) {unknown} (have: {', '.join(have)})", logs[0].root)
    held = {lg.session_key(s) for lg in logs for s in lg.select(val_sessions)}
    if held & test:
        raise SogmError(f"session(s) {sorted(held & test)} are both validation and test sessions", logs[0].root)
    train = [k for k in keys if k not in held]
    if not train:
        raise SogmError("every session is held out for validation; nothing left to train on", logs[0].root)
    return train, list(val_sessions)


def split_worlds(logs: list[Log], val_logs: list[Log], val_sessions: list[str] | None,
                 run) -> tuple[list[str], list[str]]:
    """(training sessions, validation sessions) with a validation world of its own: every session of `logs`
    trains, `val_sessions` of `val_logs` (default: all of them) validate."""
    shared = sorted({str(v.root.resolve()) for v in val_logs} & {str(v.root.resolve()) for v in logs})
    if shared:
        raise SogmError(f"validation log(s) {shared} are also training logs", run)
    train_ids, _ = split_sessions(logs, [])
    have = sorted({sid for v in val_logs for sid in v.session_ids()})
    val_ids = list(val_sessions or have)
    if not val_ids or any(not any(v.select([s]) for v in val_logs) for s in val_ids):
        raise SogmError(f"validation sessions {val_ids} not all in the validation logs (have: {have})",
                        val_logs[0].root)
    return train_ids, val_ids


def validation_target(logs: list[Log], val_ids: list[str], source: str, choice: str | None) -> str:
    """The label source of the validation targets that choose best.pt: the training labels (`source`) unless
    asked otherwise. Simulator truth ("gt") is a research option: a user's logs have none."""
    choice = choice or source
    missing = [s for log in logs for s in log.select(val_ids) if not source_available(log, s, choice)]
    if missing:
        raise SogmError(f"validation session(s) {missing} have no {choice!r} labels", logs[0].root)
    return choice


def calibrate_neighbor_limits(config: SOGMConfig, dataset, n_samples: int = 8) -> SOGMConfig:
    """Fill config.backbone.neighbor_limits from a few evenly spaced samples (uncapped matrices cost memory and
    time: the widest row sets the width of the whole matrix). A no-op when set already or disabled."""
    b = config.backbone
    if b.neighbor_limits is not None or b.neighbor_percentile is None:
        return config
    picks = np.linspace(0, len(dataset) - 1, min(n_samples, len(dataset))).round().astype(int)
    samples = []
    for k in picks:
        pts = dataset[int(k)]["points"]
        samples.append((pts, torch.tensor([len(pts)])))
    limits = neighbor_limits_from_data(samples, b.num_layers, b.first_dl, b.conv_radius, b.neighbor_percentile)
    return config.replace(backbone={"neighbor_limits": tuple(int(x) for x in limits)})


def to_device(batch: dict, device: torch.device) -> dict:
    out = dict(batch)
    for k in ("features", "labels3d", "occupancy", "sogm", "future_valid", "points", "lengths"):
        if k in out:
            out[k] = out[k].to(device, non_blocking=True)
    out["pyramid"] = batch["pyramid"].to(device)
    return out
