"""Static and dynamic risk maps from an SOGM (docs/costmap.md: the original system's deployed defaults).

An SOGM is a (T, 3, H, W) array of probabilities (channels permanent, movable, dynamic; T = 41 steps of
0.1 s from t = 0) on the robot-centred grid of `sogm.core.grid.GridConfig`: cell (r, c) has its centre at
x = (c - W//2) * dl, y = (r - H//2) * dl in the robot frame at t = 0 (rows are y, columns are x).

    static risk   (H, W):    hysteresis(max(permanent, movable) at t = 0), convolved with the static kernel,
                             divided by the response to a one-cell wall, clipped to 1, then ^ (1/3)
    dynamic risk  (T, H, W): max(low, high) where
                             low  = low_max * clip(spatial diffusion of hysteresis(dynamic) / person response, 0, 1)
                             high = clip(space-time diffusion of hysteresis(dynamic) * [p > 0.4]
                                         / space-time person response, 0, 1)
Kernels are w(d) = clip(1 - d / R, 0, 1) ** 3 (R 1.1 m static, 1.2 m dynamic, 1.0 s in time).

"Density-normalised" is ours to define; we divide each diffused map by the response the same diffusion
gives to a reference obstacle at full probability, so that the reference reads 1.0 at its centre:
a straight wall one cell thick for static risk, a disc of `person_radius` that stays put for dynamic risk.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import convolve1d
from scipy.signal import fftconvolve

from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig

PERMANENT, MOVABLE, DYNAMIC = 0, 1, 2


@dataclass(frozen=True)
class RiskConfig:
    """Every parameter of the risk maps; the defaults are the original's deployed values."""

    hysteresis_low: float = 0.15  # p <= low -> 0
    hysteresis_high: float = 0.2  # smooth ramp from 0 at `low` back to p at `high`
    static_radius: float = 1.1  # m, static kernel support
    dynamic_radius: float = 1.2  # m, dynamic kernel support
    temporal_radius: float = 1.0  # s, temporal kernel support (symmetric: past and future)
    kernel_power: float = 3.0  # w(d) = clip(1 - d / R, 0, 1) ** power
    static_power: float = 1.0 / 3.0  # static risk ** this after normalisation
    low_max: float = 0.4  # the low dynamic term is scaled to at most this
    high_threshold: float = 0.4  # dynamic probabilities above this feed the high term
    person_radius: float = 0.3  # m, reference disc for the dynamic density normalisation
    # nav2 conversion (sogm.costmap.nav2)
    lethal_probability: float = 0.5  # occupancy >= this is LETHAL (254)
    robot_radius: float = 0.3  # m, cells within this of a lethal cell are INSCRIBED (253)

    def __post_init__(self):
        if not 0 <= self.hysteresis_low < self.hysteresis_high <= 1:
            raise SogmError(f"need 0 <= hysteresis_low < hysteresis_high <= 1, got "
                            f"{self.hysteresis_low}, {self.hysteresis_high}")
        for name in ("static_radius", "dynamic_radius", "temporal_radius", "kernel_power", "person_radius"):
            if getattr(self, name) <= 0:
                raise SogmError(f"RiskConfig.{name} must be > 0, got {getattr(self, name)}")


@dataclass
class RiskMaps:
    """Risk in [0, 1] on the SOGM grid, in the robot frame at `stamp`.

    static:        (H, W) float32
    dynamic:       (T, H, W) float32, layer k at time k * grid.dt after `stamp`
    static_occ:    (H, W) float32, hysteresis(max(permanent, movable)) at t = 0 (for LETHAL cells)
    dynamic_occ:   (T, H, W) float32, hysteresis(dynamic)
    pose:          (3,) x, y, yaw of the robot frame in the world frame at `stamp` (zeros: the robot frame)
    """

    static: np.ndarray
    dynamic: np.ndarray
    static_occ: np.ndarray
    dynamic_occ: np.ndarray
    grid: GridConfig = field(default_factory=GridConfig)
    config: RiskConfig = field(default_factory=RiskConfig)
    stamp: float = 0.0
    pose: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def risk(self) -> np.ndarray:
        """(T, H, W) combined risk max(static, dynamic[t])."""
        return np.maximum(self.static[None], self.dynamic)

    @property
    def times(self) -> np.ndarray:
        """(T,) seconds after `stamp` of each dynamic layer."""
        return np.arange(self.dynamic.shape[0]) * self.grid.dt

    def origin(self) -> np.ndarray:
        """(x, y) of the outer corner of cell (0, 0) in the robot frame (the nav2 / ROS map origin)."""
        return origin_xy(self.grid, self.static.shape)


def origin_xy(grid: GridConfig, shape: tuple[int, ...]) -> np.ndarray:
    h, w = shape[-2:]
    return np.array([-(w // 2) * grid.dl - grid.dl / 2, -(h // 2) * grid.dl - grid.dl / 2])


def hysteresis(p: np.ndarray, low: float = 0.15, high: float = 0.2) -> np.ndarray:
    """0 for p <= low, p for p >= high, and p * smoothstep in between (continuous, C1 at both ends)."""
    s = np.clip((p - low) / (high - low), 0.0, 1.0)
    return (p * s * s * (3.0 - 2.0 * s)).astype(np.float32)


def radial_kernel(radius: float, dl: float, power: float = 3.0) -> np.ndarray:
    """(K, K) weights clip(1 - d / radius, 0, 1) ** power on cells of size dl, K = 2 * floor(radius / dl) + 1."""
    n = int(radius // dl)
    ax = np.arange(-n, n + 1) * dl
    d = np.hypot(ax[:, None], ax[None, :])
    return (np.clip(1.0 - d / radius, 0.0, 1.0) ** power).astype(np.float32)


def temporal_kernel(radius: float, dt: float, power: float = 3.0) -> np.ndarray:
    """(K,) weights clip(1 - |t| / radius, 0, 1) ** power at steps of dt."""
    n = int(round(radius / dt))
    t = np.arange(-n, n + 1) * dt
    return (np.clip(1.0 - np.abs(t) / radius, 0.0, 1.0) ** power).astype(np.float32)


def _diffuse_space(x: np.ndarray, kernel: np.ndarray, exact: bool = False) -> np.ndarray:
    """Zero-padded 'same' convolution over the last two axes; x (..., H, W).

    Runs of identical consecutive layers (NoPreds repeats one layer; standing people) and all-zero layers
    are convolved once / not at all. exact=True runs the FFT in float64 (for the static layer, whose ^ (1/3)
    magnifies round-off); otherwise float32, with round-off below 1e-5 of the kernel sum cut to zero.
    """
    shape = x.shape
    flat = x.reshape(-1, *shape[-2:])
    new = np.ones(len(flat), bool)
    new[1:] = ~(flat[1:] == flat[:-1]).all(axis=(1, 2))
    which = np.cumsum(new) - 1
    unique = flat[new]
    out = np.zeros(unique.shape, np.float32)
    busy = unique.any(axis=(1, 2))
    if busy.any():
        dtype = np.float64 if exact else np.float32
        conv = fftconvolve(unique[busy].astype(dtype), kernel[None].astype(dtype), mode="same", axes=(-2, -1))
        conv[conv < (1e-9 if exact else 1e-5 * float(kernel.sum()))] = 0.0
        out[busy] = conv
    return out[which].reshape(shape)


def _disc_response(kernel: np.ndarray, dl: float, radius: float) -> float:
    n = kernel.shape[0] // 2
    ax = np.arange(-n, n + 1) * dl
    inside = np.hypot(ax[:, None], ax[None, :]) <= radius + 1e-9
    return float(kernel[inside].sum())


def static_risk(occupancy: np.ndarray, config: RiskConfig | None = None, dl: float = 0.12) -> np.ndarray:
    """(H, W) static risk in [0, 1] from an (H, W) occupancy (already through the hysteresis), any grid size."""
    cfg = config or RiskConfig()
    ks = radial_kernel(cfg.static_radius, dl, cfg.kernel_power)
    wall_response = float(ks[:, ks.shape[1] // 2].sum())
    out = np.clip(_diffuse_space(np.asarray(occupancy, np.float32), ks, exact=True) / wall_response, 0.0, 1.0)
    return (out ** cfg.static_power).astype(np.float32)


def validate_sogm(sogm: np.ndarray, where=None) -> np.ndarray:
    """Raise SogmError unless sogm is a finite (T, 3, H, W) array in [0, 1]; return it as float32."""
    sogm = np.asarray(sogm)
    if sogm.ndim != 4 or sogm.shape[1] != 3:
        raise SogmError(f"SOGM has shape {sogm.shape}, expected (T, 3, H, W)", where)
    if sogm.shape[0] < 1 or sogm.shape[2] < 3 or sogm.shape[3] < 3:
        raise SogmError(f"SOGM shape {sogm.shape} is too small", where)
    if not np.issubdtype(sogm.dtype, np.number) or not np.isfinite(sogm).all():
        raise SogmError("SOGM contains NaN, inf or non-numbers", where)
    if sogm.min() < -1e-6 or sogm.max() > 1 + 1e-6:
        raise SogmError(f"SOGM values must be probabilities in [0, 1], got [{sogm.min():.3g}, {sogm.max():.3g}]",
                        where)
    return np.clip(sogm, 0.0, 1.0).astype(np.float32)


def compute_risk(sogm: np.ndarray, config: RiskConfig | None = None, grid: GridConfig | None = None,
                 stamp: float = 0.0, pose: np.ndarray | None = None) -> RiskMaps:
    """Risk maps from one SOGM.

    sogm: (T, 3, H, W) probabilities; returns RiskMaps with static (H, W) and dynamic (T, H, W) in [0, 1].
    pose: optional (x, y, yaw) of the robot frame in the world, carried into the output for publishing.
    """
    cfg = config or RiskConfig()
    grid = grid or GridConfig()
    sogm = validate_sogm(sogm)
    hyst = lambda p: hysteresis(p, cfg.hysteresis_low, cfg.hysteresis_high)  # noqa: E731

    # Static: one layer, t = 0 (static channels do not move).
    static_occ = hyst(np.maximum(sogm[0, PERMANENT], sogm[0, MOVABLE]))
    static = static_risk(static_occ, cfg, grid.dl)

    # Dynamic: per time step.
    p_dyn = sogm[:, DYNAMIC]
    dynamic_occ = hyst(p_dyn)
    kd = radial_kernel(cfg.dynamic_radius, grid.dl, cfg.kernel_power)
    kt = temporal_kernel(cfg.temporal_radius, grid.dt, cfg.kernel_power)
    person = _disc_response(kd, grid.dl, cfg.person_radius)
    high_in = dynamic_occ * (p_dyn > cfg.high_threshold)
    low_spread = _diffuse_space(dynamic_occ, kd)
    # binary maps (perception, ground truth) make both inputs equal: diffuse once
    high_spread = low_spread if np.array_equal(high_in, dynamic_occ) else _diffuse_space(high_in, kd)
    low = cfg.low_max * np.clip(low_spread / person, 0.0, 1.0)
    # Time: 'nearest' padding, i.e. beyond the horizon the last layer persists (and before t = 0 the first).
    high_st = convolve1d(high_spread, kt, axis=0, mode="nearest")
    high = np.clip(high_st / (person * float(kt.sum())), 0.0, 1.0)
    dynamic = np.maximum(low, high)

    return RiskMaps(static=static.astype(np.float32), dynamic=dynamic.astype(np.float32),
                    static_occ=static_occ, dynamic_occ=dynamic_occ, grid=grid, config=cfg,
                    stamp=float(stamp), pose=np.zeros(3) if pose is None else np.asarray(pose, float).reshape(3))
