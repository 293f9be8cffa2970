"""Replay a navigation episode in rerun, written to an .rrd file (headless, no viewer needed).

    sogm nav-view TRACE.npz --out episode.rrd      (traces: `sogm nav ... --trace`)
    rerun episode.rrd

Two 2D spaces on the timeline `sim_time` (s):
    world/   the static map, people (discs), the robot, its goal, its track, and the latest timed plan
    local/   the costmap layers of the latest replan in the robot frame (static, dynamic at several times,
             with the plan drawn on top); +y is up in both (images are flipped so row 0 is at the bottom).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError
from sogm.core.io import atomic_path

_KEYS = ("t", "robot_xy", "people_xy", "people_radius", "goal", "replan_t", "replan_pose", "plan_xy", "plan_t",
         "static_cost", "dynamic_cost", "layer_stride", "map_occupied", "map_origin", "map_resolution", "dt")


def load_trace(path: str | Path) -> dict:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _KEYS if k not in z]
            if missing:
                raise SogmError(f"not a navigation trace, missing {', '.join(missing)}", path)
            return {k: z[k] for k in _KEYS}
    except (OSError, ValueError) as e:
        raise SogmError(f"cannot read trace: {e}", path) from None


def _cost_rgb(cost: np.ndarray) -> np.ndarray:
    """(H, W) uint8 nav2 cost -> (H, W, 3) uint8, flipped so +y is up: free black, risk orange, 253 purple,
    254 red, 255 grey."""
    c = cost.astype(np.float32) / 252.0
    rgb = np.stack([255 * np.clip(c * 1.2, 0, 1), 180 * np.clip(c, 0, 1) ** 1.5, 40 * c], -1)
    rgb[cost == 253] = (150, 60, 200)
    rgb[cost == 254] = (255, 30, 30)
    rgb[cost == 255] = (110, 110, 110)
    return rgb[::-1].astype(np.uint8)


def write_recording(trace: dict, out: str | Path, layer_times=(0.0, 1.0, 2.0, 3.0)) -> Path:
    """Write the episode to an .rrd file; returns its path."""
    import rerun as rr  # optional and slow to import: only a recording needs it

    out = Path(out)
    rec = rr.RecordingStream("sogm_nav")
    occ, origin, res = trace["map_occupied"], trace["map_origin"], float(trace["map_resolution"])
    hm = occ.shape[0]

    def to_px(xy):  # world xy -> map image pixel coordinates (flipped image)
        xy = np.atleast_2d(xy)
        return np.stack([(xy[:, 0] - origin[0]) / res + 0.5, hm - 0.5 - (xy[:, 1] - origin[1]) / res], -1)

    with atomic_path(out) as tmp:
        rec.save(tmp)
        rec.set_time("sim_time", duration=0.0)
        img = np.where(occ[::-1, :, None], np.uint8(40), np.uint8(235)).repeat(3, -1)
        rec.log("world/map", rr.Image(img), static=True)
        rec.log("world/goal", rr.Points2D(to_px(trace["goal"]), radii=0.4 / res, colors=(40, 200, 60)), static=True)
        replan_t = trace["replan_t"]
        stride, dt = int(trace["layer_stride"]), float(trace["dt"])
        people_r = trace["people_radius"]
        hl = trace["static_cost"].shape[-1] if len(trace["static_cost"]) else 0
        j_last = -1
        for k, t in enumerate(trace["t"]):
            rec.set_time("sim_time", duration=float(t))
            rec.log("world/robot", rr.Points2D(to_px(trace["robot_xy"][k]), radii=0.3 / res, colors=(30, 120, 255)))
            rec.log("world/track", rr.LineStrips2D([to_px(trace["robot_xy"][: k + 1])], colors=(30, 120, 255)))
            if trace["people_xy"].size:
                rec.log("world/people", rr.Points2D(to_px(trace["people_xy"][k]), radii=people_r / res,
                                                    colors=(230, 60, 40)))
            j = int(np.searchsorted(replan_t, t + 1e-9)) - 1
            if j < 0 or j == j_last:
                continue
            j_last = j
            plan = trace["plan_xy"][j]
            rec.log("world/plan", rr.LineStrips2D([to_px(plan)], colors=(255, 200, 0),
                                                  labels=[f"plan at {replan_t[j]:.1f} s"]))
            rec.log("world/plan_points", rr.Points2D(to_px(plan), radii=0.5, colors=(255, 200, 0),
                                                     labels=[f"+{x:.1f}s" for x in trace["plan_t"][j]]))
            rec.log("local/static", rr.Image(_cost_rgb(trace["static_cost"][j])))
            # plan in local pixel coordinates: robot frame at replan time, cell (r, c) -> (c + .5, H - r - .5)
            pose = trace["replan_pose"][j]
            c, s = np.cos(pose[2]), np.sin(pose[2])
            d = plan - pose[:2]
            local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1) / res
            px = np.stack([local[:, 0] + hl // 2 + 0.5, hl - (local[:, 1] + hl // 2) - 0.5], -1)
            for lt in layer_times:
                layer = int(round(lt / (dt * stride)))
                if layer < trace["dynamic_cost"].shape[1]:
                    name = f"local/dynamic_t{lt:.0f}s"
                    rec.log(name, rr.Image(_cost_rgb(trace["dynamic_cost"][j][layer])))
                    rec.log(name + "/plan", rr.LineStrips2D([px], colors=(0, 220, 255)))
            rec.log("local/static/plan", rr.LineStrips2D([px], colors=(0, 220, 255)))
        rec.flush()
        rec.disconnect()
    return out

