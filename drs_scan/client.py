"""A client of the running system for the CLI, the demo and the evaluation: the one way the
CLI joins the running system (:func:`service_bus`: open a session, wait until the services it
needs are on the bus), queries with clear errors, waiting on stamped streams, and the twin's
helpers (place, truth pixels).

Waiting here is on bus events with wall-time timeouts (a client waits for a process);
what is measured is always taken from message stamps (robot clock).
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TypeVar

import numpy as np

from common import codec
from common.bus import Bus, BusConfig, Inbox, ZenohBus, wait_tokens
from common.errors import DrsError, QueryError
from common.keys import Keys
from common.schemas import Features, Height, Request, SimTruth

log = logging.getLogger(__name__)
T = TypeVar("T")


DISCOVER_S = 20.0
"""How long a CLI command waits for the services it needs to be on the bus by default (s, wall)."""


class ClientError(DrsError):
    """A command to the running system failed or timed out."""


class ServiceMissing(ClientError):
    """A service the command needs has no liveliness token on the bus."""


def cli_bus_config(args: argparse.Namespace) -> BusConfig:
    """Where a ``drs`` command joins the system: ``--connect``, else ``DRS_ZENOH_CONNECT``, else
    ``DRS_ZENOH_CONFIG``, else the local launch (every endpoint of ``deploy/launch.yaml``, with
    the command's ``--set`` overrides if it has them). Connecting to the endpoints, not relying
    on multicast scouting, is what lets a command right after ``drs up`` find the services."""
    env = args.env
    connect = list(args.connect or env.zenoh_connect)
    if not connect and not env.zenoh_config:
        from .launch import load_launch_config

        connect = load_launch_config(list(getattr(args, "set", None) or [])).endpoints()
    return BusConfig(connect=connect, config_file=env.zenoh_config, key_prefix=env.key_prefix)


def add_discover_option(p: argparse.ArgumentParser, default_s: float = DISCOVER_S) -> None:
    """The ``--discover-s`` option of a command that needs a service on the bus."""
    p.add_argument("--discover-s", type=float, default=default_s,
                   help=f"how long to wait for the service's liveliness token (s, default {default_s:g})")


def wait_for_services(bus: Bus, keys: Keys, services: Sequence[str], timeout_s: float, where: str = "") -> float:
    """Wait until each of ``services`` has its liveliness token ``<prefix>/alive/<service>`` on
    the bus (:func:`common.bus.wait_tokens`); returns the wall seconds it took. Raises
    :class:`ServiceMissing` naming the tokens not seen, how long it waited and where it looked."""
    t0 = time.monotonic()
    missing = wait_tokens(bus, [keys.alive(s) for s in services], timeout_s)
    waited = time.monotonic() - t0
    if missing:
        names = ", ".join(k.rsplit("/", 1)[-1] for k in missing)
        raise ServiceMissing(
            f"{names} not on the bus: no liveliness token {', '.join(missing)} after waiting {waited:.1f} s"
            f"{f' (connected to {where})' if where else ''}; is the system up (`drs status`)? "
            "--discover-s waits longer")
    log.debug("services %s on the bus after %.2f s", list(services), waited)
    return waited


@contextmanager
def cli_bus(args: argparse.Namespace) -> Iterator[tuple[ZenohBus, Keys, str]]:
    """A session where :func:`cli_bus_config` says, closed when the block ends; yields the bus,
    the keys and where it connected (for messages)."""
    cfg = cli_bus_config(args)
    where = ", ".join(cfg.connect) or (f"the Zenoh configuration {cfg.config_file}" if cfg.config_file else "")
    with ZenohBus(cfg) as bus:
        yield bus, Keys(cfg.key_prefix), where


@contextmanager
def service_bus(args: argparse.Namespace, services: Sequence[str],
                timeout_s: float | None = None) -> Iterator[tuple[ZenohBus, Keys]]:
    """The one way a ``drs`` command talks to the running system: :func:`cli_bus`, once each of
    ``services`` is on the bus (:func:`wait_for_services`, for ``timeout_s``, default the
    command's ``--discover-s``); yields the bus and the keys."""
    wait_s = timeout_s if timeout_s is not None else float(getattr(args, "discover_s", DISCOVER_S))
    with cli_bus(args) as (bus, keys, where):
        wait_for_services(bus, keys, services, wait_s, where)
        yield bus, keys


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
