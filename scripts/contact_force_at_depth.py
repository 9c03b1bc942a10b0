"""Contact force and pressure of the twin's probe held still at given depths below the contact plane.

For each sample the tip is placed (pointing down) at the sample's centre, ``depth`` mm below
the rest surface, left to settle, and held for ``--hold-s`` of physics; the script prints the
mean normal force (N), the pressure on the 6.35 mm tip (kPa, ``F / (pi a^2)``) and the spring's
``k * depth`` for comparison, as JSON. It reads the twin directly (an evaluation tool).

Usage: ``MUJOCO_GL=egl python scripts/contact_force_at_depth.py [--depths-mm 0 0.1 0.3 0.5]``
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.robot_io.sim.config import TwinConfig  # noqa: E402
from services.robot_io.sim.twin import MujocoTwin  # noqa: E402

TIP_RADIUS_MM = 3.175


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--depths-mm", nargs="+", type=float, default=[0.0, 0.1, 0.3, 0.5])
    ap.add_argument("--hold-s", type=float, default=1.0)
    args = ap.parse_args()
    out: dict[str, list[dict[str, float]]] = {}
    with MujocoTwin(TwinConfig(render_threads=False)) as tw:
        steps = int(round(args.hold_s / tw.control_period_s))
        for sid in tw.sample_ids:
            cx, cy = tw.samples[sid].centre_xy_m
            rows = []
            for depth in args.depths_mm:
                tw.place_tip(np.array([cx, cy, tw.surface_z_m(cx, cy) - depth / 1000.0]))
                forces = []
                for _ in range(steps):
                    tw.command_joint_velocity(np.zeros(7))
                    tw.step()
                    forces.append(tw.contact_force_n())
                f = float(np.mean(forces))
                rows.append({"depth_mm": depth, "force_n": round(f, 4),
                             "pressure_kpa": round(f / (math.pi * TIP_RADIUS_MM**2) * 1000.0, 2),
                             "spring_n": round(tw.stiffness_n_m(sid) * depth / 1000.0, 4)})
            out[sid] = rows
    print(json.dumps({"command": "python scripts/contact_force_at_depth.py " + " ".join(sys.argv[1:]),
                      "samples": out}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
