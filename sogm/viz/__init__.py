"""Rerun recordings and PNG overviews of logs, annotations and SOGMs."""

from sogm.viz.log_view import write_recording
from sogm.viz.overview import overview_png

__all__ = ["overview_png", "write_recording"]
