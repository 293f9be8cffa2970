"""Rerun recordings and PNG overviews of logs, annotations and SOGMs (matplotlib and rerun load lazily)."""

from __future__ import annotations


def overview_png(log, out_png, session_id=None, max_frames=50):
    """Top-down PNG of a session's points coloured by label plus the trajectory; see sogm.viz.overview."""
    from sogm.viz.overview import overview_png as _overview_png

    return _overview_png(log, out_png, session_id=session_id, max_frames=max_frames)


def write_recording(log_root, out, session_ids=None, max_frames=None):
    """Write an .rrd of a log; see sogm.viz.log_view.write_recording."""
    from sogm.viz.log_view import write_recording as _write_recording

    return _write_recording(log_root, out, session_ids, max_frames)


__all__ = ["overview_png", "write_recording"]
