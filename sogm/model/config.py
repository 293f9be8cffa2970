"""Typed configs for the SOGM network, its loss and its training, with the `paper` and `small` presets.

One `SOGMConfig` holds everything a run needs; it round-trips through JSON (a run's config.json), so a
trained run can be rebuilt without the command line that made it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig


@dataclass(frozen=True)
class BackboneConfig:
    """KP-FCNN settings (docs/pipeline.md, "The network and its loss", for `paper`)."""

    first_features: int = 128
    num_layers: int = 5
    first_dl: float = 0.12  # m, first grid subsampling
    conv_radius: float = 2.5  # in units of the layer's grid size
    kp_extent: float = 1.2
    num_kernel_points: int = 15
    influence: str = "linear"
    bn_momentum: float = 0.02
    neighbor_limits: tuple[int, ...] | None = None  # per layer; None: uncapped, or calibrated (below) by training
    # training calibrates neighbor_limits to this percentile of the neighbour counts of a few training samples
    # (the original's 90%) and stores them in the run's config.json; None keeps every neighbour
    neighbor_percentile: float | None = 90.0
    num_classes: int = 4  # ground, permanent, movable, dynamic (labels 1..4; 0 is ignored)


@dataclass(frozen=True)
class Net2DConfig:
    """2D U-Net, heads and propagation."""

    channels: tuple[int, int, int] = (128, 256, 512)  # per U-Net level
    blocks_per_level: int = 2
    bottleneck_ratio: int = 4  # ResNet bottleneck: inner width = channels // ratio
    prop_channels: int = 128  # width of the propagated state
    prop_blocks: int = 2  # ResNet blocks per propagation step
    shared_propagation: bool = False  # True: one block's convs applied 40 times (per-step heads still unshared)
    per_step_norm: bool = False  # with shared_propagation and norm "batch": BatchNorm per step over the shared convs
    bn_momentum: float = 0.02
    norm: str = "batch"  # "batch" (the original) | "group" | "none", in the U-Net, heads' state and propagation
    advect: bool = False  # propagation moves and spreads the t = 0 prediction along a learnt flow (.propagation)
    prop_stride: int = 1  # with advect: the propagated state lives on a grid this many times coarser (latency)
    keep_present: bool = False  # with advect: the present is kept (learnt rate) and what moves adds to it (noisy-or)
    keep_by_speed: bool = False  # with keep_present: the kept present fades with the field's speed at t = 0
    # also feed the U-Net each input frame's point count per cell (log1p): motion at the grid's resolution even
    # when the 3D points are subsampled coarser than the grid
    occupancy_input: bool = False
    # with grid.track_velocity: the dynamic forecast is a learnt per-step blend of the network's own and the
    # tracker's (its moving cells carried on at their velocity), starting as the tracker's (.tracker_prior)
    tracker_prior: bool = False


@dataclass(frozen=True)
class LossConfig:
    """Weights of the loss terms (docs/pipeline.md, "The network and its loss"). All of them are configurable."""

    w_3d: float = 1.0  # 3D cross-entropy
    w_init: float = 1.0  # BCE of the t = 0 head
    w_merged: float = 1.0  # BCE of the merged head (static + max over future dynamic)
    w_prop: float = 50.0  # masked BCE of the 40 propagation steps (50 in the original code)
    class_weights: tuple[float, float, float] = (1.0, 1.0, 2.0)  # permanent, movable, dynamic
    # BCE weight of positive pixels per channel in the t = 0 and merged heads (1: the original's plain BCE).
    # People cover ~0.2 % of the grid: unweighted, the heads learn "no one anywhere" long before they learn where.
    pos_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    step_weight_first: float = 1.0  # per-step weight, linear from step 1 ...
    step_weight_last: float = 2.0  # ... to step 40
    # True: the original's propagation mask (below); False: every valid pixel, with pos_weights as at t = 0. The
    # mask leaves most of the map unscored, so on a short budget the future steps learn a floor of ~pred_positive
    # everywhere, which ranks people no higher than empty floor (dynamic AP at chance while t = 0 was good).
    prop_mask: bool = True
    # positive weights of the unmasked future steps (None: pos_weights, as at t = 0)
    prop_pos_weights: tuple[float, float, float] | None = None
    pred_positive: float = 0.03  # pixels with sigmoid above this enter the propagation mask
    gt_positive: float = 0.0  # pixels with target above this enter the mask
    neg_ratio: float = 0.5  # random negatives per positive pixel
    # with net2d.advect: Huber loss of the t = 0 motion field against the target's own motion (losses.flow_target)
    # where people are, its centroid shift over flow_steps steps within flow_window cells; 0 turns it off
    w_flow: float = 0.0
    w_blend: float = 1.0  # with net2d.tracker_prior: BCE of the blended dynamic forecast (trains the blend only)
    flow_steps: int = 4
    flow_window: int = 8
    # mean-shift passes that re-read the target's shift with a (2 flow_refine_window + 1)^2 box, about a person's
    # size at 0.12 m cells. 0 keeps the wide box's estimate, which reads walkers ~20 % slow in crowds
    # (benchmarks/flow_target.py); off in `small`: its two seeds with 3 passes split 4 / 4 against those without
    flow_refine: int = 0
    flow_refine_window: int = 3


@dataclass(frozen=True)
class TrainConfig:
    optimizer: str = "sgd"  # "sgd" | "adamw"
    lr: float = 1e-2
    momentum: float = 0.98
    weight_decay: float = 1e-3
    lr_decay: float = 0.1 ** (1 / 60)  # multiplied into lr after every epoch
    grad_clip: float = 100.0
    epochs: int = 250
    steps_per_epoch: int = 500
    batch_size: int = 6  # frames per batch (per process under DDP)
    val_batches: int = 50  # at most this many validation batches per epoch
    dynamic_weight: float = 20.0  # sampler over-weighting of frames with dynamic points
    augment: bool = True
    # with grid.track_velocity: the share of augmented training samples whose tracked velocities are zeroed, as
    # when a tracker has lost or not yet found the people (so that no velocity never reads as "nobody there")
    track_dropout: float = 0.0
    amp: bool = True  # used on CUDA only
    log_every: int = 10  # steps between metric lines
    # > 0: validation, best.pt and prediction use an exponential moving average of the weights with this decay
    # per step (sogm.training.step.WeightAverage); 0: the live weights
    ema_decay: float = 0.0


@dataclass(frozen=True)
class SOGMConfig:
    """Everything a run needs. `preset` names where it came from."""

    preset: str = "paper"
    grid: GridConfig = field(default_factory=GridConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    net2d: Net2DConfig = field(default_factory=Net2DConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self):
        if self.grid.history_steps and not self.net2d.occupancy_input:
            raise ValueError("grid.history_steps reach the network as occupancy grids: they need "
                             "net2d.occupancy_input")
        if self.grid.track_velocity and not self.net2d.occupancy_input:
            raise ValueError("grid.track_velocity reaches the network as two grids beside the occupancy: it needs "
                             "net2d.occupancy_input")
        if self.net2d.tracker_prior and not self.grid.track_velocity:
            raise ValueError("net2d.tracker_prior blends in the tracker's forecast: it needs grid.track_velocity")

    def replace(self, **sections) -> "SOGMConfig":
        """A copy with whole sections or fields of sections replaced: replace(train={"epochs": 3})."""
        changes = {}
        for name, value in sections.items():
            current = getattr(self, name)
            if isinstance(value, dict) and dataclasses.is_dataclass(current):
                value = dataclasses.replace(current, **value)
            changes[name] = value
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where=None) -> "SOGMConfig":
        sections = {"grid": GridConfig, "backbone": BackboneConfig, "net2d": Net2DConfig,
                    "loss": LossConfig, "train": TrainConfig}
        unknown = set(d) - set(sections) - {"preset"}
        if unknown:
            raise SogmError(f"unknown config section(s) {sorted(unknown)}", where)
        kwargs = {"preset": d.get("preset", "custom")}
        for name, typ in sections.items():
            values = dict(d.get(name, {}))
            names = {f.name for f in dataclasses.fields(typ)}
            bad = set(values) - names
            if bad:
                raise SogmError(f"unknown field(s) {sorted(bad)} in config section {name!r}", where)
            # JSON turns tuples into lists; frozen dataclasses want hashable tuples back
            try:
                kwargs[name] = typ(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
            except ValueError as e:
                raise SogmError(str(e), where) from None
        try:
            return cls(**kwargs)
        except ValueError as e:
            raise SogmError(str(e), where) from None


def paper_config() -> SOGMConfig:
    """The original T-RO network and training (docs/pipeline.md, "The network and its loss"). Meant for one GPU."""
    return SOGMConfig(preset="paper")


def small_config() -> SOGMConfig:
    """The same architecture family, sized to train on a 2-core CPU.

    Narrower and shallower everywhere, a coarser first subsampling (fewer 3D points), and one shared
    propagation block. These changes make the most of a CPU budget of a few thousand steps (the original
    trains 125k steps on a GPU); without them a `small` model stayed at chance on future dynamic AP:
    - occupancy_input: the per-frame occupancy at the grid's 0.12 m shows motion that 0.3 m points blur;
    - advect: a learnt share of the t = 0 dynamic probability is moved along a learnt flow and spreads
      (sogm.model.propagation), so an untrained propagation repeats t = 0 and what is learnt is motion;
    - keep_present: the present is kept (a learnt rate) and what moves adds to it, so a poor motion field read
      from 0.2 s of lidar cannot trade sharp present cells for diluted, misplaced ones (mass conservation did);
    - keep_by_speed: the kept present fades with the speed the motion field reads at t = 0, so walkers' old
      cells are let go and standing people kept (mean dynamic AP up on 7 of 8 held-out world x seed pairs);
    - prop_stride 2: the propagated state (what steers turns and spread) on a 2x coarser grid, for latency;
    - prop_mask off: every pixel of the future steps is scored (the original's mask left the future at a floor
      that ranked people no higher than empty floor);
    - pos_weights / class_weights: people cover ~0.2 % of the grid; without weighting their channel the heads
      first learn "nobody anywhere".
    - track_velocity + tracker_prior: the tracker's velocities as input, and the dynamic forecast a learnt blend
      of the network's own and the tracker's (its own present carried on at the tracked velocity), starting as
      the tracker's: 15 minutes of training were behind the tracker beyond ~1 s without it, and ahead of it at
      every step of the test split with it (benchmarks/RESULTS.md, "Forecast").
    No normalisation in the 2D part: BatchNorm over batches of 2 drifted between train and eval mode.
    """
    return SOGMConfig(
        preset="small",
        grid=GridConfig(track_velocity=True),
        # 0.3 m points and a 0.6 m conv radius (the paper's 2.5 x 0.24 m at layer 1): ~3x fewer points and ~2x fewer
        # neighbours than 0.24 m / 2.5, which is most of the 3D time on a CPU; the U-Net fills the 0.12 m grid.
        backbone=BackboneConfig(first_features=16, num_layers=3, first_dl=0.3, conv_radius=2.0),
        net2d=Net2DConfig(channels=(32, 32, 64), bottleneck_ratio=2, prop_channels=16, prop_blocks=1,
                          shared_propagation=True, norm="none", occupancy_input=True, advect=True, prop_stride=2,
                          keep_present=True, keep_by_speed=True, tracker_prior=True),
        # every pixel scored in the future steps, weighted like t = 0 (prop_mask below); w_prop 1 keeps the 40 future
        # steps from drowning the present, which they are built on
        # the flow loss: through the splatting the BCE only corrects a field that is already within a cell. Weight 3:
        # the field starts at rest (zero head), so the U-Net learns motion features only as fast as this term pulls;
        # at 1 the field stayed at rest for ~2000 steps (runH) or the whole 55 min (runK); at 3 it learnt by ~1600
        loss=LossConfig(w_prop=1.0, class_weights=(1.0, 1.0, 10.0), pos_weights=(1.0, 1.0, 20.0), prop_mask=False,
                        w_flow=3.0),
        # AdamW instead of SGD(momentum 0.98): the CPU budget is minutes (a few thousand steps), not 250 x 500
        # steps, and per-parameter step sizes make progress from the first steps without an lr search, where heavy
        # momentum needs hundreds of steps to build up. The lr decays per (short) epoch: 0.98^100 ~ 0.13.
        # ema_decay: batches of 2 and a clipped gradient make the live weights wander; their average over the last
        # ~350 steps (half-life) scored higher on 7 of 8 held-out world x seed pairs (benchmarks/RESULTS.md)
        train=TrainConfig(optimizer="adamw", lr=2e-3, weight_decay=1e-4, lr_decay=0.98, grad_clip=10.0,
                          epochs=100, steps_per_epoch=50, batch_size=2, val_batches=15, ema_decay=0.998),
    )


PRESETS = {"paper": paper_config, "small": small_config}


def preset(name: str) -> SOGMConfig:
    if name not in PRESETS:
        raise SogmError(f"unknown preset {name!r} (have: {', '.join(PRESETS)})")
    return PRESETS[name]()
