"""Demonstrations on disk: one npz per demonstration (docs/learch.md, "Demonstrations").

    kind          str ()               "expert" (a synthetic expert in the simulator), "pedestrian" (a simulated
                                       person's own path, from gt/agents.npz), "robot" (a log's robot trajectory)
    stamps        float64 (N,)         s, the timesteps (absolute or from the demonstration's start)
    poses         float64 (N, 3)       x, y, yaw of the demonstrator in the world at each stamp: its SOGM's frame
    goal          float64 (2,)         world xy the demonstration heads for (its end, for pedestrians and robots)
    sogm          uint8 (N, T, 3, H, W)  the SOGM seen at each timestep, probability * 255 (float32 in [0, 1] is
                                       read too), in the robot frame of that pose (sogm.core.grid.GridConfig)
    dl, dt        float64 ()           SOGM cell (m) and layer spacing (s)
    meta          str ()               JSON: where it came from (source, seed, predictor, hidden cost, ...)
  optional:
    track_t, track_xy  float64 (M,), (M, 2)   the trajectory at a finer rate (default: stamps and poses)
    terminal      float32 (N, H, W)    m, the cost-to-go from each cell to the goal beyond the planner's horizon
                                       (default: from the SOGM's static channel, sogm.learch.planner.local_terminal)
    valid         bool (N, T)          which SOGM layers hold a forecast (default: all)
    expert_plans  float64 (N, K+1, 2)  world xy of the synthetic expert's own plan at each timestep (evaluation)
    flags         bool (N,)            timesteps made inconsistent on purpose (a detour): the filter's truth
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError
from sogm.core.io import save_npz

KINDS = ("expert", "pedestrian", "robot")
_REQUIRED = ("kind", "stamps", "poses", "goal", "sogm")


@dataclass
class Demonstration:
    kind: str
    stamps: np.ndarray
    poses: np.ndarray
    goal: np.ndarray
    sogm: np.ndarray  # (N, T, 3, H, W) uint8 or float32
    dl: float = 0.12
    dt: float = 0.1
    meta: dict = field(default_factory=dict)
    track_t: np.ndarray | None = None
    track_xy: np.ndarray | None = None
    terminal: np.ndarray | None = None
    valid: np.ndarray | None = None
    expert_plans: np.ndarray | None = None
    flags: np.ndarray | None = None
    path: Path | None = None  # the file it was read from

    def __len__(self) -> int:
        return len(self.stamps)

    def sogm_at(self, n: int) -> np.ndarray:
        """(T, 3, H, W) float32 probabilities of timestep n."""
        s = self.sogm[n]
        return s.astype(np.float32) / 255.0 if s.dtype == np.uint8 else s.astype(np.float32)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(M,) times and (M, 2) world xy of the demonstrated path."""
        if self.track_t is not None:
            return self.track_t, self.track_xy
        return self.stamps, self.poses[:, :2]

    def positions(self, times: np.ndarray) -> np.ndarray:
        """(len(times), 2) world xy at those times, linear between samples, held at both ends."""
        t, xy = self.trajectory()
        return np.stack([np.interp(times, t, xy[:, 0]), np.interp(times, t, xy[:, 1])], -1)

    def save(self, path: str | Path) -> None:
        arrays = {"kind": np.array(self.kind), "stamps": np.asarray(self.stamps, np.float64),
                  "poses": np.asarray(self.poses, np.float64), "goal": np.asarray(self.goal, np.float64),
                  "sogm": quantise(self.sogm), "dl": np.float64(self.dl), "dt": np.float64(self.dt),
                  "meta": np.array(json.dumps(self.meta, sort_keys=True))}
        for name in ("track_t", "track_xy", "terminal", "valid", "expert_plans", "flags"):
            value = getattr(self, name)
            if value is not None:
                arrays[name] = np.asarray(value)
        save_npz(path, **arrays)


def quantise(sogm: np.ndarray) -> np.ndarray:
    """Probabilities in [0, 1] -> uint8 (p * 255, rounded); uint8 passes through."""
    sogm = np.asarray(sogm)
    return sogm if sogm.dtype == np.uint8 else np.rint(np.clip(sogm, 0, 1) * 255).astype(np.uint8)


def _read(path: Path) -> dict:
    if not path.is_file():
        raise SogmError("no such demonstration file", path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise SogmError(f"cannot read demonstration npz: {e}", path) from None


def _check(d: dict, path: Path) -> None:
    """Every required key, and every shape against the N stamps; one SogmError naming the first problem."""
    missing = [k for k in _REQUIRED if k not in d]
    if missing:
        raise SogmError(f"demonstration lacks {', '.join(missing)} (keys: {', '.join(sorted(d)) or 'none'})", path)
    n = len(np.atleast_1d(d["stamps"]))
    sogm = d["sogm"]
    want = {"stamps": (n,), "poses": (n, 3), "goal": (2,)}
    for key, shape in want.items():
        if d[key].shape != shape:
            raise SogmError(f"'{key}' has shape {d[key].shape}, expected {shape}", path)
    if sogm.ndim != 5 or len(sogm) != n or sogm.shape[2] != 3:
        raise SogmError(f"'sogm' has shape {sogm.shape}, expected ({n}, T, 3, H, W)", path)
    t, h, w = sogm.shape[1], sogm.shape[3], sogm.shape[4]
    optional = {"terminal": (n, h, w), "valid": (n, t), "flags": (n,)}
    for key, shape in optional.items():
        if key in d and d[key].shape != shape:
            raise SogmError(f"'{key}' has shape {d[key].shape}, expected {shape}", path)
    if ("track_t" in d) != ("track_xy" in d) or ("track_t" in d and d["track_xy"].shape != (len(d["track_t"]), 2)):
        raise SogmError("'track_t' (M,) and 'track_xy' (M, 2) come together", path)
    if n < 1 or not np.all(np.diff(d["stamps"]) > 0):
        raise SogmError("'stamps' must be at least one, strictly increasing", path)
    for key in ("stamps", "poses", "goal"):
        if not np.isfinite(d[key]).all():
            raise SogmError(f"'{key}' holds NaN or inf", path)
    if sogm.dtype != np.uint8 and not (np.isfinite(sogm).all() and sogm.min() >= 0 and sogm.max() <= 1):
        raise SogmError("'sogm' must be uint8 or probabilities in [0, 1]", path)


def load_demo(path: str | Path) -> Demonstration:
    """Read and check one demonstration; bad input raises a one-line SogmError naming the file."""
    path = Path(path)
    d = _read(path)
    _check(d, path)
    kind = str(d["kind"])
    if kind not in KINDS:
        raise SogmError(f"kind {kind!r} is not one of {', '.join(KINDS)}", path)
    try:
        meta = json.loads(str(d["meta"])) if "meta" in d else {}
    except json.JSONDecodeError as e:
        raise SogmError(f"'meta' is not JSON: {e}", path) from None
    opt = {k: d.get(k) for k in ("track_t", "track_xy", "terminal", "valid", "expert_plans", "flags")}
    return Demonstration(kind, d["stamps"].astype(np.float64), d["poses"].astype(np.float64),
                         d["goal"].astype(np.float64), d["sogm"], float(d.get("dl", 0.12)), float(d.get("dt", 0.1)),
                         meta, **opt, path=path)


def read_meta(path: str | Path) -> dict:
    """A demonstration's meta alone (its arrays are not read)."""
    path = Path(path)
    if not path.is_file():
        raise SogmError("no such demonstration file", path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["meta"])) if "meta" in z.files else {}
    except (OSError, ValueError, EOFError, json.JSONDecodeError) as e:
        raise SogmError(f"cannot read the demonstration's meta: {e}", path) from None


def demo_files(paths) -> list[Path]:
    """npz files named, and those directly in the folders named (sorted); at least one."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(p.glob("*.npz"))
        elif p.exists():
            out.append(p)
        else:
            raise SogmError("no such demonstration file or folder", p)
    if not out:
        raise SogmError(f"no demonstration files (*.npz) in {', '.join(map(str, paths))}")
    return out


def load_demos(paths) -> list[Demonstration]:
    return [load_demo(p) for p in demo_files(paths)]
