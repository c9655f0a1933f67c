"""The one process shape of every role (each role's main.py stands on it).

A role process reads its settings once, installs its signal handlers (``setup``), opens its
session (``session_for``, retrying until the router answers), builds its role, and runs
``serve``: one loop that pumps the transport and gives the role the clock, ending on the role's
own finish, on a Stop message, on SIGTERM/SIGINT, or when the parent that started it is gone.
The caller closes the session on every path (a with-block or try/finally).
"""

from __future__ import annotations

import os
import signal
import time
from typing import TYPE_CHECKING

from .keys import Keys
from .messages import MessageError, decode
from .transport import Interrupted, Transport, TransportError
from .transport import blocked as transport_blocked
from .zenoh_transport import ZenohTransport, make_config

if TYPE_CHECKING:  # an open run never loads the secure module
    from .secure import Identity

POLL = 0.05  # seconds the loop waits for a message before giving the role the clock


_SIGNALLED: dict = {}  # the process's stop flag: the retry loops of start-up give up on it too
_told = os.environ.get("CMARL_PARENT_PID", "")
LAUNCHER = int(_told) if _told.isascii() and _told.isdigit() else None  # set by `cmarl run`


def stopped() -> bool:
    """A signal arrived, or the launcher that started us is gone (start-up waits end too)."""
    return bool(_SIGNALLED.get("stop")) or LAUNCHER is not None and os.getppid() != LAUNCHER


def install_signals(flag: dict) -> None:
    def on_signal(signum, _frame):
        flag["stop"] = _SIGNALLED["stop"] = signal.Signals(signum).name
        if transport_blocked[0]:  # inside pump's wait: end it now, whatever should have woken it
            transport_blocked[0] = False
            raise Interrupted(flag["stop"])

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)


class Health:
    """Touches $CMARL_HEALTH_FILE at most once a second while the loop runs (a container
    healthcheck reads its age)."""

    def __init__(self):
        self.path = os.environ.get("CMARL_HEALTH_FILE")
        self.last = 0.0

    def beat(self) -> None:
        if self.path:
            now = time.monotonic()
            if now - self.last >= 1.0:
                self.last = now
                with open(self.path, "a"):
                    os.utime(self.path)


def parent_to_watch(watch: bool) -> tuple[int, bool]:
    """The process whose exit ends us, and whether to watch for it. A child of `cmarl run`
    is told its launcher's pid (if the launcher is gone before we look, our parent is another
    one already); otherwise the parent we have now, unless that is init (a container's role, or
    one started by hand and detached)."""
    if LAUNCHER is not None:
        return LAUNCHER, watch
    parent = os.getppid()
    return parent, watch and parent != 1


def serve(role, transport: Transport, flag: dict, watch_parent: bool = True,
          until=None) -> str:
    """The loop of every role process. Returns why it ended."""
    parent, watch_parent = parent_to_watch(watch_parent)
    health = Health()
    done = until or (lambda: role.finished)
    role.start()
    profile = os.environ.get("CMARL_PROFILE")  # a path prefix: write cProfile stats per process
    if profile:
        import cProfile

        prof = cProfile.Profile(time.thread_time)  # CPU of this thread, not wall time
        prof.enable()
    next_parent_check = 0.0
    try:
        while not done():
            transport.pump(POLL)
            now = time.monotonic()
            role.poll(now)
            health.beat()
            if flag.get("stop"):
                return flag["stop"]
            if watch_parent and now >= next_parent_check:  # a syscall: at most 20 times a second
                if os.getppid() != parent:
                    return "parent exited"
                next_parent_check = now + POLL
        return "finished"
    finally:
        if profile:
            prof.disable()
            prof.dump_stats(f"{profile}.{role.name.replace(' ', '-')}.{os.getpid()}")
        role.close()


def session_for(args, mode: str | None = None, lease_ms: int = 2000, listen=None
                ) -> ZenohTransport:
    identity = identity_of(args)
    mode = mode or os.environ.get("CMARL_ZENOH_MODE", "peer")
    if mode not in ("peer", "client"):
        raise TransportError(f"CMARL_ZENOH_MODE must be peer or client, got {mode!r}")
    if mode == "client" or identity is not None:
        listen = []  # a client reaches everyone through the router
    listen = listen if listen is not None else (args.listen or ["tcp/127.0.0.1:0"])
    endpoints = endpoints_of(args)
    conf = make_config(mode, endpoints, listen, lease_ms, args.zenoh_config)
    if identity is not None:
        identity.apply(conf)
    return ZenohTransport.open(conf, retry_for=args.connect_timeout, stopped=stopped,
                               endpoint=endpoints[0] if identity is not None else None)


def endpoints_of(args) -> list[str]:
    """The routers of ``--connect``: one endpoint, or several meshed ones, comma-separated."""
    endpoints = [e.strip() for e in args.connect.split(",") if e.strip()]
    if not endpoints:
        raise TransportError("--connect names no endpoint")
    return endpoints


def checkpoint_of(args, name: str) -> str | None:
    """DIR/<name>.jsonl of ``--checkpoint-dir DIR`` (None without it): where a role that
    resumes after a restart keeps its state."""
    folder = getattr(args, "checkpoint_dir", None)
    return os.path.join(folder, f"{name}.jsonl") if folder else None


def restart_reason() -> str:
    """Why this process was started again, as its supervisor tells it ("" if it is not)."""
    return os.environ.get("CMARL_RESTART_REASON", "")[:200]


def resume_wait(default: float) -> float:
    """How long a resumed role waits for the agents of its market before it goes on without
    them: ``default`` (a round deadline: one role restarted while the agents run), or what
    CMARL_RESUME_WAIT says (a whole run resumed: every agent is starting too)."""
    try:
        value = float(os.environ.get("CMARL_RESUME_WAIT", ""))
    except ValueError:
        return default
    return value if value > 0 else default


def identity_of(args) -> Identity | None:
    """The identity a role process was given (--identity or $CMARL_IDENTITY), checked against
    its run; None in an open run."""
    path = getattr(args, "identity", None)
    if not path:
        return None
    from .secure import load_identity

    identity = load_identity(path)
    if identity.run != args.run:
        raise TransportError(f"the identity {path} belongs to run {identity.run!r}, "
                             f"not {args.run!r}")
    if not all(e.startswith("tls/") for e in endpoints_of(args)):
        raise TransportError(f"an identity logs in over TLS: --connect must name tls/ "
                             f"endpoints, got {args.connect}")
    return identity


def ask(transport: Transport, key: str, request: bytes, expected, timeout: float, what: str):
    """Query ``key`` until a valid ``expected`` reply comes (the answering role may still be
    starting); TransportError after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return decode(transport.query(key, request, timeout=min(2.0, timeout)), expected)
        except (TransportError, MessageError) as exc:
            if time.monotonic() >= deadline:
                raise TransportError(f"{what} ({exc})") from None
            if stopped():
                raise KeyboardInterrupt from None


def setup(args) -> tuple[dict, Keys]:
    """The stop flag (set by SIGTERM/SIGINT) and the run's keys of a role process."""
    flag: dict = {}
    install_signals(flag)
    keys = Keys(args.run)
    return flag, keys
