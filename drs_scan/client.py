"""A client of the running system for the CLI, the demo and the evaluation: queries with
clear errors, waiting on stamped streams, and the twin's helpers (place, truth pixels).

Waiting here is on bus events with wall-time timeouts (a client waits for a process);
what is measured is always taken from message stamps (robot clock).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from common import codec
from common.bus import Bus, Inbox
from common.errors import DrsError, QueryError
from common.keys import Keys
from common.schemas import Features, Height, Request, SimTruth

log = logging.getLogger(__name__)
T = TypeVar("T")


class ClientError(DrsError):
    """A command to the running system failed or timed out."""


class SystemClient:
    """Talks to robot_io, spectro and servo over a bus."""

    def __init__(self, bus: Bus, keys: Keys | None = None) -> None:
        self.bus = bus
        self.keys = keys or Keys()
        self.decoder = codec.DecodeCounter(log)
        self._truth: Inbox | None = None

    def robot(self, command: str, timeout_s: float = 30.0, **args: Any) -> dict[str, Any]:
        """Run a robot_io command; its reply data (raises ClientError with the reason)."""
        return self._ask(self.keys.robot_cmd(command), command, args, timeout_s)

    def spectro(self, command: str, timeout_s: float = 30.0, **args: Any) -> dict[str, Any]:
        """Run a spectro command; its reply data."""
        return self._ask(self.keys.spectro_cmd(command), command, args, timeout_s)

    def _ask(self, key: str, command: str, args: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        try:
            reply = self.bus.query(key, Request(command, args), timeout_s=timeout_s)
        except QueryError as exc:
            raise ClientError(f"{command}: {exc}") from exc
        if not reply.ok:
            raise ClientError(f"{command} refused: {reply.error}")
        return reply.data

    def wait_message(self, inbox: Inbox, expected: type[T], cond: Callable[[T], bool], timeout_s: float,
                     what: str) -> T:
        """The first message on ``inbox`` satisfying ``cond`` (ClientError after ``timeout_s`` wall)."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            rx = inbox.recv(timeout_s=min(left, 0.5))
            if rx is None:
                continue
            msg = self.decoder.decode(rx.key, rx.payload, expected)
            if msg is not None and cond(msg):
                return msg
        raise ClientError(f"timed out after {timeout_s:.0f} s waiting for {what}")

    def wait_perception_locked(self, features: Inbox, height: Inbox, after_ns: int, timeout_s: float) -> None:
        """Wait until perception has locked on after a change of scene (a placement, a reset):
        a measured (not predicted) Features message with both tip and light valid, and a valid
        measured Height, stamped at or after ``after_ns`` (robot time). A line sent before that would start
        on features that are still re-initialising their tracks."""
        self.wait_message(features, Features,
                          lambda f: f.stamp_ns >= after_ns and f.tip_valid and f.light_valid and not f.predicted,
                          timeout_s, "perception to lock on (valid measured features)")
        self.wait_message(height, Height, lambda h: h.stamp_ns >= after_ns and h.valid and not h.predicted,
                          timeout_s, "a valid measured contact height")

    # ---------------------------------------------------------------- twin only (truth)

    def truth_inbox(self) -> Inbox:
        """A subscription to simulation truth (evaluation and demo only: never servo/perception)."""
        if self._truth is None:
            self._truth = self.bus.subscribe(self.keys.sim_truth, capacity=4096)
        return self._truth

    def truth_after(self, stamp_ns: int, timeout_s: float = 30.0) -> SimTruth:
        """The first truth message stamped at or after ``stamp_ns``."""
        return self.wait_message(self.truth_inbox(), SimTruth, lambda m: m.stamp_ns >= stamp_ns, timeout_s,
                                 "simulation truth")

    def surface_pixel(self, x_m: float, y_m: float) -> np.ndarray:
        """Scene-camera pixel of the tissue surface point below (x, y): place the tip there in
        contact (height 0) and read the light centre from truth."""
        placed = self.robot("place", x_m=x_m, y_m=y_m, height_mm=0.0)
        return np.asarray(self.truth_after(int(placed["time_ns"])).light_px, float)
