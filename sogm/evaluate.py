"""`sogm eval RUN LOG... --json OUT [--png PLOT]`: a trained run and the baselines, scored on the same frames.

Target: the SOGM built from simulator truth where the log has gt/ (so annotation errors count against every
method), else the annotation-derived SOGM. Inputs (points, poses, the input-frame labels the baselines use):
the annotation where the log is annotated, else simulator truth (only for logs that were never annotated).
Methods: the run's model (sogm.predict.Predictor; RUN = "none" scores the baselines only), the model's own
present repeated over the horizon (model_present: what its forecast adds to its perception), static world,
constant velocity, the navigator's tracker run over the session and extrapolated (tracked_velocity),
and the annotation-derived future SOGM (the ceiling; only on annotated logs).

The JSON: {"methods": {method: {channel: {"ap" | "soft_iou" | "best_f1" | "mse": [value per step 0 .. 40],
"n_positive": [...], "summary": {metric: {"1s", "2s", "3s", "4s", "mean"}}}}}, "horizons_s": [...],
"model_vs_baselines": {"ahead", "steps", "behind_s", ...} (steps_ahead: the model's dynamic AP against every
baseline's at each step from 1 to 4 s), ...}, all over the frames of every LOG pooled; with two or more LOGs also
"per_log": {log: the same keys over that log's frames alone}. `--baselines EARLIER.json` reuses the baselines of an
earlier evaluation of the same frames (they do not depend on the run, and constant velocity is slow).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from sogm.config import GridConfig
from sogm.errors import SogmError
from sogm.io import atomic_path, write_json
from sogm.metrics import SOGMMetrics, to_json_safe, with_summaries

Method = Callable[[list], torch.Tensor]  # samples -> (B, 41, 3, H, W) probabilities


class ModelMethod:
    """A trained run as an evaluation method: collate the samples with the run's pyramid settings, predict."""

    name = "model"

    def __init__(self, run_dir: str | Path, device: str | None = None, checkpoint: str = "best",
                 weights: str = "auto"):
        from sogm.predict import Predictor

        self.predictor = Predictor.from_run(run_dir, device=device, checkpoint=checkpoint, weights=weights)
        self.grid: GridConfig = self.predictor.config.grid
        self.last: tuple[list, torch.Tensor] | None = None  # the last batch and its prediction

    def __call__(self, samples: list) -> torch.Tensor:
        from sogm.datasets.samples import collate_sogm

        if self.last is not None and self.last[0] is samples:  # asked again for the same batch (model_present)
            return self.last[1]
        b = self.predictor.config.backbone
        batch = collate_sogm(samples, num_layers=b.num_layers, first_dl=b.first_dl, conv_radius=b.conv_radius,
                             neighbor_limits=b.neighbor_limits)
        pred = self.predictor.predict_batch(batch).float().cpu()
        self.last = (samples, pred)
        return pred


class PresentRepeated:
    """A method's own t = 0 dynamic map repeated over the horizon (static channels as predicted): what its
    forecast adds over its perception of the present (model vs model_present in the table)."""

    def __init__(self, method: Method):
        self.method = method

    def __call__(self, samples: list) -> torch.Tensor:
        pred = self.method(samples).clone()
        pred[:, 1:, -1] = pred[:, :1, -1]
        return pred


def accumulate(methods: dict[str, Method], dataset, batch_size: int = 4, progress: bool = True,
               indices: Sequence[int] | None = None, n_bins: int = 1000, grid: GridConfig | None = None,
               groups: Sequence[str] | None = None):
    """Run every method on the same samples of `dataset` (items of SOGMDataset, targets in item["sogm"]).
    groups: a name per dataset index (`sogm eval`: its log), to score each group's frames on their own as well.

    -> ({name: SOGMMetrics} over all frames, {name: seconds spent}, number of frames,
        {group: {name: SOGMMetrics}} ({} without groups))."""
    from tqdm import tqdm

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
             groups: Sequence[str] | None = None) -> dict:
    """Score every method on the same samples of `dataset` (see `accumulate`).

    -> {"methods": {name: per-channel metrics with summaries}, "horizons_s", "n_frames", "ms_per_frame"}, and
    with two or more groups "per_log": {group: {"methods", "horizons_s", "n_frames"}}, each group's frames alone.
    """
    grid = grid or getattr(dataset, "grid", None) or GridConfig()
    acc, spent, n, by_group = accumulate(methods, dataset, batch_size, progress, indices, n_bins, grid, groups)
    horizons = [round(k * grid.dt, 6) for k in range(grid.n_steps)]
    results = {"methods": {name: with_summaries(a.compute(), grid.dt) for name, a in acc.items()},
               "horizons_s": horizons, "n_frames": n, "ms_per_frame": {name: 1000 * s / n for name, s in spent.items()}}
    if len(by_group) > 1:
        results["per_log"] = {g: {"methods": {name: with_summaries(a.compute(), grid.dt) for name, a in per.items()},
                                  "horizons_s": horizons, "n_frames": next(iter(per.values())).n_frames}
                              for g, per in by_group.items()}
    return results


def plot_ap(results: dict, path: str | Path, title: str = "") -> None:
    """PNG of AP vs horizon, one panel per channel, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    horizons = np.asarray(results["horizons_s"])
    channels = list(next(iter(results["methods"].values())).keys())
    fig, axes = plt.subplots(1, len(channels), figsize=(4.2 * len(channels), 3.6), squeeze=False)
    for ax, ch in zip(axes[0], channels):
        for name, per in results["methods"].items():
            ap = np.array([np.nan if v is None else v for v in per[ch]["ap"]], float)
            ax.plot(horizons[1:], ap[1:], label=name, lw=1.6)
        ax.set_title(ch)
        ax.set_xlabel("horizon (s)")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("AP")
    axes[0][-1].legend(fontsize=8, loc="upper right")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


BASELINES = ("static", "constant_velocity", "tracked_velocity")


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
    behind, scored = [], 0
    for k in steps:
        mine = _number(results["methods"][method][channel][metric][k])
        theirs = [_number(results["methods"][b][channel][metric][k]) for b in found]
        if np.isnan(mine) and np.isnan(theirs).all():
            continue
        scored += 1
        if not mine > np.nanmax(theirs + [-np.inf]):
            behind.append(horizons[k])
    if not scored:
        return None
    return {"method": method, "baselines": found, "channel": channel, "metric": metric, "span_s": list(span_s),
            "steps": scored, "ahead": scored - len(behind), "behind_s": behind}


def format_table(results: dict, channel: str = "dynamic", metric: str = "ap") -> str:
    rows = [f"{channel} {metric}: method | 1 s | 2 s | 3 s | 4 s | mean 0.1-4 s"]
    for name, per in results["methods"].items():
        s = per[channel]["summary"][metric]
        rows.append(f"  {name:<20} " + " ".join("  n/a " if s[k] is None or s[k] != s[k] else f"{s[k]:.3f}"
                                                 for k in ("1s", "2s", "3s", "4s", "mean")))
    check = steps_ahead(results, channel=channel, metric=metric)
    if check is not None:
        behind = check["behind_s"]
        rows.append(f"  model ahead of {' and '.join(check['baselines'])} at {check['ahead']} / {check['steps']} steps "
                    f"from {check['span_s'][0]:g} to {check['span_s'][1]:g} s"
                    + (f" (behind at {_spans(behind)} s)" if behind else ""))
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
                 if k not in mine["methods"] and k not in ("model", "model_present")}
        return {**mine, "methods": {**mine["methods"], **taken}}

    merged = lacking(results, earlier)
    if "per_log" in results:  # the logs are the same (checked above); an older JSON may lack the breakdown
        earlier_logs = {str(Path(k).resolve()): v for k, v in earlier.get("per_log", {}).items()}
        merged["per_log"] = {log: lacking(part, earlier_logs.get(str(Path(log).resolve()), {}))
                             for log, part in results["per_log"].items()}
    return {**merged, "baselines_from": str(path)}


# ---- command line ----------------------------------------------------------------------------------------------
def _choose_sources(log, sids: list[str], input_source: str, target_source: str) -> tuple[str, str]:
    from sogm.datasets.sogm_labels import source_available

    if target_source == "auto":
        target_source = "gt" if all(source_available(log, s, "gt") for s in sids) else "annotation"
    if input_source == "auto":
        input_source = "annotation" if all(source_available(log, s, "annotation") for s in sids) else "gt"
    return input_source, target_source


def held_out_dataset(logs, sessions: list[str] | None, grid: GridConfig, input_dl: float,
                     input_source: str = "auto", target_source: str = "auto"):
    """The frames of `sessions` (default: all) in `logs`, as `sogm eval` scores them.

    -> (dataset, {log: {"input", "target", "sessions"}}, whether every chosen session is annotated)."""
    from torch.utils.data import ConcatDataset

    from sogm.datasets.log import Log
    from sogm.datasets.samples import SOGMDataset
    from sogm.datasets.sogm_labels import source_available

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
        print(f"eval: {log.root}: sessions {', '.join(sids)}; inputs from {inputs}, target from {target}; "
              f"{len(datasets[-1])} frames")
    if not datasets:
        raise SogmError(f"none of the sessions {sessions} is in {', '.join(map(str, logs))}")
    return ConcatDataset(datasets), sources, annotated


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help='a training run folder, or "none" for the baselines only')
    parser.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    parser.add_argument("--json", type=Path, required=True, help="write the metrics here")
    parser.add_argument("--png", type=Path, default=None, help="plot AP vs horizon per method here")
    parser.add_argument("--sessions", nargs="*", default=None, help="held-out session ids (default: all)")
    parser.add_argument("--methods", nargs="*", default=None,
                        help="subset of: model model_present static constant_velocity tracked_velocity "
                             "annotation_ceiling")
    parser.add_argument("--input-source", choices=("auto", "annotation", "gt"), default="auto")
    parser.add_argument("--target-source", choices=("auto", "annotation", "gt"), default="auto")
    parser.add_argument("--baselines", type=Path, default=None, metavar="EARLIER.json",
                        help="take the methods this evaluation lacks (static, constant_velocity, ...) from an "
                             "earlier evaluation JSON of the same frames, e.g. with --methods model")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--max-frames", type=int, default=None, help="evenly spaced subset of the frames")
    parser.add_argument("--device", default=None)
    parser.add_argument("--checkpoint", default="best", choices=("best", "last"),
                        help="which checkpoint of the run (best = highest validation dynamic AP)")
    parser.add_argument("--weights", default="auto", choices=("auto", "ema", "live"),
                        help="the checkpoint's moving average of the weights (auto: where it has one) or the "
                             "live weights")


def run(args: argparse.Namespace) -> int:
    from sogm.baselines import ConstantVelocity, FutureSOGM, StaticWorld, TrackedVelocity

    model = None if str(args.run).lower() == "none" else ModelMethod(args.run, device=args.device,
                                                                     checkpoint=args.checkpoint, weights=args.weights)
    grid = model.grid if model is not None else GridConfig()
    input_dl = model.predictor.config.backbone.first_dl if model is not None else grid.dl
    dataset, sources, annotated = held_out_dataset(args.logs, args.sessions, grid, input_dl, args.input_source,
                                                   args.target_source)
    methods: dict[str, Method] = {}
    if model is not None:
        methods["model"] = model
        methods["model_present"] = PresentRepeated(model)
    methods["static"] = StaticWorld(grid)
    methods["constant_velocity"] = ConstantVelocity(grid)
    methods["tracked_velocity"] = TrackedVelocity(grid)
    if annotated:
        methods["annotation_ceiling"] = FutureSOGM(grid, "annotation")
    if args.methods:
        unknown = set(args.methods) - set(methods)
        if unknown:
            raise SogmError(f"unknown or unavailable method(s) {sorted(unknown)}; available: {sorted(methods)}")
        methods = {k: v for k, v in methods.items() if k in args.methods}
    n = len(dataset)
    indices = None
    if args.max_frames and args.max_frames < n:
        indices = np.unique(np.linspace(0, n - 1, args.max_frames).round().astype(int)).tolist()
    log_of = [log for log, part in zip(sources, dataset.datasets) for _ in range(len(part))]
    results = evaluate(methods, dataset, batch_size=args.batch_size, indices=indices, grid=grid, groups=log_of)
    results.update({"run": str(args.run), "logs": sources, "grid": {"dl": grid.dl, "size": grid.size, "dt": grid.dt},
                    "input_dl": input_dl})
    results = to_json_safe(results)
    if args.baselines:
        results = merge_baselines(results, args.baselines)
    for part in [results, *results.get("per_log", {}).values()]:
        check = steps_ahead(part)
        if check is not None:
            part["model_vs_baselines"] = check
    write_json(args.json, results)
    print(format_table(results))
    print(f"eval: {results['n_frames']} frames, metrics -> {args.json}")
    if args.png:
        plot_ap(results, args.png, title=f"AP vs horizon ({results['n_frames']} frames)")
        print(f"eval: plot -> {args.png}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point for scripts/eval.py and the main job (same options as `sogm eval`)."""
    from sogm.cli import main as cli_main

    return cli_main(["eval", *(sys.argv[1:] if argv is None else argv)])
