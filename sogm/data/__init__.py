"""Log readers/writers, importers, the simulator, SOGM labels and torch datasets."""

from sogm.data.log import Frame, Log, Session, read_frame, write_frame

__all__ = ["Frame", "Log", "Session", "read_frame", "write_frame"]
