"""`sogm eval RUN LOG... --json OUT [--png PLOT]`: a trained run and the baselines, scored on the same frames.

Target: the SOGM built from simulator truth where the log has gt/ (so annotation errors count against every
method), else the annotation-derived SOGM. Inputs (points, poses, the input-frame labels the baselines use):
the annotation where the log is annotated, else simulator truth (only for logs that were never annotated).
Methods: the run's model (sogm.inference.predict.Predictor; RUN = "none" scores the baselines only), the model's own
present repeated over the horizon (model_present: what its forecast adds to its perception), with
net2d.tracker_prior the network's own forecast before its blend with the tracker's (model_own), static world,
constant velocity, the navigator's tracker run over the session and extrapolated (tracked_velocity), the larger
of the model's and the tracker's dynamic forecast per cell (model_tracked: the navigator's DeepLinSOGM), and the
annotation-derived future SOGM (the ceiling; only on annotated logs).

The JSON: {"methods": {method: {channel: {"ap" | "soft_iou" | "best_f1" | "mse": [value per step 0 .. 40],
"n_positive": [...], "summary": {metric: {"1s", "2s", "3s", "4s", "mean"}}}}}, "horizons_s": [...],
"model_vs_baselines" and "model_tracked_vs_baselines": {"ahead", "steps", "behind_s", ...} (steps_ahead: that
method's dynamic AP against every baseline's at each step from 1 to 4 s; "surely_ahead_s" / "surely_behind_s": the
steps where the 95 % interval of the lead lies above / below zero), "ahead_interval": {method: {"difference",
"low", "high": per step, "blocks", "block_s", ...}} (a paired bootstrap over blocks of --block-s seconds of each
session), all over the frames of every LOG pooled; with two or more LOGs also "per_log": {log: the same keys over
that log's frames alone}. `--baselines EARLIER.json` reuses the baselines of an
earlier evaluation of the same frames (they do not depend on the run, and constant velocity is slow).
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch.utils.data import ConcatDataset
from tqdm import tqdm

from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.core.io import atomic_path
from sogm.data.log import Log
from sogm.evaluation.baselines import ConstantVelocity, FutureSOGM, StaticWorld, TrackedVelocity
from sogm.evaluation.metrics import MIN_BLOCKS, BlockHistograms, SOGMMetrics, to_json_safe, with_summaries
from sogm.inference.predict import Predictor
from sogm.labels.samples import SOGMDataset
from sogm.labels.sogm_labels import source_available
from sogm.model.batch import collate_for

logger = logging.getLogger(__name__)

Method = Callable[[list], torch.Tensor]  # samples -> (B, 41, 3, H, W) probabilities


class ModelMethod:
    """A trained run as an evaluation method: collate the samples with the run's pyramid settings, predict."""

    name = "model"

    def __init__(self, run_dir: str | Path, device: str | None = None, checkpoint: str = "best",
                 weights: str = "auto"):
        self.predictor = Predictor.from_run(run_dir, device=device, checkpoint=checkpoint, weights=weights)
        self.grid: GridConfig = self.predictor.config.grid
        self.collate = collate_for(self.predictor.config)

    def __call__(self, samples: list) -> torch.Tensor:
        batch = self.collate(samples)
        return self.predictor.predict_batch(batch).float().cpu()


class Remembered:
    """A method that answers a second question about the same batch from memory (the methods built on it)."""

    def __init__(self, method: Method):
        self.method = method
        self.last: tuple[list, torch.Tensor] | None = None  # the last batch and its prediction

    def __call__(self, samples: list) -> torch.Tensor:
        if self.last is None or self.last[0] is not samples:
            self.last = (samples, torch.as_tensor(self.method(samples)))
        return self.last[1]


class LargerDynamic:
    """The larger of two methods' dynamic forecasts in each cell and step, the first's static channels: with the
    model and the tracked velocity, what the navigator's DeepLinSOGM plans through (model_tracked)."""

    def __init__(self, first: Method, second: Method):
        self.first, self.second = first, second

    def __call__(self, samples: list) -> torch.Tensor:
        pred = self.first(samples).clone()
        pred[:, :, -1] = torch.maximum(pred[:, :, -1], self.second(samples)[:, :, -1].to(pred))
        return pred


class OwnForecast:
    """A run with net2d.tracker_prior without its blend: the network's own forecast of the same batch
    (model_own), to show what the blend with the tracker adds."""

    def __init__(self, remembered: Remembered, model: ModelMethod):
        self.remembered, self.model = remembered, model

    def __call__(self, samples: list) -> torch.Tensor:
        self.remembered(samples)  # the model has run on this batch
        return torch.sigmoid(self.model.predictor.last_own_logits.float()).cpu()


class PresentRepeated:
    """A method's own t = 0 dynamic map repeated over the horizon (static channels as predicted): what its
    forecast adds over its perception of the present (model vs model_present in the table)."""

    def __init__(self, method: Method):
        self.method = method

    def __call__(self, samples: list) -> torch.Tensor:
        pred = self.method(samples).clone()
        pred[:, 1:, -1] = pred[:, :1, -1]
        return pred


def block_key(sample: dict, index: int, block_s: float, group=None) -> tuple:
    """The bootstrap block of a sample (dataset index `index`): its group (log), session and which block_s seconds
    of the session's clock; a sample without a stamp makes a block of its own."""
    meta = sample.get("meta", {})
    if "stamp" not in meta:
        return group, None, index
    return group, meta.get("session"), math.floor(meta["stamp"] / block_s)


def accumulate(methods: dict[str, Method], dataset, batch_size: int = 4, progress: bool = True,
               indices: Sequence[int] | None = None, n_bins: int = 1000, grid: GridConfig | None = None,
               groups: Sequence[str] | None = None, blocks: BlockHistograms | None = None, block_s: float = 4.0,
               block_methods: Sequence[str] = ()):
    """Run every method on the same samples of `dataset` (items of SOGMDataset, targets in item["sogm"]).
    groups: a name per dataset index (`sogm eval`: its log), to score each group's frames on their own as well.
    blocks: also fill these histograms for block_methods, per `block_key` of each sample.

    -> ({name: SOGMMetrics} over all frames, {name: seconds spent}, number of frames,
        {group: {name: SOGMMetrics}} ({} without groups))."""
    grid = grid or getattr(dataset, "grid", None) or GridConfig()
    idx = list(range(len(dataset))) if indices is None else list(indices)
    if not idx:
        raise SogmError("nothing to evaluate: the dataset is empty")
    group_of = [None if groups is None else groups[k] for k in idx]
    by_group: dict = {}
    spent = {name: 0.0 for name in methods}
    for start in tqdm(range(0, len(idx), batch_size), desc="eval", unit="batch", disable=not progress):
        samples = [dataset[k] for k in idx[start:start + batch_size]]
        target = torch.stack([s["sogm"] for s in samples])
        valid = torch.stack([s["future_valid"] for s in samples])
        in_batch = group_of[start:start + batch_size]
        rows = {g: torch.tensor([i for i, h in enumerate(in_batch) if h == g]) for g in dict.fromkeys(in_batch)}
        for name, method in methods.items():
            t0 = time.perf_counter()
            pred = method(samples)
            spent[name] += time.perf_counter() - t0
            if tuple(pred.shape) != tuple(target.shape):
                raise SogmError(f"method {name!r} returned shape {tuple(pred.shape)}, expected {tuple(target.shape)}")
            pred = pred.detach().float().cpu()
            if blocks is not None and name in block_methods:
                keys = [block_key(x, k, block_s, g) for x, k, g in zip(samples, idx[start:], in_batch)]
                blocks.update(name, keys, pred, target, valid)
            for g, r in rows.items():
                acc = by_group.setdefault(g, {}).setdefault(name, SOGMMetrics(grid.n_steps, grid.channels, n_bins))
                if len(r) == len(samples):
                    acc.update(pred, target, valid)
                else:
                    acc.update(pred[r], target[r], valid[r])
    if len(by_group) == 1:
        pooled = next(iter(by_group.values()))
    else:
        pooled = {name: SOGMMetrics(grid.n_steps, grid.channels, n_bins) for name in methods}
        for per_method in by_group.values():
            for name, acc in per_method.items():
                pooled[name].add(acc)
    return pooled, spent, len(idx), ({} if groups is None else by_group)


def evaluate(methods: dict[str, Method], dataset, batch_size: int = 4, progress: bool = True,
             indices: Sequence[int] | None = None, n_bins: int = 1000, grid: GridConfig | None = None,
             groups: Sequence[str] | None = None, block_s: float | None = 4.0) -> dict:
    """Score every method on the same samples of `dataset` (see `accumulate`).

    -> {"methods": {name: per-channel metrics with summaries}, "horizons_s", "n_frames", "ms_per_frame"}, and
    with two or more groups "per_log": {group: {"methods", "horizons_s", "n_frames"}}, each group's frames alone.
    With a model (LEADERS) and a baseline among the methods and block_s, each part also holds "ahead_interval":
    {leader: `difference_interval`}, how sure its lead over the baselines is, from blocks of block_s seconds.
    """
    grid = grid or getattr(dataset, "grid", None) or GridConfig()
    leaders, baselines = [m for m in LEADERS if m in methods], [b for b in BASELINES if b in methods]
    blocks = (BlockHistograms(grid.n_steps, list(grid.channels).index("dynamic"), n_bins)
              if block_s and leaders and baselines and "dynamic" in grid.channels else None)
    acc, spent, n, by_group = accumulate(methods, dataset, batch_size, progress, indices, n_bins, grid, groups,
                                         blocks, block_s or 1.0, leaders + baselines)
    horizons = [round(k * grid.dt, 6) for k in range(grid.n_steps)]
    results = {"methods": {name: with_summaries(a.compute(), grid.dt) for name, a in acc.items()},
               "horizons_s": horizons, "n_frames": n, "ms_per_frame": {name: 1000 * s / n for name, s in spent.items()}}
    if blocks is not None:
        results["ahead_interval"] = {m: difference_interval(blocks, [m, *baselines], block_s) for m in leaders}
    if len(by_group) > 1:
        results["per_log"] = {g: {"methods": {name: with_summaries(a.compute(), grid.dt) for name, a in per.items()},
                                  "horizons_s": horizons, "n_frames": next(iter(per.values())).n_frames}
                              for g, per in by_group.items()}
        if blocks is not None:
            for g, part in results["per_log"].items():
                part["ahead_interval"] = {m: difference_interval(blocks, [m, *baselines], block_s, log=g)
                                          for m in leaders}
    return results


def plot_ap(results: dict, path: str | Path, title: str = "") -> None:
    """PNG of AP vs horizon, one panel per channel, one line per method; with "ahead_interval" a last panel of
    each model's dynamic AP lead over the best baseline and its bootstrap interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    horizons = np.asarray(results["horizons_s"])
    channels = list(next(iter(results["methods"].values())).keys())
    leads = results.get("ahead_interval", {})
    n_panels = len(channels) + bool(leads)
    fig, axes = plt.subplots(1, n_panels, figsize=(4.2 * n_panels, 3.6), squeeze=False)
    if leads:
        ax = axes[0][-1]
        for name, lead in leads.items():
            d, lo, hi = (np.array([np.nan if v is None else v for v in lead[k]], float)
                         for k in ("difference", "low", "high"))
            ax.plot(horizons[1:], d[1:], label=name, lw=1.6)
            ax.fill_between(horizons[1:], lo[1:], hi[1:], alpha=0.25)
        ax.axhline(0, color="k", lw=0.8)
        level = 100 * next(iter(leads.values()))["level"]
        ax.set_title(f"dynamic AP minus the best baseline ({level:g} %)", fontsize=9)
        ax.set_xlabel("horizon (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for ax, ch in zip(axes[0], channels):
        for name, per in results["methods"].items():
            ap = np.array([np.nan if v is None else v for v in per[ch]["ap"]], float)
            ax.plot(horizons[1:], ap[1:], label=name, lw=1.6)
        ax.set_title(ch)
        ax.set_xlabel("horizon (s)")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("AP")
    axes[0][len(channels) - 1].legend(fontsize=8, loc="upper right")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


BASELINES = ("static", "constant_velocity", "tracked_velocity")
RUN_METHODS = ("model", "model_present", "model_own", "model_tracked")  # those that depend on the run
LEADERS = ("model", "model_tracked")  # those compared with the baselines step by step


def _number(v) -> float:
    return float("nan") if v is None else float(v)


def steps_ahead(results: dict, method: str = "model", baselines: Sequence[str] = BASELINES,
                channel: str = "dynamic", metric: str = "ap", span_s: tuple[float, float] = (1.0, 4.0)) -> dict | None:
    """At which horizon steps within span_s the method scores above every baseline present (issue 5's target:
    the model ahead of static world, constant velocity and, where present, the tracked velocity at every step
    from 1 to 4 s). A baseline's undefined value (no positives) is left out of the comparison; the method's
    counts as behind; a step where every value is undefined (no valid future there) is not counted. None without
    the method or any baseline, or when no step of span_s can be scored."""
    found = [b for b in baselines if b in results["methods"]]
    if method not in results["methods"] or not found:
        return None
    horizons = results["horizons_s"]
    steps = [k for k, t in enumerate(horizons) if span_s[0] - 1e-9 <= t <= span_s[1] + 1e-9]
    behind, scored = [], []
    for k in steps:
        mine = _number(results["methods"][method][channel][metric][k])
        theirs = [_number(results["methods"][b][channel][metric][k]) for b in found]
        if np.isnan(mine) and np.isnan(theirs).all():
            continue
        scored.append(k)
        if not mine > np.nanmax(theirs + [-np.inf]):
            behind.append(horizons[k])
    if not scored:
        return None
    out = {"method": method, "baselines": found, "channel": channel, "metric": metric, "span_s": list(span_s),
           "steps": len(scored), "ahead": len(scored) - len(behind), "behind_s": behind}
    sure = results.get("ahead_interval", {}).get(method)
    if sure and [sure[k] for k in ("method", "baselines", "channel", "metric")] == [method, found, channel, metric]:
        # the steps where the bootstrap interval of the lead lies wholly above (below) zero
        low, high = (np.array([_number(v) for v in sure[k]]) for k in ("low", "high"))
        out.update(surely_ahead_s=[horizons[k] for k in scored if low[k] > 0],
                   surely_behind_s=[horizons[k] for k in scored if high[k] < 0],
                   interval={k: sure[k] for k in ("level", "block_s", "blocks")})
    return out


def difference_interval(blocks: BlockHistograms, compared: Sequence[str], block_s: float, log: str | None = None,
                        level: float = 0.95) -> dict:
    """The dynamic AP of compared[0] minus the best of the others at each step, with the `level` interval of a
    paired bootstrap over blocks of block_s seconds (of one log, or of every log)."""
    chosen = [k for k in blocks.hists[compared[0]] if log is None or k[0] == log]
    estimate, low, high = blocks.ap_difference_interval(compared[0], compared[1:], chosen, level)
    return {"method": compared[0], "baselines": list(compared[1:]), "channel": "dynamic", "metric": "ap",
            "level": level, "block_s": block_s, "blocks": len(chosen), "difference": estimate.tolist(),
            "low": low.tolist(), "high": high.tolist()}


def format_table(results: dict, channel: str = "dynamic", metric: str = "ap") -> str:
    rows = [f"{channel} {metric}: method | 1 s | 2 s | 3 s | 4 s | mean 0.1-4 s"]
    for name, per in results["methods"].items():
        s = per[channel]["summary"][metric]
        rows.append(f"  {name:<20} " + " ".join("  n/a " if s[k] is None or s[k] != s[k] else f"{s[k]:.3f}"
                                                 for k in ("1s", "2s", "3s", "4s", "mean")))
    for leader in LEADERS:
        check = steps_ahead(results, leader, channel=channel, metric=metric)
        if check is None:
            continue
        behind = check["behind_s"]
        rows.append(f"  {leader} ahead of {' and '.join(check['baselines'])} at {check['ahead']} / {check['steps']} "
                    f"steps from {check['span_s'][0]:g} to {check['span_s'][1]:g} s"
                    + (f" (behind at {_spans(behind)} s)" if behind else ""))
        if "interval" in check and check["interval"]["blocks"] < MIN_BLOCKS:
            rows.append(f"    no interval of the lead: {check['interval']['blocks']} blocks of "
                        f"{check['interval']['block_s']:g} s, {MIN_BLOCKS} needed")
        elif "interval" in check:
            i, sure_behind = check["interval"], check["surely_behind_s"]
            rows.append(f"    surely ahead at {len(check['surely_ahead_s'])}, surely behind at {len(sure_behind)}"
                        + (f" ({_spans(sure_behind)} s)" if sure_behind else "")
                        + f": {100 * i['level']:g} % interval of the lead, bootstrap over {i['blocks']} blocks of "
                          f"{i['block_s']:g} s")
    for log, part in results.get("per_log", {}).items():
        rows.append(f"{log} alone ({part['n_frames']} frames):")
        rows.extend("  " + row for row in format_table(part, channel, metric).splitlines()[1:])
    return "\n".join(rows)


def _spans(times: list[float], dt: float = 0.1) -> str:
    """[1.0, 1.1, 1.2, 2.6] -> "1.0-1.2, 2.6": consecutive steps as ranges."""
    out, start = [], None
    for i, t in enumerate(times):
        if start is None:
            start = t
        if i + 1 == len(times) or times[i + 1] - t > 1.5 * dt:
            out.append(f"{start:.1f}" if t == start else f"{start:.1f}-{t:.1f}")
            start = None
    return ", ".join(out)


def merge_baselines(results: dict, path: Path) -> dict:
    """Add the methods of an earlier evaluation (`path`, its JSON) that `results` lacks, after checking that it
    scored the same frames (logs, sessions, sources, grid, frame count). The run's own methods are not taken."""
    try:
        earlier = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise SogmError("no such evaluation JSON", path) from None
    except (OSError, ValueError) as e:
        raise SogmError(f"not a readable evaluation JSON ({e})", path) from None
    if not isinstance(earlier, dict) or not isinstance(earlier.get("methods"), dict):
        raise SogmError("not an evaluation JSON of `sogm eval` (no methods)", path)

    def same_frames(r: dict) -> dict:  # JSON types, log paths resolved; input_dl only where recorded
        r = json.loads(json.dumps({k: r.get(k) for k in ("logs", "n_frames", "grid", "horizons_s", "input_dl")}))
        r["logs"] = {str(Path(k).resolve()): v for k, v in (r["logs"] or {}).items()}
        return r

    mine, theirs = same_frames(results), same_frames(earlier)
    if theirs["input_dl"] is None:  # written before the input subsampling was recorded
        mine["input_dl"] = None
    for key, value in mine.items():
        if theirs[key] != value:
            raise SogmError(f"scored other frames than this evaluation ({key}: {theirs[key]!r} there, "
                            f"{value!r} here)", path)

    def lacking(mine: dict, theirs: dict) -> dict:
        taken = {k: v for k, v in theirs.get("methods", {}).items()
                 if k not in mine["methods"] and k not in RUN_METHODS}
        return {**mine, "methods": {**mine["methods"], **taken}}

    merged = lacking(results, earlier)
    if "per_log" in results:  # the logs are the same (checked above); an older JSON may lack the breakdown
        earlier_logs = {str(Path(k).resolve()): v for k, v in earlier.get("per_log", {}).items()}
        merged["per_log"] = {log: lacking(part, earlier_logs.get(str(Path(log).resolve()), {}))
                             for log, part in results["per_log"].items()}
    return {**merged, "baselines_from": str(path)}


def _choose_sources(log, sids: list[str], input_source: str, target_source: str) -> tuple[str, str]:
    if target_source == "auto":
        target_source = "gt" if all(source_available(log, s, "gt") for s in sids) else "annotation"
    if input_source == "auto":
        input_source = "annotation" if all(source_available(log, s, "annotation") for s in sids) else "gt"
    return input_source, target_source


def held_out_dataset(logs, sessions: list[str] | None, grid: GridConfig, input_dl: float,
                     input_source: str = "auto", target_source: str = "auto"):
    """The frames of `sessions` (default: all) in `logs`, as `sogm eval` scores them.

    -> (dataset, {log: {"input", "target", "sessions"}}, whether every chosen session is annotated)."""
    datasets, sources, annotated = [], {}, True
    for root in logs:
        log = Log(root)
        sids = log.select(sessions) if sessions else log.session_ids()
        if not sids:
            continue
        inputs, target = _choose_sources(log, sids, input_source, target_source)
        annotated &= all(source_available(log, s, "annotation") for s in sids)
        datasets.append(SOGMDataset([log], source=inputs, target_source=target, grid=grid, sessions=sids,
                                    input_dl=input_dl, progress=True))
        sources[str(log.root)] = {"input": inputs, "target": target, "sessions": sids}
        logger.info(f"eval: {log.root}: sessions {', '.join(sids)}; inputs from {inputs}, target from {target}; "
                    f"{len(datasets[-1])} frames")
    if not datasets:
        raise SogmError(f"none of the sessions {sessions} is in {', '.join(map(str, logs))}")
    return ConcatDataset(datasets), sources, annotated


def eval_methods(model: ModelMethod | None, grid: GridConfig, annotated: bool,
                 names: Sequence[str] | None = None) -> dict[str, Method]:
    """The methods `sogm eval` scores: the model and its variants (with a run), the baselines, and the
    annotation's own future (where the sessions are annotated); `names` picks some of them."""
    methods: dict[str, Method] = {}
    if model is not None:
        methods["model"] = Remembered(model)
        methods["model_present"] = PresentRepeated(methods["model"])
        if model.predictor.config.net2d.tracker_prior:
            methods["model_own"] = OwnForecast(methods["model"], model)
    methods["static"] = StaticWorld(grid)
    methods["constant_velocity"] = ConstantVelocity(grid)
    methods["tracked_velocity"] = Remembered(TrackedVelocity(grid))
    if model is not None:  # after the tracker, whose time is its own
        methods["model_tracked"] = LargerDynamic(methods["model"], methods["tracked_velocity"])
    if annotated:
        methods["annotation_ceiling"] = FutureSOGM(grid, "annotation")
    if names:
        unknown = set(names) - set(methods)
        if unknown:
            raise SogmError(f"unknown or unavailable method(s) {sorted(unknown)}; available: {sorted(methods)}")
        methods = {k: v for k, v in methods.items() if k in names}
    return methods


def evaluate_run(run: str | Path | None, logs, sessions: list[str] | None = None, *, methods=None,
                 input_source: str = "auto", target_source: str = "auto", baselines: Path | None = None,
                 batch_size: int = 4, max_frames: int | None = None, block_s: float = 4.0, device=None,
                 checkpoint: str = "best", weights: str = "auto") -> dict:
    """`sogm eval`: score a run (None: the baselines only) on `sessions` of `logs` -> the results dict, with
    each leader's steps ahead of the baselines (`model_vs_baselines`) pooled and per log."""
    if block_s < 0 or not math.isfinite(block_s):
        raise SogmError(f"--block-s must be >= 0 seconds, got {block_s}")
    model = None if run is None else ModelMethod(run, device=device, checkpoint=checkpoint, weights=weights)
    grid = model.grid if model is not None else GridConfig()
    input_dl = model.predictor.config.backbone.first_dl if model is not None else grid.dl
    dataset, sources, annotated = held_out_dataset(logs, sessions, grid, input_dl, input_source, target_source)
    chosen = eval_methods(model, grid, annotated, methods)
    n = len(dataset)
    indices = None
    if max_frames and max_frames < n:
        indices = np.unique(np.linspace(0, n - 1, max_frames).round().astype(int)).tolist()
    log_of = [log for log, part in zip(sources, dataset.datasets) for _ in range(len(part))]
    results = evaluate(chosen, dataset, batch_size=batch_size, indices=indices, grid=grid, groups=log_of,
                       block_s=block_s)
    results.update({"run": str(run) if run is not None else "none", "logs": sources,
                    "grid": {"dl": grid.dl, "size": grid.size, "dt": grid.dt}, "input_dl": input_dl})
    results = to_json_safe(results)
    if baselines:
        results = merge_baselines(results, baselines)
        for part in [results, *results.get("per_log", {}).values()]:  # an interval of fewer baselines is no answer
            found = [b for b in BASELINES if b in part["methods"]]
            kept = {m: v for m, v in part.pop("ahead_interval", {}).items() if v["baselines"] == found}
            if kept:
                part["ahead_interval"] = kept
    for part in [results, *results.get("per_log", {}).values()]:
        for leader in LEADERS:
            check = steps_ahead(part, leader)
            if check is not None:
                part[f"{leader}_vs_baselines"] = check
    return results
