"""Weights that ship with the package (sogm/weights/NAME.pt, written by `sogm export`; how each was made and how
it scores is in its file's "about" and in sogm/weights/NAME.json), so that a user can predict before training."""

from __future__ import annotations

from pathlib import Path

from sogm.core.errors import SogmError

SHIPPED_DIR = Path(__file__).resolve().parents[1] / "weights"


def shipped_names() -> list[str]:
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.pt"))


def weights_path(spec: str | Path) -> Path:
    """A shipped name ("small") -> its file; anything else is a path (a .pt file or a run folder)."""
    if str(spec) in shipped_names():
        return SHIPPED_DIR / f"{spec}.pt"
    path = Path(spec)
    if not path.exists():
        have = ", ".join(shipped_names()) or "none"
        raise SogmError(f"no such weights file or run folder (shipped weights: {have})", path)
    return path
