"""The main job: start the system on the digital twin, calibrate, scan a line, write a report.

``drs demo`` (the README's first command):

1. launches the services and the session recorder under supervisord (``drs up``);
2. resets the twin and chooses the sample; calibrates the spectrometer (dark, white);
3. chooses the line (``--line`` in pixels, or a line across the sample's centre found from the
   twin) and a start pose above the tissue, sends the line to servo as a ``Target`` and waits for
   ``done`` or ``aborted``;
4. closes the recording and writes the report (figures and metrics) from it;
5. stops everything (``drs down``), unless ``--keep-up``.

``--scripted`` runs only robot_io and the recorder and moves the probe by a scripted twist
sequence (a check of the twin and the bus, no perception or servo).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from common import codec
from common.bus import QoS, ZenohBus
from common.keys import Keys
from common.schemas import Image, RobotState, ServoStatus, Stage, Target, Twist

from . import launch
from .client import ClientError, SystemClient
from .evaluation import h_star_of, servo_config
from .report import write_report

log = logging.getLogger(__name__)


@dataclass
class DemoConfig:
    """What the demo does (``drs demo --help``)."""

    out_dir: str = "runs/demo"
    sample: str = "lamb_liver"
    line_px: list[float] = field(default_factory=list)  # u1, v1, u2, v2; empty = across the sample
    line_length_mm: float = 30.0
    speed_mm_s: float = 5.0
    start_height_mm: float = 15.0
    start_offset_mm: list[float] = field(default_factory=lambda: [-8.0, 6.0])
    seed: int = 1
    real_time_factor: float = 0.0  # 0: as fast as the machine allows
    scripted: bool = False
    keep_up: bool = False
    timeout_s: float = 900.0
    backend: str = "sim"  # robot_io backend: sim, or iiwa-twin (the FRI backend on the twin-backed stand-in)
    free_ports: bool = False  # launch on free loopback ports instead of deploy/launch.yaml's
    ready_timeout_s: float = 0.0  # how long services may take to come up; 0 = deploy/launch.yaml's


def _launch_config(cfg: DemoConfig, services: list[str], extra: dict[str, str]) -> launch.LaunchConfig:
    base = launch.load_launch_config()
    base.run_dir = str(Path(cfg.out_dir) / "run")
    base.services = services
    base.extra_args = {**extra, "robot_io": f"--set backend={cfg.backend} {extra.get('robot_io', '')}".strip()}
    if cfg.free_ports:
        base.ports = launch.free_ports()
    if cfg.ready_timeout_s > 0:
        base.ready_timeout_s = cfg.ready_timeout_s
    return base


def _save_frames(bus: ZenohBus, keys: Keys, out: Path, tag: str, timeout_s: float = 60.0) -> list[Path]:
    """Save the next frame of each camera as PNG."""
    paths = []
    for key, name in ((keys.camera_scene, "scene"), (keys.camera_wrist, "wrist")):
        box = bus.subscribe(key, capacity=1)
        rx = box.recv(timeout_s=timeout_s)
        if rx is None:
            raise ClientError(f"no {name} frame within {timeout_s:.0f} s")
        img = codec.decode(rx.payload, Image).to_array()
        path = out / f"{tag}_{name}.png"
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img)
        paths.append(path)
    return paths


def _twist_for(bus: ZenohBus, keys: Keys, state_box, vel_m_s: list[float], duration_s: float, seq: int) -> int:
    """Stream a constant twist for ``duration_s`` of robot time (paced by robot state)."""
    t_end = None
    while True:
        rx = state_box.recv(timeout_s=10.0)
        if rx is None:
            raise ClientError("robot state stopped arriving")
        st = codec.decode(rx.payload, RobotState)
        t_end = t_end or st.stamp_ns + int(duration_s * 1e9)
        if st.stamp_ns >= t_end:
            return seq
        bus.publish(keys.twist, Twist(st.stamp_ns, seq, vel_m_s, "demo"), QoS.CONTROL)
        seq += 1


def run_scripted(cfg: DemoConfig) -> Path:
    """robot_io + recorder only: a scripted motion down to the tissue, along it and back up."""
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    extra = {"robot_io": f"--set safety.require_servo_liveliness=false --set real_time_factor={cfg.real_time_factor}"}
    lcfg = _launch_config(cfg, ["robot_io", "recorder"], extra)
    sup = launch.up(lcfg)
    keys = Keys()
    try:
        with ZenohBus(launch.client_bus_config(lcfg)) as bus:
            client = SystemClient(bus, keys)
            client.robot("reset", seed=cfg.seed)
            above = client.robot("sample", id=cfg.sample)["tip_pos_m"]
            client.robot("place", x_m=above[0], y_m=above[1], height_mm=cfg.start_height_mm)
            frames = _save_frames(bus, keys, out, "start")
            state_box = bus.subscribe(keys.robot_state, capacity=4)
            seq = _twist_for(bus, keys, state_box, [0, 0, -0.005], cfg.start_height_mm / 5.0 + 0.4, 0)
            frames += _save_frames(bus, keys, out, "contact")
            seq = _twist_for(bus, keys, state_box, [0.005, 0, 0], 3.0, seq)
            _twist_for(bus, keys, state_box, [0, 0, 0.005], 2.0, seq)
            frames += _save_frames(bus, keys, out, "end")
            status = client.robot("status")
        sup.ctl("stop", "recorder")
        lines = ["# drs-scan scripted demo on the digital twin", "",
                 f"Sample `{cfg.sample}`; probe lowered {cfg.start_height_mm:.0f} mm into contact at 5 mm/s, "
                 "moved 15 mm along +x, raised 10 mm.", "",
                 f"Robot at the end: mode `{status['mode']}`, faults {status['faults']}, "
                 f"achieved real-time factor {status['real_time_factor']:.2f}.", ""]
        lines += [f"![{p.stem}]({p.name})" for p in frames]
        path = out / "report.md"
        path.write_text("\n".join(lines) + "\n")
        return path
    finally:
        if not cfg.keep_up:
            sup.shutdown()


def default_line(client: SystemClient, centre_m: list[float], length_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """A line across the sample centre along x, in scene pixels (found on the twin)."""
    half = length_mm / 2000.0
    a = client.surface_pixel(centre_m[0] - half, centre_m[1])
    b = client.surface_pixel(centre_m[0] + half, centre_m[1])
    return a, b


def run_scan(cfg: DemoConfig) -> Path:
    """The full main job (see the module docstring); returns the report path."""
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    extra = {"robot_io": f"--set real_time_factor={cfg.real_time_factor}"}
    lcfg = _launch_config(cfg, ["robot_io", "perception", "servo", "spectro", "recorder"], extra)
    sup = launch.up(lcfg)
    keys = Keys()
    try:
        with ZenohBus(launch.client_bus_config(lcfg)) as bus:
            client = SystemClient(bus, keys)
            client.robot("reset", seed=cfg.seed)
            centre = client.robot("sample", id=cfg.sample)["tip_pos_m"]
            client.spectro("calibrate", kind="dark")
            client.spectro("calibrate", kind="white")
            if len(cfg.line_px) == 4:
                start, end = np.asarray(cfg.line_px[:2]), np.asarray(cfg.line_px[2:])
            else:
                start, end = default_line(client, centre, cfg.line_length_mm)
            off = np.asarray(cfg.start_offset_mm) / 1000.0
            features_box = bus.subscribe(keys.features, capacity=64)
            height_box = bus.subscribe(keys.height, capacity=64)
            placed = client.robot("place", x_m=centre[0] - cfg.line_length_mm / 2000 + off[0],
                                  y_m=centre[1] + off[1], height_mm=cfg.start_height_mm)
            client.wait_perception_locked(features_box, height_box, int(placed["time_ns"]), 60.0)
            status_box = bus.subscribe(keys.servo_status, capacity=256)
            line_id = f"demo-{cfg.sample}-{cfg.seed}"
            bus.publish(keys.target, Target(start.tolist(), end.tolist(), cfg.speed_mm_s, line_id, cfg.sample))
            log.info("line %s sent: %s -> %s px", line_id, start.round(1).tolist(), end.round(1).tolist())
            final = client.wait_message(
                status_box, ServoStatus,
                lambda s: s.line_id == line_id and s.stage in (Stage.DONE, Stage.ABORTED), cfg.timeout_s,
                f"line {line_id} to finish")
            log.info("line %s ended %s %s", line_id, final.stage, final.reason)
        sup.ctl("stop", "recorder")
        recordings = sorted((Path(lcfg.run_dir) / "recordings").glob("*.mcap"))
        if not recordings:
            raise ClientError("the recorder wrote no file")
        h_star = {cfg.sample: h_star_of(servo_config(), cfg.sample)}
        return write_report(recordings[-1], out / "report", h_star, title=f"drs-scan demo: {cfg.sample}")
    finally:
        if not cfg.keep_up:
            sup.shutdown()


def run_demo(cfg: DemoConfig) -> Path:
    """Run the demo in the configured mode; returns the report path."""
    started = time.monotonic()
    path = run_scripted(cfg) if cfg.scripted else run_scan(cfg)
    log.info("demo finished in %.0f s (wall)", time.monotonic() - started)
    return path
