"""Everything a report page needs inside itself, so it opens from disk (file://) with no
server and no network: images as data: URIs, and the export's three.js viewer with its
modules and the GLB inlined.

Browsers refuse to fetch files or import modules from a file:// page, but they do fetch and
import data: URLs. An ES module loaded from a data: URL cannot resolve relative imports
(``./three.core.js``), so each inlined module's relative imports are rewritten to bare names
that the page's import map maps to further data: URLs.
"""

from __future__ import annotations

import base64
import json
import posixpath
import re
from pathlib import Path

import cv2
import numpy as np

from .. import artefacts

# import/export ... from '...' and bare import '...'; group 2 is the specifier
_IMPORT = re.compile(r"""(\b(?:from|import)\s*)(['"])(\.{1,2}/[^'"]+)\2""")
BARE_PREFIX = "hifihead-inline:"


def data_url(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def image_data_url(path: Path, max_side: int = 768, quality: int = 85) -> str:
    """An image file as a data: URL, downscaled to at most ``max_side`` pixels: JPEG, or PNG
    when it has an alpha channel."""
    img = artefacts.read_image(path)                 # RGB(A), uint8 or uint16
    if img.dtype != np.uint8:
        img = (img.astype(np.float64) * (255.0 / np.iinfo(img.dtype).max)).round().astype(np.uint8)
    h, w = img.shape[:2]
    if max(h, w) > max_side:
        s = max_side / max(h, w)
        img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    if img.ndim == 3 and img.shape[2] == 4:
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., [2, 1, 0, 3]]))
        mime = "image/png"
    else:
        bgr = img[..., ::-1] if img.ndim == 3 else img
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(bgr), [cv2.IMWRITE_JPEG_QUALITY, quality])
        mime = "image/jpeg"
    if not ok:
        raise ValueError(f"{path}: could not encode a preview")
    return data_url(buf.tobytes(), mime)


def inline_modules(files: dict[str, Path], entry_points: dict[str, str]) -> dict[str, str]:
    """An import map {specifier: data URL} for ES modules given as {virtual path: file}.

    files: every module reachable from the entry points, keyed by its path in a virtual tree
        (e.g. "build/three.module.js", "examples/jsm/loaders/GLTFLoader.js").
    entry_points: {specifier the page imports: virtual path} (e.g. {"three": "build/three.module.js"}).
    Relative imports inside the modules are resolved in the virtual tree and rewritten to
    ``hifihead-inline:<path>``; a bare specifier the page's code imports (e.g. "three") is
    left for the map. Raises ValueError for a relative import whose target is not in ``files``.
    """
    imports: dict[str, str] = {}
    for vpath, src in files.items():
        text = src.read_text(encoding="utf-8")

        def rewrite(m: re.Match, base=posixpath.dirname(vpath)) -> str:
            target = posixpath.normpath(posixpath.join(base, m.group(3)))
            if target not in files:
                raise ValueError(f"{vpath} imports {m.group(3)!r}, which is not inlined")
            return f"{m.group(1)}{m.group(2)}{BARE_PREFIX}{target}{m.group(2)}"

        imports[BARE_PREFIX + vpath] = data_url(_IMPORT.sub(rewrite, text).encode("utf-8"), "text/javascript")
    for spec, vpath in entry_points.items():
        imports[spec] = imports[BARE_PREFIX + vpath]
    return imports


def with_import_map(html: str, imports: dict[str, str]) -> str:
    """``html`` with its ``<script type="importmap">`` replaced (or added to <head>)."""
    block = f'<script type="importmap">\n{json.dumps({"imports": imports})}\n</script>'
    pattern = re.compile(r'<script type="importmap">.*?</script>', re.S)
    if pattern.search(html):
        return pattern.sub(lambda _: block, html, count=1)
    return html.replace("</head>", block + "\n</head>", 1)
