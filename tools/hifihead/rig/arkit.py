"""The 52 ARKit blendshape names (ARKit's order) and where each comes from in ICT's model.

ICT's ``_L`` / ``_R`` shapes move the subject's left / right side (x > 0 / x < 0 in model
coordinates; checked on the geometry by ``tests/test_rig.py``), which is ARKit's Left / Right.
"""

from __future__ import annotations

from dataclasses import dataclass

# ARKit's order (ARFaceAnchor.BlendShapeLocation as Unreal's EARFaceBlendShape lists it):
# left eye, right eye, jaw, mouth, brows, cheeks, nose, tongue.
ARKIT_NAMES = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft",
    "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight",
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight",
    "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight",
    "noseSneerLeft", "noseSneerRight",
    "tongueOut",
)

# Gaze of the eyeLook shapes at weight 1 (degrees; "in" turns towards the nose). ARKit gives
# no angles. Scanned in 2.5 degree steps on ICT's mean head with ICT's eyeLook lids
# (docs/rig.md): the largest angles at which no eyeball vertex pokes more than 0.25 mm
# through the lids and no lid vertex enters the eyeball (Down 25 pokes 0.6 mm, In 27.5 and
# Out 25 about 0.3 mm).
GAZE_DEG = {"Up": 25.0, "Down": 20.0, "In": 25.0, "Out": 22.5}
JAW_SHAPES = ("jawOpen", "jawLeft", "jawRight", "jawForward")


@dataclass(frozen=True)
class Source:
    """How one ARKit target is made: ``ict`` the ICT expressions summed (None: none),
    ``how`` one of copied | merged | authored | rotation, ``note`` for the docs."""

    ict: tuple[str, ...] | None
    how: str
    note: str = ""


def _ict_name(arkit: str) -> str:
    if arkit in ("mouthLeft", "mouthRight", "jawLeft", "jawRight"):   # a direction, not a side
        return arkit
    for side, suffix in (("Left", "_L"), ("Right", "_R")):
        if arkit.endswith(side):
            return arkit[: -len(side)] + suffix
    return arkit


def name_table() -> dict[str, Source]:
    """ARKit name -> Source, in ARKit's order."""
    table: dict[str, Source] = {}
    for name in ARKIT_NAMES:
        if name in ("browInnerUp", "cheekPuff"):
            table[name] = Source((f"{name}_L", f"{name}_R"), "merged", "ICT's two halves summed")
        elif name == "tongueOut":
            table[name] = Source(None, "authored", "tongue pushed forward out of the mouth, smooth from its root")
        elif name.startswith("eyeLook"):
            direction = name[len("eyeLook"):].replace("Left", "").replace("Right", "")
            table[name] = Source((_ict_name(name),), "rotation",
                                 f"ICT's lid motion transferred; the eyeball rotated rigidly {GAZE_DEG[direction]:g} deg "
                                 f"{direction.lower()} about its centre")
        elif name in JAW_SHAPES:
            table[name] = Source((name,), "copied", "skin transferred; lower teeth, lower gums and tongue moved "
                                                    "rigidly about the jaw pivot (ICT's motion, fitted)")
        else:
            table[name] = Source((_ict_name(name),), "copied")
    return table


def table_document(table: dict[str, Source]) -> dict[str, dict]:
    """The name table as rig.json stores it: {arkit: {ict: [...] | null, how, note}}."""
    return {k: {"ict": None if s.ict is None else list(s.ict), "how": s.how, **({"note": s.note} if s.note else {})}
            for k, s in table.items()}
