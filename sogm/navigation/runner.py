"""Many navigation episodes: the episode plan, `run_many` with resume and worker processes, reading episodes
back, and the metrics plot.

run_many writes each episode to OUT/<predictor>/<seed>_<crowd>.json as it ends (and its trace beside it), and
OUT/<predictor>/config.json records the settings they ran with, so that a rerun resumes and another setting is
refused rather than mixed into one table.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sogm.core.errors import SogmError
from sogm.core.io import atomic_path, file_sha256, write_json
from sogm.core.workers import spawn_pool
from sogm.inference.calibration import CALIBRATION_FILE
from sogm.inference.predict import Predictor
from sogm.navigation.config import CROWD_LEVELS, NavConfig
from sogm.navigation.episode import EpisodeResult, EpisodeTrace, check_planner, run_episode
from sogm.navigation.predictors import NETWORK_PREDICTORS
from sogm.navigation.simenv import EPISODE_VERSION

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def episode_plan(episodes: int, seed0: int = 0, crowds=CROWD_LEVELS) -> list[tuple[int, str]]:
    """(seed, crowd) for each episode: seeds count up, crowd levels cycle with the seed.

    The crowd is a function of the seed alone, so a range split across processes runs the same episodes as
    one process. LOW falls on seeds = 1 (mod 3), which keeps the episodes of benchmarks/RESULTS.md (ranges
    from seeds 100 and 151)."""
    return [(s, crowds[(s - 1) % len(crowds)]) for s in range(seed0, seed0 + episodes)]


def _calibration_record(run: str) -> dict | None:
    """The run's calibration file as recorded with the episodes: a changed calibration is other settings."""
    path = Path(run) / CALIBRATION_FILE
    return json.loads(path.read_text()) if path.exists() else None


def run_many(predictor: str, plan: list[tuple[int, str]], cfg: NavConfig, out: Path | None, run: str | None = None,
             traces: bool = False, workers: int = 1, map_cache: Path | None = None,
             planner=None) -> list[EpisodeResult]:
    """Episodes with resume: each result is written to out/<predictor>/<seed>_<crowd>.json and reused.
    out/<predictor>/config.json records the settings; resuming with other settings is refused. `workers` > 1
    runs episodes in that many processes, the cores shared among them; every episode is seeded, so the results
    are the same as in one process. map_cache: the folder of the worlds' prior maps (map_source "annotation"),
    out/maps by default, shared by every predictor (and process) that runs the same worlds. planner: a learned
    cost's, with NavConfig.cost naming its file (sogm.navigation.episode.run_episode)."""
    if workers < 1:
        raise SogmError(f"workers must be >= 1, got {workers}")
    check_planner(cfg, planner)
    if predictor in NETWORK_PREDICTORS:  # before anything is written or any worker starts
        if not run:
            raise SogmError(f"predictor {predictor} needs a trained run")
        Predictor.run_config(run)
    if out is not None:
        record_settings(out / predictor / "config.json", predictor, cfg, run)
    paths = [None if out is None else out / predictor / f"{seed:04d}_{crowd}.json" for seed, crowd in plan]
    done = {i: read_episode(p) for i, p in enumerate(paths) if p is not None and p.exists()}
    if map_cache is None and out is not None:
        map_cache = out / "maps"
    jobs = [(seed, crowd, predictor, cfg, run, traces, paths[i], map_cache, planner)
            for i, (seed, crowd) in enumerate(plan) if i not in done]
    bar = tqdm(total=len(plan), initial=len(done), desc=f"nav {predictor}", unit="ep")
    results = []
    for r in run_jobs(_episode_job, jobs, workers):  # in plan order; each episode is written as it ends
        results.append(r)
        bar.update()
    bar.close()
    new = iter(results)
    return [done[i] if i in done else next(new) for i in range(len(plan))]


def record_settings(recorded: Path, predictor: str, cfg: NavConfig, run: str | None) -> None:
    """Write the settings of a predictor's episodes to `recorded` (its config.json), refusing a folder of
    episodes run with other settings or of another episode version."""
    deep = predictor in NETWORK_PREDICTORS  # and so has a run (run_many checks)
    settings = {"nav": asdict(cfg), "run": str(Path(run).resolve()) if deep else None,
                "episode_version": EPISODE_VERSION}
    if deep and (calibration := _calibration_record(run)) is not None:
        settings["calibration"] = calibration
    if cfg.cost is not None:  # the learned cost's content: a file retrained in place is another cost
        settings["cost_sha256"] = file_sha256(Path(cfg.cost), "learned cost")
    settings = json.loads(json.dumps(settings))  # tuples as lists, as they read back
    if recorded.exists():
        old = json.loads(recorded.read_text())
        if old.get("episode_version", 1) != EPISODE_VERSION:
            raise SogmError(f"these episodes are of episode version {old.get('episode_version', 1)} and this "
                            f"sogm runs version {EPISODE_VERSION}, whose episodes differ; choose a new --out", recorded)
        if _with_new_fields(old) != settings:
            raise SogmError("these episodes were run with other settings; choose a new --out or delete this "
                            "file", recorded)
    write_json(recorded, settings)


def run_jobs(job_fn, jobs: list, workers: int):
    """The results of job_fn (a module-level function) on each job, in order: here, or in `workers` processes
    sharing the cores."""
    if workers == 1 or len(jobs) < 2:
        yield from map(job_fn, jobs)
        return
    threads = str(max(1, (os.cpu_count() or 1) // workers))
    saved = {k: os.environ.get(k) for k in THREAD_VARIABLES}
    os.environ.update(dict.fromkeys(THREAD_VARIABLES, threads))  # the children's BLAS and torch pools
    try:
        with spawn_pool(min(workers, len(jobs))) as pool:
            yield from pool.map(job_fn, jobs)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# NavConfig fields added with a default that changes the episodes, at the value that gives the behaviour before
OLD_BEHAVIOUR = {"crowd_route": 0.0}


def _with_new_fields(recorded: dict) -> dict:
    """The recorded settings with the fields added to NavConfig since they were written, at their defaults: a new
    field's default keeps the old behaviour, so episodes run before it existed resume; a field whose default is
    not the old behaviour reads as the value that was (OLD_BEHAVIOUR)."""
    defaults = json.loads(json.dumps({"nav": asdict(NavConfig()) | OLD_BEHAVIOUR}))

    def fill(rec, new):
        out = dict(rec)
        for k, v in new.items():
            if k not in out:
                out[k] = v
            elif isinstance(v, dict) and isinstance(out[k], dict):
                out[k] = fill(out[k], v)
        return out

    return fill(recorded, defaults) if "nav" in recorded else recorded


def _episode_job(job) -> EpisodeResult:
    """One episode of run_many, written to its json (and trace) when it has a path."""
    seed, crowd, predictor, cfg, run, traces, path, map_cache, planner = job
    tr = EpisodeTrace() if traces else None
    r = run_episode(seed, crowd, predictor, cfg, run, tr, map_cache, planner)
    if path is not None:
        if tr is not None:
            tr.save(path.with_suffix(".trace.npz"))
        write_json(path, asdict(r))
    return r


def read_episode(path: Path) -> EpisodeResult:
    """One episode's json (run_many writes them) -> EpisodeResult; a clear error for a corrupt or foreign file."""
    try:
        return EpisodeResult(**json.loads(Path(path).read_text()))
    except (OSError, json.JSONDecodeError, TypeError) as e:
        raise SogmError(f"not a navigation episode ({e})", path) from None


def read_episodes(folder: Path) -> list[EpisodeResult]:
    """Every episode of a predictor folder (OUT/<predictor>/<seed>_<crowd>.json), in seed order."""
    folder = Path(folder)
    files = sorted(f for f in folder.glob("*.json") if f.name != "config.json")
    if not files:
        raise SogmError("no episodes here (a predictor folder of benchmarks/nav.py or sogm nav)", folder)
    return sorted((read_episode(f) for f in files), key=lambda r: (r.seed, r.crowd))


def plot(results: dict[str, list[EpisodeResult]], path: Path) -> None:
    """Bar charts of the metrics per predictor and crowd level."""
    import matplotlib  # slow to import, and only the plot needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [("collision_ratio", "collision ratio %"), ("risk_ratio", "risk ratio %"),
               ("time_to_finish", "time to finish s"), ("stopped_ratio", "time stopped %")]
    names = list(results)
    crowds = sorted({r.crowd for rs in results.values() for r in rs}, key=lambda c: CROWD_LEVELS.index(c)
                    if c in CROWD_LEVELS else 9)
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.6))
    width = 0.8 / max(len(names), 1)
    for ax, (key, label) in zip(axes, metrics):
        for i, name in enumerate(names):
            vals = []
            for c in crowds:
                rs = [r for r in results[name] if r.crowd == c and (key != "time_to_finish" or r.success)]
                vals.append(np.mean([getattr(r, key) for r in rs]) if rs else np.nan)
            ax.bar(np.arange(len(crowds)) + i * width, vals, width, label=name)
        ax.set_xticks(np.arange(len(crowds)) + width * (len(names) - 1) / 2, crowds)
        ax.set_title(label, fontsize=10)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
