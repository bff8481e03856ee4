"""The web side of the export: the viewer page and its three.js files, and the checks that
need Node (the Khronos glTF validator) and a browser (headless Chromium via puppeteer-core).

The npm packages (package.json / package-lock.json at the repository root) are installed by
``./run.sh setup`` (``npm ci``) into ``node_modules/`` there, or wherever
``$HIFIHEAD_NODE_MODULES`` points; nothing is fetched at run time.
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import json
import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

from ..errors import InputError

HERE = Path(__file__).resolve().parent
# three.js files the viewer imports (import map: "three" and "three/addons/"), source under
# node_modules/three -> destination under DIR/three
THREE_FILES = {
    "build/three.module.js": "three.module.js",
    "build/three.core.js": "three.core.js",
    "examples/jsm/controls/OrbitControls.js": "addons/controls/OrbitControls.js",
    "examples/jsm/loaders/GLTFLoader.js": "addons/loaders/GLTFLoader.js",
    "examples/jsm/utils/BufferGeometryUtils.js": "addons/utils/BufferGeometryUtils.js",
    "examples/jsm/utils/SkeletonUtils.js": "addons/utils/SkeletonUtils.js",
    "LICENSE": "LICENSE",
}
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")


def node_modules() -> Path:
    return Path(os.environ.get("HIFIHEAD_NODE_MODULES", HERE.parents[2] / "node_modules"))


def three_dir() -> Path:
    """The installed three.js package; InputError (one line) when setup has not installed it."""
    d = node_modules() / "three"
    missing = [s for s in THREE_FILES if not (d / s).is_file()]
    if missing:
        raise InputError(d, "three.js is not installed (run ./run.sh setup, which runs npm ci)")
    return d


def write_viewer(out: Path, glb_name: str) -> list[str]:
    """viewer.html loading ``glb_name`` and the three.js files beside it; returns the files written."""
    src = three_dir()
    html = (HERE / "viewer.html").read_text().replace("__GLB__", glb_name)
    (out / "viewer.html").write_text(html)
    written = ["viewer.html"]
    for s, d in THREE_FILES.items():
        dst = out / "three" / d
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src / s, dst)
        written.append(f"three/{d}")
    return written


def node() -> str | None:
    return shutil.which("node")


def chromium() -> str | None:
    """The browser: ``$HIFIHEAD_CHROMIUM`` when set (None if it is not an executable), else on PATH."""
    if os.environ.get("HIFIHEAD_CHROMIUM"):
        return shutil.which(os.environ["HIFIHEAD_CHROMIUM"])
    return next(filter(None, map(shutil.which, CHROMIUM_NAMES)), None)


def missing_tools(browser: bool = False) -> str | None:
    """Why the web checks cannot run here (None when they can)."""
    if node() is None:
        return "node is not installed (./run.sh setup installs nodejs)"
    for pkg in ("gltf-validator", "three") + (("puppeteer-core",) if browser else ()):
        if not (node_modules() / pkg).is_dir():
            return f"npm package {pkg} is not installed in {node_modules()} (./run.sh setup runs npm ci)"
    if browser and chromium() is None:
        return "chromium is not installed (./run.sh setup installs it)"
    return None


def _node(*args: str, timeout: float) -> dict:
    env = {**os.environ, "NODE_PATH": str(node_modules())}
    done = subprocess.run([node(), str(HERE / "webcheck.mjs"), *args], capture_output=True, text=True,
                          timeout=timeout, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"webcheck.mjs {args[0]} failed ({done.returncode}): {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout)


def validate_glb(path: Path, timeout: float = 120) -> dict:
    """The Khronos glTF validator's report of a GLB (``report["issues"]["numErrors"]`` ...)."""
    return _node("validate", str(path), timeout=timeout)


@contextlib.contextmanager
def serve(folder: Path) -> Iterator[str]:
    """Serve ``folder`` on 127.0.0.1 (a free port) for the duration; yields the base URL."""
    handler = functools.partial(_QuietHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map, ".js": "text/javascript",
                      ".mjs": "text/javascript", ".glb": "model/gltf-binary"}

    def log_message(self, *args) -> None:
        pass


def screenshots(folder: Path, shots: list[dict], out_dir: Path, size: tuple[int, int] = (800, 600),
                page: str = "viewer.html", timeout: float = 180) -> dict:
    """Open ``folder/page`` in headless Chromium and take one screenshot per shot
    ({name, weights: {target: value}, points: [[x, y, z], ...]}) into ``out_dir/<name>.png``.
    Returns the page's target names, meshes, each shot's projected points (page pixels) and
    the console messages."""
    with tempfile.TemporaryDirectory() as tmp, serve(folder) as url:
        spec = Path(tmp) / "shots.json"
        spec.write_text(json.dumps(shots))
        return _node("shots", chromium(), url + page, str(out_dir), str(spec), str(size[0]), str(size[1]),
                     timeout=timeout)
