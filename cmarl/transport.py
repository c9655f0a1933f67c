"""The one Transport interface, and its in-process loopback implementation.

A transport moves bytes between roles under Zenoh-style key expressions: ``*`` matches one chunk
of a key, ``**`` any number of chunks. It also carries liveliness tokens (a role is live while
its token is declared) and request/reply queries (used to join a run).

Handlers run wherever the implementation delivers: the loopback bus calls them on the thread that
runs the bus, in FIFO order, so an in-process run is deterministic; the Zenoh transport calls them
on Zenoh's threads and the process shell moves them onto its own loop (see ``cmarl.shell``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque
from typing import Callable

Handler = Callable[[str, bytes], None]
LivelinessHandler = Callable[[str, bool], None]
QueryHandler = Callable[[bytes], bytes]


class TransportError(RuntimeError):
    """The transport cannot do what was asked (closed, no reply, cannot connect)."""


class Closeable(ABC):
    @abstractmethod
    def close(self) -> None: ...


class Transport(ABC):
    """What a role may do with the network. Keys are full keys, including the run prefix."""

    @abstractmethod
    def put(self, key: str, payload: bytes) -> None:
        """Send ``payload`` reliably to every subscriber whose expression matches ``key``."""

    @abstractmethod
    def subscribe(self, key_expr: str, handler: Handler) -> Closeable:
        """Call ``handler(key, payload)`` for every put matching ``key_expr``."""

    @abstractmethod
    def declare_token(self, key: str) -> Closeable:
        """Hold a liveliness token at ``key`` until closed (or the process dies)."""

    @abstractmethod
    def watch_liveliness(self, key_expr: str, handler: LivelinessHandler) -> Closeable:
        """Call ``handler(key, alive)`` for tokens under ``key_expr``, current ones first."""

    @abstractmethod
    def serve(self, key: str, handler: QueryHandler) -> Closeable:
        """Answer queries on ``key`` with ``handler(request) -> reply``."""

    @abstractmethod
    def query(self, key: str, payload: bytes, timeout: float) -> bytes:
        """Ask the queryable at ``key``; raise TransportError when none answers in time."""

    @abstractmethod
    def await_subscribers(self, keys: list[str], timeout: float) -> list[str]:
        """Wait until a put on each key would reach a subscriber (a put before that is lost);
        return the keys still without one after ``timeout`` seconds."""

    @abstractmethod
    def close(self) -> None:
        """Release everything; idempotent."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# -- key expressions ------------------------------------------------------------------------------


def key_matches(expr: str, key: str) -> bool:
    """Zenoh key-expression intersection for the subset cmarl uses (``*`` and ``**``)."""
    return _match(expr.split("/"), key.split("/"))


def _match(pat: list[str], key: list[str]) -> bool:
    if not pat:
        return not key
    head = pat[0]
    if head == "**":
        return any(_match(pat[1:], key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    if head == "*" or head == key[0]:
        return _match(pat[1:], key[1:])
    return False


# -- loopback -------------------------------------------------------------------------------------


class _Entry(Closeable):
    def __init__(self, registry: list, item):
        self._registry = registry
        self.item = item
        registry.append(self)

    def close(self) -> None:
        if self in self._registry:
            self._registry.remove(self)


class LoopbackBus:
    """An in-process network: one FIFO queue of deliveries, drained by ``run``.

    Every put, token change and subscription notice is queued and delivered in order, one at a
    time, on the thread that calls ``run``; nothing depends on clocks or threads, so the same
    roles with the same seed always see the same message sequence.
    """

    def __init__(self):
        self._queue: deque = deque()
        self.subscribers: list[_Entry] = []
        self.watchers: list[_Entry] = []
        self.queryables: dict[str, QueryHandler] = {}
        self.tokens: dict[str, int] = {}
        self._route_cache: dict[str, list] = {}
        self.delivered = 0

    # routing
    def _routes(self, key: str):
        routes = self._route_cache.get(key)
        if routes is None:
            routes = [e for e in self.subscribers if key_matches(e.item[0], key)]
            self._route_cache[key] = routes
        return routes

    def invalidate(self) -> None:
        self._route_cache.clear()

    def enqueue(self, fn, *args) -> None:
        self._queue.append((fn, args))

    def pending(self) -> int:
        return len(self._queue)

    def run(self, max_deliveries: int | None = None) -> int:
        """Deliver queued items until the queue is empty (or ``max_deliveries``); return count."""
        n = 0
        queue = self._queue
        while queue and (max_deliveries is None or n < max_deliveries):
            fn, args = queue.popleft()
            fn(*args)
            n += 1
        self.delivered += n
        return n


class LoopbackTransport(Transport):
    """One role's session on a LoopbackBus."""

    def __init__(self, bus: LoopbackBus):
        self.bus = bus
        self._owned: list[Closeable] = []
        self._closed = False

    def _own(self, entry: Closeable) -> Closeable:
        self._owned.append(entry)
        return entry

    def _check(self):
        if self._closed:
            raise TransportError("transport is closed")

    def put(self, key: str, payload: bytes) -> None:
        self._check()
        payload = bytes(payload)
        for entry in self.bus._routes(key):
            self.bus.enqueue(_deliver, entry, key, payload)

    def subscribe(self, key_expr: str, handler: Handler) -> Closeable:
        self._check()
        entry = _Entry(self.bus.subscribers, (key_expr, handler))
        self.bus.invalidate()
        return self._own(_Invalidating(entry, self.bus))

    def declare_token(self, key: str) -> Closeable:
        self._check()
        return self._own(_Token(self.bus, key))

    def watch_liveliness(self, key_expr: str, handler: LivelinessHandler) -> Closeable:
        self._check()
        entry = _Entry(self.bus.watchers, (key_expr, handler))
        for key in sorted(self.bus.tokens):
            if key_matches(key_expr, key):
                self.bus.enqueue(_notify, entry, key, True)
        return self._own(entry)

    def serve(self, key: str, handler: QueryHandler) -> Closeable:
        self._check()
        if key in self.bus.queryables:
            raise TransportError(f"a queryable already serves {key}")
        self.bus.queryables[key] = handler
        return self._own(_Queryable(self.bus, key))

    def await_subscribers(self, keys: list[str], timeout: float) -> list[str]:
        # One thread, nothing to wait for: a subscriber is there now or not.
        self._check()
        return [k for k in keys if not self.bus._routes(k)]

    def query(self, key: str, payload: bytes, timeout: float) -> bytes:
        # In one thread there is no waiting: the queryable answers at once or not at all.
        self._check()
        handler = self.bus.queryables.get(key)
        if handler is None:
            raise TransportError(f"no queryable answers {key}")
        return handler(bytes(payload))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for entry in reversed(self._owned):
            entry.close()
        self._owned.clear()


def _deliver(entry: _Entry, key: str, payload: bytes) -> None:
    if entry in entry._registry:  # closed subscriptions get nothing still queued for them
        entry.item[1](key, payload)


def _notify(entry: _Entry, key: str, alive: bool) -> None:
    if entry in entry._registry:
        entry.item[1](key, alive)


class _Invalidating(Closeable):
    def __init__(self, entry: _Entry, bus: LoopbackBus):
        self.entry, self.bus = entry, bus

    def close(self) -> None:
        self.entry.close()
        self.bus.invalidate()


class _Token(Closeable):
    def __init__(self, bus: LoopbackBus, key: str):
        self.bus, self.key, self.open = bus, key, True
        bus.tokens[key] = bus.tokens.get(key, 0) + 1
        if bus.tokens[key] == 1:
            self._announce(True)

    def _announce(self, alive: bool) -> None:
        for entry in list(self.bus.watchers):
            if key_matches(entry.item[0], self.key):
                self.bus.enqueue(_notify, entry, self.key, alive)

    def close(self) -> None:
        if not self.open:
            return
        self.open = False
        self.bus.tokens[self.key] -= 1
        if self.bus.tokens[self.key] == 0:
            del self.bus.tokens[self.key]
            self._announce(False)


class _Queryable(Closeable):
    def __init__(self, bus: LoopbackBus, key: str):
        self.bus, self.key = bus, key

    def close(self) -> None:
        self.bus.queryables.pop(self.key, None)
