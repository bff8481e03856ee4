"""The smile gate's statistic (fitting.optimize.smile_score, the mouthSmile weight the front
landmarks show) on the unit test's faces, random population heads and stored captures.

    python scripts/eval_smile_gate.py [--captures NAME=VIEWS_DIR:FIT_INIT_JSON ...]

Random heads: 20 identities (all modes N(0, 1), seed 0) scored against the mean face (a fit-init
that knows nothing) neutral and with mouthSmile_L/R 0.3. Each capture: its front view's
multipie68 points against its fit-init identity.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from hifihead.fitting.optimize import smile_score  # noqa: E402
from hifihead.model import package  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "ict")
    ap.add_argument("--captures", nargs="*", default=[], metavar="NAME=VIEWS_JSON:FIT_INIT_JSON")
    a = ap.parse_args()
    m = package.load(a.model)
    lm = np.asarray(m.vertex_sets["landmarks68"])
    smile = sum(m.expressions[m.expression_names.index(n)] for n in ("mouthSmile_L", "mouthSmile_R"))
    K = m.identity.shape[0]

    def image(V):
        return V[lm, :2] * np.array([1.0, -1.0])

    V = m.shape(np.zeros(K))
    print(f"mean face: neutral {smile_score(image(V), m):.3f}, mouthSmile 0.3 {smile_score(image(V + 0.3 * smile), m):.3f}")
    rng = np.random.default_rng(0)
    cs = [rng.normal(0, 1, K) for _ in range(20)]
    neu = [smile_score(image(m.shape(c)), m) for c in cs]
    smi = [smile_score(image(m.shape(c) + 0.3 * smile), m) for c in cs]
    print(f"20 random heads, fit-init = mean face: neutral {min(neu):.3f} .. {max(neu):.3f}, "
          f"mouthSmile 0.3 {min(smi):.3f} .. {max(smi):.3f}")
    for spec in a.captures:
        name, paths = spec.split("=", 1)
        views, init = paths.split(":")
        v = next(x for x in json.loads(Path(views).read_text())["views"] if x["group"] == "front")
        ident = np.asarray(json.loads(Path(init).read_text())["shape"]["identity"])
        print(f"{name}: {smile_score(np.asarray(v['multipie68']['points2d']), m, ident):.3f}")


if __name__ == "__main__":
    main()
