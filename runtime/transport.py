"""The one Transport interface and its drive contract; implementations: runtime.loopback
(in-process) and runtime.zenoh_transport.

A transport moves bytes between roles under Zenoh-style key expressions: ``*`` matches one chunk
of a key, ``**`` any number of chunks. It also carries liveliness tokens (a role is live while
its token is declared) and request/reply queries (used to join a run).

Handlers run wherever the implementation delivers: the loopback bus calls them on the thread that
runs the bus, in FIFO order, so an in-process run is deterministic; the Zenoh transport calls them
on Zenoh's threads and ``pump`` runs them on the role's own thread (see ``runtime.shell``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable

Handler = Callable[[str, bytes], None]
LivelinessHandler = Callable[[str, bool], None]
QueryHandler = Callable[[bytes], bytes]


class TransportError(RuntimeError):
    """The transport cannot do what was asked (closed, no reply, cannot connect)."""


class Interrupted(Exception):
    """Raised by a process's signal handler to end a blocking wait of ``pump`` at once (see
    ``blocked``): a SIGTERM is served within the wait's signal check, whatever else has failed."""


# Whether this process's main thread is inside a blocking wait that a signal handler may end by
# raising Interrupted (set only around such a wait, by the transport that waits).
blocked = [False]


class Closeable(ABC):
    @abstractmethod
    def close(self) -> None: ...


class Transport(ABC):
    """What a role may do with the network. Keys are full keys, including the run prefix.

    The drive contract, the same for every implementation: handlers run only inside ``pump``,
    on the thread that calls it, one at a time; a role's loop calls ``pump`` and nothing else
    runs its handlers. ``use_inbox`` names the role's frequent key expression, which an
    implementation may serve faster than the rest.
    """

    # Whether a liveliness token can vanish while its holder lives: true where tokens travel
    # through routers (a Zenoh client, or a peer with no listen endpoint), since a token goes
    # with the link to a router that dies, and comes back when its holder reconnects. The roles
    # then give a lost token ``token_grace`` seconds before they count its holder as gone.
    tokens_follow_links = False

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
    def use_inbox(self, inbox: str) -> None:
        """``inbox`` (ending in ``/**``) holds this role's frequent messages; call it before
        subscribing under it."""

    @abstractmethod
    def pump(self, timeout: float) -> int:
        """Run the handlers that are due on this thread, waiting up to ``timeout`` seconds for
        one if none is; return how many ran."""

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
