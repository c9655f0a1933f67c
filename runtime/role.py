"""What every role process has in common: its transport, its keys, its log, its drop counters.

A role is an event handler: the transport (or the process shell) calls its ``on_*`` methods, one
at a time, and the role answers by putting bytes on the transport. ``poll(now)`` gives it the
clock for deadlines; nothing in a fault-free run depends on it.
"""

from __future__ import annotations

import sys
from collections import Counter, deque

from runtime.keys import Keys
from runtime.messages import MessageError, Stop, decode
from runtime.transport import Transport


class Role:
    name = "role"

    def __init__(self, transport: Transport, keys: Keys, log=None):
        self.transport = transport
        self.keys = keys
        self.dropped: Counter = Counter()  # reason -> messages refused
        self.finished = False
        self.stopped = False  # a Stop message arrived (finished may also mean: work done)
        self.failed: str | None = None  # why the role gave up (its process exits non-zero)
        self._log = log if log is not None else _stderr_log
        self._handles: list = []  # what start() declared on the transport, closed by close()

    def log(self, text: str) -> None:
        self._log(f"[{self.name}] {text}")

    def drop(self, reason: str, detail: str = "") -> None:
        """Count a refused message; log the first of each kind only (a flood must not flood)."""
        self.dropped[reason] += 1
        if self.dropped[reason] == 1:
            self.log(f"dropped a message: {reason}{': ' + detail if detail else ''} "
                     f"(further ones of this kind are counted, not logged)")

    def decode(self, payload: bytes, expected):
        """Decode or count-and-drop: returns None for anything invalid."""
        try:
            return decode(payload, expected)
        except MessageError as exc:
            self.drop("invalid message", str(exc))
            return None

    def fail(self, reason: str) -> None:
        """Give up for good: the role's loop ends and its process exits with an error."""
        self.log(reason)
        self.failed = reason
        self.finished = True

    def poll(self, now: float) -> None:
        """Deadlines; the default role has none."""

    def on_stop(self, key: str, payload: bytes) -> None:
        """The explicit stop message ends the role's loop."""
        if self.decode(payload, Stop) is not None:
            self.stopped = self.finished = True

    def close(self) -> None:
        """Release what the role declared on the transport."""
        for h in reversed(self._handles):
            h.close()
        self._handles = []


RESEND_EVERY = 0.25  # seconds between sends again to a holder whose token came back


class Resend:
    """The last ``keep`` payloads put on one key, oldest first, to put again when what they
    were sent to may have missed them (its token went and came back, or it was restarted and
    resumed from a checkpoint). ``sent`` counts every put ever made through it."""

    def __init__(self, key: str, keep: int):
        self.key = key
        self.kept: deque = deque(maxlen=keep)
        self.sent = 0

    def put(self, transport: Transport, payload: bytes) -> None:
        self.kept.append(payload)
        self.sent += 1
        transport.put(self.key, payload)

    def again(self, transport: Transport, count: int | None = None) -> None:
        """Put the last ``count`` kept payloads again (all of them by default), in order."""
        kept = list(self.kept)
        for payload in kept[max(0, len(kept) - (len(kept) if count is None else count)):]:
            transport.put(self.key, payload)


class TokenGrace:
    """Lost liveliness tokens that may yet come back (``Transport.tokens_follow_links``).

    A role calls ``hold(who, now)`` when a token goes: False means it counts as gone now (no
    grace: peers, or the loopback bus); True means wait. ``back(who, now)`` when it appears:
    True if it had been held, so its holder never left, and what was sent to it meanwhile may
    be lost: the role sends it again at once, and again whenever ``due(now)`` names it, every
    RESEND_EVERY seconds for a grace period. A link's first moments after a failover can lose
    a put too (a route or a subscriber not known yet), and a duplicate costs the receiver one
    refused message. ``expired(now)`` lists those held longer than the grace: gone.
    """

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.since: dict = {}
        self.resend: dict = {}  # who -> (until, next send again)

    @classmethod
    def of(cls, cfg, transport: Transport) -> "TokenGrace":
        return cls(cfg.token_grace if transport.tokens_follow_links else 0.0)

    def hold(self, who, now: float) -> bool:
        if self.seconds <= 0:
            return False
        self.since.setdefault(who, now)
        self.resend.pop(who, None)
        return True

    def back(self, who, now: float) -> bool:
        if self.since.pop(who, None) is None:
            return False
        self.again(who, now)
        return True

    def again(self, who, now: float) -> None:
        """Name ``who`` in ``due`` for a grace period from now."""
        if self.seconds > 0:
            self.resend[who] = (now + self.seconds, now + RESEND_EVERY)

    def settle(self, who) -> None:
        """Nothing more to send ``who`` again (it has answered)."""
        self.resend.pop(who, None)

    def due(self, now: float) -> list:
        if not self.resend:
            return []
        out = []
        for who, (until, at) in list(self.resend.items()):
            if now >= until:
                del self.resend[who]
            elif now >= at:
                self.resend[who] = (until, now + RESEND_EVERY)
                out.append(who)
        return out

    def expired(self, now: float) -> list:
        if not self.since:
            return []
        gone = [w for w, t in self.since.items() if now - t > self.seconds]
        for w in gone:
            del self.since[w]
        return gone


def _stderr_log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)
