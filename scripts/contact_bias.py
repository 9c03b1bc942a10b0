"""Per-sample error and bias (detected − label, u and v in px) of the tip and the light centre on
the scene frames of a data set: the figure behind an approach that ends off the line start
(servo cannot see a bias the two features share).

Usage: ``python scripts/contact_bias.py data/perception_contact0 --split val --models models/perception``
(the in-contact validation frames; prints JSON; ~20 s per 300 frames on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.perception.config import PerceptionConfig  # noqa: E402
from services.perception.dataset import load_scene  # noqa: E402
from services.perception.evaluation import frame_errors  # noqa: E402
from services.perception.pipeline import Pipeline  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("--split", default="val")
    ap.add_argument("--models", default="models/perception")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    pipe = Pipeline.from_config(PerceptionConfig(models_dir=args.models, num_threads=args.threads))
    scene = load_scene(args.data, args.split)
    rows: dict[str, dict[str, list[np.ndarray]]] = defaultdict(lambda: defaultdict(list))
    for i in range(len(scene)):
        f, r = frame_errors(pipe, scene, i), rows[str(scene.sample[i])]
        for feat, delta in (("tip", f.tip_delta_px), ("light", f.light_delta_px)):
            if delta is not None:
                r[feat].append(delta)
    out = {}
    for sample, r in sorted(rows.items()):
        out[sample] = {}
        for feat, d in r.items():
            a = np.asarray(d)
            out[sample][feat] = {"n": len(a), "err_px_median": round(float(np.median(np.hypot(*a.T))), 3),
                                 "bias_uv_px_median": np.median(a, axis=0).round(2).tolist()}
    print(json.dumps({"data": args.data, "split": args.split, "models": args.models,
                      "light_label": scene.light_label, "by_sample": out}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
