"""``hifihead select-frames``: pick the front, left, right and up views of a capture.

Implements the paper's two-stage frame selection (see ``hifihead.frames``). Output folder
(written atomically: a failed run leaves nothing)::

    DIR/
      views.json            schema data_schema/views.v1.schema.json (format hifihead.views/1):
                            capture, model, groups found / missing, and per view: capture frame,
                            file paths, upright colour and depth intrinsics, 2D landmarks
                            (detector scheme, e.g. MediaPipe 478) and the 68 Multi-PIE subset,
                            lifted 3D landmarks (view camera frame, metres, null = no depth),
                            rough pose (PnP against the model's mean face), front_to_view
                            (4x4 row-major, metres), blur score, rigidity numbers
      report.json           schema data_schema/select-frames-report.v1.schema.json: every
                            frame's pose, openness, face size, blur score, group, status and
                            screening reasons; counts, per-group summary, settings, timings
      contact_sheet.png     the chosen frames with their landmarks (green: rigid inliers, red:
                            used but outliers, yellow: not used), for people to look at
      <group>/color.jpg|png the frame's colour, UPRIGHT (the stored JPEG copied byte for byte
                            when no rotation is needed, else a lossless PNG)
      <group>/depth.exr     preprocessed depth (float32 metres, 0 = none), upright, registered
                            to the colour camera, at the depth sensor's resolution

Groups are those of the settings (default front, left, right, up); views exist for the
groups found; later stages must accept any subset that includes front.
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from ..errors import InputError
from ..frames.settings import Settings


def _load_settings(settings_file: Path | None, settings_json: str | None) -> Settings:
    data = {}
    if settings_file is not None:
        import yaml
        try:
            loaded = yaml.safe_load(settings_file.read_text()) or {}
        except FileNotFoundError:
            raise InputError(settings_file, "file not found") from None
        except yaml.YAMLError as e:
            raise InputError(settings_file, f"not valid YAML/JSON ({e})") from None
        data = loaded.get("select_frames", loaded) if isinstance(loaded, dict) else {}
    if settings_json:
        try:
            extra = json.loads(settings_json)
        except json.JSONDecodeError as e:
            raise InputError(None, f"--settings-json is not valid JSON ({e})") from None
        if not isinstance(extra, dict):
            raise InputError(None, "--settings-json must be a JSON object")
        data = _merge(data, extra)
    return Settings.from_mapping(data, str(settings_file or "--settings-json"))


def _merge(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``, section by section (groups are replaced whole)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) and k != "groups" else v
    return out


@click.command("select-frames")
@click.argument("capture", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Views folder to write (replaced if present).")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Model package (its mean face gives the rough poses).")
@click.option("--settings", "settings_file", type=click.Path(path_type=Path),
              help="YAML/JSON with the select_frames settings (a config.yaml works: its select_frames section is used).")
@click.option("--settings-json", help="The same settings as a JSON object (overrides --settings key by key, within sections).")
@click.option("--landmarks", "landmarks_file", type=click.Path(path_type=Path),
              help="Use landmarks from this hifihead.landmarks/1 file instead of running a detector.")
@click.option("--workers", type=int, help="Landmark detection processes (default: settings, 2).")
def select_frames(capture: Path, out: Path, model_dir: Path, settings_file: Path | None, settings_json: str | None,
                  landmarks_file: Path | None, workers: int | None) -> None:
    """Select the front, left, right and up views of the capture folder CAPTURE into OUT.

    Landmarks (MediaPipe FaceMesh, offline) on every frame, a rough PnP pose per frame
    against the model's mean face, screening (extreme poses, closed eyes, open mouth, odd
    face size), pose groups, depth preprocessing (range gate, default 0.2-1 m; flying pixels;
    enclosed holes; bilateral filter), then the sharpest front frame and, per other group,
    the sharpest frame whose landmarks moved rigidly with respect to it (RANSAC over 3D
    landmarks, refined by ICP on the depth). Fails (exit 2, nothing written) when no face or
    no usable front frame exists.
    """
    from ..frames import pipeline

    settings = _load_settings(settings_file, settings_json)
    res = pipeline.run(capture, out, model_dir, settings, landmarks_file, workers)
    found, missing = res.views["groups_found"], res.views["groups_missing"]
    msg = f"wrote {out}: views {', '.join(found)}"
    if missing:
        msg += f"; missing {', '.join(missing)}"
    click.echo(msg + f" ({res.report['timings_s']['total']:.1f} s)")
