"""Self-supervised annotation of lidar logs by ray tracing free space (docs/pipeline.md, "Annotation").

    annotate_log(log_or_path, workers=1, session=None, progress=True) -> {session id: report}
    sogm.data.annotation: annotation_labels, annotation_poses, is_annotated, read_report

Labels (sogm.core.classes.Label): 0 uncertain, 1 ground, 2 permanent, 3 movable, 4 dynamic.

Stages (sogm.annotate.pipeline), each reading back what the previous one wrote, so reruns resume:
1. poses: poses.txt as given, else kiss-icp per session (odometry.py) and a coarse yaw search + ICP
   that aligns each run to the mapping session (align.py);
2. per session, every frame deskewed into the world and accumulated into 0.1 m voxels; a ground height
   grid (ground.py); every non-ground voxel observed in (every other) frame's polar range image
   (raytrace.py): free / occupied counts (occupancy.py). The range image is fitted to the returns themselves:
   one row per ring (the ring field, else clusters of elevations) and columns at the spacing of neighbouring
   returns within a ring, or, where the elevations form no rings (solid-state patterns, rings blurred by
   deskewing), an elevation grid at the returns' nearest-neighbour spacing, looked up over each query's footprint.
   Voxels whose neighbourhood fills a volume (a person's accumulated path) are traced without an incidence angle;
3. the permanent map: every session's static voxels minus those any session saw free; low, small,
   free-standing objects whose top was seen (space above them seen free) are furniture (classify.py);
4. labels per point: ground by height, permanent near the map, dynamic where the session saw the voxel
   free in >= 5 % of its observations, movable where static, then a neighbourhood vote (morphology.py).

Around the stages: sweeps that cannot be read (0 points, a truncated or corrupt file, NaN coordinates) are left out
of their session (sogm.data.log.Session.skipped) and counted in its report; a session whose frames changed since
its annotation (annotation/<sid>/frames.json) is annotated again, and the map with it (changes.py); each report
says how well the ray tracing went: the inferred sensor model and how it was found (report["sensor"]: rows
"rings" or "grid", rows_from, azimuth_from, angular_spacing_deg), the share of ray-traced voxels it cleared and of
those traced as volumes, and a warning where the labels are likely poor (report.py).

Differences from the original, on purpose: the margin grows with incidence angle (no hard grazing cut
alone), queries off every ring's beam cone are not observed (floors and ceilings between widely spaced
rings), the permanent map takes static structure from every session (not only the mapping session, whose
coverage may be partial), and a furniture prior (config.furniture_prior) labels unmoved furniture movable.
"""

from sogm.annotate.pipeline import annotate_log
from sogm.data.annotation import annotation_labels, annotation_poses, is_annotated

__all__ = ["annotate_log", "annotation_labels", "annotation_poses", "is_annotated"]
