"""Where the ICT-FaceKit source is: the environment, the shared data folder, or a download.
Light (no numpy): the workflow asks it while parsing the Snakefile."""

from __future__ import annotations

import os
import urllib.request
from pathlib import Path

from ..errors import InputError

# The published ICT-FaceKit revision the project is tested with.
ICT_COMMIT = "da5f95a607f5e6b37755b38d3385d7f2853732e5"
ICT_ARCHIVE_URL = f"https://github.com/ICT-VGL/ICT-FaceKit/archive/{ICT_COMMIT}.tar.gz"


def locate_source(repo_root: Path, download_dir: Path | None = None) -> Path:
    """Where to read ICT-FaceKit from: ``$HIFIHEAD_ICT_FACEKIT``, else the shared data folder
    beside the checkout, else a downloaded GitHub archive (fetched into ``download_dir``
    when given and not there yet). InputError when none is available."""
    env = os.environ.get("HIFIHEAD_ICT_FACEKIT")
    if env:
        if not Path(env).exists():
            raise InputError(env, "HIFIHEAD_ICT_FACEKIT points to nothing")
        return Path(env)
    shared = repo_root.parent / "shared" / "data" / "ict-facekit" / "ict-facekit-light.tar.xz"
    if shared.is_file():
        return shared
    archive = (download_dir or repo_root / "data" / "downloads") / f"ICT-FaceKit-{ICT_COMMIT}.tar.gz"
    if not archive.is_file():
        if download_dir is None:
            raise InputError(archive, "ICT-FaceKit not found: set HIFIHEAD_ICT_FACEKIT or run "
                                      "'hifihead model fetch-ict' (or ./run.sh setup) to download it")
        from ..artefacts import atomic_file
        try:
            with atomic_file(archive) as tmp, urllib.request.urlopen(ICT_ARCHIVE_URL, timeout=60) as r:
                with open(tmp, "wb") as f:
                    for chunk in iter(lambda: r.read(1 << 20), b""):
                        f.write(chunk)
        except OSError as e:
            raise InputError(ICT_ARCHIVE_URL, f"download failed ({e}); set HIFIHEAD_ICT_FACEKIT to a local copy") from None
    return archive
