"""What the twin's contact chatter does to the simulated spectrometer's pressure response.

On each sample the tip is pressed 0.3 mm into the rest surface (the depth servo settles at) and
slid 4 s along +x at 5 mm/s, following the surface (joint velocities from the tip Jacobian). Per
control step it takes what robot_io's truth reports (``contact_force_n``, ``in_contact``) and the
block's indentation, and prints as JSON: the fraction of steps flagged in contact, the mean
solver force beside the spring's ``k * indentation``, the gap between the tip face and the pushed
block's surface, and the mean pressure target ``s(P)`` spectro takes from truth (0 when not
flagged) beside the one the spring force would give. It reads the twin directly (an evaluation
tool; docs/twin.md, Limitations).

Usage: ``MUJOCO_GL=egl python scripts/sliding_contact.py [--seconds 4] [--depth-mm 0.3]``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.robot_io.sim.config import TwinConfig  # noqa: E402
from services.robot_io.sim.twin import MujocoTwin  # noqa: E402
from services.spectro.config import ProbeConfig  # noqa: E402
from services.spectro.optics import PressureResponse  # noqa: E402
from services.spectro.sim import pressure_target  # noqa: E402

SPEED_M_S = 0.005


def slide(tw: MujocoTwin, sid: str, seconds: float, depth_m: float) -> dict[str, float]:
    """Press ``depth_m`` into ``sid`` and slide; the figures of one sample (see the module docstring)."""
    cx, cy = tw.samples[sid].centre_xy_m
    x0 = cx - 0.01
    tw.place_tip(np.array([x0, cy, tw.surface_z_m(x0, cy) - depth_m]))
    for _ in range(100):  # settle
        tw.command_joint_velocity(np.zeros(7))
        tw.step()
    dt, k = tw.control_period_s, tw.stiffness_n_m(sid)
    radius_mm, response = ProbeConfig().tip_radius_mm, PressureResponse()
    rows = []
    for _ in range(int(round(seconds / dt))):
        tip = tw.tip_pose()[0]
        z_next = tw.surface_z_m(tip[0] + SPEED_M_S * dt, tip[1]) - depth_m
        v = np.array([SPEED_M_S, 0.0, 0.5 * (z_next - tip[2]) / dt, 0.0, 0.0, 0.0])
        tw.command_joint_velocity(np.linalg.lstsq(tw.tip_jacobian(), v, rcond=None)[0])
        tw.step()
        t = tw.truth()
        x_mm = tw.indentation_m(sid) * 1000.0
        rows.append((t.contact_force_n, t.in_contact, x_mm, t.contact_height_mm + x_mm,
                     pressure_target(t.contact_force_n, t.in_contact, radius_mm, response),
                     pressure_target(k * x_mm / 1000.0, True, radius_mm, response)))
    f, flag, x, gap, s_truth, s_spring = (np.array(c, float) for c in zip(*rows, strict=True))
    return {"in_contact_fraction": round(float(flag.mean()), 3), "force_n_mean": round(float(f.mean()), 4),
            "spring_n_mean": round(float(k * x.mean() / 1000.0), 4), "indentation_mm_mean": round(float(x.mean()), 3),
            "gap_mm_median": round(float(np.median(gap)), 3), "gap_mm_p95": round(float(np.percentile(gap, 95)), 3),
            "pressure_target_from_truth": round(float(s_truth.mean()), 3),
            "pressure_target_from_spring": round(float(s_spring.mean()), 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--depth-mm", type=float, default=0.3)
    args = ap.parse_args()
    with MujocoTwin(TwinConfig(render_threads=False)) as tw:
        out = {sid: slide(tw, sid, args.seconds, args.depth_mm / 1000.0) for sid in tw.sample_ids}
    print(json.dumps({"command": "python scripts/sliding_contact.py " + " ".join(sys.argv[1:]), "samples": out},
                     indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
