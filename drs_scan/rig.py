"""``drs rig check``: what of the cell this host finds, through each backend's own probing.

- cameras: each configured camera (``scene``, ``wrist`` of ``deploy/robot_io.yaml``) opened by
  the camera factory (:func:`services.robot_io.cameras.probe_camera`), a few frames read, their
  host-clock rate measured;
- arm: the configured backend built (:func:`services.robot_io.backends.make_backend`), stepped
  ``arm_steps`` times with zero velocity (the twin, the kinematic arm) or only read (iiwa: one FRI
  cycle, the state), its control rate and its clock's offset to the host clock measured;
- spectrometer: python-seabreeze, if installed, lists the Ocean Insight devices on its configured
  backend (cseabreeze or pyseabreeze); the spectro service's own backend is reported too.

Each row names the fix when something is missing. Nothing moves the arm.
"""

from __future__ import annotations

import importlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import DrsError
from common.rate import WallRate

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
ROBOT_IO_YAML = ROOT / "deploy" / "robot_io.yaml"
SPECTRO_YAML = ROOT / "deploy" / "spectro.yaml"
ARM_DEVICES = {"sim": "MuJoCo twin (iiwa 14)", "kinematic": "kinematic iiwa 14", "iiwa": "KUKA LBR iiwa 14 (FRI)"}


@dataclass
class RigRow:
    """One line of the rig table."""

    component: str
    name: str
    found: bool
    backend: str
    device: str = ""
    version: str = ""
    rate_hz: float = 0.0
    clock: str = ""
    fix: str = ""
    details: dict[str, Any] = field(default_factory=dict)
    skipped: bool = False
    """Disabled in the configuration (e.g. a camera another host's robot_io publishes): not missing."""


def _version(module: str) -> str:
    try:
        return f"{module} {importlib.import_module(module).__version__}"
    except (ImportError, AttributeError):
        return ""


def check_arm(cfg: Any, steps: int = 200) -> tuple[RigRow, Any]:
    """Build the configured arm, step it with zero velocity (not iiwa), measure; (row, arm or None)."""
    from services.robot_io.backends import make_backend
    from services.robot_io.cameras import ClockMap, host_ns

    if cfg.backend == "cameras":
        return RigRow("arm", "arm", False, "cameras",
                      fix="backend cameras: this robot_io runs cameras only; check the arm on the robot host"), None
    try:
        arm, is_twin = make_backend(cfg)
    except DrsError as exc:
        return RigRow("arm", "arm", False, cfg.backend, fix=str(exc)), None
    clock = ClockMap(window=max(steps, 1))
    wall0, robot0 = time.monotonic(), arm.time_ns()
    n = steps if cfg.backend != "iiwa" else 1
    rtf = cfg.real_time_factor
    pacer = WallRate(rtf / arm.control_period_s) if rtf > 0 and cfg.backend != "iiwa" else None
    for _ in range(n):
        arm.command_joint_velocity(np.zeros(7))
        arm.step()
        clock.observe(arm.time_ns(), host_ns())
        if pacer is not None:
            pacer.sleep()  # the twin's clock paced as robot_io paces it, so the offset means something
    wall = time.monotonic() - wall0
    robot_s = (arm.time_ns() - robot0) / 1e9
    version = {"sim": _version("mujoco"), "kinematic": "iiwa 14 DH model"}.get(cfg.backend, "")
    if cfg.backend == "iiwa":
        bridge = getattr(arm, "_fri", None)
        version = f"FRI bridge {getattr(bridge, '__name__', '?')} {getattr(bridge, '__version__', '')}".strip()
    device = ARM_DEVICES.get(cfg.backend, cfg.backend)
    row = RigRow("arm", "arm", True, cfg.backend, device=device, version=version, rate_hz=1.0 / arm.control_period_s,
                 clock=f"robot - host = {clock.offset_ns / 1e6:.3f} ms (spread {clock.spread_ns / 1e6:.3f} ms)",
                 details={"control_period_s": arm.control_period_s, "is_twin": is_twin, "steps": n,
                          "real_time_factor_max": robot_s / wall if wall > 0 else 0.0,
                          "clock_offset_ns": clock.offset_ns, "clock_spread_ns": clock.spread_ns})
    if not is_twin:
        closer = getattr(arm, "close", None)
        if closer is not None:
            closer()
        return row, None
    return row, arm


def check_cameras(cfg: Any, twin: Any = None, frames: int = 5) -> list[RigRow]:
    """A row per configured camera, probed through the camera factory."""
    from services.robot_io.cameras import probe_camera

    rows = []
    for name in ("scene", "wrist"):
        cam_cfg = getattr(cfg, name)
        p = probe_camera(name, cam_cfg, twin=twin, frames=frames)
        clock = "robot time of the twin's step" if p.source == "twin" else \
            "host monotonic + the robot-host offset (ClockMap)" if p.found else ""
        rows.append(RigRow("camera", name, p.found, p.source, p.device, p.version, p.fps, clock, p.fix,
                           {"width": p.width, "height": p.height, **p.details}, skipped=not cam_cfg.enabled))
    return rows


def check_spectrometer(spectro_cfg: Any) -> RigRow:
    """The Ocean Insight devices python-seabreeze lists (if installed), and the spectro backend."""
    backend = spectro_cfg.backend
    sb_backend = spectro_cfg.seabreeze.backend
    try:
        import seabreeze
    except ImportError:
        found = backend == "sim"
        return RigRow("spectrometer", "spectrometer", found, backend, "sim model" if found else "",
                      fix="" if found else "python-seabreeze is not installed: pip install 'drs-scan[seabreeze]'")
    try:
        seabreeze.use(sb_backend)
        from seabreeze.spectrometers import list_devices

        devices = [f"{d.model} S/N {d.serial_number}" for d in list_devices()]
    except Exception as exc:  # the USB layer or the backend's native library is missing
        return RigRow("spectrometer", "spectrometer", backend == "sim", backend, version=_version("seabreeze"),
                      fix=f"seabreeze {sb_backend} cannot list devices ({type(exc).__name__}: {exc}); "
                          "try seabreeze.backend=pyseabreeze (pip install pyusb)")
    version = f"{_version('seabreeze')} ({sb_backend})"
    if devices:
        return RigRow("spectrometer", "spectrometer", True, backend, ", ".join(devices), version,
                      details={"devices": devices, "serial": spectro_cfg.seabreeze.serial})
    fix = ("no Ocean Insight spectrometer found: connect it over USB and install its udev rules "
           "(seabreeze_os_setup, as root); set spectro backend: seabreeze")
    if backend == "sim":
        return RigRow("spectrometer", "spectrometer", True, "sim", "sim model (no device found by seabreeze)", version,
                      fix=fix)
    return RigRow("spectrometer", "spectrometer", False, backend, version=version, fix=fix)


def rig_check(robot_cfg: Any, spectro_cfg: Any, *, frames: int = 5, arm_steps: int = 200) -> list[RigRow]:
    """Every row of the rig table (the arm closed again afterwards)."""
    arm_row, twin = check_arm(robot_cfg, arm_steps)
    try:
        rows = [arm_row, *check_cameras(robot_cfg, twin, frames), check_spectrometer(spectro_cfg)]
    finally:
        closer = getattr(twin, "close", None)
        if closer is not None:
            closer()
    return rows


def format_table(rows: list[RigRow]) -> str:
    """The rows as a plain-text table, fixes listed under it."""
    head = ("component", "name", "found", "backend", "device", "version", "rate_hz", "clock")
    cells = [[r.component, r.name, "yes" if r.found else "off" if r.skipped else "NO", r.backend, r.device, r.version,
              f"{r.rate_hz:.1f}" if r.rate_hz else "", r.clock] for r in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in cells]
    fixes = [f"- {r.component} {r.name}: {r.fix}" for r in rows if r.fix and not r.skipped]
    return "\n".join(lines + (["", "fix:", *fixes] if fixes else []))


def all_found(rows: list[RigRow]) -> bool:
    """Whether every part that is not disabled was found."""
    return all(r.found or r.skipped for r in rows)


def write_json(rows: list[RigRow], path: str | Path) -> None:
    """The rows as JSON (``{"rows": [...], "all_found": bool}``)."""
    body = {"all_found": all_found(rows), "rows": [asdict(r) for r in rows]}
    Path(path).write_text(json.dumps(body, indent=2, default=str) + "\n")
