"""`sogm predict`: the SOGM of one frame window from a trained run, with a latency breakdown.

    sogm predict RUN LOG --session ID --frame I [--out FILE.npz] [--device cuda] [--repeat 5]

Python:
    p = Predictor.from_run("runs/small")
    probs = p.predict_frames(frames, poses)     # K Frames (oldest first) + (K, 4, 4) T_world_sensor -> (41, 3, H, W)
    Predictor.run_config("runs/small").grid.window_steps  # the K sweeps' steps before the current one: (2, 1, 0)
    p.last_latency                              # ms: pyramid, 3d, 2d, propagation, total
"""

from __future__ import annotations

import json
import time
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import nn

from sogm.core.allocator import retain_freed_memory
from sogm.core.errors import SogmError
from sogm.inference.calibration import load_calibration
from sogm.inference.network_tracks import NetworkTracks
from sogm.labels.samples import history_occupancy, merge_window
from sogm.labels.sogm_labels import source_poses
from sogm.labels.tracks import sensor_velocity_grid
from sogm.model.config import SOGMConfig
from sogm.model.kpconv import build_pyramid
from sogm.model.network import SOGMNet
from sogm.model.propagation import flow_cells
from sogm.model.unet import fold_batchnorm

STAGES = ("pyramid", "3d", "2d", "propagation")
ONEDNN_MIN_CHANNELS = 128  # 2D nets narrower than this run their convs without oneDNN
@contextmanager
def _onednn(enabled: bool):
    """oneDNN convolutions on or off within (torch.backends.mkldnn.flags also resets TF32 and warns about it)."""
    before = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = enabled
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = before


class _Stage(nn.Module):
    """One method of the model as a module, so that TorchScript can trace and freeze it with the weights."""

    def __init__(self, model: nn.Module, method: str):
        super().__init__()
        self.model, self.method = model, method

    def forward(self, *inputs):
        return getattr(self.model, self.method)(*inputs)


def _tensors(out) -> list:
    return list(out) if isinstance(out, (tuple, list)) else [out]


class _Clock:
    """Stage timer; synchronises CUDA before each reading so that asynchronous kernels are counted."""

    def __init__(self, device: torch.device):
        self.device = device
        self.t = time.perf_counter()
        self.ms: dict[str, float] = {}

    def lap(self, name: str) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        now = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + 1000 * (now - self.t)
        self.t = now

    def exclude(self, seconds: float) -> None:
        """Leave out of the current stage time spent on one-off setup."""
        self.t += seconds


def merge_frames(frames, poses: np.ndarray, grid, input_dl: float | None, tracks=None):
    """The sweeps of grid.window_steps (oldest first; a history sweep may be None: it did not exist) and their
    T_world_sensor (K, 4, 4) -> the network input in the last frame's sensor frame: points (N, 3) float32,
    one-hot frame features (N, n_input_frames) float32, occupancy (grid.n_occupancy, H, W) float32
    (sogm.labels.samples.merge_window, history_occupancy and tracks.sensor_velocity_grid, as in training).

    tracks: with grid.track_velocity, the current sweep's tracked points as (xy (M, 2), v (M, 2)) in the world
    (a sogm.labels.tracks.SweepTracker's, or frame_tracks of a session's cache)."""
    poses = np.asarray(poses, np.float64)
    n_window, n_input = len(grid.window_steps), grid.n_input_frames
    if len(frames) != n_window or poses.shape != (n_window, 4, 4):
        raise SogmError(f"need {n_window} frames and ({n_window}, 4, 4) poses, got {len(frames)} frames and poses "
                        f"of shape {poses.shape}")
    n_hist = n_window - n_input
    if any(f is None for f in frames[n_hist:]):
        raise SogmError(f"the last {n_input} frames (the merged input) must all exist")
    to_current = np.linalg.inv(poses[-1]) @ poses
    points, idx, _, occupancy = merge_window([f.points for f in frames[n_hist:]], to_current[n_hist:], grid,
                                             input_dl)
    if len(idx) == 0:
        raise SogmError(f"no points within {grid.radius} m of the sensor in the {n_input} frames")
    if n_hist:
        past = [None if f is None else f.points for f in frames[:n_hist]]
        occupancy = np.concatenate([occupancy, history_occupancy(past, to_current[:n_hist], grid)])
    if grid.track_velocity:
        if tracks is None:
            raise SogmError("this run reads tracked velocities (grid.track_velocity): pass the current sweep's tracks")
        occupancy = np.concatenate([occupancy, sensor_velocity_grid(*tracks, poses[-1], grid)])
    return points, np.eye(n_input, dtype=np.float32)[idx], occupancy


def find_checkpoint(run: Path, which: str = "best") -> Path:
    for name in ([f"{which}.pt"] + (["last.pt"] if which == "best" else [])):
        p = run / "checkpoints" / name
        if p.exists():
            return p
    raise SogmError(f"run has no {which} checkpoint (train it first)", run / "checkpoints")


class Predictor:
    """A trained SOGMNet in eval mode on one device. `last_latency` holds the breakdown of the last call (ms).

    retain_memory: call retain_freed_memory() (process-wide) for the latency of repeated predictions.
    trace: run the 2D stages (U-Net and heads, propagation) as TorchScript traces, one per input shape, traced
    at its first call (a few seconds, left out of last_latency, counted in setup_s) and checked there against the
    eager module (which runs instead where they differ or tracing fails). Why: their fixed-shape grids are
    thousands of small ops (the `small` propagation: ~50 ops a step, 40 steps), and the traced graph calls
    them without Python in between (benchmarks/RESULTS.md). Default: on the CPU, where it was measured.
    TorchScript keeps what it traced for the life of the process (~150 MB for `small`, not freed with the
    Predictor): make one Predictor per run and reuse it (as `sogm nav` does), or pass trace=False."""

    def __init__(self, model: SOGMNet, device: torch.device | str | None = None, calibration=None,
                 checkpoint_step: int | None = None, retain_memory: bool = True, trace: bool | None = None):
        if retain_memory:
            retain_freed_memory()
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.trace = self.device.type == "cpu" if trace is None else trace
        self._stages: dict[tuple, object] = {}
        self.setup_s = 0.0
        self.model = fold_batchnorm(model.to(self.device).eval())
        self.config: SOGMConfig = model.config
        self.calibration = calibration  # sogm.inference.calibration.Calibration for the risk maps, or None
        self.checkpoint_step = checkpoint_step
        self.last_latency: dict[str, float] = {}
        # a run with net2d.advect: the t = 0 motion field (B, 2, H, W) of the last prediction, cells per step (x, y)
        self.last_flow: torch.Tensor | None = None
        self.last_own_logits: torch.Tensor | None = None

    @staticmethod
    def run_config(run_dir: str | Path) -> SOGMConfig:
        """The run's config.json, without loading its weights (e.g. to check a frame window first)."""
        cfg_path = Path(run_dir) / "config.json"
        if not cfg_path.exists():
            raise SogmError("not a run folder (no config.json)", run_dir)
        try:
            return SOGMConfig.from_dict(json.loads(cfg_path.read_text()), cfg_path)
        except json.JSONDecodeError as e:
            raise SogmError(f"cannot parse the run's config: {e}", cfg_path) from None

    @classmethod
    def from_run(cls, run_dir: str | Path, device: torch.device | str | None = None,
                 checkpoint: str = "best", weights: str = "auto") -> "Predictor":
        """weights: "auto" (the moving average where the run kept one, train.ema_decay), "ema" or "live"."""
        if weights not in ("auto", "ema", "live"):
            raise SogmError(f"unknown weights {weights!r} (have: auto, ema, live)")
        run = Path(run_dir)
        config = cls.run_config(run)
        path = find_checkpoint(run, checkpoint)
        try:
            ck = torch.load(path, map_location="cpu", weights_only=False)
            state, step, average = ck["model"], ck.get("global_step"), ck.get("ema")
        except Exception as e:
            raise SogmError(f"cannot read checkpoint: {e}", path) from None
        if weights == "ema" and average is None:
            raise SogmError("the checkpoint holds no moving average of the weights (train.ema_decay was 0)", path)
        if weights != "live" and average is not None:
            state = average
        model = SOGMNet(config)
        model.load_state_dict(state)
        return cls(model, device, load_calibration(run, step), step)

    def for_risk(self, probs) -> np.ndarray:
        """Probabilities (41, 3, H, W) (tensor or array) -> float32 numpy on the risk maps' scale: calibrated
        where the run has a calibration for this checkpoint (`sogm calibrate`), else as predicted."""
        if hasattr(probs, "detach"):
            probs = probs.detach().float().cpu().numpy()
        probs = np.asarray(probs, np.float32)
        return probs if self.calibration is None else self.calibration.apply(probs)

    @torch.inference_mode()
    def _run(self, features: torch.Tensor, pyramid, occupancy: torch.Tensor, clock: _Clock,
             velocity_from=None) -> torch.Tensor:
        """velocity_from: logits3d (N, 4) -> the (2, H, W) tracked velocities, which replace occupancy's last two
        grids of a one-sample batch (the tracker fed with the network's own classes: predict_frames)."""
        features = features.to(self.device)
        point_features, logits3d = self.model.encode3d(features, pyramid)
        if velocity_from is not None:
            occupancy = occupancy.clone()
            occupancy[0, -2:] = torch.as_tensor(velocity_from(logits3d), dtype=occupancy.dtype)
        clock.lap("3d")
        # oneDNN's per-call setup outweighs the work of narrow 2D convs on the CPU (benchmarks/RESULTS.md)
        with _onednn(max(self.config.net2d.channels) >= ONEDNN_MIN_CHANNELS):
            grid2d = self.model.grid_input(point_features, pyramid, occupancy.to(self.device))
            state, init_logits, _ = self._stage("decode_grid", clock, grid2d)
            if self.model.flow_head is not None:
                self.last_flow = flow_cells(state[:, :2])
            clock.lap("2d")
            own = self._stage("propagate", clock, state, init_logits)
            probs = torch.sigmoid(self.model.with_tracker(own, occupancy))
            # with net2d.tracker_prior: the network's own logits before the blend (sogm eval's model_own)
            self.last_own_logits = own if self.model.blend is not None else None
        clock.lap("propagation")
        return probs

    def _stage(self, method: str, clock: _Clock, *inputs):
        """self.model.<method>(*inputs), through its trace for these input shapes when tracing is on."""
        if not self.trace:
            return getattr(self.model, method)(*inputs)
        key = (method, *((tuple(t.shape), t.dtype) for t in inputs))
        if key not in self._stages:
            t0 = time.perf_counter()
            self._stages[key] = self._traced(method, inputs)
            self.setup_s += time.perf_counter() - t0
            clock.exclude(time.perf_counter() - t0)
        return self._stages[key](*inputs)

    def _traced(self, method: str, inputs: tuple):
        """The frozen trace of self.model.<method> if it reproduces the eager output on `inputs`, else the method."""
        eager = getattr(self.model, method)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # TorchScript's deprecation and tracer warnings
                traced = torch.jit.freeze(torch.jit.trace(_Stage(self.model, method).eval(), inputs, check_trace=False))
                got, want = _tensors(traced(*inputs)), _tensors(eager(*inputs))
                for _ in range(2):  # TorchScript profiles the first calls and optimises the graph after them
                    traced(*inputs)
        except Exception as e:  # noqa: BLE001 - any failure to trace leaves the eager module, which works
            warnings.warn(f"sogm predict: {method} runs untraced ({type(e).__name__}: {e})")
            return eager
        if len(got) != len(want) or not all(torch.allclose(g, w, rtol=1e-4, atol=1e-5) for g, w in zip(got, want)):
            warnings.warn(f"sogm predict: the trace of {method} differs from the module; it runs untraced")
            return eager
        return traced

    def predict_batch(self, batch: dict) -> torch.Tensor:
        """A collate_sogm batch (with its pyramid) -> probabilities (B, 41, 3, H, W) on the predictor's device."""
        clock = _Clock(self.device)
        pyramid = batch["pyramid"].to(self.device)
        clock.lap("pyramid")
        probs = self._run(batch["features"], pyramid, batch["occupancy"], clock)
        self.last_latency = {**{k: clock.ms.get(k, 0.0) for k in STAGES}, "total": sum(clock.ms.values())}
        return probs

    def predict_points(self, points: np.ndarray | torch.Tensor, features: np.ndarray | torch.Tensor,
                       occupancy: np.ndarray | torch.Tensor, velocity_from=None) -> torch.Tensor:
        """Merged input points (N, 3) in the current sensor frame + one-hot features (N, 3) + the 2D input grids
        (grid.n_occupancy, H, W) (merge_frames) -> (41, 3, H, W). velocity_from: see _run."""
        b = self.config.backbone
        clock = _Clock(self.device)
        points = torch.as_tensor(points, dtype=torch.float32).to(self.device)
        lengths = torch.tensor([len(points)], dtype=torch.int64, device=self.device)
        with torch.inference_mode():
            pyramid = build_pyramid(points, lengths, b.num_layers, b.first_dl, b.conv_radius, b.neighbor_limits)
        clock.lap("pyramid")
        probs = self._run(torch.as_tensor(features, dtype=torch.float32), pyramid,
                          torch.as_tensor(occupancy, dtype=torch.float32)[None], clock, velocity_from)
        self.last_latency = {**{k: clock.ms.get(k, 0.0) for k in STAGES}, "total": sum(clock.ms.values())}
        return probs[0]

    def predict_frames(self, frames, poses: np.ndarray, tracks=None, tracker: NetworkTracks | None = None
                       ) -> torch.Tensor:
        """The Frames of the run's grid.window_steps (oldest first; None for a history sweep that does not exist)
        and their (K, 4, 4) T_world_sensor (any pose where the frame is None) -> probabilities (41, 3, H, W).
        For a run with grid.track_velocity, either `tracks`, the current sweep's tracked points (merge_frames), or
        `tracker`, fed with the current sweep's points that the network's own 3D head puts off the map (no
        labels needed: a live robot).

        The merge (transform, crop, subsample) is counted in the 'pyramid' stage."""
        t0 = time.perf_counter()
        grid = self.config.grid
        live = tracker is not None and grid.track_velocity
        if live:
            tracks = (np.zeros((0, 2)), np.zeros((0, 2)))  # replaced after the 3D stage
        points, features, occupancy = merge_frames(frames, poses, grid, self.config.backbone.first_dl, tracks)
        velocity_from = None
        if live:
            current = features[:, -1] > 0

            def velocity_from(logits3d):
                labels = logits3d.argmax(1).cpu().numpy() + 1  # the 3D classes are Labels 1..4
                return tracker.velocity_grid(points[current], labels[current], poses[-1], frames[-1].stamp, grid)
        merge_ms = 1000 * (time.perf_counter() - t0)
        probs = self.predict_points(points, features, occupancy, velocity_from)
        self.last_latency["pyramid"] += merge_ms
        self.last_latency["total"] += merge_ms
        return probs


def format_latency(ms: dict[str, float]) -> str:
    return "  ".join(f"{k} {ms[k]:.1f} ms" for k in (*STAGES, "total") if k in ms)


def session_poses(log, session_id: str, which: str) -> np.ndarray:
    if which == "log":
        poses = log.session(session_id).poses()
        if poses is None:
            raise SogmError("session has no poses.txt", log.session(session_id).root)
        return poses
    return source_poses(log, session_id, which)


