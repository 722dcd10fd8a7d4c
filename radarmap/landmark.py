"""The two landmark types of the paper (Sec. III): point scatterers and specular reflectors."""

from enum import IntEnum


class LandmarkType(IntEnum):
    """What produced a detection.

    ``SCATTERER``: a static point (a corner, a pillar); its state is its position.
    ``REFLECTOR``: a wall seen by a specular bounce; its state is the incidence point, the foot
    of the perpendicular from the UE onto the wall, which slides along the wall as the UE moves.
    """

    SCATTERER = 0
    REFLECTOR = 1

    @property
    def label(self) -> str:
        """The lower-case name used in files: ``"scatterer"`` or ``"reflector"``."""
        return self.name.lower()
