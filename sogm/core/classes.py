"""The one label enum shared by the simulator, the annotation, the SOGM labels and the losses."""

from enum import IntEnum


class Label(IntEnum):
    UNCERTAIN = 0  # too few observations; ignored by every loss
    GROUND = 1
    PERMANENT = 2  # structure present in every session (walls, pillars)
    MOVABLE = 3  # static within a session, but not permanent (tables, chairs, parked carts)
    DYNAMIC = 4  # moves within the session (people)


LABEL_NAMES = {int(lab): lab.name.lower() for lab in Label}
# RGB colours used by every viewer, uint8.
LABEL_COLORS = {
    Label.UNCERTAIN: (128, 128, 128),
    Label.GROUND: (150, 110, 70),
    Label.PERMANENT: (40, 120, 230),
    Label.MOVABLE: (60, 200, 80),
    Label.DYNAMIC: (230, 40, 40),
}
