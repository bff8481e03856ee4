"""The report page: one self-contained index.html over a capture's stage results."""

from __future__ import annotations

import html
import os
from pathlib import Path
from typing import Any

from .collect import StageResult
from .embed import data_url, image_data_url, inline_modules, with_import_map

FORMAT = "hifihead.report/1"
# A GLB larger than this is linked, not embedded (the page would take long to open).
MAX_EMBEDDED_GLB = 64 * 1024 * 1024

_CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 0 auto; max-width: 1200px; padding: 12px 20px; color: #222; }
h1 { font-size: 22px; margin: 8px 0 4px; } h2 { font-size: 17px; margin: 22px 0 6px; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 6px 0; } td, th { border: 1px solid #ddd; padding: 3px 8px; text-align: left; white-space: nowrap; }
td.muted { white-space: normal; }
th { background: #f3f3f3; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
.status-done { color: #1a7f37; } .status-not-run { color: #888; } .status-unreadable { color: #b3261e; }
figure { display: inline-block; margin: 4px 8px 8px 0; vertical-align: top; }
figure img { max-width: 360px; max-height: 360px; border: 1px solid #ccc; display: block; }
figure.wide img { max-width: 100%; max-height: 520px; }
figcaption { font-size: 12px; color: #555; }
iframe.viewer { width: 100%; height: 560px; border: 1px solid #ccc; }
.note { color: #8a5a00; } .muted { color: #777; }
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return _e(v)


def _figure(path: Path, base: Path, caption: str | None = None, wide: bool = False) -> str:
    try:
        src = image_data_url(path, max_side=1024 if wide else 640)
    except Exception as e:                   # a broken picture must not break the report
        return f'<p class="note">{_e(path.name)}: {_e(e)}</p>'
    rel = os.path.relpath(path, base)
    cap = _e(caption or rel)
    cls = ' class="wide"' if wide else ""
    return f'<figure{cls}><a href="{_e(rel)}"><img src="{src}" alt="{cap}"></a><figcaption>{cap}</figcaption></figure>'


def _timings_table(results: list[StageResult]) -> str:
    rows = []
    total = 0.0
    for r in results:
        if r.spec.name == "score":
            continue
        secs = "" if r.seconds is None else f"{r.seconds:.2f}"
        total += r.seconds or 0.0
        phases = ", ".join(f"{k} {v:.2f}" for k, v in r.timings.items() if v >= 0.005)
        rows.append(f'<tr><td>{_e(r.spec.name)}</td><td class="status-{r.status.replace(" ", "-")}">{_e(r.status)}'
                    f'</td><td class="num">{secs}</td><td class="muted">{_e(phases)}</td></tr>')
    return ("<table><tr><th>stage</th><th>status</th><th>seconds</th><th>phases (s)</th></tr>"
            + "".join(rows) + f'<tr><th>recorded total</th><th></th><th class="num">{total:.2f}</th><th></th></tr></table>')


def _kv_table(items: list[tuple[str, Any]]) -> str:
    rows = "".join(f"<tr><th>{_e(k)}</th><td>{_fmt(v)}</td></tr>" for k, v in items if v is not None)
    return f"<table>{rows}</table>" if rows else ""


def _facts(r: StageResult) -> list[tuple[str, Any]]:
    """A few numbers per stage a person looks for first."""
    d = r.document or {}
    name = r.spec.name
    if name == "ingest":
        frames = d.get("frames")
        src = d.get("source")
        if isinstance(src, dict):
            src = " ".join(str(src[k]) for k in ("kind", "path", "camera") if src.get(k))
        return [("source", src), ("mode", d.get("mode")),
                ("frames", len(frames) if isinstance(frames, list) else None),
                ("rotation to upright", d.get("rotation_to_upright"))]
    if name == "select-frames":
        c = d.get("counts") or {}
        return [("frames", d.get("n_frames")), ("faces found", c.get("faces")), ("selected", c.get("selected")),
                ("groups found", ", ".join(d.get("groups_found") or [])),
                ("groups missing", ", ".join(d.get("groups_missing") or []) or "none"),
                ("rejections", ", ".join(f"{k} {v}" for k, v in (c.get("by_reason") or {}).items()))]
    if name == "optimize":
        fl = d.get("final_losses") or {}
        cos = d.get("identity_cosine") or {}
        ref = d.get("refine") or {}
        q = d.get("quality") or {}
        lm = q.get("landmarks_inner") or {}
        fin, ini = lm.get("final") or {}, lm.get("fit_init") or {}
        ident = q.get("identity") or {}
        quality = [
            ("inner-landmark error, final vs fit-init (px, % of eye distance)",
             None if fin.get("px") is None or ini.get("px") is None else
             f"{fin['px']:.2f} ({fin.get('iod_pct') or 0:.2f} %) vs {ini['px']:.2f} ({ini.get('iod_pct') or 0:.2f} %)"),
            ("identity coefficients: norm / largest (sd)",
             None if "norm_sd" not in ident else f"{ident['norm_sd']:.2f} / {ident['max_abs_sd']:.2f}"),
            ("depth weight per view (estimated noise)",
             ", ".join(f"{v.get('group')} {v.get('depth_weight', 0):.2f} ({_fmt(v.get('noise_mm'))} mm)"
                       for v in q.get("depth") or []) or None)]
        return quality + [("views", ", ".join(v.get("group", "?") for v in d.get("views_used") or [])),
                ("final depth loss", fl.get("depth")), ("final landmark loss", fl.get("landmarks")),
                ("identity cosine input vs render", None if cos.get("final") is None
                 else f"{cos.get('init', float('nan')):.3f} -> {cos['final']:.3f}"),
                ("depth refinement iterations", ref.get("iterations"))]
    if name == "score":
        res = d.get("results") or {}
        b = (res.get("before") or {}).get("gt_to_pred") or {}
        a = (res.get("after") or {}).get("gt_to_pred") or {}
        return [("GT -> prediction before ICP: median / mean / p90 (mm)",
                 " / ".join(f"{b[k]:.3f}" for k in ("median", "mean", "p90") if k in b) or None),
                ("after rigid ICP: median / mean / p90 (mm)",
                 " / ".join(f"{a[k]:.3f}" for k in ("median", "mean", "p90") if k in a) or None)]
    out: list[tuple[str, Any]] = []
    for key in ("style", "resolution", "method", "targets", "metrics"):
        v = d.get(key)
        if isinstance(v, list):
            v = f"{len(v)}: " + ", ".join(map(str, v[:8])) + (" ..." if len(v) > 8 else "")
        elif isinstance(v, dict):
            v = ", ".join(f"{k} {_fmt(x)}" for k, x in v.items() if isinstance(x, (int, float, str)))
        out.append((key, v))
    return out


def viewer_document(glb: Path) -> str | None:
    """The export's viewer page with three.js and ``glb`` inlined, for an <iframe srcdoc>;
    None when the export's viewer or three.js is not installed here, or the GLB is too big."""
    try:
        from ..export import web
        three = web.three_dir()
        template = (web.HERE / "viewer.html").read_text()
    except Exception:
        return None
    if glb.stat().st_size > MAX_EMBEDDED_GLB:
        return None
    files = {dst: three / src for src, dst in web.THREE_FILES.items() if dst.endswith(".js")}
    entry = {"three": "three.module.js"}
    entry.update({f"three/{d}": d for d in files if d.startswith("addons/")})
    imports = inline_modules(files, entry)
    page = template.replace("__GLB__", data_url(glb.read_bytes(), "model/gltf-binary"))
    return with_import_map(page, imports)


def render(capture_dir: Path, out_dir: Path, results: list[StageResult], title: str) -> str:
    """The page's HTML. Images are embedded (previews), each linked to its full-size file by a
    path relative to ``out_dir``, the folder the page is written to."""
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{_e(title)}</title>"
             f"<style>{_CSS}</style></head><body>",
             f"<h1>{_e(title)}</h1><p class='muted'>hifihead capture report for <code>{_e(capture_dir)}</code>. "
             "Every picture links to its full-size file.</p>",
             "<h2>Stages and timings</h2>", _timings_table(results)]
    by_name = {r.spec.name: r for r in results}
    export = by_name.get("export")
    glb = None if export is None or export.status != "done" else export.folder / "head.glb"
    parts.append("<h2>3D head</h2>")
    if glb is not None and glb.is_file():
        doc = viewer_document(glb)
        if doc is not None:
            parts.append(f'<iframe class="viewer" id="viewer" title="3D head" srcdoc="{_e(doc)}"></iframe>')
        else:
            parts.append(f'<p class="note">The embedded viewer needs three.js (./run.sh setup); open '
                         f'<a href="{_e(os.path.relpath(export.folder / "viewer.html", out_dir))}">the export\'s '
                         f'viewer</a> instead.</p>')
    else:
        parts.append("<p class='muted'>not run: no export/head.glb yet.</p>")
    for r in results:
        parts.append(f"<h2>{_e(r.spec.name)} <span class='status-{r.status.replace(' ', '-')}'>({_e(r.status)})"
                     "</span></h2>")
        if r.status == "not run":
            parts.append(f"<p class='muted'>no folder {_e(r.spec.folder)}/ in this capture.</p>")
            continue
        if r.problem:
            parts.append(f"<p class='note'>{_e(r.problem)}</p>")
        parts.append(_kv_table(_facts(r)))
        for n in r.notes:
            parts.append(f"<p class='note'>note: {_e(n)}</p>")
        wide = r.spec.name in ("select-frames", "score")
        for p in r.pictures:
            parts.append(_figure(p, out_dir, os.path.relpath(p, capture_dir), wide=wide))
    # The page says whether every picture decoded (checked by the tests in headless Chromium).
    parts.append("<script>window.addEventListener('load', () => { const imgs = [...document.images]; "
                 "const bad = imgs.filter((i) => !(i.complete && i.naturalWidth > 0)); "
                 "document.body.dataset.images = bad.length ? 'broken ' + bad.length : 'ok ' + imgs.length; });"
                 "</script>")
    parts.append("</body></html>")
    return "\n".join(parts)


def summary(capture_dir: Path, results: list[StageResult]) -> dict[str, Any]:
    """report.json: what the page shows, as data."""
    return {"capture": str(capture_dir),
            "stages": [{"stage": r.spec.name, "folder": r.spec.folder, "status": r.status,
                        "seconds": r.seconds, "phases_s": r.timings, "notes": r.notes, "problem": r.problem,
                        "pictures": [os.path.relpath(p, capture_dir) for p in r.pictures]} for r in results],
            "files": {"page": "index.html"}}
