"""Open3D without its machine-learning package and its Plotly viewer: ``from hifihead.o3d import o3d``.

``import open3d`` also imports ``open3d.ml``, whose dataset readers pull in scikit-learn and
pandas: 1.2 of the 2.2 CPU seconds of the import (measured here, scripts/bench_pipeline.py),
paid by every stage that casts rays or queries closest points (optimize's depth refinement,
rig, hair). No stage uses ``open3d.ml``, so a placeholder stands in for it while Open3D
initialises and is removed afterwards: a later ``import open3d.ml`` loads the real package.
Likewise ``open3d.visualization.draw_plotly`` (Dash, Plotly, Werkzeug: another ~20 % of the
import): its two functions load the real module when called. (``./run.sh`` installs Open3D
without those packages, requirements-nodeps.txt; a plain ``pip install`` brings them.)
"""

from __future__ import annotations

import sys
import types


_PLOTLY = "open3d.visualization.draw_plotly"


def _plotly_on_call(name: str):
    """A stand-in for draw_plotly.<name> that loads the real module when called."""
    def call(*args, **kwargs):
        import importlib.util
        spec = importlib.util.find_spec(_PLOTLY)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return getattr(module, name)(*args, **kwargs)
    call.__name__ = name
    return call


def _load():
    if "open3d" in sys.modules:
        return sys.modules["open3d"]
    plotly = types.ModuleType(_PLOTLY)
    plotly.draw_plotly, plotly.draw_plotly_server = _plotly_on_call("draw_plotly"), _plotly_on_call("draw_plotly_server")
    placeholders = {"open3d.ml": types.ModuleType("open3d.ml"), _PLOTLY: plotly}
    held = [name for name, module in placeholders.items() if sys.modules.setdefault(name, module) is module]
    try:
        import open3d
    finally:
        for name in held:
            if sys.modules.get(name) is placeholders[name]:
                del sys.modules[name]
    return open3d


o3d = _load()
