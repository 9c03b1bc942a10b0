"""Run the servo controller against the fake plant in lock-step (no bus, no threads) and
measure what the seed measures: approach time and end error, scan tracking error and speed.

Used by the unit tests and ``drs bench servo``. Everything is on the plant's clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.clock import ns_to_s
from common.errors import ValidationError
from common.schemas import AreaTarget, Features, Height, RobotState, Stage, Target

from .controller import ServoController
from .plant import FakePlant


@dataclass
class Trace:
    """One closed-loop run, sampled at every control tick."""

    t_s: list[float] = field(default_factory=list)
    stage: list[str] = field(default_factory=list)
    pos_m: list[list[float]] = field(default_factory=list)
    vel_m_s: list[list[float]] = field(default_factory=list)
    features_px: list[list[float]] = field(default_factory=list)
    height_mm: list[float] = field(default_factory=list)
    target_px: list[list[float]] = field(default_factory=list)
    beta: list[float] = field(default_factory=list)
    twists: int = 0

    def arrays(self) -> dict[str, np.ndarray]:
        """The trace as numpy arrays."""
        return {k: np.asarray(v) for k, v in self.__dict__.items() if isinstance(v, list)}


def deliver(controller: ServoController, msg: object) -> None:
    """Hand one plant output to the controller."""
    if isinstance(msg, RobotState):
        controller.observe_robot_state(msg)
    elif isinstance(msg, Features):
        controller.observe_features(msg)
    elif isinstance(msg, Height):
        controller.observe_height(msg)


def run(controller: ServoController, plant: FakePlant, target: Target | AreaTarget | None, max_s: float,
        settle_s: float = 0.1) -> Trace:
    """Let the plant settle, submit ``target`` (a line or an area), then run until the controller
    is idle/terminal or ``max_s`` of plant time has passed."""
    trace = Trace()
    t_end = plant.t_ns + int(settle_s * 1e9)
    while plant.t_ns < t_end:
        _step(controller, plant, trace, record=False)
    if isinstance(target, AreaTarget):
        reason, _plan = controller.submit_area(target)
        if reason:
            raise ValidationError(f"target refused: {reason}")
    elif target is not None:
        reason = controller.submit_target(target)
        if reason:
            raise ValidationError(f"target refused: {reason}")
    t_end = plant.t_ns + int(max_s * 1e9)
    while plant.t_ns < t_end:
        _step(controller, plant, trace, record=True)
        if controller.stage in (Stage.DONE, Stage.ABORTED):
            break
    return trace


def _step(controller: ServoController, plant: FakePlant, trace: Trace, record: bool) -> None:
    plant.step()
    for msg in plant.outputs():
        deliver(controller, msg)
    v, _fresh = controller.tick()
    if v is not None:
        plant.command(v)
        trace.twists += 1
    if record:
        trace.t_s.append(ns_to_s(plant.t_ns))
        trace.stage.append(controller.stage)
        trace.pos_m.append(plant.pos.tolist())
        trace.vel_m_s.append(plant.vel.tolist())
        trace.features_px.append(plant.ideal_features().tolist())
        trace.height_mm.append(plant.height_mm())
        tgt = controller.target_px()
        tgt = np.zeros(2) if tgt is None else tgt
        trace.target_px.append([float(tgt[0]), float(tgt[1])])
        trace.beta.append(controller.status(0).beta)


def metrics(trace: Trace) -> dict[str, float]:
    """Seed-style figures of a run: approach time (s), end-of-approach error (px, height mm),
    scan tracking error of tip and light (mean / p90 px, to the moving image target), scan
    speed (mean / std mm/s over the scan's middle 80 %) and the final stage."""
    a = trace.arrays()
    stage = a["stage"]
    out: dict[str, float | str] = {"final_stage": str(stage[-1]) if len(stage) else "none"}
    t = a["t_s"]
    appr = np.flatnonzero(stage == Stage.APPROACH)
    scan = np.flatnonzero(stage == Stage.SCAN)
    if len(appr):
        out["approach_time_s"] = float(t[appr[-1]] - t[appr[0]])
        i = appr[-1]
        out["approach_end_err_px"] = float(np.max(np.abs(a["features_px"][i] - np.tile(a["target_px"][i], 2))))
        out["approach_end_height_mm"] = float(a["height_mm"][i])
    if len(scan) > 10:
        f, tg = a["features_px"][scan], a["target_px"][scan]
        e_tip = np.linalg.norm(f[:, :2] - tg, axis=1)
        e_light = np.linalg.norm(f[:, 2:] - tg, axis=1)
        out["scan_err_tip_px_mean"] = float(e_tip.mean())
        out["scan_err_tip_px_p90"] = float(np.percentile(e_tip, 90))
        out["scan_err_light_px_mean"] = float(e_light.mean())
        out["scan_err_light_px_p90"] = float(np.percentile(e_light, 90))
        n = len(scan)
        mid = scan[int(0.1 * n): int(0.9 * n)]
        speed = np.linalg.norm(a["vel_m_s"][mid][:, :2], axis=1) * 1000.0
        out["scan_speed_mm_s_mean"] = float(speed.mean())
        out["scan_speed_mm_s_std"] = float(speed.std())
        out["scan_height_mm_mean"] = float(a["height_mm"][scan].mean())
        out["scan_height_mm_absmax"] = float(np.abs(a["height_mm"][scan]).max())
        out["scan_time_s"] = float(t[scan[-1]] - t[scan[0]])
    return out  # type: ignore[return-value]
