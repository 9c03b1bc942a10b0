"""Robot-clock helpers.

The robot clock is the one clock of the system (DESIGN.md section 3): simulation time in the
twin, the robot's monotonic time with the real arm. It reaches every service as ``stamp_ns`` in
robot state and image messages. Services keep a :class:`RobotClock` fed from those stamps and use
it for filters, PIDs, watchdogs and staleness; they never use wall time for behaviour.
"""

from __future__ import annotations

import threading

NS_PER_S = 1_000_000_000
NS_PER_MS = 1_000_000


def s_to_ns(seconds: float) -> int:
    """Seconds to integer nanoseconds (rounded)."""
    return int(round(seconds * NS_PER_S))


def ns_to_s(ns: int) -> float:
    """Nanoseconds to seconds."""
    return ns / NS_PER_S


def ms_to_ns(ms: float) -> int:
    """Milliseconds to integer nanoseconds (rounded)."""
    return int(round(ms * NS_PER_MS))


def age_s(now_ns: int, stamp_ns: int) -> float:
    """Age in seconds of a stamp relative to ``now_ns`` (negative if it lies in the future)."""
    return (now_ns - stamp_ns) / NS_PER_S


class RobotClock:
    """Latest robot time seen by a service, fed from message stamps (thread-safe).

    ``now_ns`` never goes backwards: an older stamp (reordered or bogus) is ignored and counted.
    ``reset`` is for a simulation reset, where the robot clock restarts at zero.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._now_ns: int | None = None
        self.backwards_count = 0

    def observe(self, stamp_ns: int) -> bool:
        """Feed a stamp; return True if it advanced (or equalled) the clock."""
        with self._lock:
            if self._now_ns is None or stamp_ns >= self._now_ns:
                self._now_ns = stamp_ns
                return True
            self.backwards_count += 1
            return False

    def reset(self) -> None:
        """Forget the clock (the robot clock restarted, e.g. after a simulation reset)."""
        with self._lock:
            self._now_ns = None

    @property
    def started(self) -> bool:
        """True once at least one stamp has been observed."""
        return self._now_ns is not None

    def now_ns(self) -> int:
        """Latest robot time in ns; 0 before the first stamp."""
        with self._lock:
            return self._now_ns or 0
