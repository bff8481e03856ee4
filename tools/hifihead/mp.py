"""MediaPipe with only the solutions the stages use: ``from hifihead.mp import mp``.

``import mediapipe`` imports every legacy solution (pose, hands, holistic, objectron, the
drawing utilities, whose ``plot_landmarks`` imports ``matplotlib.pyplot``) and the whole Tasks
API (audio, text, vision, genai): about two thirds of MediaPipe's import without matplotlib and
most of it with (``python -X importtime -c "import mediapipe"``), paid by hair and by each of
select-frames' landmark workers. The stages use two legacy solutions, ``face_mesh`` and
``selfie_segmentation``, so placeholders stand in for the rest while MediaPipe initialises and
are taken out again afterwards (of ``sys.modules`` and of the packages' attributes): a later
``import mediapipe.tasks.python`` or ``import matplotlib.pyplot`` loads the real module, as
``hifihead.o3d`` does for ``open3d.ml``.
"""

from __future__ import annotations

import sys
import types

# what mediapipe/__init__.py and mediapipe/python/solutions/__init__.py (0.10.14) import beside
# face_mesh, face_mesh_connections and selfie_segmentation
_SOLUTIONS = "mediapipe.python.solutions"
_HELD_BACK = (("mediapipe.tasks", "mediapipe.tasks.python")
              + tuple(f"{_SOLUTIONS}.{name}" for name in ("drawing_styles", "drawing_utils", "face_detection",
                                                          "hands", "hands_connections", "holistic", "objectron",
                                                          "pose"))
              + ("matplotlib", "matplotlib.pyplot"))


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
            parent, _, attr = name.rpartition(".")
            if getattr(sys.modules.get(parent), attr, None) is placeholder:
                delattr(sys.modules[parent], attr)
    tasks = held.get("mediapipe.tasks.python")
    if tasks is not None and getattr(mediapipe, "tasks", None) is tasks:
        del mediapipe.tasks                 # bound by ``import mediapipe.tasks.python as tasks``
    return mediapipe


mp = _load()
