"""Timing of the twin: per-frame render cost of each camera, physics cost per control step, how
distinct wrist frames 1 mm apart in height are, how well the light decal fits the tissue, and
the real-time factor of a robot_io-like
loop (200 Hz steps, both cameras at 30 Hz of robot time) with rendering on the simulation
thread versus in the render workers.

Run: ``python -m services.robot_io.sim.bench [--seconds 3] [--json out.json]``. Prints JSON.
Wall-clock timing is what this measures; nothing here drives the simulation by wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path

import numpy as np

from . import MujocoTwin, TwinConfig


def _per_call_ms(fn: Callable[[], object], n: int) -> dict[str, float]:
    """Wall time and process CPU time (all threads: less sensitive to other jobs) per call, ms."""
    fn()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n):
        fn()
    return {"wall_ms": round((time.perf_counter() - t0) / n * 1e3, 3),
            "cpu_ms": round((time.process_time() - c0) / n * 1e3, 3)}


def _pressing_pose(twin: MujocoTwin) -> None:
    cx, cy = twin.samples["rump_steak"].centre_xy_m
    twin.place_tip(np.array([cx, cy, twin.surface_z_m(cx, cy) - 0.002]))


def _loop_rtf(twin: MujocoTwin, seconds: float, asynchronous: bool) -> dict[str, float]:
    """Real-time factor of stepping ``seconds`` of robot time with 30 Hz frames of both cameras;
    the tip slides at 5 mm/s (a scan)."""
    _pressing_pose(twin)
    frame_period_ns = int(1e9 / 30)
    next_frame_ns = twin.time_ns()
    pending: list[Future] = []
    frames = 0
    v = np.array([0.005, 0.0, 0.0, 0.0, 0.0, 0.0])
    t0, c0 = time.perf_counter(), time.process_time()
    end_ns = twin.time_ns() + int(seconds * 1e9)
    while twin.time_ns() < end_ns:
        if twin.time_ns() >= next_frame_ns:
            next_frame_ns += frame_period_ns
            if asynchronous:
                for fut in pending:  # the previous frames must be done before new ones are queued
                    fut.result()
                frames += len(pending)
                pending = [cam.submit() for cam in twin.cameras.values()]
            else:
                for cam in twin.cameras.values():
                    cam.grab()
                    frames += 1
        twin.command_joint_velocity(np.linalg.pinv(twin.tip_jacobian()) @ v)
        twin.step()
        twin.truth()
    for fut in pending:
        fut.result()
    frames += len(pending)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"robot_s": seconds, "wall_s": round(wall, 3), "real_time_factor": round(seconds / wall, 3),
            "cpu_s": round(cpu, 3), "frames": frames}


def wrist_separation(twin: MujocoTwin, step_mm: float = 1.0) -> dict[str, float]:
    """Per sample: the smallest mean absolute difference (grey levels) between wrist frames
    ``step_mm`` apart in height, over -10 ... +40 mm above the contact plane at the centre."""
    heights = np.arange(-10.0, 40.0 + 1e-9, step_mm)
    out = {}
    for sid in twin.sample_ids:
        cx, cy = twin.samples[sid].centre_xy_m
        frames = []
        for h in heights:
            twin.place_tip(np.array([cx, cy, twin.surface_z_m(cx, cy) + h / 1000.0]))
            frames.append(twin.cameras["wrist"].grab().astype(float))
        out[sid] = round(min(float(np.abs(a - b).mean()) for a, b in zip(frames, frames[1:], strict=False)), 3)
    return out


def decal_fit(twin: MujocoTwin, per_sample: int = 12) -> dict[str, float]:
    """How well the flat light decal sits on the uneven tissue, over random tip positions on
    each sample at heights 0, 10, 20 and 40 mm: how far it floats above the surface at its centre
    (mm), and how far the centroids of the light masks (visible part; whole spot, the data sets'
    label) lie from the truth light pixel (px)."""
    rng = np.random.default_rng(0)
    lifts: list[float] = []
    offsets: dict[tuple[str, float], list[float]] = {(m, h): [] for m in ("", "whole_") for h in (0.0, 40.0)}
    for sid in twin.sample_ids:
        g = twin.samples[sid]
        for k in range(per_sample):
            x, y = np.array(g.centre_xy_m) + rng.uniform(-0.025, 0.025, 2)
            h = (0.0, 10.0, 20.0, 40.0)[k % 4]
            twin.place_tip(np.array([x, y, twin.surface_z_m(x, y) + h / 1000.0]))
            snap = twin.scene_snapshot()
            lifts.append(float(snap.decal_pos[0, 2]) * 1e3)
            if h in (0.0, 40.0):
                labels = twin.scene_labels(snap, whole_spot=True)
                u, v = twin.truth().light_px
                for m, mask in (("", labels.light_mask), ("whole_", labels.whole_light_mask())):
                    vs, us = np.nonzero(mask)
                    offsets[(m, h)].append(float(np.hypot(us.mean() - u, vs.mean() - v)))
    out = {"lift_median_mm": round(float(np.median(lifts)), 2), "lift_max_mm": round(max(lifts), 2)}
    for (m, h), values in offsets.items():
        out[f"{m}mask_centroid_offset_h{int(h)}_median_px"] = round(float(np.median(values)), 2)
        out[f"{m}mask_centroid_offset_h{int(h)}_max_px"] = round(max(values), 2)
    return out


def run(seconds: float) -> dict[str, object]:
    """All measurements, as a JSON-ready mapping."""
    with MujocoTwin(TwinConfig()) as twin:
        _pressing_pose(twin)
        scene, wrist = twin.cameras["scene"], twin.cameras["wrist"]
        result: dict[str, object] = {
            "scene_rgb_640x480": _per_call_ms(scene.grab, 20),
            "wrist_grey_160x120": _per_call_ms(wrist.grab, 40),
            "scene_labels": _per_call_ms(twin.scene_labels, 10),
            "snapshot": _per_call_ms(twin.snapshot, 200),
            "truth": _per_call_ms(twin.truth, 200),
            "step_5ms_in_contact": _per_call_ms(twin.step, 400),
        }
        result["wrist_min_difference_1mm_grey_levels"] = wrist_separation(twin)
        result["light_decal_fit"] = decal_fit(twin)
        # alternate the two modes, so a change in the machine's load hits both alike
        runs: dict[str, list[dict[str, float]]] = {"loop_render_on_sim_thread": [], "loop_render_in_workers": []}
        for _ in range(2):
            runs["loop_render_on_sim_thread"].append(_loop_rtf(twin, seconds, asynchronous=False))
            runs["loop_render_in_workers"].append(_loop_rtf(twin, seconds, asynchronous=True))
        result.update(runs)
    result["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(),
                         "load_avg_1min": round(os.getloadavg()[0], 2)}
    return result


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: print (and optionally write) the measurements as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="robot time of each loop run")
    parser.add_argument("--json", default=None, help="also write the result to this file")
    args = parser.parse_args(argv)
    text = json.dumps(run(args.seconds), indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
