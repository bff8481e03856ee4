"""MediaPipe with only the solutions the stages use: ``from hifihead.mp import mp``.

``import mediapipe`` imports every legacy solution (pose, hands, holistic, objectron, the
drawing utilities, whose ``plot_landmarks`` imports matplotlib) and the whole Tasks
API (audio, text, vision, genai): about two thirds of MediaPipe's import without matplotlib and
most of it with (``python -X importtime -c "import mediapipe"``), paid by hair and by each of
select-frames' landmark workers. The stages use two legacy solutions, ``face_mesh`` and
``selfie_segmentation``, so placeholders stand in for the rest while MediaPipe initialises and
are taken out again afterwards (of ``sys.modules`` and of the packages' attributes): a later
``import mediapipe.tasks.python`` loads the real module, as ``hifihead.o3d`` does for
``open3d.ml``. Holding back the drawing utilities also keeps matplotlib out.
"""

from __future__ import annotations

import sys
import types

# what mediapipe/__init__.py and mediapipe/python/solutions/__init__.py (0.10.14, the pin in
# requirements-nodeps.txt) import beside face_mesh, face_mesh_connections and selfie_segmentation
_SOLUTIONS = "mediapipe.python.solutions"
_HELD_BACK = ("mediapipe.tasks", "mediapipe.tasks.python") + tuple(
    f"{_SOLUTIONS}.{name}" for name in ("drawing_styles", "drawing_utils", "face_detection", "hands",
                                        "hands_connections", "holistic", "objectron", "pose"))


def _load():
    if "mediapipe" in sys.modules:
        return sys.modules["mediapipe"]
    held = {}
    for name in _HELD_BACK:
        placeholder = types.ModuleType(name)
        if sys.modules.setdefault(name, placeholder) is placeholder:
            held[name] = placeholder
    try:
        import mediapipe
    finally:
        for name, placeholder in held.items():
            if sys.modules.get(name) is placeholder:
                del sys.modules[name]
        # and wherever an import bound one (``import mediapipe.tasks.python as tasks``)
        placeholders = {id(p) for p in held.values()}
        for name, module in list(sys.modules.items()):
            if name == "mediapipe" or name.startswith("mediapipe."):
                for attr in [a for a, v in vars(module).items() if id(v) in placeholders]:
                    delattr(module, attr)
    return mediapipe


mp = _load()
