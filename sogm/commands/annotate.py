"""`sogm annotate LOG`: label every point of a log (sogm.annotate), settings from --config / --set."""

from __future__ import annotations

import argparse

from sogm.annotate.config import AnnotateConfig
from sogm.annotate.pipeline import annotate_log
from sogm.commands import add_settings_arguments
from sogm.core.settings import settings_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="log root (the folder holding sessions/)")
    parser.add_argument("--workers", type=int, default=1, help="sessions annotated in parallel processes")
    parser.add_argument("--session", default=None, help="annotate only this session (builds the map if needed)")
    parser.add_argument("--force", action="store_true",
                        help="delete annotation/ and rebuild everything (with --session: that session's labels)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    add_settings_arguments(parser, "annotation (sogm.annotate.config.AnnotateConfig)")


def run(args: argparse.Namespace) -> int:
    config = settings_from_args(AnnotateConfig(), args.config, args.set)
    reports = annotate_log(args.log, workers=max(1, args.workers), session=args.session,
                           progress=not args.quiet, force=args.force, config=config)
    for sid, r in reports.items():
        shares = " ".join(f"{k} {100 * v:.1f}%" for k, v in r["shares"].items())
        skipped = f" ({r['skipped_frames']} sweeps skipped)" if r.get("skipped_frames") else ""
        print(f"{sid}: {r['frames']} frames{skipped}, {r['points']} points: {shares}  "
              f"({r['frames_per_s']:.1f} frames/s)")
        if "sanity" in r:  # reports from before the sanity checks lack it
            print(f"  {_sanity_line(r['sensor'], r['sanity'])}")
        for w in r["warnings"]:
            print(f"  warning: {w}")
    return 0


def _sanity_line(sensor: dict, sanity: dict) -> str:
    """The inferred sensor model and how much the ray tracing cleared, in one line."""
    rng, width = sanity.get("median_range_m"), sanity.get("azimuth_bin_m")
    at = f", {width:.3f} m at the median range of {rng:.1f} m" if rng is not None and width is not None else ""
    n_rows = sensor.get("n_rings", len(sensor.get("ring_elevations_deg", [])))
    grid = sensor.get("rows") == "grid"  # the elevations formed no rings
    rows = f"{n_rows} elevation rows of {sensor.get('row_step_deg', 0):.3f} deg" if grid else f"{n_rows} rings"
    found = f", rows from the {sensor['rows_from']}" if "rows_from" in sensor else ""
    return (f"sensor model: {rows} x {sensor['n_azimuth']} azimuth bins ({360 / sensor['n_azimuth']:.3f} deg{at}"
            f"{found}); {100 * sanity['cleared_share']:.2f} % of {sanity['traced_voxels']} ray-traced voxels seen free "
            "at least once")
