"""Pictures of library hair styles on a fitted head, as the export shows them (three.js).

    python scripts/hair_pictures.py --results results/demo --work results/hair-pictures \
        --styles estimate side_part long_wavy --out docs/images/hair_demo_styles.jpg

Per style: 'hifihead hair VIEWS RIG --style STYLE' (the style fitted to the head, coloured
from the views; 'estimate': the style the stage chooses itself), 'hifihead export RIG --hair', then a front screenshot of the export's
viewer in headless Chromium (the export's own check, hifihead/export/web.py). The shots are
tiled into one picture with the style names; the hair stage's preview.png (front, side,
back, untextured) of each style lies in WORK/STYLE/hair/.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from hifihead import artefacts  # noqa: E402
from hifihead.export import web  # noqa: E402

VIEWER_PANEL_PX = 250


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=Path, default=Path("results/demo"), help="a capture's results (views, optimize, rig)")
    ap.add_argument("--work", type=Path, default=Path("results/hair-pictures"))
    ap.add_argument("--styles", nargs="+", default=["estimate", "side_part", "long_wavy"],
                    help="library styles to force; 'estimate' = the style the hair stage chooses")
    ap.add_argument("--library", default="models/hair")
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--size", type=int, nargs=2, default=(400, 480), help="picture width height per style")
    ap.add_argument("--out", type=Path, default=Path("docs/images/hair_demo_styles.jpg"))
    args = ap.parse_args()
    missing = web.missing_tools(browser=True)
    if missing:
        sys.exit(f"error: {missing}")
    r = args.results
    shots = []
    for style in args.styles:
        d = args.work / style
        if not (d / "hair").is_dir():
            forced = [] if style == "estimate" else ["--style", style]
            subprocess.run(["hifihead", "hair", str(r / "views"), str(r / "rig"), "--optimize", str(r / "optimize"),
                            "--out", str(d / "hair"), "--library", args.library, "--model", args.model, *forced],
                           check=True)
        if not (d / "export").is_dir():
            subprocess.run(["hifihead", "export", str(r / "rig"), "--textures", str(r / "head-textures"),
                            "--hair", str(d / "hair"), "--out", str(d / "export"), "--model", args.model], check=True)
        web.screenshots(d / "export", [{"name": "front", "weights": {}}], d / "shots",
                        (args.size[0] + VIEWER_PANEL_PX, args.size[1]))
        # the viewer's blendshape panel (250 px) is on the right: keep the canvas
        shot = np.ascontiguousarray(artefacts.read_image(d / "shots" / "front.png")[:, :-VIEWER_PANEL_PX, :3])
        chosen = artefacts.read_json(d / "hair" / "hair.json")["style"]
        label = f"{chosen} (estimated)" if style == "estimate" else chosen
        cv2.putText(shot, label, (10, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (235, 235, 235), 2, cv2.LINE_AA)
        shots.append(shot)
    pic = np.concatenate(shots, axis=1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(pic, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
