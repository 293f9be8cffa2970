"""What a session's report.json says beside its counts: warnings, the sweeps skipped, and the ray tracing's sanity.

The sanity checks say when the labels are likely poor although nothing failed:
- almost nothing cleared: under MIN_CLEARED_SHARE of the ray-traced voxels (the session's non-ground voxels) were
  ever seen free. A static world clears 1-4 % of them (edges, range noise), people's paths far more; a sensor model
  that does not fit the lidar (its beams miss the voxels) clears next to nothing, and nothing can then be labelled
  dynamic. A sensor that never moves clears nothing where nothing moved: it is warned about only when it also
  observed under half of the voxels.
- a coarse range image: an azimuth bin wider than a person (PERSON_WIDTH) at the session's median range cannot see
  the floor between or behind people, so the space they leave is not cleared either.
"""

from __future__ import annotations

import numpy as np

from sogm.annotate.occupancy import SessionTrace
from sogm.data.log import Session

SHORT_SESSION = 20  # frames: 2 s at 10 Hz (shorter sessions are ray traced frame by frame: config.trace_stride)
PERSON_WIDTH = 0.5  # m
MIN_CLEARED_SHARE = 0.005


def never_moves(poses: np.ndarray, reach: float = 0.1) -> bool:
    """Whether the sensor never got `reach` m from where it started: odometry noise adds up to a path length for
    a lidar that never moved (0.3 m over 120 sweeps), but not to a distance."""
    return len(poses) == 0 or float(np.linalg.norm(poses[:, :3, 3] - poses[:1, :3, 3], axis=1).max()) < reach


def median_range(points: np.ndarray, min_range: float, every: int = 7) -> float:
    """The median range (m) of a sweep's returns beyond min_range (of every `every`-th return: it is a typical
    range for the sanity checks, not a measurement); nan without any."""
    p = points[::every] if len(points) >= 20 * every else points
    r = np.sqrt(np.einsum("ij,ij->i", p, p))
    r = r[r >= min_range]
    return float(np.median(r)) if len(r) else float("nan")


def sanity(tr: SessionTrace, typical_range: float, volume_spread: float = 0.1, static_sensor: bool = False
           ) -> tuple[dict, list[str]]:
    """The ray tracing's sanity (report["sanity"]) and the warnings it gives, from the session's statistics and
    the median range of its returns (m). volume_share: the ray-traced voxels whose neighbourhood fills a volume
    (config volume_spread), traced without an incidence angle: mostly people's paths. A sensor that never moves
    (static_sensor) and saw most voxels clears nothing where nothing moved: no warning then."""
    traced = ~tr.ground
    free, occ = tr.free[traced], tr.occ[traced]
    n_traced = int(traced.sum())
    observed = int(((free + occ) > 0).sum())
    share = int((free > 0).sum()) / max(n_traced, 1)
    step = tr.sensor.azimuth_step
    bin_m = typical_range * step if np.isfinite(typical_range) else float("nan")
    out = {"traced_voxels": n_traced, "observed_share": round(observed / max(n_traced, 1), 5),
           "cleared_share": round(share, 5),
           "free_observation_share": round(float(free.sum()) / max(float(free.sum() + occ.sum()), 1.0), 5),
           "median_range_m": round(typical_range, 3) if np.isfinite(typical_range) else None,
           "azimuth_bin_m": round(bin_m, 4) if np.isfinite(bin_m) else None}
    if tr.spread is not None:
        out["volume_share"] = round(float((tr.spread[traced] > volume_spread).mean()) if n_traced else 0.0, 5)
    warnings = []
    if n_traced and share < MIN_CLEARED_SHARE and not (static_sensor and observed >= 0.5 * n_traced):
        warnings.append(f"likely poor annotation: only {100 * share:.2f} % of the {n_traced} ray-traced voxels "
                        f"were ever seen free (a static world clears 1-4 %): free space was hardly found, "
                        f"so almost nothing can be labelled dynamic; check the sensor model "
                        f"({tr.sensor.n_rings} rings x {tr.sensor.n_azimuth} azimuth bins) and the poses")
    if bin_m > PERSON_WIDTH:
        warnings.append(f"likely poor annotation: the range image's azimuth bin ({np.degrees(step):.2f} deg, "
                        f"{tr.sensor.n_azimuth} bins) is {bin_m:.2f} m wide at the session's median range of "
                        f"{typical_range:.1f} m, wider than a person ({PERSON_WIDTH} m): the space people leave is "
                        f"hardly cleared, expect few dynamic labels")
    out["likely_poor"] = bool(warnings)
    return out, warnings


def skipped_record(session: Session) -> list[dict]:
    return [{"file": name, "problem": problem} for name, problem in session.skipped]


def session_warnings(session: Session, info: dict, poses: np.ndarray, single: bool) -> list[str]:
    """The report's warnings about the session's input: skipped sweeps, one session only, the poses, its length."""
    warnings = []
    skipped = session.skipped
    if skipped:
        listed = ", ".join(f"{name} ({problem})" for name, problem in skipped[:3]) + (", ..." if len(skipped) > 3
                                                                                    else "")
        warnings.append(f"{len(skipped)} of {len(session) + len(skipped)} sweeps skipped, empty or unreadable: "
                        f"{listed}")
    if info.get("excluded_from_map"):
        warnings.append(f"ERROR: the session does not fit the map session (alignment fitness "
                        f"{info['alignment_fitness']:.2f} after re-aligning): left out of the shared map and labelled "
                        "from its own sweeps only; movable is not told from permanent")
    elif single:
        warnings.append("single-session log: movable (3) needs other sessions to tell it from permanent; "
                        "static points of this session are labelled permanent")
    for gap in info.get("odometry_gaps", []):
        if gap.get("bridged_by"):  # the robot's odometry carried kiss-icp across it: nothing to check
            continue
        weak = "; weak, check the labels" if gap["join_fitness"] < 0.3 else ""
        warnings.append(f"{gap['gap_s']:.2f} s without frames before stamp {gap['stamp']:.3f}: odometry restarted "
                        f"and joined by ICP (fitness {gap['join_fitness']:.2f}{weak})")
    if len(session) < SHORT_SESSION:
        warnings.append(f"only {len(session)} frames: a moving thing is labelled dynamic where other frames saw its "
                        "place empty, and a short session has few such frames; expect few dynamic labels")
    if never_moves(poses):
        warnings.append("the sensor never moves (static lidar): free space comes from one viewpoint only")
    return warnings
