"""The Zenoh implementation of Transport (eclipse-zenoh 1.10).

Every callback Zenoh makes (samples, liveliness changes, queries) is put on one queue and run by
``pump`` on the role's own thread, one at a time: roles never see two threads, exactly as on the
loopback bus. Protocol traffic is reliable with BLOCK congestion control: the default (DROP)
loses messages when queues fill, and a lost action or gossip message would stall a round.

Sessions are opened in the process that uses them (never before a fork) and closed on exit.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import struct
import sys
import threading
import time

import zenoh

from runtime.transport import (Closeable, Handler, Interrupted, LivelinessHandler, QueryHandler,
    Transport, TransportError, blocked, key_matches)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

# One worker thread per Zenoh runtime pool: a cmarl process handles one message at a time, and
# on a 2-core machine with 8 processes the default pools cost more in wake-ups than they give
# (measured: agent CPU per round 1.2 ms -> 0.8 ms). Read when the first session opens; a user's
# own ZENOH_RUNTIME wins.
SMALL_RUNTIME = ("(app: (worker_threads: 1), acc: (worker_threads: 1), net: (worker_threads: 1), "
                 "tx: (max_blocking_threads: 1, worker_threads: 1), rx: (worker_threads: 1))")
os.environ.setdefault("ZENOH_RUNTIME", SMALL_RUNTIME)


# Zenoh sets SO_LINGER to 10 s on every TCP (and TLS) socket of its links, hard-coded in
# zenoh-link-tcp (eclipse-zenoh/zenoh#1101, #2350). When a link to a host that no longer answers
# is closed (its lease expired: a cut, a host gone), close(2) then blocks the Zenoh runtime
# thread that runs it for 10 s, waiting for an acknowledgement of the FIN that never comes; with
# one rx worker that thread serves every link of the process, so the whole process receives
# nothing for 10 s (measured with strace: close() = 0 <10.18>, then <8.15> for the second link
# to the same peer), as long as the round deadline, and its peers' tokens only go after it. We
# switch lingering off on our process's TCP sockets: close() returns at once and the kernel
# still sends what is queued, and the FIN, on its own.
UNLINGER_EVERY = 0.25  # seconds between scans of the process's sockets for new links
_unlinger_started = False
_unlinger_lock = threading.Lock()


def clear_tcp_linger(seen: set) -> int:
    """Turn SO_LINGER off on this process's TCP sockets not in ``seen`` (socket inodes done;
    updated). Returns how many sockets had it on. A socket counts as done once its linger was
    found on and turned off (Zenoh sets it once, when the link is made, which may be after we
    first see the socket: a connect still pending), or when it is not a TCP socket. Linux only
    (/proc); elsewhere nothing."""
    try:
        fds = os.listdir("/proc/self/fd")
    except OSError:
        return 0
    cleared = 0
    live = set()
    for name in fds:
        try:
            target = os.readlink(f"/proc/self/fd/{name}")
        except OSError:
            continue  # closed meanwhile
        if not target.startswith("socket:"):
            continue
        live.add(target)
        if target in seen:
            continue
        try:
            fd = os.dup(int(name))
        except OSError:
            continue  # closed meanwhile
        try:
            # a duplicate of Zenoh's descriptor: socket options belong to the socket, not to the
            # descriptor; linger is off before our duplicate closes, so that close never waits
            sock = socket.socket(fileno=fd)
        except OSError:
            os.close(fd)  # the number was reused by something that is not a socket
            continue
        try:
            if sock.type != socket.SOCK_STREAM or sock.family not in (socket.AF_INET,
                                                                       socket.AF_INET6):
                seen.add(target)
                continue
            on, _ = struct.unpack("ii", sock.getsockopt(socket.SOL_SOCKET, socket.SO_LINGER, 8))
            if on:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 0, 0))
                seen.add(target)
                cleared += 1
        except OSError:
            pass
        finally:
            sock.close()
    seen &= live
    return cleared


def unlinger_zenoh_sockets(every: float = UNLINGER_EVERY) -> None:
    """Start (once per process) the thread that keeps SO_LINGER off on Zenoh's TCP sockets."""
    global _unlinger_started
    with _unlinger_lock:
        if _unlinger_started:
            return
        _unlinger_started = True

    def run():
        seen: set = set()
        while True:
            clear_tcp_linger(seen)
            time.sleep(every)  # new links appear at any time: look again

    threading.Thread(target=run, daemon=True, name="cmarl-unlinger").start()


def make_config(mode: str = "peer", connect: list[str] | None = None,
                listen: list[str] | None = None, lease_ms: int = 2000,
                config_file: str | None = None) -> zenoh.Config:
    """A Zenoh config for one cmarl process.

    Multicast scouting is off (Docker networks carry none, and a run must only see its own
    router); peers still find each other through the router's gossip and then talk directly.
    The transport lease bounds how long a frozen process goes undetected.
    """
    try:
        conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    except Exception as exc:
        raise TransportError(f"cannot load Zenoh config {config_file}: {exc}") from None
    try:
        conf.insert_json5("mode", json.dumps(mode))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
            # a role fails fast when no router is there yet (open_session retries with
            # back-off); a router meshed with others starts while they may be down, and keeps
            # trying to reach them
            conf.insert_json5("connect/exit_on_failure", json.dumps({mode: mode != "router"}))
            conf.insert_json5("connect/timeout_ms", json.dumps({mode: 1000}))
            if mode == "router":
                conf.insert_json5("connect/retry", json.dumps(
                    {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))
        if listen is not None:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
        # keep-alives several times per lease, so that a live peer is never expired by mistake
        conf.insert_json5("transport/link/tx/keep_alive", "4")
    except Exception as exc:
        raise TransportError(f"invalid Zenoh setting: {exc}") from None
    return conf


def tokens_follow_links(conf: zenoh.Config) -> bool:
    """Whether a session of ``conf`` reaches the others through routers only (a client, or a
    peer that listens nowhere), so that its tokens, and theirs for it, go with its link to a
    router (Transport.tokens_follow_links)."""
    mode = json.loads(conf.get_json("mode")) or "peer"
    listen = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(listen, dict):  # Zenoh's defaults, per mode
        listen = listen.get(mode)
    return mode == "client" or not listen


def open_session(conf: zenoh.Config, retry_for: float = 30.0, stopped=None,
                 endpoint: str | None = None) -> zenoh.Session:
    """Open a session, retrying while the router is not up yet (connect with retry, no sleeps
    in the callers). Raises TransportError after ``retry_for`` seconds, and KeyboardInterrupt
    between attempts once ``stopped()`` holds (a signal arrived). ``endpoint``, given for a
    session that logs in (an identity): where three attempts fail while it accepts TCP
    connections, the router is up and refuses us (a wrong password or certificate), which is
    said at once rather than retried. A probe that gets no answer (a loaded machine, a router
    between two lives) neither counts as a refusal nor clears the ones seen."""
    started = time.monotonic()
    deadline = started + retry_for
    delay = 0.05
    attempts = refused = 0
    while True:
        attempts += 1
        try:
            session = zenoh.open(conf)
            unlinger_zenoh_sockets()
            return session
        except Exception as exc:  # zenoh.ZError: cannot connect yet
            if endpoint is not None and _accepts_tcp(endpoint):
                refused += 1
                if refused >= 3:
                    raise TransportError(
                        f"the router at {endpoint} refused this session: its credentials or "
                        f"certificate are not accepted (or it needs credentials: --identity) "
                        f"({exc})") from None
            if time.monotonic() >= deadline:
                tried = f"{attempts} attempts in {time.monotonic() - started:.1f} s"
                if endpoint is not None:
                    tried += f", {refused} of them at an endpoint that accepts TCP"
                raise TransportError(f"cannot open a Zenoh session ({tried}): {exc}") from None
            if stopped is not None and stopped():
                raise KeyboardInterrupt from None
            time.sleep(delay)  # a back-off between connection attempts, not a synchronisation
            delay = min(delay * 2, 1.0)


def _accepts_tcp(endpoint: str) -> bool:
    """Whether a tcp/ or tls/ endpoint's host:port accepts a TCP connection now."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("#", 1)[0].rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return False
    host = host.strip("[]")
    try:
        with socket.create_connection((host, int(port)), timeout=2.0):
            return True
    except OSError:
        return False


class _Handle(Closeable):
    def __init__(self, undeclare):
        self._undeclare = undeclare

    def close(self) -> None:
        if self._undeclare is not None:
            try:
                self._undeclare()
            except Exception:  # the session may be closed already
                pass
            self._undeclare = None


class ZenohTransport(Transport):
    """One role's Zenoh session. Call ``pump`` from the role's loop to run its handlers.

    ``inbox`` names the role's hot key expression (e.g. ``cmarl/<run>/agent/<n>/**``): its
    samples arrive through one FIFO channel that the role's thread reads itself, so that the
    frequent messages cost no thread hop (SPEC 6). Everything else (liveliness, queries, rare
    keys) comes through callbacks, which queue their work and wake the channel with an empty
    sample on ``<inbox>/wake``; a ticker thread does the same every ``tick`` seconds so that
    deadlines and signals are served while no message arrives.
    """

    def __init__(self, session: zenoh.Session, inbox: str | None = None, tick: float = 0.05,
                 stopped=None):
        self.session = session
        self.stopped = stopped  # the process's signal flag: long waits give up on it
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._handles: list[_Handle] = []
        self._closed = False
        self._lock = threading.Lock()
        self._hot = None
        self._hot_handlers: list[tuple[str, Handler]] = []
        self._routes: dict[str, list[Handler]] = {}
        self._tick_every = tick
        if inbox is not None:
            self.use_inbox(inbox)

    def use_inbox(self, inbox: str) -> None:
        """Serve key expressions under ``inbox`` from one channel read by the role's thread.
        Call before subscribing under it."""
        if not inbox.endswith("/**"):
            raise ValueError("an inbox key expression must end with /**")
        if self._hot is not None:
            raise ValueError("this transport has an inbox already")
        self._prefix = inbox[:-2]
        self._wake_key = self._prefix + "wake"
        self._waker = self.session.declare_publisher(
            self._wake_key, congestion_control=zenoh.CongestionControl.DROP,
            allowed_destination=zenoh.Locality.SESSION_LOCAL)
        self._hot = self.session.declare_subscriber(inbox, zenoh.handlers.FifoChannel(1 << 16))
        self._ticker_stop = threading.Event()
        self._wake_failing = False
        self._ticker_restarted = False
        self._pumps = 0  # the ticker's health is looked at every 32nd pump
        self._main = None  # whether pump runs on the main thread (signals end its waits)
        self._ticker = threading.Thread(target=self._tick, args=(self._tick_every,), daemon=True,
                                        name="cmarl-ticker")
        self._ticker.start()

    @classmethod
    def open(cls, conf: zenoh.Config, retry_for: float = 30.0, inbox: str | None = None,
             stopped=None, endpoint: str | None = None) -> "ZenohTransport":
        t = cls(open_session(conf, retry_for, stopped, endpoint), inbox=inbox, stopped=stopped)
        t.tokens_follow_links = tokens_follow_links(conf)
        return t

    def _tick(self, every: float) -> None:
        while not self._ticker_stop.wait(every):
            try:
                self._wake()
            except BaseException:  # nothing may end the one thread that bounds pump's wait
                self._wake_failing = True

    def _wake(self) -> None:
        try:
            self._waker.put(b"")
            self._wake_failing = False
        except Exception:  # closing, or a waker that no longer works: pump polls instead
            self._wake_failing = True

    def _ticker_alive(self) -> bool:
        """The ticker runs; one that died (it should not) is started again, and said so once."""
        if self._ticker.is_alive() or self._ticker_stop.is_set():
            return True
        if not self._ticker_restarted:
            self._ticker_restarted = True
            print("cmarl: the transport's ticker thread died; started again", file=sys.stderr,
                  flush=True)
        self._ticker = threading.Thread(target=self._tick, args=(self._tick_every,),
                                        daemon=True, name="cmarl-ticker")
        self._ticker.start()
        return False

    def _poll_inbox(self, timeout: float):
        """The next inbox sample within ``timeout`` (or None), by polling: the wait when the
        ticker's wake-ups cannot be counted on."""
        end = time.monotonic() + timeout
        while True:
            sample = self._hot.try_recv()
            if sample is not None or not self.queue.empty() or time.monotonic() >= end:
                return sample
            time.sleep(0.002)

    def _enqueue(self, fn, args) -> None:
        self.queue.put((fn, args))
        if self._hot is not None:
            self._wake()

    # -- Transport --------------------------------------------------------------------------------

    def put(self, key: str, payload: bytes) -> None:
        if self._closed:
            raise TransportError("transport is closed")
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publisher(key)
        pub.put(payload)

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                express=True,  # lockstep rounds: send now rather than wait to fill a batch
            )
            self._publishers[key] = pub
        return pub

    def await_subscribers(self, keys: list[str], timeout: float) -> list[str]:
        """Zenoh drops a put for which this session knows no subscriber yet: wait, through
        matching listeners, until each key has one. The transport's ``stopped()`` ends the wait
        early with KeyboardInterrupt."""
        if self._closed:
            raise TransportError("transport is closed")
        deadline = time.monotonic() + timeout
        stopped = self.stopped
        missing = []
        for key in keys:
            pub = self._publisher(key)
            ready = threading.Event()
            listener = pub.declare_matching_listener(
                lambda status, ready=ready: status.matching and ready.set())
            try:
                while not (pub.matching_status.matching or ready.is_set()):
                    left = deadline - time.monotonic()
                    if stopped is not None and stopped():
                        raise KeyboardInterrupt  # a signal, or our launcher is gone
                    if left <= 0:
                        missing.append(key)
                        break
                    ready.wait(min(left, 0.1))  # a signal is seen within 0.1 s
            finally:
                listener.undeclare()
        return missing

    def subscribe(self, key_expr: str, handler: Handler) -> Closeable:
        if self._hot is not None and key_expr.startswith(self._prefix):
            entry = (key_expr, handler)
            self._hot_handlers.append(entry)
            self._routes.clear()

            def remove():
                if entry in self._hot_handlers:
                    self._hot_handlers.remove(entry)
                    self._routes.clear()

            return self._own(remove)
        enqueue = self._enqueue

        def on_sample(sample):
            enqueue(handler, (str(sample.key_expr), sample.payload.to_bytes()))

        sub = self.session.declare_subscriber(key_expr, on_sample)
        return self._own(sub.undeclare)

    def declare_token(self, key: str) -> Closeable:
        token = self.session.liveliness().declare_token(key)
        return self._own(token.undeclare)

    def watch_liveliness(self, key_expr: str, handler: LivelinessHandler) -> Closeable:
        enqueue = self._enqueue

        def on_change(sample):
            alive = sample.kind == zenoh.SampleKind.PUT
            enqueue(handler, (str(sample.key_expr), alive))

        sub = self.session.liveliness().declare_subscriber(key_expr, on_change, history=True)
        return self._own(sub.undeclare)

    def serve(self, key: str, handler: QueryHandler) -> Closeable:
        enqueue = self._enqueue

        def answer(query):
            try:
                request = query.payload.to_bytes() if query.payload is not None else b""
                query.reply(key, handler(request))
            finally:
                query.drop()  # finalises the query: the asker stops waiting

        def on_query(query):
            enqueue(answer, (query,))  # answered on the role's thread, with its state

        q = self.session.declare_queryable(key, on_query)
        return self._own(q.undeclare)

    def query(self, key: str, payload: bytes, timeout: float) -> bytes:
        replies = self.session.get(key, payload=payload, timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        raise TransportError(f"no answer on {key} within {timeout} s")

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._hot is not None:
            self._ticker_stop.set()
            self._ticker.join(timeout=1.0)
        for h in reversed(self._handles):
            h.close()
        for pub in list(self._publishers.values()) + ([self._waker] if self._hot else []):
            try:
                pub.undeclare()
            except Exception:
                pass
        self._publishers.clear()
        if self._hot is not None:
            try:
                self._hot.undeclare()
            except Exception:
                pass
        try:
            self.session.close()
        except Exception:
            pass

    # -- the role's loop ---------------------------------------------------------------------------

    def pump(self, timeout: float) -> int:
        """Run pending work on this thread: queued callbacks, then the inbox channel (blocking
        until a sample or a wake-up arrives; without an inbox, up to ``timeout`` on the queue).
        Returns how many handlers ran.

        Every wait is bounded. The inbox wait ends at the ticker's next wake-up (every ``tick``
        seconds); a ticker found dead (looked at every 32nd pump) is started again, and while
        its wake-ups fail the wait polls for ``timeout`` instead. On the main thread a SIGTERM or SIGINT ends the
        wait within Zenoh's signal check (0.1 s) whatever else has failed (``Interrupted``,
        raised by runtime/shell.py's handler)."""
        n = self._drain_queue() if not self.queue.empty() else 0
        if self._hot is None:
            if n:
                return n
            try:
                fn, args = self.queue.get(timeout=timeout)
            except queue.Empty:
                return 0
            fn(*args)
            return 1 + self._drain_queue()
        self._pumps += 1
        if self._wake_failing or (self._pumps & 31 == 1 and not self._ticker_alive()):
            sample = self._poll_inbox(timeout)
        else:
            main = self._main
            if main is None:  # the thread that pumps is always the same one: ask once
                main = self._main = threading.current_thread() is threading.main_thread()
            if main:
                blocked[0] = True
            try:
                sample = self._hot.recv()
            except Interrupted:
                return n
            finally:
                if main:
                    blocked[0] = False
        if sample is not None:
            n += self._dispatch(sample)
        try_recv = self._hot.try_recv
        for _ in range(10000):
            sample = try_recv()
            if sample is None:
                break
            n += self._dispatch(sample)
        return n + self._drain_queue() if not self.queue.empty() else n

    def _dispatch(self, sample) -> int:
        key = str(sample.key_expr)
        if key == self._wake_key:
            return 0
        handlers = self._routes.get(key)
        if handlers is None:
            handlers = [h for expr, h in self._hot_handlers if key_matches(expr, key)]
            if len(self._routes) < 4096:
                self._routes[key] = handlers
        payload = sample.payload.to_bytes()
        for h in handlers:
            h(key, payload)
        return len(handlers)

    def _drain_queue(self) -> int:
        n = 0
        get = self.queue.get_nowait
        while n < 10000:
            try:
                fn, args = get()
            except queue.Empty:
                break
            fn(*args)
            n += 1
        return n

    def _own(self, undeclare) -> Closeable:
        h = _Handle(undeclare)
        self._handles.append(h)
        return h
