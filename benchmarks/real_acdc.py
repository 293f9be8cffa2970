"""A real recording through import and annotation: 250 VLP-32C sweeps of a car driving through a campus.

The data (MIT licence, Institute for Automotive Engineering (ika), RWTH Aachen University; from the public
repository ika-rwth-aachen/acdc-notebooks) are organised range images (32, 240, 6) = x, y, z, intensity, range,
camera-made semantic label, cropped to the front camera's field of view; they live in ../shared/real/ beside the
repository and are never copied into it. The benchmark imports train/ and val/ as one session (one drive), runs
`sogm annotate` with estimated poses (kiss-icp; the data bring none), and scores the annotation's labels against
the camera classes: a static class (Road, Sidewalk, Building, Pole, Vegetation) labelled dynamic is a false
positive; cars may be parked, so a mover class's dynamic share is only an upper bound on what moved. It also
reports the odometry's path (length, straightness, direction in the sensor frame: a car drives forward, +x) and
renders a top-down map and one sweep in range-image layout.

    python benchmarks/real_acdc.py --out runs/real_acdc               # all 250 sweeps (~1-2 min on 2 cores)
    python benchmarks/real_acdc.py --frames 40 --out /tmp/acdc40        # the first 40 sweeps
    python benchmarks/real_acdc.py --start 105 --frames 67 --out /tmp/acdc_gapfree   # 6.6 s without gaps
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sogm.annotate import annotate_log, annotation_labels, annotation_poses
from sogm.annotate.odometry import odometry_gaps
from sogm.core.classes import LABEL_COLORS, LABEL_NAMES, Label
from sogm.data.log import Log
from sogm.importers import import_log
from sogm.importers.arrays import read_kept

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / ".." / "shared" / "real" / "acdc-vlp32c-front"
CLASSES = ("Road", "Sidewalk", "Building", "Pole", "Vegetation", "Person", "TwoWheeler", "Car", "Truck", "Bus",
           "None")
STATIC = ("Road", "Sidewalk", "Building", "Pole", "Vegetation")
MOVERS = ("Person", "TwoWheeler", "Car", "Truck", "Bus")
# the Cityscapes palette for the camera classes (None: light grey)
CLASS_COLORS = ((128, 64, 128), (244, 35, 232), (70, 70, 70), (153, 153, 153), (107, 142, 35), (220, 20, 60),
                (119, 11, 32), (0, 0, 142), (0, 0, 70), (0, 60, 100), (210, 210, 210))
LABELS = tuple(Label)  # uncertain, ground, permanent, movable, dynamic


def cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def source_folders(data: Path, frames: int | None, tmp: Path, start: int = 0) -> list[Path]:
    """train/ and val/, or a folder of links to `frames` sweeps of the drive from sweep `start` on."""
    folders = [data / "train", data / "val"]
    if frames is None and start == 0:
        return folders
    files = sorted((p for d in folders for p in d.glob("*.npy")), key=lambda p: int(p.stem))
    files = files[start:] if frames is None else files[start:start + frames]
    sub = tmp / f"sweeps{start}+{len(files)}"
    sub.mkdir(parents=True, exist_ok=True)
    for p in files:
        if not (sub / p.name).exists():
            (sub / p.name).symlink_to(p.resolve())
    return [sub]


def camera_class(values: np.ndarray) -> np.ndarray:
    """Camera labels (floats in the arrays) -> class index; NaN or out of range -> None."""
    v = np.nan_to_num(np.asarray(values, np.float64), nan=-1)
    c = np.round(v).astype(np.int64)
    return np.where((c >= 0) & (c < len(CLASSES)), c, CLASSES.index("None"))


def confusion(log: Log, sid: str) -> np.ndarray:
    """(classes, labels) point counts: camera class x annotation label, over every frame."""
    s = log.session(sid)
    conf = np.zeros((len(CLASSES), len(LABELS)), np.int64)
    for i in range(len(s)):
        lab = annotation_labels(log, sid, i)
        cam = camera_class(read_kept(s, i)["label"])
        np.add.at(conf, (cam, lab), 1)
    return conf


def label_shares(conf: np.ndarray) -> dict:
    rows = {}
    for k, name in enumerate(CLASSES):
        n = int(conf[k].sum())
        rows[name] = {"points": n, **{LABEL_NAMES[int(lab)]: float(conf[k, int(lab)] / max(n, 1)) for lab in LABELS}}
    for group, names in (("static classes", STATIC), ("mover classes", MOVERS), ("all", CLASSES)):
        c = conf[[CLASSES.index(n) for n in names]].sum(0)
        n = int(c.sum())
        rows[group] = {"points": n, **{LABEL_NAMES[int(lab)]: float(c[int(lab)] / max(n, 1)) for lab in LABELS}}
    return rows


def odometry_stats(stamps: np.ndarray, poses: np.ndarray) -> dict:
    """The path's length, straightness and direction in the sensor frame (each step seen from the frame before)."""
    xyz = poses[:, :3, 3]
    steps = np.einsum("nji,nj->ni", poses[:-1, :3, :3], xyz[1:] - xyz[:-1])  # R^T (p_i+1 - p_i)
    length = np.linalg.norm(steps, axis=1)
    path = float(length.sum())
    end = float(np.linalg.norm(xyz[-1] - xyz[0]))
    moving = length > 0.05
    heading = np.degrees(np.arctan2(steps[:, 1], steps[:, 0]))
    backward = steps[:, 0] < 0
    gaps = set(odometry_gaps(stamps).tolist())  # step k goes to frame k + 1
    at_gap = np.array([k + 1 in gaps for k in range(len(steps))], bool)
    speed = length / np.diff(stamps)
    return {"path_m": path, "end_to_end_m": end, "straightness": end / max(path, 1e-9),
            "forward_share_of_path": float(length[np.abs(heading) < 45].sum() / max(path, 1e-9)),
            "median_abs_heading_deg": float(np.median(np.abs(heading[moving]))) if moving.any() else float("nan"),
            "backward_steps": int(backward.sum()), "backward_steps_at_gaps": int((backward & at_gap).sum()),
            "gaps": len(gaps), "steps": int(len(steps)), "median_speed_m_s": float(np.median(speed)),
            "duration_s": float(stamps[-1] - stamps[0])}


def _world(log: Log, sid: str, poses: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = log.session(sid)
    pts, lab, cam = [], [], []
    for i in range(len(s)):
        f = s.read_frame(i)
        near = np.linalg.norm(f.points, axis=1) < max_range
        pts.append(f.points[near].astype(np.float64) @ poses[i, :3, :3].T + poses[i, :3, 3])
        lab.append(annotation_labels(log, sid, i)[near])
        cam.append(camera_class(read_kept(s, i)["label"])[near])
    return np.vstack(pts), np.concatenate(lab), np.concatenate(cam)


def _majority_image(xy: np.ndarray, cls: np.ndarray, n_cls: int, lo: np.ndarray, shape: tuple, cell: float,
                    salient: tuple[int, ...] = ()):
    """(H, W) index of the most frequent class per cell (the most frequent `salient` class where those make a
    quarter of the cell's points), -1 where empty."""
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    flat = ij[:, 1] * shape[1] + ij[:, 0]
    counts = np.bincount(flat * n_cls + cls, minlength=shape[0] * shape[1] * n_cls).reshape(-1, n_cls)
    n = counts.sum(1)
    img = np.where(n > 0, counts.argmax(1), -1)
    if salient:
        sal = counts[:, list(salient)]
        shown = (n > 0) & (sal.sum(1) >= 0.25 * n)
        img[shown] = np.asarray(salient)[sal[shown].argmax(1)]
    return img.reshape(shape)


def _rgb(img: np.ndarray, colors) -> np.ndarray:
    pal = np.vstack([np.array(colors, np.uint8), [[255, 255, 255]]])  # -1 -> white
    return pal[np.where(img < 0, len(colors), img)]


def render_map(path: Path, log: Log, sid: str, poses: np.ndarray, cell: float = 0.3, max_range: float = 40.0):
    """Top-down map of every sweep's points in the estimated world frame: annotation labels beside camera classes,
    each cell coloured by its most frequent label (dynamic, or a mover class, where they make a quarter of its
    points), the estimated path in black with its odometry restarts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    pts, lab, cam = _world(log, sid, poses, max_range)
    lo, hi = pts[:, :2].min(0) - 1, pts[:, :2].max(0) + 1
    shape = (int((hi[1] - lo[1]) / cell) + 1, int((hi[0] - lo[0]) / cell) + 1)
    label_colors = [LABEL_COLORS[lb] for lb in LABELS]
    movers = tuple(CLASSES.index(n) for n in MOVERS)
    img_lab = _majority_image(pts[:, :2], lab, len(LABELS), lo, shape, cell, (int(Label.DYNAMIC),))
    img_cam = _majority_image(pts[:, :2], cam, len(CLASSES), lo, shape, cell, movers)
    panels = [("sogm annotate (kiss-icp poses)", _rgb(img_lab, label_colors), [LABEL_NAMES[int(lb)] for lb in LABELS],
               label_colors), ("camera classes", _rgb(img_cam, CLASS_COLORS), list(CLASSES), CLASS_COLORS)]
    restarts = odometry_gaps(log.session(sid).stamps)
    wide = shape[1] > 2 * shape[0]  # a long straight drive: panels above one another, else side by side
    fig, axes = plt.subplots(2 if wide else 1, 1 if wide else 2, figsize=(11, 8) if wide else (12, 6))
    for ax, (title, rgb, names, colors) in zip(axes, panels):
        ax.imshow(rgb, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), interpolation="nearest")
        ax.plot(poses[:, 0, 3], poses[:, 1, 3], "k-", lw=1.0)
        ax.plot(poses[0, 0, 3], poses[0, 1, 3], "ko", ms=4)
        ax.plot(poses[restarts, 0, 3], poses[restarts, 1, 3], "kx", ms=5)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(handles=[Patch(color=np.array(c) / 255, label=n) for n, c in zip(names, colors)], fontsize=7,
                  loc="best", ncol=2 if len(names) > 6 else 1, framealpha=0.8)
    fig.suptitle(f"{len(poses)} real VLP-32C sweeps (front crop, points within {max_range:g} m); {cell:g} m cells "
                 "coloured by their most frequent label (dynamic / a mover class where a quarter of the points);\n"
                 "estimated path from the dot, x: odometry restarts at gaps in the stamps. Data: ika, RWTH Aachen "
                 "University (MIT licence)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def pick_sweep(log: Log, sid: str) -> int:
    """The sweep with the most person and two-wheeler points (then car points): one worth looking at."""
    s = log.session(sid)
    best, key = 0, (-1, -1)
    for i in range(len(s)):
        cam = camera_class(read_kept(s, i)["label"])
        k = (int(np.isin(cam, [5, 6]).sum()), int((cam == 7).sum()))
        if k > key:
            best, key = i, k
    return best


def render_sweep(path: Path, log: Log, sid: str, i: int) -> None:
    """One sweep in range-image layout (rows = lasers, columns = azimuth): annotation labels above camera classes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    s = log.session(sid)
    meta = s.meta["range_image"]
    kept = read_kept(s, i)
    lab = annotation_labels(log, sid, i)
    img_lab = np.full((meta["rows"], meta["cols"]), -1)
    img_cam = np.full((meta["rows"], meta["cols"]), -1)
    img_lab[kept["row"], kept["col"]] = lab
    img_cam[kept["row"], kept["col"]] = camera_class(kept["label"])
    label_colors = [LABEL_COLORS[lb] for lb in LABELS]
    fig, axes = plt.subplots(2, 1, figsize=(11, 4.6))
    for ax, title, img, names, colors in (
            (axes[0], "sogm annotate", _rgb(img_lab, label_colors), [LABEL_NAMES[int(lb)] for lb in LABELS],
             label_colors),
            (axes[1], "camera classes", _rgb(img_cam, CLASS_COLORS), list(CLASSES), CLASS_COLORS)):
        ax.imshow(img, aspect=2.0, interpolation="nearest")
        ax.set_title(f"{title}: sweep {i} ({s.stamps[i]:.3f}), white = no return", fontsize=9)
        ax.set_ylabel("laser row")
        ax.legend(handles=[Patch(color=np.array(c) / 255, label=n) for n, c in zip(names, colors)], fontsize=6,
                  loc="center left", bbox_to_anchor=(1.01, 0.5), framealpha=0.8)
    axes[1].set_xlabel("column (azimuth, left to right)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def table(shares: dict, odo: dict, timing: dict) -> str:
    head = "| camera class | points | dynamic % | uncertain % | ground % | permanent % | movable % |"
    lines = [head, "|" + "---|" * 7]
    for name in (*STATIC, "static classes", *MOVERS, "mover classes", "None", "all"):
        r = shares[name]
        if r["points"] == 0:
            continue
        pct = " | ".join(f"{100 * r[k]:.1f}" for k in ("dynamic", "uncertain", "ground", "permanent", "movable"))
        bold = "**" if name in ("static classes", "mover classes", "all") else ""
        lines.append(f"| {bold}{name}{bold} | {r['points']} | {pct} |")
    lines += ["", "| odometry (kiss-icp) | value |", "|---|---|",
              f"| path length / end-to-end distance | {odo['path_m']:.1f} m / {odo['end_to_end_m']:.1f} m "
              f"(straightness {odo['straightness']:.2f}) over {odo['duration_s']:.1f} s |",
              f"| median speed | {odo['median_speed_m_s']:.1f} m/s |",
              "| share of the path heading within 45 deg of +x (forward) | "
              f"{100 * odo['forward_share_of_path']:.1f} % |",
              f"| median abs. heading of the steps in the sensor frame | {odo['median_abs_heading_deg']:.1f} deg |",
              f"| steps backwards (-x) / of them across a gap in the stamps | {odo['backward_steps']} / "
              f"{odo['backward_steps_at_gaps']} (of {odo['steps']} steps, {odo['gaps']} gaps) |",
              "", "| speed | value |", "|---|---|",
              f"| import | {timing['import_s']:.1f} s ({timing['frames'] / timing['import_s']:.0f} frames/s) |",
              f"| annotate (wall) | {timing['annotate_s']:.1f} s, "
              f"{timing['frames'] / timing['annotate_s']:.1f} frames/s |",
              f"| annotate (its report) | {timing['report_frames_per_s']:.1f} frames/s |",
              f"| annotate CPU time | {timing['annotate_cpu_s']:.1f} s, "
              f"{1000 * timing['annotate_cpu_s'] / timing['frames']:.0f} ms per frame |"]
    return "\n".join(lines)


def run(args: argparse.Namespace, tmp: Path) -> dict:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log_dir = Path(args.log) if args.log else tmp / "log"
    srcs = source_folders(Path(args.data), args.frames, tmp, args.start)
    t0 = time.perf_counter()
    (summary,) = import_log(srcs, log_dir, session_id="acdc")
    t_import = time.perf_counter() - t0
    print("\n".join(summary.lines()[:3]), flush=True)
    t0, c0 = time.perf_counter(), cpu_seconds()
    report = annotate_log(log_dir, workers=args.workers, progress=False)["acdc"]
    t_annotate, c_annotate = time.perf_counter() - t0, cpu_seconds() - c0
    for w in report["warnings"]:
        print(f"  annotate warning: {w}")
    log = Log(log_dir)
    s = log.session("acdc")
    poses = annotation_poses(log, "acdc")
    shares = label_shares(confusion(log, "acdc"))
    odo = odometry_stats(s.stamps, poses)
    timing = {"frames": len(s), "import_s": t_import, "annotate_s": t_annotate, "annotate_cpu_s": c_annotate,
              "report_frames_per_s": report["frames_per_s"]}
    render_map(out / "acdc_map.png", log, "acdc", poses)
    sweep = pick_sweep(log, "acdc") if args.sweep is None else args.sweep
    render_sweep(out / "acdc_sweep.png", log, "acdc", sweep)
    text = table(shares, odo, timing)
    print("\n" + text)
    result = {"frames": len(s), "points": report["points"], "shares": shares, "odometry": odo, "timing": timing,
              "sweep": sweep, "annotation_warnings": report["warnings"], "machine": platform.machine(),
              "import": summary.lines()}
    (out / "table.md").write_text(text + "\n")
    (out / "metrics.json").write_text(json.dumps(result, indent=1))
    print(f"\nwrote {out / 'acdc_map.png'}, {out / 'acdc_sweep.png'} (sweep {sweep}), {out / 'table.md'}, "
          f"{out / 'metrics.json'}")
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(DATA), help="the recording (default ../shared/real/acdc-vlp32c-front)")
    ap.add_argument("--out", default=str(REPO / "runs" / "real_acdc"), help="pictures, table and metrics")
    ap.add_argument("--frames", type=int, default=None, help="only N sweeps (default all 250)")
    ap.add_argument("--start", type=int, default=0, help="the first sweep (0-249; default 0)")
    ap.add_argument("--log", default=None, help="keep the log here (default a temporary folder)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--sweep", type=int, default=None, help="the sweep to draw (default: most people)")
    args = ap.parse_args(argv)
    if not (Path(args.data) / "train").is_dir():
        print(f"skipped: the real recording is not there ({Path(args.data).resolve()}/train); it lives in "
              "../shared/real/ beside the repository")
        return 0
    with tempfile.TemporaryDirectory(prefix="sogm_acdc_") as tmp:
        run(args, Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
