"""The message bus: a small :class:`Bus` interface, its Zenoh implementation and an in-memory
fake for unit tests (the same interface, the same codec, no network).

Rules from DESIGN.md section 9, built in here so services cannot get them wrong:
- samples and queries land in Zenoh's native ``RingChannel`` (no Python on Zenoh's network
  thread, the oldest dropped when full, never blocks); one pump thread per key moves them on to
  a bounded ring (:class:`Inbox`, latest wins); decoding and replies happen in the service's
  own threads;
- images are published express with congestion DROP at DATA_LOW priority (below everything
  else); twist commands and e-stop with REAL_TIME priority and congestion BLOCK (:class:`QoS`);
- sessions are context managers and close cleanly on SIGINT/SIGTERM.
"""

from __future__ import annotations

import collections
import enum
import fnmatch
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

from . import codec
from .errors import BusError, DecodeError, QueryError
from .schemas import Reply, Request

log = logging.getLogger(__name__)

PUMP_JOIN_S = 5.0
"""How long closing a bus waits for each key's pump thread to end (s, wall)."""
TOKEN_ASK_EVERY_S = 1.0
"""While :func:`wait_tokens` waits, how often it also asks which tokens are alive (s, wall)."""


class QoS(enum.Enum):
    """Publication classes: DATA (reliable, default priority), IMAGE (express, drop when
    congested, DATA_LOW priority), CONTROL (real-time priority, block rather than drop)."""

    DATA = "data"
    IMAGE = "image"
    CONTROL = "control"


@dataclass
class Received:
    """One sample taken from an inbox: the concrete key it was published on, and its bytes."""

    key: str
    payload: bytes
    wall_ns: int = 0


class Inbox:
    """Bounded, thread-safe ring of received samples: when full, the oldest is dropped
    (``dropped`` counts them). ``put`` never blocks, so it is safe inside a Zenoh callback.

    With a ``handler``, nothing is queued: ``put`` counts the item and calls ``handler(item)``
    in the delivering thread (the bus's pump for that key), until :meth:`close`. A subscriber
    that would only move each sample on from its own thread saves that thread's wake-up."""

    def __init__(self, capacity: int = 64, handler: Callable[[Any], None] | None = None) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self._q: collections.deque[Any] = collections.deque(maxlen=capacity)
        self._cv = threading.Condition()
        self._handler = handler
        self.dropped = 0
        self.received = 0
        self.closed = False

    def put(self, item: Any) -> None:
        """Hand one item off (non-blocking; with a handler, as long as the handler takes)."""
        if self._handler is not None:
            with self._cv:
                if self.closed:
                    return
                self.received += 1
            self._handler(item)
            return
        with self._cv:
            if len(self._q) == self._q.maxlen:
                self.dropped += 1
            self._q.append(item)
            self.received += 1
            self._cv.notify()

    def try_recv(self) -> Any | None:
        """The oldest item, or None if empty."""
        with self._cv:
            return self._q.popleft() if self._q else None

    def recv(self, timeout_s: float | None = None) -> Any | None:
        """The oldest item, waiting up to ``timeout_s`` (None: forever); None on timeout/close."""
        with self._cv:
            if not self._cv.wait_for(lambda: self._q or self.closed, timeout=timeout_s):
                return None
            return self._q.popleft() if self._q else None

    def drain(self) -> list[Any]:
        """All queued items, oldest first."""
        with self._cv:
            items = list(self._q)
            self._q.clear()
            return items

    def latest(self) -> Any | None:
        """The newest item (the rest are discarded), or None."""
        items = self.drain()
        return items[-1] if items else None

    def close(self) -> None:
        """Wake any waiter; later ``recv`` returns None once empty."""
        with self._cv:
            self.closed = True
            self._cv.notify_all()


@dataclass
class IncomingQuery:
    """A query waiting in a service's queryable inbox; answer it with :meth:`reply`."""

    key: str
    payload: bytes | None
    _respond: Callable[[bytes], None]
    _answered: bool = field(default=False)

    def request(self) -> Request:
        """Decode the query body as a :class:`Request` (an empty body is ``Request('')``)."""
        if not self.payload:
            return Request(command="")
        return codec.decode_text_or_msgpack(self.payload, Request)

    def reply(self, reply: Reply) -> None:
        """Send the answer (once)."""
        if self._answered:
            raise BusError(f"query on {self.key} answered twice")
        self._answered = True
        self._respond(codec.encode(reply))


class LivelinessWatch:
    """Tracks which liveliness tokens under a key expression are alive (callback-fed)."""

    def __init__(self) -> None:
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self.changes = 0

    def _set(self, key: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self._alive.add(key)
            else:
                self._alive.discard(key)
            self.changes += 1

    def alive(self) -> bool:
        """True while at least one matching token is alive."""
        with self._lock:
            return bool(self._alive)

    def alive_keys(self) -> set[str]:
        """The alive token keys."""
        with self._lock:
            return set(self._alive)


class Bus(Protocol):
    """What services need from the message bus."""

    def publish(self, key: str, msg: Any, qos: QoS = QoS.DATA) -> None:
        """Publish a message dataclass (or raw bytes) on ``key``."""

    def subscribe(self, key: str, capacity: int = 64, handler: Callable[[Received], None] | None = None) -> Inbox:
        """Receive samples matching ``key`` into a ring of ``capacity`` (latest wins); with a
        ``handler``, call it with each sample in the bus's delivery thread instead (:class:`Inbox`)."""

    def queryable(self, key: str, capacity: int = 16) -> Inbox:
        """Receive :class:`IncomingQuery` items for ``key``; the service answers each."""

    def query(self, key: str, request: Request, timeout_s: float = 5.0) -> Reply:
        """Ask a queryable and return its :class:`Reply` (raises QueryError on none)."""

    def declare_token(self, key: str) -> Any:
        """Declare a liveliness token (alive until undeclared or the process dies)."""

    def watch_liveliness(self, key: str) -> LivelinessWatch:
        """Track liveliness tokens matching ``key``."""

    def alive_tokens(self, key: str, timeout_s: float = 1.0) -> set[str]:
        """Ask once which liveliness tokens matching ``key`` are alive now (a liveliness query)."""

    def close(self) -> None:
        """Release everything."""


def wait_tokens(bus: Bus, keys: Sequence[str], timeout_s: float) -> list[str]:
    """Wait (wall time) until a liveliness token matching each of ``keys`` is alive; returns the
    keys still without one at the deadline (empty: all seen). Two ways at once: a liveliness
    subscriber with history (:meth:`Bus.watch_liveliness`) and, every :data:`TOKEN_ASK_EVERY_S`
    until the deadline, a liveliness query (:meth:`Bus.alive_tokens`) for the keys not seen yet,
    so a token the subscriber misses on a loaded machine (a false "servo is not alive" was
    reported in issue 28) is still found."""
    watches = {k: bus.watch_liveliness(k) for k in keys}
    asked: set[str] = set()
    deadline = time.monotonic() + timeout_s
    next_ask = time.monotonic() + TOKEN_ASK_EVERY_S / 2
    while True:
        missing = [k for k, w in watches.items() if k not in asked and not w.alive()]
        now = time.monotonic()
        if not missing or now >= deadline:
            return missing
        if now >= next_ask:
            asked.update(k for k in missing if bus.alive_tokens(k, timeout_s=min(TOKEN_ASK_EVERY_S, deadline - now)))
            next_ask = time.monotonic() + TOKEN_ASK_EVERY_S
        else:
            time.sleep(0.02)


def no_reply(key: str, timeout_s: float, waited_s: float) -> str:
    """The message of a query that got no reply: how long it waited, and whether it was the
    timeout or no queryable answering at all (Zenoh ends a query at once when none is known)."""
    if waited_s < timeout_s - 0.05:
        return (f"{key}: no reply after {waited_s:.1f} s (no queryable answered; the timeout was {timeout_s:g} s): "
                "is the service running?")
    return f"{key}: no reply within {timeout_s:g} s (waited {waited_s:.1f} s): is the service running?"


def _payload_bytes(msg: Any) -> bytes:
    if isinstance(msg, bytes | bytearray | memoryview):
        return bytes(msg)
    return codec.encode(msg)


# --------------------------------------------------------------------------- Zenoh


@dataclass
class BusConfig:
    """How to join the Zenoh network.

    With ``connect`` or ``listen`` endpoints given, multicast scouting is switched off (tests
    and deployments name their peers explicitly). ``config_file`` is a Zenoh JSON5 file used as
    the base configuration.
    """

    mode: str = "peer"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None
    multicast_scouting: bool | None = None
    key_prefix: str = "drs"


def zenoh_config(cfg: BusConfig) -> Any:
    """Build a ``zenoh.Config`` from :class:`BusConfig`."""
    import zenoh

    conf = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    scouting = cfg.multicast_scouting
    if scouting is None:
        scouting = not (cfg.connect or cfg.listen or cfg.config_file)
    if not scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _received(sample: Any) -> Received:
    """A Zenoh sample as :class:`Received`, stamped with the time it was taken (monotonic ns)."""
    return Received(str(sample.key_expr), sample.payload.to_bytes(), time.monotonic_ns())


def _incoming_query(query: Any) -> IncomingQuery:
    """A Zenoh query as an :class:`IncomingQuery` whose ``reply`` answers and finalises it."""
    payload = query.payload.to_bytes() if query.payload is not None else None
    qkey = str(query.key_expr)

    def respond(data: bytes) -> None:
        query.reply(qkey, data)
        query.drop()

    return IncomingQuery(qkey, payload, respond)


class ZenohBus:
    """:class:`Bus` over a Zenoh session (peer mode by default). Use as a context manager."""

    def __init__(self, cfg: BusConfig) -> None:
        import zenoh

        self._z = zenoh
        try:
            self.session = zenoh.open(zenoh_config(cfg))
        except Exception as exc:  # zenoh raises ZError
            raise BusError(f"cannot open Zenoh session: {exc}") from exc
        self._publishers: dict[tuple[str, QoS], Any] = {}
        self._entities: list[Any] = []
        self._pumps: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._closed = False

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _publisher(self, key: str, qos: QoS) -> Any:
        z = self._z
        with self._lock:
            pub = self._publishers.get((key, qos))
            if pub is None:
                if qos is QoS.IMAGE:
                    # below DATA: a link backed up with frames drops frames, not the state and
                    # truth queued behind them (docs/faults.md, finding 8)
                    opts = dict(express=True, congestion_control=z.CongestionControl.DROP,
                                priority=z.Priority.DATA_LOW)
                elif qos is QoS.CONTROL:
                    opts = dict(
                        priority=z.Priority.REAL_TIME,
                        congestion_control=z.CongestionControl.BLOCK,
                        express=True,
                    )
                else:
                    opts = {}
                pub = self.session.declare_publisher(key, **opts)
                self._publishers[(key, qos)] = pub
            return pub

    def publish(self, key: str, msg: Any, qos: QoS = QoS.DATA) -> None:
        self._publisher(key, qos).put(_payload_bytes(msg))

    def subscribe(self, key: str, capacity: int = 64, handler: Callable[[Received], None] | None = None) -> Inbox:
        inbox = Inbox(capacity, handler)
        sub = self.session.declare_subscriber(key, self._z.handlers.RingChannel(capacity))
        self._entities.append(sub)
        self._pump(sub.handler, inbox, _received, f"bus-sub {key}")
        return inbox

    def queryable(self, key: str, capacity: int = 16) -> Inbox:
        inbox = Inbox(capacity)
        qbl = self.session.declare_queryable(key, self._z.handlers.RingChannel(capacity))
        self._entities.append(qbl)
        self._pump(qbl.handler, inbox, _incoming_query, f"bus-qbl {key}")
        return inbox

    def _pump(self, handler: Any, inbox: Inbox, convert: Callable[[Any], Any], name: str) -> None:
        """Move what Zenoh's native ring ``handler`` holds into ``inbox``, in a thread of its own.

        Zenoh's network thread only pushes into the native ring, which drops the oldest when
        full and never takes the GIL, so a flooded key cannot hold up the samples of other
        keys behind it. (A Python callback runs in a thread of its own behind a bounded
        channel: when a flooded key's callback fell behind, the network thread waited on it,
        and an e-stop on the same link arrived up to 200 ms late; docs/faults.md.) The thread
        ends when the entity is undeclared: ``recv`` raises once the ring is closed and empty."""
        zerror = self._z.ZError

        def run() -> None:
            while True:
                try:
                    item = handler.recv()  # blocks with the GIL released
                except zerror:
                    return
                try:
                    inbox.put(convert(item))
                except Exception:  # one bad sample must not stop the key's delivery
                    log.exception("%s: dropped a sample that could not be taken", name)

        pump = threading.Thread(target=run, name=name, daemon=True)
        pump.start()
        self._pumps.append(pump)

    def query(self, key: str, request: Request, timeout_s: float = 5.0) -> Reply:
        t0 = time.monotonic()
        replies = self.session.get(key, payload=codec.encode(request), timeout=timeout_s)
        for r in replies:
            if r.ok is None:
                detail = r.err.payload.to_bytes() if r.err is not None else b""
                raise QueryError(f"{key}: error reply {detail!r}")
            try:
                return codec.decode(r.ok.payload.to_bytes(), Reply)
            except DecodeError as exc:
                raise QueryError(f"{key}: undecodable reply: {exc}") from exc
        raise QueryError(no_reply(key, timeout_s, time.monotonic() - t0))

    def declare_token(self, key: str) -> Any:
        token = self.session.liveliness().declare_token(key)
        self._entities.append(token)
        return token

    def watch_liveliness(self, key: str) -> LivelinessWatch:
        watch = LivelinessWatch()
        put_kind = self._z.SampleKind.PUT

        def on_token(sample: Any) -> None:
            watch._set(str(sample.key_expr), sample.kind == put_kind)

        self._entities.append(self.session.liveliness().declare_subscriber(key, on_token, history=True))
        return watch

    def alive_tokens(self, key: str, timeout_s: float = 1.0) -> set[str]:
        return {str(r.ok.key_expr) for r in self.session.liveliness().get(key, timeout=timeout_s) if r.ok is not None}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for ent in self._entities + list(self._publishers.values()):
            try:
                ent.undeclare()
            except Exception as exc:  # already undeclared by session teardown
                log.debug("undeclare failed: %s", exc)
        # the pumps end once their entity is undeclared; one still inside Zenoh when the
        # interpreter finalises would abort the process (SIGABRT), so wait for them here
        for pump in self._pumps:
            pump.join(timeout=PUMP_JOIN_S)
            if pump.is_alive():
                log.warning("%s did not end within %.0f s of the undeclare", pump.name, PUMP_JOIN_S)
        self.session.close()


# --------------------------------------------------------------------------- fake


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh-style key matching for the fake bus: ``*`` one chunk, ``**`` any chunks."""
    pparts, kparts = pattern.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(pparts):
            return j == len(kparts)
        if pparts[i] == "**":
            return any(match(i + 1, jj) for jj in range(j, len(kparts) + 1))
        if j == len(kparts):
            return False
        return fnmatch.fnmatchcase(kparts[j], pparts[i]) and match(i + 1, j + 1)

    return match(0, 0)


class FakeBus:
    """In-memory :class:`Bus` for unit tests: synchronous delivery through the real codec.

    ``published`` records every (key, payload) in order; several FakeBus objects can share one
    ``hub`` to model several processes.
    """

    def __init__(self, hub: FakeHub | None = None) -> None:
        self.hub = hub or FakeHub()
        self.published: list[tuple[str, bytes]] = []
        self._tokens: list[str] = []

    def __enter__(self) -> FakeBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def publish(self, key: str, msg: Any, qos: QoS = QoS.DATA) -> None:
        data = _payload_bytes(msg)
        self.published.append((key, data))
        self.hub.deliver(key, data)

    def subscribe(self, key: str, capacity: int = 64, handler: Callable[[Received], None] | None = None) -> Inbox:
        inbox = Inbox(capacity, handler)
        self.hub.subs.append((key, inbox))
        return inbox

    def queryable(self, key: str, capacity: int = 16) -> Inbox:
        inbox = Inbox(capacity)
        self.hub.queryables.append((key, inbox))
        return inbox

    def query(self, key: str, request: Request, timeout_s: float = 5.0) -> Reply:
        for pattern, inbox in self.hub.queryables:
            if key_matches(pattern, key):
                return self._ask(inbox, key, request, timeout_s)
        raise QueryError(f"{key}: no queryable")

    @staticmethod
    def _ask(inbox: Inbox, key: str, request: Request, timeout_s: float) -> Reply:
        box: list[bytes] = []
        done = threading.Event()

        def respond(data: bytes) -> None:
            box.append(data)
            done.set()

        inbox.put(IncomingQuery(key, codec.encode(request), respond))
        if not done.wait(timeout_s):
            raise QueryError(f"{key}: no reply within {timeout_s} s")
        return codec.decode(box[0], Reply)

    def declare_token(self, key: str) -> Any:
        self._tokens.append(key)
        self.hub.set_token(key, True)
        return key

    def undeclare_token(self, key: str) -> None:
        """Fake-only: withdraw a token (as a dying process would)."""
        self._tokens.remove(key)
        self.hub.set_token(key, False)

    def watch_liveliness(self, key: str) -> LivelinessWatch:
        watch = LivelinessWatch()
        self.hub.watches.append((key, watch))
        for token in self.hub.tokens:
            if key_matches(key, token):
                watch._set(token, True)
        return watch

    def alive_tokens(self, key: str, timeout_s: float = 1.0) -> set[str]:
        return {token for token in self.hub.tokens if key_matches(key, token)}

    def close(self) -> None:
        for token in list(self._tokens):
            self.undeclare_token(token)


@dataclass
class FakeHub:
    """The shared 'network' of several :class:`FakeBus` objects."""

    subs: list[tuple[str, Inbox]] = field(default_factory=list)
    queryables: list[tuple[str, Inbox]] = field(default_factory=list)
    watches: list[tuple[str, LivelinessWatch]] = field(default_factory=list)
    tokens: set[str] = field(default_factory=set)

    def deliver(self, key: str, data: bytes) -> None:
        for pattern, inbox in self.subs:
            if key_matches(pattern, key):
                inbox.put(Received(key, data, time.monotonic_ns()))

    def set_token(self, key: str, alive: bool) -> None:
        (self.tokens.add if alive else self.tokens.discard)(key)
        for pattern, watch in self.watches:
            if key_matches(pattern, key):
                watch._set(key, alive)


@contextmanager
def open_bus(cfg: BusConfig) -> Iterator[ZenohBus]:
    """Open a :class:`ZenohBus` and close it on exit (the usual way in ``run``)."""
    bus = ZenohBus(cfg)
    try:
        yield bus
    finally:
        bus.close()
