"""`annotate_log`: poses -> map -> per-session labels, resumable, sessions in parallel processes.

Every stage reads back what the previous stage wrote (poses.txt, trace.npz, map.npz), so a run that was
killed midway and rerun computes from the very same inputs and gives the same labels.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import replace

import numpy as np
from tqdm import tqdm

from sogm.annotate.align import align_to_map
from sogm.annotate.changes import frames_record, redo_changed_sessions
from sogm.annotate.classify import (
    DYNAMIC,
    STATIC,
    components,
    low_small_objects,
    permanent_candidates,
    seen_free_elsewhere,
    voxel_state,
)
from sogm.annotate.config import AnnotateConfig
from sogm.annotate.frames import world_points
from sogm.annotate.level import level_poses, session_floor_planes
from sogm.annotate.morphology import vote
from sogm.annotate.occupancy import (
    FrameSource,
    SessionTrace,
    clear_frame_cache,
    flat_normals,
    observe,
    trace_session,
    volume_voxels,
)
from sogm.annotate.odometry import estimate_poses
from sogm.annotate.report import median_range, never_moves, sanity, session_warnings, skipped_record
from sogm.annotate.voxels import lookup, near, voxel_keys
from sogm.core.classes import LABEL_NAMES, Label
from sogm.core.errors import SogmError
from sogm.core.io import atomic_path, save_npy, write_json
from sogm.core.workers import spawn_pool
from sogm.data import annotation as out
from sogm.data.log import Log
from sogm.data.poses import write_tum

logger = logging.getLogger(__name__)

MAP_VERSION = 1
# a run whose sweeps fit the map session's this little after alignment (the share of its structure within 1.5
# voxels of the map's; runs that fit score 0.5-0.8) is re-aligned, then left out of the shared map
WEAK_ALIGNMENT = 0.3


# ---- helpers -------------------------------------------------------------------------------------
class _Workers:
    """One pool of spawned processes (safe with open3d/torch) shared by every stage of a run: each
    process pays its imports once. workers <= 1 runs everything in this process."""

    def __init__(self, n: int):
        self.n = n
        self._pool = None

    def map(self, fn, jobs: list[tuple]) -> list:
        if self.n <= 1 or len(jobs) <= 1:
            return [fn(*j) for j in jobs]
        if self._pool is None:
            self._pool = spawn_pool(self.n)
        return list(self._pool.map(fn, *zip(*jobs)))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None


def _pmap(fn, jobs: list[tuple], workers) -> list:
    """fn(*job) for every job, on a _Workers pool (or an int: that many processes, for one stage)."""
    if isinstance(workers, _Workers):
        return workers.map(fn, jobs)
    w = _Workers(workers)
    try:
        return w.map(fn, jobs)
    finally:
        w.close()


def _poses_info(log: Log, sid: str) -> dict:
    p = out.session_dir(log, sid) / "poses.json"
    return json.loads(p.read_text()) if p.exists() else {}


def _session_cfg(cfg: AnnotateConfig, info: dict) -> AnnotateConfig:
    """Estimated poses carry centimetres of error: wider ray-tracing margins, and voxels traced without an incidence
    angle (occupancy.tracing_normals) must be seen free more often to count as dynamic."""
    if info.get("source") == "given":
        return cfg
    return replace(cfg, margin_abs=cfg.margin_abs + cfg.margin_est_poses,
                   volume_free_ratio=max(cfg.volume_free_ratio, cfg.volume_free_ratio_est_poses))


def save_npz(path, **arrays) -> None:
    """Atomic, uncompressed (these caches are read back at once; compression cost more than it saved)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def _load_trace(log: Log, sid: str) -> SessionTrace | None:
    p = out.session_dir(log, sid) / "trace.npz"
    if not p.exists():
        return None
    with np.load(p) as d:
        return SessionTrace.from_arrays(d) if int(d.get("version", 0)) == MAP_VERSION else None


def _save_trace(log: Log, sid: str, tr: SessionTrace) -> SessionTrace:
    arrays = tr.to_arrays()
    arrays["version"] = np.array(MAP_VERSION)
    arrays["timings"] = np.array([tr.timings.get("voxels_s", 0.0), tr.timings.get("ray_tracing_s", 0.0)])
    save_npz(out.session_dir(log, sid) / "trace.npz", **arrays)
    return _load_trace(log, sid)


def _trace_timings(log: Log, sid: str) -> dict:
    with np.load(out.session_dir(log, sid) / "trace.npz") as d:
        t = d["timings"]
    return {"voxels_s": float(t[0]), "ray_tracing_s": float(t[1])}


# ---- stage 1: poses ------------------------------------------------------------------------------
def _odometry_job(root: str, sid: str, min_range: float, progress: bool,
                  prior: bool) -> tuple[np.ndarray, float, list]:
    t0 = time.perf_counter()
    poses, gaps = estimate_poses(Log(root).session(sid), min_range, progress, prior)
    return poses, time.perf_counter() - t0, gaps


def _session_cloud(log: Log, sid: str, poses: np.ndarray, max_frames: int = 30) -> np.ndarray:
    s = log.session(sid)
    idx = np.unique(np.linspace(0, len(s) - 1, min(len(s), max_frames)).round().astype(int))
    return np.vstack([world_points(s.read_frame(i), poses[i], None) for i in idx])


def _align(log: Log, sid: str, poses: np.ndarray, target: np.ndarray, map_poses: np.ndarray, info: dict):
    """A run's alignment to the map session (align_to_map): -> (T, fitness). A weak one is tried again with finer
    yaws and more, more widely spread starting places, and more of them refined (info records it)."""
    cloud = _session_cloud(log, sid, poses)
    T, fit = align_to_map(cloud, poses[0, :3, 3], target, map_poses[:, :3, 3])
    if fit < WEAK_ALIGNMENT:
        T2, fit2 = align_to_map(cloud, poses[0, :3, 3], target, map_poses[:, :3, 3], yaw_step_deg=5.0,
                                n_refine=12, spacing=0.5, reach=6.0)
        info["realigned"] = {"fitness_before": fit, "fitness_after": fit2}
        if fit2 > fit:
            T, fit = T2, fit2
    return T, fit


def _level(log: Log, sid: str, poses: np.ndarray, floor_height: float | None):
    return level_poses(poses, session_floor_planes(log.session(sid)), floor_height)


def ensure_poses(log: Log, cfg: AnnotateConfig, workers, progress: bool) -> None:
    """annotation/<sid>/poses.txt for every session: given poses as they are, else kiss-icp + alignment."""
    sids = log.session_ids()
    map_sid = log.map_session().id
    todo = [s for s in sids if not out.poses_path(log, s).exists()]
    if not todo:
        return
    given = {s: log.session(s).poses() for s in sids}  # validates every poses.txt (SogmError names the file)
    all_given = all(given[s] is not None for s in sids)
    est = [s for s in todo if given[s] is None]
    results = dict(zip(est, _pmap(_odometry_job, [(str(log.root), s, cfg.min_range, progress, cfg.odometry_prior)
                                                  for s in est],
                                  workers)))
    levelled = {}  # sid -> (poses, floor height, frames that saw the floor)
    floor_height = None
    if cfg.level_floor and given[map_sid] is None:
        if map_sid in results:
            levelled[map_sid] = _level(log, map_sid, results[map_sid][0], None)
            floor_height = levelled[map_sid][1]
        else:  # the map's levelled poses were written by an earlier run
            floor_height = _poses_info(log, map_sid).get("floor_height")
    map_poses = given[map_sid] if given[map_sid] is not None else None
    if map_sid in results:
        map_poses = levelled[map_sid][0] if map_sid in levelled else results[map_sid][0]
    elif map_poses is None:  # the map's estimated poses were written by an earlier run
        map_poses = out.annotation_poses(log, map_sid)
    target = None
    for sid in todo:
        s = log.session(sid)
        info = {"source": "given" if given[sid] is not None else "kiss-icp"}
        if given[sid] is None and cfg.odometry_prior and (s.root / "odometry.txt").exists():
            info["motion_prior"] = "odometry.txt"
        poses = given[sid] if given[sid] is not None else results[sid][0]
        if sid in results:
            info["odometry_s"] = results[sid][1]
            if results[sid][2]:
                info["odometry_gaps"] = results[sid][2]
        if sid != map_sid and not all_given:
            if target is None:
                target = _session_cloud(log, map_sid, map_poses)
            t0 = time.perf_counter()
            T, fit = _align(log, sid, poses, target, map_poses, info)
            poses = T @ poses
            info.update(aligned_to=map_sid, alignment_fitness=fit, alignment_s=time.perf_counter() - t0)
            if fit < WEAK_ALIGNMENT:
                info["excluded_from_map"] = True
                logger.error(f"session {sid} of {log.root} does not fit the map session {map_sid} (alignment "
                             f"fitness {fit:.2f}, under {WEAK_ALIGNMENT}, after re-aligning with more candidates): "
                             "it is left out of the shared map and labelled from its own sweeps only")
        if sid in results and cfg.level_floor:
            if sid not in levelled:  # a run: levelled after its alignment, onto the map's floor height
                levelled[sid] = _level(log, sid, poses, floor_height)
            poses, h, n_floor = levelled[sid]
            info.update(floor_height=h, frames_with_floor=n_floor)
        write_json(out.session_dir(log, sid) / "poses.json", info)
        write_json(out.frames_path(log, sid), frames_record(s))
        write_tum(out.poses_path(log, sid), s.stamps, poses)  # written last: marks the poses done


# ---- stage 2: the permanent map ------------------------------------------------------------------
def _trace_job(root: str, sid: str, cfg: AnnotateConfig, progress: bool) -> None:
    log = Log(root)
    if _load_trace(log, sid) is not None:
        return
    src = FrameSource(log.session(sid), out.annotation_poses(log, sid))
    scfg = _session_cfg(cfg, _poses_info(log, sid))
    _save_trace(log, sid, trace_session(src, scfg, scfg.margin_abs, progress))


def _cross_job(root: str, sid: str, cfg: AnnotateConfig, cand: dict, progress: bool) -> None:
    """How session `sid` saw every permanent candidate of the log (own statistics where it hit the voxel
    itself, else ray traced against its frames) and every probe point above low objects.
    -> annotation/<sid>/cross.npz: free, occ per candidate; probe_free, probe_occ per probe."""
    log = Log(root)
    path = out.session_dir(log, sid) / "cross.npz"
    if path.exists():
        with np.load(path) as d:
            if np.array_equal(d["keys"], cand["keys"]) and np.array_equal(d["probes"], cand["probes"]):
                return
    tr = _load_trace(log, sid)
    own = lookup(tr.keys, cand["keys"])
    free = np.where(own >= 0, tr.free[np.maximum(own, 0)], 0).astype(np.int32)
    occ = np.where(own >= 0, tr.occ[np.maximum(own, 0)], 0).astype(np.int32)
    novel = np.flatnonzero(own < 0)
    t0 = time.perf_counter()
    probes = cand["probes"]
    pts = np.vstack([cand["points"][novel], probes])
    nrm = np.vstack([cand["normals"][novel], np.full((len(probes), 3), np.nan)])  # probes: empty space
    f, o = np.zeros(0, np.int32), np.zeros(0, np.int32)
    if len(pts):
        src = FrameSource(log.session(sid), out.annotation_poses(log, sid))
        scfg = _session_cfg(cfg, _poses_info(log, sid))
        f, o = observe(src, tr.sensor, pts, nrm, scfg, scfg.margin_abs, progress, "map check")
    free[novel], occ[novel] = f[:len(novel)], o[:len(novel)]
    save_npz(path, keys=cand["keys"], free=free, occ=occ, probes=probes, probe_free=f[len(novel):],
             probe_occ=o[len(novel):], seconds=np.array(time.perf_counter() - t0))


def _excluded(log: Log) -> list[str]:
    """The sessions left out of the shared map: their alignment to the map session failed (ensure_poses)."""
    return [s for s in log.session_ids() if _poses_info(log, s).get("excluded_from_map")]


def _map_meta(log: Log, cfg: AnnotateConfig) -> dict:
    return {"version": MAP_VERSION, "sessions": log.session_ids(), "map_session": log.map_session().id,
            "excluded": _excluded(log),
            "config": cfg.to_dict()}


def ensure_map(log: Log, cfg: AnnotateConfig, workers, progress: bool) -> None:
    """The permanent map: every session's static voxels (the mapping session's first), minus every
    voxel that any session saw free. Objects moved between sessions leave it; structure stays."""
    mdir = out.map_dir(log)
    want = _map_meta(log, cfg)
    if (mdir / "map.npz").exists():
        have = json.loads((mdir / "meta.json").read_text()) if (mdir / "meta.json").exists() else {}
        have.setdefault("excluded", [])  # maps from before sessions could be left out had none
        if {k: have.get(k) for k in want} != want:
            raise SogmError("annotation was built with other sessions or settings; rerun with --force",
                            mdir / "meta.json")
        return
    map_sid = want["map_session"]
    sids = [map_sid] + [s for s in log.session_ids() if s != map_sid and s not in want["excluded"]]
    _pmap(_trace_job, [(str(log.root), s, cfg, progress) for s in sids], workers)
    keys, pts, nrm, origin = [], [], [], []
    for k, s in enumerate(sids):
        tr = _load_trace(log, s)
        c = permanent_candidates(voxel_state(tr.free, tr.occ, cfg, volume_voxels(tr.spread, cfg)), tr.hits,
                                 tr.ground)
        keys.append(tr.keys[c]), pts.append(tr.centroids[c]), nrm.append(tr.normals[c])
        origin.append(np.full(int(c.sum()), k))
    keys, pts, nrm, origin = map(np.concatenate, (keys, pts, nrm, origin))
    keys, first = np.unique(keys, return_index=True)  # first nomination wins: the mapping session's
    points, normals = pts[first], nrm[first]
    mtr = _load_trace(log, map_sid)
    comp = components(keys)
    low = np.zeros(len(keys), bool)
    probes, probe_comp = np.zeros((0, 3)), np.zeros(0, np.int64)
    if cfg.furniture_prior and len(sids) > 1:
        low, probes, probe_comp = low_small_objects(comp, points, mtr.ground_model.height_at(points[:, :2]),
                                                    cfg.furniture_height, cfg.furniture_extent)
    cand = {"keys": keys, "points": points, "normals": normals, "probes": probes}
    _pmap(_cross_job, [(str(log.root), s, cfg, cand, progress) for s in sids], workers)
    removed = np.zeros(len(keys), bool)
    removed_by = {}
    pf, po = np.zeros(len(probes), np.int64), np.zeros(len(probes), np.int64)
    for s in sids:
        with np.load(out.session_dir(log, s) / "cross.npz") as d:
            gone = seen_free_elsewhere(d["free"], d["occ"], cfg)
            pf += d["probe_free"]
            po += d["probe_occ"]
        removed_by[s] = int(gone.sum())
        removed |= gone
    # A low object is free-standing furniture when the space above its top was seen empty (more of its
    # probes seen free than seen occupied; beams often pass no probe at all, between widely spaced rings).
    above_free = seen_free_elsewhere(pf, po, cfg)
    above_occ = (po >= cfg.min_free) & (po > pf)
    n_comp = int(comp.max()) + 1 if len(comp) else 0
    n_free = np.bincount(probe_comp, above_free, n_comp)
    n_occ = np.bincount(probe_comp, above_occ, n_comp)
    confirmed = (n_free >= 1) & (n_free > n_occ)
    furniture = low & confirmed[comp] & ~removed if len(comp) else low
    keep = ~removed & ~furniture
    meta = dict(want, candidates=int(len(keys)), permanent=int(keep.sum()), removed_by_session=removed_by,
                removed_by_furniture_prior=int(furniture.sum()),
                nominated_by_session={s: int((origin[first] == k).sum()) for k, s in enumerate(sids)})
    write_json(mdir / "meta.json", meta)
    save_npz(mdir / "map.npz", permanent_keys=keys[keep], permanent_points=points[keep],
             permanent_normals=normals[keep], probes=probes, probe_free=pf, probe_occ=po,
             probe_object=probe_comp, **mtr.ground_model.to_arrays())  # last: marks it done


def load_map(log: Log) -> dict:
    with np.load(out.map_dir(log) / "map.npz") as d:
        return {k: d[k] for k in d.files}


# ---- stage 3: labels of one session --------------------------------------------------------------
def _voxel_labels(tr: SessionTrace, perm_keys: np.ndarray, cfg: AnnotateConfig, single: bool):
    """(V,) uint8 label per session voxel and (V,) float score for the vote (1 dynamic, 0 static, nan)."""
    state = voxel_state(tr.free, tr.occ, cfg, volume_voxels(tr.spread, cfg))
    near_perm = near(perm_keys, tr.keys, 1)
    lab = np.full(len(tr.keys), Label.UNCERTAIN, np.uint8)
    lab[state == STATIC] = Label.PERMANENT if single else Label.MOVABLE
    lab[state == DYNAMIC] = Label.DYNAMIC
    lab[near_perm & (state != DYNAMIC)] = Label.PERMANENT
    lab[tr.ground] = Label.GROUND
    score = np.full(len(tr.keys), np.nan)
    score[lab == Label.DYNAMIC] = 1.0
    score[lab == Label.MOVABLE] = 0.0
    if single:
        score[(state == STATIC) & ~near_perm & ~tr.ground] = 0.0
    return lab, score


def label_frame(f, pw: np.ndarray, tr: SessionTrace, vlab: np.ndarray, vscore: np.ndarray,
                cfg: AnnotateConfig, static_label: int, vflat: np.ndarray | None = None) -> np.ndarray:
    """(N,) uint8 labels of one frame from its world points (N, 3) and the session's voxel decisions
    (vflat: flat_normals of the session's voxels, when the caller has them)."""
    idx = lookup(tr.keys, voxel_keys(pw, cfg.voxel))
    lab = np.where(idx >= 0, vlab[np.maximum(idx, 0)], Label.UNCERTAIN).astype(np.uint8)
    if vflat is None:
        vflat = flat_normals(tr.normals, cfg)
    flat = np.zeros(len(pw), bool) if len(tr.keys) == 0 else vflat[np.maximum(idx, 0)]
    lab[tr.ground_model.is_ground(pw, cfg.ground_band, flat, cfg.ground_tight)] = Label.GROUND
    near = np.einsum("ij,ij->i", f.points, f.points) < cfg.min_range ** 2
    lab[near] = Label.UNCERTAIN
    new = np.flatnonzero(~near & ((lab == Label.DYNAMIC) | (lab == Label.MOVABLE) | (lab == Label.UNCERTAIN)
                                  | ((lab == Label.PERMANENT) & np.isfinite(vscore[np.maximum(idx, 0)]))))
    if len(new):
        s = vote(pw[new], vscore[np.maximum(idx[new], 0)], cfg.smooth_radius, cfg.smooth_iterations)
        lab[new] = np.where(np.isnan(s), Label.UNCERTAIN, np.where(s >= 0.5, Label.DYNAMIC, static_label))
    return lab


def _label_timings(log: Log, sid: str, info: dict, labels_s: float) -> dict:
    timings = dict(_trace_timings(log, sid), labels_s=labels_s)
    cross = out.session_dir(log, sid) / "cross.npz"
    if cross.exists():
        with np.load(cross) as d:
            timings["map_check_s"] = float(d["seconds"])
    for k in ("odometry_s", "alignment_s"):
        if k in info:
            timings[k] = info[k]
    return timings


def label_session(root: str, sid: str, cfg: AnnotateConfig, progress: bool = True) -> dict:
    log = Log(root)
    t0 = time.perf_counter()
    session = log.session(sid)
    info = _poses_info(log, sid)
    poses = out.annotation_poses(log, sid)
    tr = _load_trace(log, sid)
    if tr is None:  # cache deleted: own statistics suffice for labelling
        _trace_job(root, sid, cfg, progress)
        tr = _load_trace(log, sid)
    m = load_map(log)
    # a session that does not fit the map is labelled as a log of its own: from its own sweeps, not the map
    alone = bool(info.get("excluded_from_map"))
    single = len(log.session_ids()) == 1 or alone
    scfg = _session_cfg(cfg, info)
    vlab, vscore = _voxel_labels(tr, m["permanent_keys"][:0] if alone else m["permanent_keys"], scfg, single)
    static_label = Label.PERMANENT if single else Label.MOVABLE
    vflat = flat_normals(tr.normals, cfg)
    src = FrameSource(session, poses, budget_mb=0)
    counts = np.zeros(len(Label), np.int64)
    ranges = np.full(len(session), np.nan)
    for i in tqdm(range(len(session)), desc=f"labels {sid}", disable=not progress, leave=False):
        f, pw = src.get(i)
        lab = label_frame(f, pw, tr, vlab, vscore, scfg, static_label, vflat)
        counts += np.bincount(lab, minlength=len(Label))
        ranges[i] = median_range(f.points, cfg.min_range)
        save_npy(out.labels_path(log, sid, f.stamp), lab)
    timings = _label_timings(log, sid, info, time.perf_counter() - t0)
    total = sum(timings.values())
    checks, poor = sanity(tr, float(np.nanmedian(ranges)) if np.isfinite(ranges).any() else float("nan"),
                          cfg.volume_spread, never_moves(poses))
    travel = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()) if len(poses) > 1 else 0.0
    n = int(counts.sum())
    report = {
        "session": sid, "role": session.role, "frames": len(session), "points": n,
        "skipped_frames": len(session.skipped), "skipped": skipped_record(session),
        "counts": {LABEL_NAMES[k]: int(c) for k, c in enumerate(counts)},
        "shares": {LABEL_NAMES[k]: round(float(c) / max(n, 1), 5) for k, c in enumerate(counts)},
        "poses": info, "travel_m": round(travel, 3), "timings_s": {k: round(v, 4) for k, v in timings.items()},
        "frames_per_s": round(len(session) / max(total, 1e-9), 3),
        "warnings": session_warnings(session, info, poses, single) + poor,
        "sensor": tr.sensor.to_dict(), "sanity": checks, "voxels": int(len(tr.keys)), "config": cfg.to_dict(),
    }
    write_json(out.report_path(log, sid), report)  # last: marks the session finished
    return report


# ---- entry point ---------------------------------------------------------------------------------
def annotate_log(log_or_path, workers: int = 1, session: str | None = None, progress: bool = True,
                 force: bool = False, config: AnnotateConfig | None = None) -> dict:
    """Annotate every session of a log (or only `session`); returns {session id: report dict}.

    Finished sessions (report.json present) are skipped; `force` rebuilds everything from scratch (with
    `session`: only that session's labels, keeping the shared poses and map other jobs may be using)."""
    log = out.as_log(log_or_path)
    cfg = config or AnnotateConfig()
    sids = log.session_ids()
    if not sids:
        raise SogmError("log has no sessions", log.root / "sessions")
    if session is not None:
        log.session(session)  # raises naming the missing session
    if force and session is not None:  # one session again (its labels and report); map and poses stay
        for name in ("labels", "report.json"):
            p = out.session_dir(log, session) / name
            shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
    elif force and log.annotation_dir.exists():
        shutil.rmtree(log.annotation_dir)
    for s in sids:  # fail early on broken sessions, before any work
        sess = log.session(s)
        sess.meta
        sess.stamps
    redo_changed_sessions(log)
    targets = [session] if session is not None else sids
    todo = [s for s in targets if not out.is_annotated(log, s)]
    if todo:
        t0 = time.perf_counter()
        pool = _Workers(workers)
        try:
            ensure_poses(log, cfg, pool, progress)
            ensure_map(log, cfg, pool, progress)
            pool.map(label_session, [(str(log.root), s, cfg, progress) for s in todo])
        finally:
            pool.close()
            clear_frame_cache()
        if progress:
            logger.info(f"annotated {len(todo)} session(s) of {log.root} in {time.perf_counter() - t0:.1f} s "
                        f"-> {log.annotation_dir}")
    return {s: out.read_report(log, s) for s in targets}
