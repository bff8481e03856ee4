"""What each stage left in a capture's results folder: its JSON, timings, notes and pictures.

A capture's folder holds one sub-folder per stage (``RESULTS/CAPTURE/<folder>``); a stage that
has not run has no folder and is reported as not run. Nothing here renders HTML.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class StageSpec:
    """A stage as the report knows it: its folder under the capture and its main JSON file."""

    name: str
    folder: str
    document: str
    pictures: tuple[str, ...] = ()     # glob patterns of images worth showing, in order


# Pipeline order. Pictures: previews a person looks at first.
STAGES = (
    StageSpec("ingest", "capture", "capture.json"),
    StageSpec("select-frames", "views", "report.json", ("contact_sheet.png",)),
    StageSpec("fit-init", "fit-init", "fit-init.json", ("texture.png", "albedo_init.png")),
    StageSpec("optimize", "optimize", "optimize.json", ("overlays/*.png", "renders/*.png", "albedo.png", "losses.png")),
    StageSpec("regional-fit", "regional-fit", "regional-fit.json", ("delit_512.png", "albedo_2048.png", "normal_2048.png")),
    StageSpec("refine-maps", "refine-maps", "refine-maps.json", ("albedo.png", "normal.png")),
    StageSpec("complete-head", "head", "head.json", ("preview*.png",)),
    StageSpec("rig", "rig", "rig.json", ("preview*.png",)),
    StageSpec("hair", "hair", "hair.json", ("preview*.png", "mask*.png", "hair_albedo.png")),
    StageSpec("head-textures", "head-textures", "textures.json", ("textures/tile0_albedo.png", "textures/tile1_albedo.png")),
    StageSpec("export", "export", "head.json", ("*.png",)),
    StageSpec("score", "score", "geometry-score.json", ("error_map.png",)),
)


@dataclass
class StageResult:
    """One stage's outcome. status: "done", "not run" (no folder) or "unreadable" (a folder
    without a readable JSON document: an interrupted or foreign folder)."""

    spec: StageSpec
    status: str
    folder: Path
    document: dict[str, Any] | None = None
    seconds: float | None = None
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    pictures: list[Path] = field(default_factory=list)
    problem: str | None = None


def total_seconds(doc: dict[str, Any]) -> tuple[float | None, dict[str, float]]:
    """A stage's wall time and its phases from the ways stages record them: ``timings``
    {..., total_s} (fit-init, optimize and the later stages) or ``timings_s`` {..., total}
    (select-frames). (None, {}) when the document has no timings."""
    for key, total_key, suffix in (("timings", "total_s", "_s"), ("timings_s", "total", "")):
        t = doc.get(key)
        if not isinstance(t, dict):
            continue
        phases = {}
        for k, v in t.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k != total_key and k.endswith(suffix) \
                    and not k.endswith("_cpu_s") and not k.startswith("total"):
                phases[k[: len(k) - len(suffix)] if suffix else k] = float(v)
        total = t.get(total_key)
        if isinstance(total, (int, float)):
            return float(total), phases
        return (sum(phases.values()) if phases else None), phases
    return None, {}


def _pictures(folder: Path, patterns: tuple[str, ...]) -> list[Path]:
    seen: list[Path] = []
    for pattern in patterns:
        for p in sorted(folder.glob(pattern)):
            if p.is_file() and p not in seen:
                seen.append(p)
    return seen


def stage_result(capture_dir: Path, spec: StageSpec) -> StageResult:
    folder = capture_dir / spec.folder
    if not folder.is_dir():
        return StageResult(spec, "not run", folder)
    path = folder / spec.document
    try:
        doc = json.loads(path.read_text())
        if not isinstance(doc, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as e:
        return StageResult(spec, "unreadable", folder, problem=f"{path.name}: {e}",
                           pictures=_pictures(folder, spec.pictures))
    seconds, phases = total_seconds(doc)
    notes = [str(n) for n in doc.get("notes", []) if isinstance(n, str)]
    return StageResult(spec, "done", folder, doc, seconds, phases, notes, _pictures(folder, spec.pictures))


def collect_results(capture_dir: Path) -> list[StageResult]:
    """Every known stage's result for the capture folder, in pipeline order."""
    return [stage_result(capture_dir, spec) for spec in STAGES]
