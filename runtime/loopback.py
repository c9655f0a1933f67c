"""The in-process loopback Transport: every role of a run on one deterministic bus.

Every put, token change and subscription notice is queued and delivered in FIFO order on the
thread that pumps the bus, so the same roles with the same seed always see the same messages.
"""

from __future__ import annotations

from collections import deque

from runtime.transport import (Closeable, Handler, LivelinessHandler, QueryHandler, Transport,
    TransportError, key_matches)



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
        return n


class LoopbackTransport(Transport):
    """One role's session on a LoopbackBus."""

    def __init__(self, bus: LoopbackBus):
        self.bus = bus
        self._owned: list[Closeable] = []
        self._closed = False
        self._down = False

    def _own(self, entry: Closeable) -> Closeable:
        self._owned.append(entry)
        return entry

    def _check(self):
        if self._closed:
            raise TransportError("transport is closed")

    def put(self, key: str, payload: bytes) -> None:
        self._check()
        if self._down:
            return  # no link: lost, as a Zenoh client's put while its router is gone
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

    def use_inbox(self, inbox: str) -> None:
        """Nothing to set up: every delivery on the bus is already on the pumping thread."""
        self._check()

    def pump(self, timeout: float) -> int:
        """Deliver everything queued on the bus (every role's messages: one thread runs them
        all); there is nothing to wait for, so ``timeout`` is not used."""
        self._check()
        return self.bus.run()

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

    def link(self, up: bool) -> None:
        """What a Zenoh client sees when its link to its router goes, then comes back (for
        tests of ``tokens_follow_links``). Down: what it puts is lost, and so is whatever is
        still queued for it; every token goes for it, and its tokens go for everyone else. Up:
        its subscriptions, watches and tokens are back, and it is told of every token again."""
        self._check()
        if up != self._down:
            return
        entries = [e for e in self._owned if isinstance(e, (_Entry, _Invalidating))]
        watches = [e for e in entries if isinstance(e, _Entry)
                   and e._registry is self.bus.watchers]
        tokens = [e for e in self._owned if isinstance(e, _Token) and e.open]
        if not up:
            for w in watches:
                for key in sorted(self.bus.tokens):
                    if key_matches(w.item[0], key):
                        self.bus.enqueue(w.item[1], key, False)  # told now, though cut off
            for e in entries:
                e.close()  # closed entries get nothing still queued for them
            for token in tokens:
                token.close()
                token.open = True  # ours still: it comes back with the link
            self._down = True
            return
        self._down = False
        for token in tokens:
            token.open = False
            token.__init__(self.bus, token.key)  # announced to everyone else
        for e in entries:
            entry = e.entry if isinstance(e, _Invalidating) else e
            entry._registry.append(entry)
        self.bus.invalidate()
        for w in watches:
            for key in sorted(self.bus.tokens):
                if key_matches(w.item[0], key):
                    self.bus.enqueue(_notify, w, key, True)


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
