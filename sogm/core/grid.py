"""Typed configs shared by several stages. Stage-specific configs live beside their stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class GridConfig:
    """The SOGM grid around the robot (docs/pipeline.md, "The SOGM grid")."""

    dl: float = 0.12  # cell size, m
    radius: float = 8.0  # the grid is the square inscribed in this radius
    dt: float = 0.1  # s between stamps
    n_future: int = 40  # future steps 0.1 .. 4.0 s; with t = 0: 41 steps
    n_input_frames: int = 3  # merged input frames (-0.2, -0.1, 0.0 s)
    # earlier sweeps, in steps of dt before the current one, that reach the network only as occupancy grids (the
    # 2D stage's input, with net2d.occupancy_input): seconds of motion for the price of a few 2D channels, where
    # the 3D points cost latency per frame. A sweep that does not exist (a session's first seconds) is empty.
    history_steps: tuple[int, ...] = ()
    # the constant-velocity tracker's velocity of each point of the current sweep, as two more 2D input grids
    # (vx, vy; sogm.labels.tracks): seconds of tracked motion, where the sweeps show ~0.2 s of it
    track_velocity: bool = False
    channels: tuple[str, ...] = ("permanent", "movable", "dynamic")

    def __post_init__(self):
        h = self.history_steps
        if any(int(s) != s or s < self.n_input_frames for s in h) or len(set(h)) != len(h):
            raise ValueError(f"grid.history_steps must be distinct whole steps before the input window "
                             f"(>= n_input_frames = {self.n_input_frames}), got {list(h)}")

    @property
    def window_steps(self) -> tuple[int, ...]:
        """Steps of dt before the current sweep of every sweep a prediction reads, oldest first: the history
        steps, then the n_input_frames merged ones (..., 1, 0)."""
        return tuple(sorted(self.history_steps, reverse=True)) + tuple(range(self.n_input_frames - 1, -1, -1))

    @property
    def n_occupancy(self) -> int:
        """Grids of a sample's 2D input: one per input frame, one per history sweep, then vx, vy if tracked."""
        return self.n_input_frames + len(self.history_steps) + (2 if self.track_velocity else 0)

    @property
    def size(self) -> int:
        """Cells per side, odd so the robot sits in the centre cell: 95 for the defaults."""
        return 2 * int((self.radius / 2**0.5) // self.dl) + 1

    @property
    def n_steps(self) -> int:
        return self.n_future + 1

    @property
    def half_extent(self) -> float:
        return self.size * self.dl / 2
