"""Perception's bias at the campaign's line starts: the tip placed (kinematically, default
visuals) at each trial's line start of ``drs eval`` (same plans: seed, sample, index), at a few
heights above the contact plane; the scene frame goes through ``Pipeline.scene`` (no filter) and
the tip and light centre are compared with truth. Prints JSON: per sample and height, the
median bias (detected − truth, u and v in px) and the tip's v bias per trial.

Usage: ``python scripts/line_start_bias.py --samples stomach_phantom liver_phantom`` (~20 s per
sample on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drs_scan.trials import TrialConfig, plan_trials  # noqa: E402
from services.perception.config import PerceptionConfig  # noqa: E402
from services.perception.pipeline import Pipeline  # noqa: E402
from services.robot_io.sim.twin import MujocoTwin  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", nargs="+", default=["stomach_phantom"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--heights-mm", type=float, nargs="+", default=[0.0, 0.3])
    ap.add_argument("--models", default="models/perception")
    ap.add_argument("--light-centre", choices=["image", "surface"], default="image",
                    help="perception's light_centre (surface: the centroid on the tissue plane)")
    args = ap.parse_args()
    pipe = Pipeline.from_config(PerceptionConfig(models_dir=args.models, num_threads=2,
                                                 light_centre=args.light_centre))
    out: dict[str, dict[str, object]] = {}
    with MujocoTwin() as twin:
        for sample in args.samples:
            plans = plan_trials(sample, twin.samples[sample].centre_xy_m,
                                TrialConfig(trials=args.trials, seed=args.seed))
            for h in args.heights_mm:
                tip, light = [], []
                for plan in plans:
                    x, y = plan.start_xy_m
                    twin.place_tip(np.array([x, y, twin.surface_z_m(x, y) + h / 1000.0]))
                    res, truth = pipe.scene(twin.cameras["scene"].grab()), twin.truth()
                    if res.tip_px is not None:
                        tip.append(np.asarray(res.tip_px) - truth.tip_px)
                    if res.light_px is not None:
                        light.append(np.asarray(res.light_px) - truth.light_px)
                t, lt = np.asarray(tip), np.asarray(light)
                out.setdefault(sample, {})[f"h{h:g}mm"] = {
                    "tip_bias_uv_px_median": np.median(t, axis=0).round(2).tolist() if len(t) else None,
                    "light_bias_uv_px_median": np.median(lt, axis=0).round(2).tolist() if len(lt) else None,
                    "tip_bias_v_px": t[:, 1].round(2).tolist() if len(t) else [],
                }
    print(json.dumps({"seed": args.seed, "models": args.models, "by_sample": out}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
