"""`sogm run BAG_OR_FOLDER... --topic /points --out DIR`: a user's own recording to costmaps their ROS tools load.

Stages, each ending with a marker in DIR/.stages/ (a rerun resumes at the first unfinished stage; import,
annotation and training also resume midway):
    import      one session per source, the first mapping the place; bags bring the lidar's mount (/tf_static)
                and, for a single source, the odometry (/tf or /odom) as the session's poses (--odometry)
    annotate    sogm annotate; labels: the SOGM training targets
    train       the `small` preset for --train-minutes (or --weights FILE: those weights, no training)
    calibrate   on the validation session
    costmaps    every --every-th frame of the last session, through sogm.costmap.live (the ROS 2 node's path):
                costmaps/costmap_<frame>.npz, one .png, latency.json, and the OccupancyGrid MCAP costmaps_mcap/
    map         the annotation's permanent map as a nav2 map: map/map.yaml + map/map.pgm
    view        a rerun recording (run.rrd) and the annotated map overview (overview.png)
    summary     SUMMARY.md (with the pictures) and summary.json

Sessions: with three or more sources, training takes all but the last two, the second-to-last validates (and
calibrates) and the last one gets the costmaps, used for nothing else. With two, the first trains and the second
validates and gets the costmaps. One source is one session: it trains, calibrates and gets the costmaps, and the
summary says that the costmaps are then of a session the network trained on.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from sogm.commands import run_command
from sogm.commands.demo import training_processes
from sogm.commands.stages import Stages
from sogm.core.errors import SogmError
from sogm.core.io import write_json, write_text
from sogm.costmap.live import Latencies, replay_session, session_live
from sogm.costmap.nav2 import Nav2Costmap
from sogm.costmap.risk import RiskConfig
from sogm.costmap.ros_export import (
    FREE_PIXEL,
    HORIZONS,
    OCCUPIED_PIXEL,
    permanent_map_2d,
    write_costmap_mcap,
    write_nav2_map,
)
from sogm.data.annotation import annotation_poses
from sogm.data.log import Log
from sogm.importers import ODOMETRY
from sogm.importers.bags import BASE_FRAME, bag_kind
from sogm.importers.session_writer import safe_id
from sogm.inference.predict import Predictor
from sogm.inference.shipped import weights_path
from sogm.model.config import PRESETS

TRACE_MIN_COSTMAPS = 20  # fewer costmaps than this are predicted untraced
STAGES = ("import", "annotate", "labels", "train", "calibrate", "costmaps", "map", "view", "summary")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", type=Path, nargs="+", metavar="BAG_OR_FOLDER",
                   help="ROS 1/2 bags, .mcap files or folders of frames, one session each (the first maps the place)")
    p.add_argument("--out", type=Path, required=True, help="output folder (resumed when it holds an earlier run)")
    p.add_argument("--topic", help="PointCloud2 topic of the bags (default: the only one)")
    p.add_argument("--base-frame", default=BASE_FRAME, help="the robot frame the lidar is mounted on (/tf_static)")
    p.add_argument("--odometry", default="auto", choices=ODOMETRY,
                   help="poses from the bag's /tf or /odom (with the mount) instead of kiss-icp; auto: for a "
                        "single bag that has them (several bags have an odometry frame each: kiss-icp aligns them); "
                        "where kiss-icp estimates the poses, the odometry is its motion prior (odometry.txt)")
    p.add_argument("--weights", metavar="NAME_OR_PATH",
                   help="weights to use instead of training: a shipped name (small: trained on simulated worlds), "
                        "a file of `sogm export`, a checkpoint (.pt) or a run folder")
    p.add_argument("--train-minutes", type=float, default=15.0, help="training time budget (default 15)")
    p.add_argument("--max-steps", type=int, help="also stop training after this many steps")
    p.add_argument("--preset", default="small", choices=sorted(PRESETS), help="network and training preset")
    p.add_argument("--config", metavar="FILE", help="training config file (as sogm train --config)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a training setting (as sogm train --set; repeatable)")
    p.add_argument("--every", type=int, default=1, metavar="N", help="costmaps at every N-th frame (default 1)")
    p.add_argument("--horizons", type=float, nargs="+", default=list(HORIZONS),
                   help="dynamic layers written to the MCAP, s ahead (default 0 1 2 3 4)")
    p.add_argument("--no-npz", action="store_true", help="write the costmaps to the MCAP only")
    p.add_argument("--map-resolution", type=float, default=0.1, help="m per pixel of the nav2 map (default 0.1)")
    p.add_argument("--view-frames", type=int, default=40, help="frames per session in the rerun recording")
    p.add_argument("--workers", type=int, default=2, help="annotation worker processes")
    p.add_argument("--processes", type=int, help="training processes (default: 2 on a CPU with 2 threads, else 1)")
    p.add_argument("--device", help="cpu, cuda, ... (default: cuda when available)")
    p.add_argument("--seed", type=int, default=0)


def _session_name(src: Path) -> str:
    if src.is_file() and bag_kind(src) in ("ros2", "mcap") and (src.parent / "metadata.yaml").is_file():
        return src.parent.name
    return src.stem if src.is_file() else src.name


def session_ids(srcs: list[Path]) -> list[str]:
    """One session id per source, from its name, made unique."""
    out: list[str] = []
    for s in srcs:
        base = safe_id(_session_name(s))
        sid, k = base, 2
        while sid in out:
            sid, k = f"{base}_{k}", k + 1
        out.append(sid)
    return out


def split(ids: list[str]) -> dict:
    """Which sessions train, validate (and calibrate) and get the costmaps (module docstring)."""
    if len(ids) == 1:
        return {"train": ids, "validation": None, "calibration": ids[0], "costmaps": ids[0], "test": None,
                "costmaps_trained_on": True}
    if len(ids) == 2:
        return {"train": ids[:1], "validation": ids[1], "calibration": ids[1], "costmaps": ids[1], "test": None,
                "costmaps_trained_on": False}
    return {"train": ids[:-2], "validation": ids[-2], "calibration": ids[-2], "costmaps": ids[-1], "test": ids[-1],
            "costmaps_trained_on": False}


def _check_out(out: Path, args, ids: list[str]) -> None:
    """OUT/run_args.json: a rerun into OUT must read the same sources."""
    record = {"sources": [str(s.resolve()) for s in args.src], "sessions": ids, "topic": args.topic,
              "base_frame": args.base_frame,
              "weights": None if args.weights is None else str(weights_path(args.weights).resolve())}
    path = out / "run_args.json"
    if path.exists():
        have = json.loads(path.read_text())
        if {k: have.get(k) for k in record} != record:
            raise SogmError("holds a run of other sources or settings (run_args.json); choose another --out", out)
    else:
        write_json(path, record)


def _load_weights(src: Path):
    """A file of `sogm export` loads as plain tensors and numbers; a training checkpoint (with its RNG states) only
    with weights_only=False: a run folder or checkpoint the user made and trusts."""
    try:
        return torch.load(src, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - torch's unpickling errors have several types
        return torch.load(src, map_location="cpu", weights_only=False)


def install_weights(weights: str | Path, run_dir: Path) -> dict:
    """Make run_dir a run folder holding the given weights (a shipped name, a file or a run folder): config.json
    and checkpoints/best.pt."""
    weights = weights_path(weights)
    src = weights
    if weights.is_dir():
        src = next((weights / "checkpoints" / n for n in ("best.pt", "last.pt")
                    if (weights / "checkpoints" / n).is_file()), None)
        if src is None:
            raise SogmError("not a run folder with checkpoints/best.pt or last.pt", weights)
    if not src.is_file():
        raise SogmError("no such weights file", src)
    try:
        ck = _load_weights(src)
    except Exception as e:  # noqa: BLE001 - torch raises many types on a bad file
        raise SogmError(f"cannot read the weights: {e}", src) from None
    config = ck.get("config") if isinstance(ck, dict) else None
    for cfg_file in (src.parent.parent / "config.json", weights / "config.json"):
        if config is None and cfg_file.is_file():
            config = json.loads(cfg_file.read_text())
    if config is None or "model" not in ck:
        raise SogmError("not a sogm checkpoint (needs its model weights and config, or the run's config.json)", src)
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    write_json(run_dir / "config.json", config)
    shutil.copyfile(src, run_dir / "checkpoints" / "best.pt")
    info = {"weights_from": str(src.resolve()), "global_step": ck.get("global_step"), "about": ck.get("about")}
    write_json(run_dir / "weights.json", info)
    return info


def run(args: argparse.Namespace) -> int:
    if args.every < 1:
        raise SogmError(f"--every must be >= 1, got {args.every}")
    for s in args.src:
        if not s.exists():
            raise SogmError("source not found", s)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    ids = session_ids(args.src)
    _check_out(out, args, ids)
    log_dir, run_dir = out / "log", out / "train"
    plan = split(ids)
    stages = Stages(out, "run", STAGES)

    def sogm(*argv) -> None:
        rc = run_command([str(a) for a in argv if a is not None])
        if rc != 0:
            raise SogmError(f"stage 'sogm {argv[0]}' failed with exit code {rc}", out)

    for name, fn in _stage_functions(args, sogm, ids, plan, log_dir, run_dir, out).items():
        stages.run(name, fn)
    print(f"[run] summary in {out / 'SUMMARY.md'}")
    return 0


def _stage_functions(args, sogm, ids: list[str], plan: dict, log_dir: Path, run_dir: Path, out: Path) -> dict:
    def import_():
        for src, sid in zip(args.src, ids):
            bag = bag_kind(src) is not None
            odometry = args.odometry if len(ids) == 1 or args.odometry != "auto" else "none"
            sogm("import", src, log_dir, "--session-id", sid, *(["--topic", args.topic] if args.topic else []),
                 *(["--odometry", odometry, "--base-frame", args.base_frame] if bag else []))

    def train():
        if args.weights is not None:
            info = install_weights(args.weights, run_dir)
            print(f"[run] weights from {info['weights_from']}: no training")
            return
        resume = ["--resume"] if (run_dir / "config.json").exists() else []
        settings = ["--config", args.config] if args.config else ["--preset", args.preset]
        sogm("train", log_dir, *settings, *sum((["--set", s] for s in args.sets), []), "--out", run_dir,
             "--max-minutes", args.train_minutes, *(["--max-steps", args.max_steps] if args.max_steps else []),
             *(["--val-sessions", plan["validation"]] if plan["validation"] else []),
             *(["--test-sessions", plan["test"]] if plan["test"] else []), "--seed", args.seed,
             "--processes", args.processes or training_processes(run_dir), *resume,
             *(["--device", args.device] if args.device else []))

    def view():
        sogm("view", log_dir, "--out", out / "run.rrd", "--run", run_dir, "--max-frames", args.view_frames,
             "--png", out / "overview.png")

    return {"import": import_, "annotate": lambda: sogm("annotate", log_dir, "--workers", args.workers, "--quiet"),
            "labels": lambda: sogm("sogm-labels", log_dir, "--source", "annotation"),
            "train": train,
            "calibrate": lambda: sogm("calibrate", run_dir, log_dir, "--sessions", plan["calibration"],
                                      *(["--device", args.device] if args.device else [])),
            "costmaps": lambda: write_json(out / "costmaps" / "latency.json", costmaps_stage(args, log_dir, run_dir,
                                                                                             plan, out)),
            "map": lambda: write_json(out / "map" / "map.json", map_stage(log_dir, out / "map", args.map_resolution)),
            "view": view,
            "summary": lambda: write_summary(out, log_dir, run_dir, plan, args)}


def world_frame(log: Log) -> str:
    """The name of the annotation's world frame: the odometry's frame where every session's poses came from it,
    else `map` (the mapping session's first lidar pose, levelled on its floor)."""
    frames = {(s.meta.get("frame_ids") or {}).get("odometry") if (s.meta.get("odometry") or {}).get("used_as_poses")
              else None for s in log.sessions()}
    return frames.pop() if len(frames) == 1 and None not in frames else "map"


def costmaps_stage(args, log_dir: Path, run_dir: Path, plan: dict, out: Path) -> dict:
    """Costmaps of the costmap session through the live path: npz per costmap, the MCAP, one PNG; -> latency."""
    log = Log(log_dir)
    session = log.session(plan["costmaps"])
    predictor = Predictor.from_run(run_dir, device=args.device)
    # tracing the 2D stages costs seconds once and pays back over many sweeps (sogm.inference.predict)
    predictor.trace = predictor.trace and len(range(0, len(session), args.every)) >= TRACE_MIN_COSTMAPS
    live = session_live(predictor, session, RiskConfig())
    lat = Latencies()
    folder = out / "costmaps"
    folder.mkdir(parents=True, exist_ok=True)
    best: dict = {"score": -1.0}

    def costmaps():
        for i, cm in replay_session(live, session, annotation_poses(log, session.id), args.every, lat):
            if not args.no_npz:
                cm.save_npz(folder / f"costmap_{i:06d}.npz")
            score = float((cm.dynamic_cost >= 253).sum()) + 1e-3 * float(cm.dynamic_risk.sum())
            if score > best["score"]:
                best.update(score=score, index=i, costmap=cm)
            yield cm

    counts = write_costmap_mcap(out / "costmaps_mcap", costmaps(), args.horizons, world_frame(log))
    if "costmap" not in best:
        raise SogmError(f"no frame of session {session.id} has the run's window of sweeps", session.root)
    cm: Nav2Costmap = best["costmap"]
    cm.save_png(folder / f"costmap_{best['index']:06d}.png")  # the frame with the most lethal dynamic cells
    return {"session": session.id, "every": args.every, "frame_id": cm.frame_id, "shown": best["index"],
            "device": str(predictor.device), "torch_threads": torch.get_num_threads(), "traced": predictor.trace,
            "load_average": list(os.getloadavg()),
            "topics": counts,
            **lat.summary()}


def map_stage(log_dir: Path, folder: Path, resolution: float) -> dict:
    m = permanent_map_2d(Log(log_dir), resolution)
    write_nav2_map(folder, m)
    return {"resolution": m.resolution, "origin": [float(m.origin[0]), float(m.origin[1]), 0.0],
            "width": int(m.pixels.shape[1]), "height": int(m.pixels.shape[0]),
            "occupied": int((m.pixels == OCCUPIED_PIXEL).sum()), "free": int((m.pixels == FREE_PIXEL).sum()),
            "frame": world_frame(Log(log_dir))}


def _mount_line(meta: dict) -> str:
    ids = meta.get("frame_ids") or {}
    T = meta.get("T_base_lidar")
    if T is None:
        return (f"lidar frame `{ids.get('lidar') or 'unknown'}`: no mount found (no /tf_static to the base frame), so "
                "the lidar frame is taken as `base_link`")
    T = np.asarray(T, float)
    rpy = np.degrees(Rotation.from_matrix(T[:3, :3]).as_euler("xyz"))
    return (f"lidar frame `{ids.get('lidar')}` mounted on `{ids.get('base')}` ({meta.get('mount_source')}): "
            f"T_base_lidar translation ({T[0, 3]:.3f}, {T[1, 3]:.3f}, {T[2, 3]:.3f}) m, roll/pitch/yaw "
            f"({rpy[0]:.1f}, {rpy[1]:.1f}, {rpy[2]:.1f}) deg")


def _odometry_line(meta: dict) -> str:
    odo = meta.get("odometry") or {}
    have = odo.get("available") or {}
    if not have:
        return "odometry: none in the source; poses estimated by `sogm annotate` (kiss-icp)"
    used = odo.get("used_as_poses")
    found = ", ".join(f"{v['topic']} ({v['frame']} -> {v['child_frame']}, {v['messages']} messages)"
                      for v in have.values())
    if used:
        return (f"odometry: {found}; {have[used]['topic']} composed with the mount is the session's poses.txt "
                "(T_odom_lidar), used as given by the annotation")
    return f"odometry: {found}; not used as poses (kiss-icp estimated them)"


def _training_lines(run_dir: Path, plan: dict) -> list[str]:
    weights = run_dir / "weights.json"
    if weights.exists():
        w = json.loads(weights.read_text())
        lines = [f"No training: the weights of `{w['weights_from']}` (step {w.get('global_step')})."]
    else:
        s = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
        best = s.get("best_score")
        best = f"; best validation score {best:.3f}" if isinstance(best, (int, float)) and np.isfinite(best) else ""
        lines = [f"Trained ({run_dir.name}/) on {', '.join(plan['train'])}: {s.get('global_step')} steps in "
                 f"{s.get('minutes', 0):.1f} min ({s.get('stopped')}){best}."]
    if plan["validation"]:
        lines.append(f"best.pt chosen and the forecast calibrated on {plan['validation']}, against the annotation's "
                     "labels.")
    else:
        lines.append(f"One session: no validation (the last checkpoint is used), calibrated on {plan['calibration']}, "
                     "the session it trained on.")
    return lines


def _costmap_lines(out: Path, plan: dict, lat: dict) -> list[str]:
    where = ("**a session the network trained on** (the recording is a single session: give several bags to "
             "get costmaps of a session it never saw)" if plan["costmaps_trained_on"] else
             "a session the network did not train on" + (" (it chose the checkpoint and the calibration)"
                                                         if plan["costmaps"] == plan["validation"] else ""))
    t = lat.get("total_ms", {})
    traced = (f"; the first, with one-off tracing, {lat.get('first_ms') or 0:.0f} ms" if lat.get("traced")
              else ", untraced (few costmaps)")
    topics = ", ".join(f"`{k}`" for k in lat.get("topics", {}) if k != "/sogm/robot_pose")
    every = "every frame" if lat.get("every") == 1 else f"every {lat.get('every')}-th frame"
    return [f"{lat.get('costmaps')} costmaps of session {plan['costmaps']}, at {every} with the run's window of "
            f"sweeps: {where}.", "",
            f"Frame: `{lat.get('frame_id')}`, levelled (the robot's base frame with roll and pitch removed, x "
            "forward): the SOGM grid, centred on the lidar in the lidar frame as the network was trained, becomes "
            "costmaps through the mount T_base_lidar (sogm.costmap.frames). Every npz (`frame_id`) and MCAP message "
            "(`header.frame_id`) names it.", "",
            f"Latency, the ROS 2 node's code path (sogm.costmap.live): {t.get('median', float('nan')):.0f} ms per "
            f"sweep (median; p90 {t.get('p90', float('nan')):.0f} ms; network {lat['network_ms'].get('median', 0):.0f}"
            f" ms, risk and costmaps {lat['costmap_ms'].get('median', 0):.0f} ms; CPU time "
            f"{lat.get('cpu_ms', {}).get('median', 0):.0f} ms) on {lat.get('device')} with "
            f"{lat.get('torch_threads')} threads{traced}, load average {lat.get('load_average', [0])[0]:.1f} "
            "(wall times grow with the machine's load).",
            "", f"`costmaps_mcap/` (ROS 2 bag, MCAP): nav_msgs/msg/OccupancyGrid on {topics}, nav2's values "
            "(0..252 -> 0..98, 253 -> 99, 254 -> 100, 255 -> -1), header.stamp the sweep's, info.map_load_time the "
            "instant a layer forecasts; `/sogm/robot_pose` (PoseStamped) in the world frame; `ros2 bag play "
            "costmaps_mcap`.", "",
            f"![costmap](costmaps/costmap_{lat.get('shown', 0):06d}.png)", ""]


def summary_markdown(out: Path, log: Log, run_dir: Path, plan: dict, seconds: dict) -> tuple[str, dict]:
    lat = json.loads((out / "costmaps" / "latency.json").read_text())
    mp = json.loads((out / "map" / "map.json").read_text())
    lines = ["# sogm run", "", "| session | role | frames | s | source |", "|---|---|---|---|---|"]
    for s in log.sessions():
        lines.append(f"| {s.id} | {s.role} | {len(s)} | {s.stamps[-1] - s.stamps[0]:.1f} | `{s.meta.get('source')}` |")
    lines += ["", "## Frames", ""]
    for s in log.sessions():
        lines += [f"- {s.id}: {_mount_line(s.meta)}; {_odometry_line(s.meta)}."]
    lines += ["", "## Training", "", *_training_lines(run_dir, plan), "", "## Costmaps", "",
              *_costmap_lines(out, plan, lat), "## Map", "",
              f"`map/map.yaml` + `map/map.pgm` (nav2 map_server, trinary): the permanent map between 0.15 and 1.9 m "
              f"above the floor, {mp['width']} x {mp['height']} pixels of {mp['resolution']:g} m, origin "
              f"{mp['origin']} in the annotation's world frame `{mp['frame']}` ({mp['occupied']} occupied, "
              f"{mp['free']} free pixels). `/sogm/robot_pose` in the MCAP places each costmap in that frame.", "",
              "![overview](overview.png)", "",
              "Files: log/ (the imported and annotated log), train/ (the run), costmaps/, costmaps_mcap/, map/, "
              "overview.png, run.rrd (`rerun run.rrd`), summary.json.", "",
              "Stage times: " + ", ".join(f"{k} {v}" for k, v in seconds.items()), ""]
    data = {"split": plan, "costmaps": lat, "map": mp, "stages": seconds,
            "sessions": {s.id: {k: s.meta.get(k) for k in ("role", "source", "frame_ids", "T_base_lidar",
                                                            "mount_source", "odometry")} for s in log.sessions()},
            "topics": lat.get("topics", {})}
    return "\n".join(lines), data


def write_summary(out: Path, log_dir: Path, run_dir: Path, plan: dict, args) -> None:
    text, data = summary_markdown(out, Log(log_dir), run_dir, plan, Stages(out, "run", STAGES).seconds())
    write_json(out / "summary.json", data)
    write_text(out / "SUMMARY.md", text)
