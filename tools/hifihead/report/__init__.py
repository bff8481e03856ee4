"""The capture report: one self-contained HTML page over a capture's stage folders."""

from __future__ import annotations

from pathlib import Path

from .. import artefacts
from ..errors import InputError
from .collect import collect_results
from .page import FORMAT, render, summary


def write_report(capture_dir: Path, out: Path, title: str | None = None) -> dict:
    """Write ``out/index.html`` (self-contained: opens from disk) and ``out/report.json`` for the
    capture folder ``capture_dir`` (RESULTS/CAPTURE with one sub-folder per stage)."""
    capture_dir = Path(capture_dir)
    if not capture_dir.is_dir():
        raise InputError(capture_dir, "not a folder (expected RESULTS/CAPTURE with the stages' folders)")
    results = collect_results(capture_dir)
    if all(r.status == "not run" for r in results):
        raise InputError(capture_dir, "no stage folder found (capture/, views/, fit-init/, optimize/, ...)")
    page = render(capture_dir, Path(out), results, title or f"hifihead: {capture_dir.name}")
    doc = summary(capture_dir, results)
    with artefacts.atomic_dir(out) as tmp:
        (tmp / "index.html").write_text(page, encoding="utf-8")
        artefacts.write_json(tmp / "report.json", doc, FORMAT)
    return doc
