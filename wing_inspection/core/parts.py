"""Aircraft part labels shared by masks, point clouds, meshes and reports."""

from __future__ import annotations

from enum import IntEnum


class Part(IntEnum):
    """Label of an aircraft part; the value is the pixel value in a ``parts/mask`` mono8 image.

    Mirroring an image swaps LEFT_WING and RIGHT_WING (see :meth:`mirrored`).
    """

    BACKGROUND = 0
    LEFT_WING = 1
    RIGHT_WING = 2
    FUSELAGE = 3
    TAIL = 4

    @property
    def label(self) -> str:
        """Lower-case name used in JSON reports, e.g. ``"left_wing"``."""
        return self.name.lower()

    def mirrored(self) -> Part:
        """The part seen in a left-right mirrored image."""
        swap = {Part.LEFT_WING: Part.RIGHT_WING, Part.RIGHT_WING: Part.LEFT_WING}
        return swap.get(self, self)

    @classmethod
    def from_label(cls, label: str | int) -> Part:
        """Parse ``"left_wing"``, ``"LEFT_WING"`` or ``1``."""
        if isinstance(label, int):
            return cls(label)
        try:
            return cls[str(label).strip().upper()]
        except KeyError:
            names = ", ".join(p.label for p in cls)
            raise ValueError(f"unknown part {label!r}; expected one of {names}") from None


AIRCRAFT_PARTS: tuple[Part, ...] = (Part.LEFT_WING, Part.RIGHT_WING, Part.FUSELAGE, Part.TAIL)
