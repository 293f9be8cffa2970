"""Self-supervised annotation of lidar logs by ray tracing free space (FACTS.md section 1).

    annotate_log(log_or_path, workers=1, session=None, progress=True) -> {session id: report}
    sogm.annotate.output: annotation_labels, annotation_poses, is_annotated
"""

from sogm.annotate.output import annotation_labels, annotation_poses, is_annotated


def annotate_log(log_or_path, workers: int = 1, session: str | None = None, progress: bool = True,
                 force: bool = False, config=None) -> dict:
    """Label every point of every frame; see sogm.annotate.pipeline.annotate_log."""
    from sogm.annotate.pipeline import annotate_log as _run

    return _run(log_or_path, workers=workers, session=session, progress=progress, force=force, config=config)


__all__ = ["annotate_log", "annotation_labels", "annotation_poses", "is_annotated"]
