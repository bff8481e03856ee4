"""The hair styles of the library: each a few parameters that ``shells.generate`` turns into
a mesh on any head of the model's topology.

Heights are metres above the brow line (the mean height of the 10 brow landmarks), lengths
metres below it; volume is the hair's thickness over the crown. The three length classes
follow where the hair ends: above the ears, at the chin, at the shoulders.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

LENGTH_CLASSES = ("bald", "above_ears", "to_chin", "to_shoulders")


@dataclass(frozen=True)
class StyleParams:
    """One hairstyle. ``hairline``: front hairline height above the brows (m); ``volume``: shell
    thickness over the crown (m); ``length``: how far below the brows a hanging curtain ends
    (m; 0 = none, the hair ends on the scalp); ``side_length``: how low the scalp hair reaches
    at the temples and the nape (m below the brows); ``fringe``: the hair falls over the
    forehead to this height above the brows (m; None = combed back); ``part``: side parting
    offset (m, + = subject's left; None = none); ``wave``: amplitude of the curtain's waves
    (m); ``extra``: "ponytail" | "bun" | None; ``recede``: how far the temples recede (m)."""

    name: str
    length_class: str
    hairline: float = 0.058
    volume: float = 0.012
    length: float = 0.0
    side_length: float = 0.0
    fringe: float | None = None
    part: float | None = None
    wave: float = 0.0
    extra: str | None = None
    recede: float = 0.0

    def to_json(self) -> dict:
        return asdict(self)

    def adjusted(self, hairline: float | None = None, volume: float | None = None,
                 length: float | None = None) -> "StyleParams":
        """A copy with measured values, each kept within half to twice the style's own (so
        the style stays itself; a missing measure keeps the style's value)."""
        def clamp(v, ref, lo, hi):
            return ref if v is None or ref == 0 else float(min(max(v, lo * ref), hi * ref))
        return replace(self, hairline=clamp(hairline, self.hairline, 0.7, 1.5),
                       volume=clamp(volume, self.volume, 0.5, 2.0), length=clamp(length, self.length, 0.8, 1.25))


STYLES: tuple[StyleParams, ...] = (
    StyleParams("bald", "bald", volume=0.0),
    StyleParams("buzz", "above_ears", volume=0.003, side_length=0.03),
    StyleParams("short", "above_ears", volume=0.012, side_length=0.04),
    StyleParams("side_part", "above_ears", volume=0.018, side_length=0.045, part=0.03),
    StyleParams("fringe", "above_ears", volume=0.016, side_length=0.05, fringe=0.012),
    StyleParams("receding", "above_ears", hairline=0.085, volume=0.01, side_length=0.035, recede=0.03),
    StyleParams("medium", "to_chin", volume=0.018, length=0.13, side_length=0.05),
    StyleParams("bob_volume", "to_chin", volume=0.035, length=0.12, side_length=0.05),
    StyleParams("long_straight", "to_shoulders", volume=0.014, length=0.26, side_length=0.05),
    StyleParams("long_wavy", "to_shoulders", volume=0.025, length=0.25, side_length=0.05, wave=0.012),
    StyleParams("ponytail", "to_shoulders", volume=0.006, side_length=0.04, extra="ponytail"),
    StyleParams("bun", "above_ears", volume=0.006, side_length=0.04, extra="bun"),
    StyleParams("afro", "to_chin", volume=0.065, side_length=0.05),
)

BY_NAME = {s.name: s for s in STYLES}
