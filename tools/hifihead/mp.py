"""MediaPipe without matplotlib: ``from hifihead.mp import mp``.

``import mediapipe`` imports ``mediapipe.solutions.drawing_utils``, which imports
``matplotlib.pyplot`` for its one 3-D plotting helper (``plot_landmarks``): about two thirds
of MediaPipe's import (measured with ``python -X importtime -c "import mediapipe"``), paid by
hair and by each of select-frames' landmark workers. No stage plots with MediaPipe, so
placeholders stand in for matplotlib while MediaPipe initialises and are removed afterwards
(a later ``import matplotlib.pyplot`` loads the real package), as ``hifihead.o3d`` does for
``open3d.ml``.
"""

from __future__ import annotations

import sys
import types


def _load():
    if "mediapipe" in sys.modules:
        return sys.modules["mediapipe"]
    held = []
    for name in ("matplotlib", "matplotlib.pyplot"):
        placeholder = types.ModuleType(name)
        if sys.modules.setdefault(name, placeholder) is placeholder:
            held.append((name, placeholder))
    if held and held[0][0] == "matplotlib":
        held[0][1].pyplot = sys.modules["matplotlib.pyplot"]
    try:
        import mediapipe
    finally:
        for name, placeholder in held:
            if sys.modules.get(name) is placeholder:
                del sys.modules[name]
    return mediapipe


mp = _load()
