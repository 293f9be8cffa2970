"""Typed configs shared by several stages. Stage-specific configs live beside their stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class GridConfig:
    """The SOGM grid around the robot (FACTS.md section 2)."""

    dl: float = 0.12  # cell size, m
    radius: float = 8.0  # the grid is the square inscribed in this radius
    dt: float = 0.1  # s between stamps
    n_future: int = 40  # future steps 0.1 .. 4.0 s; with t = 0: 41 steps
    n_input_frames: int = 3  # merged input frames (-0.2, -0.1, 0.0 s)
    channels: tuple[str, ...] = ("permanent", "movable", "dynamic")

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
