"""Rate-loop helpers.

:class:`StampRate` decides, from robot stamps, when a periodic action is due (e.g. publish
features at 30 Hz of robot time). :class:`WallRate` paces a loop in wall time; it is used only
to pace the simulator to a real-time factor and to keep idle loops from spinning, never to
decide behaviour.
"""

from __future__ import annotations

import time

from .clock import NS_PER_S


class StampRate:
    """Fires at ``hz`` on a robot clock: ``due(now_ns)`` is True once per period (no catch-up burst)."""

    def __init__(self, hz: float) -> None:
        if hz <= 0:
            raise ValueError(f"rate must be positive, got {hz}")
        self.period_ns = int(round(NS_PER_S / hz))
        self._next_ns: int | None = None

    def due(self, now_ns: int) -> bool:
        """Return True if the period has elapsed at robot time ``now_ns``, and schedule the next."""
        if self._next_ns is None or now_ns < self._next_ns - self.period_ns:
            # first call, or the clock was reset backwards
            self._next_ns = now_ns + self.period_ns
            return True
        if now_ns >= self._next_ns:
            missed = (now_ns - self._next_ns) // self.period_ns
            self._next_ns += (missed + 1) * self.period_ns
            return True
        return False


class WallRate:
    """Sleeps so that successive ``sleep()`` calls are ``1/hz`` of wall time apart (no drift)."""

    def __init__(self, hz: float) -> None:
        if hz <= 0:
            raise ValueError(f"rate must be positive, got {hz}")
        self.period_s = 1.0 / hz
        self._next = time.monotonic() + self.period_s

    def sleep(self) -> float:
        """Sleep until the next tick; return the lateness in seconds (0 if on time)."""
        now = time.monotonic()
        delay = self._next - now
        if delay > 0:
            time.sleep(delay)
            self._next += self.period_s
            return 0.0
        self._next = now + self.period_s
        return -delay
