"""One test suite over both Transport implementations: loopback and Zenoh."""

from __future__ import annotations

import subprocess
import sys
import uuid

import pytest

from runtime.loopback import LoopbackBus, LoopbackTransport
from runtime.transport import TransportError, key_matches

from zhelpers import REPO, zenoh_transport


class Net:
    """Two or more transports of one kind, and a way to let them deliver."""

    def __init__(self, kind: str, router_endpoint: str | None):
        self.kind = kind
        self.bus = LoopbackBus() if kind == "loopback" else None
        self.endpoint = router_endpoint
        self.opened = []
        self.prefix = f"t{uuid.uuid4().hex[:8]}"

    def transport(self, inbox: str | None = None):
        if self.kind == "loopback":
            t = LoopbackTransport(self.bus)
        else:
            t = zenoh_transport(self.endpoint, inbox=inbox)
        self.opened.append(t)
        return t

    def until(self, predicate, what: str, timeout: float = 15.0) -> None:
        if self.kind == "loopback":
            self.bus.run()
            assert predicate(), f"loopback delivered everything but not {what}"
            return
        import time

        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            for t in self.opened:
                t.pump(0.02) if t._hot is None else _pump_nowait(t)

    def ready(self, publisher, subscriber, name: str) -> None:
        """The subscriber declares a token after its subscriptions; wait until the publisher
        sees it (liveliness, not a sleep)."""
        seen = []
        publisher.watch_liveliness(f"{self.prefix}/ready/{name}", lambda k, alive: seen.append(alive))
        subscriber.declare_token(f"{self.prefix}/ready/{name}")
        self.until(lambda: True in seen, f"the {name} token")

    def close(self):
        for t in self.opened:
            t.close()


def _pump_nowait(t):
    # a transport with an inbox blocks in pump until a sample or its ticker's wake-up
    t.pump(0.02)


@pytest.fixture(params=["loopback", "zenoh"])
def net(request):
    endpoint = request.getfixturevalue("router") if request.param == "zenoh" else None
    n = Net(request.param, endpoint)
    yield n
    n.close()


def test_key_expressions():
    assert key_matches("a/*/c", "a/b/c")
    assert not key_matches("a/*/c", "a/b/x/c")
    assert key_matches("a/**", "a/b/x/c")
    assert key_matches("a/**", "a")
    assert key_matches("a/**/c", "a/c")
    assert not key_matches("a/b", "a/b/c")


def test_put_reaches_matching_subscribers_only(net):
    a, b = net.transport(), net.transport()
    got, other = [], []
    b.subscribe(f"{net.prefix}/x/*", lambda k, p: got.append((k, p)))
    b.subscribe(f"{net.prefix}/y/**", lambda k, p: other.append((k, p)))
    net.ready(a, b, "sub")
    payload = bytes(range(256)) * 3
    a.put(f"{net.prefix}/x/1", payload)
    a.put(f"{net.prefix}/z/1", b"nobody")
    a.put(f"{net.prefix}/x/2", b"")
    net.until(lambda: len(got) == 2, "two samples")
    assert got == [(f"{net.prefix}/x/1", payload), (f"{net.prefix}/x/2", b"")]
    assert other == []


def test_inbox_channel_and_callbacks_together(net):
    """Zenoh's hot inbox (one channel) and ordinary callbacks deliver side by side."""
    a = net.transport()
    b = net.transport(inbox=f"{net.prefix}/in/**") if net.kind == "zenoh" else net.transport()
    hot, cold = [], []
    b.subscribe(f"{net.prefix}/in/obs", lambda k, p: hot.append(p))
    b.subscribe(f"{net.prefix}/other", lambda k, p: cold.append(p))
    net.ready(a, b, "inbox")
    for i in range(50):
        a.put(f"{net.prefix}/in/obs", i.to_bytes(2, "big"))
        if i % 10 == 0:
            a.put(f"{net.prefix}/other", b"c%d" % i)
    net.until(lambda: len(hot) == 50 and len(cold) == 5, "all samples")
    assert [int.from_bytes(p, "big") for p in hot] == list(range(50))
    assert cold == [b"c0", b"c10", b"c20", b"c30", b"c40"]


def test_order_is_kept_per_key(net):
    a, b = net.transport(), net.transport()
    got = []
    b.subscribe(f"{net.prefix}/seq", lambda k, p: got.append(int(p)))
    net.ready(a, b, "seq")
    for i in range(2000):
        a.put(f"{net.prefix}/seq", str(i).encode())
    net.until(lambda: len(got) == 2000, "2000 samples")
    assert got == list(range(2000))


def test_liveliness_history_join_and_leave(net):
    a, b = net.transport(), net.transport()
    early = b.declare_token(f"{net.prefix}/alive/agent/1")
    events = []
    a.watch_liveliness(f"{net.prefix}/alive/agent/*", lambda k, alive: events.append((k, alive)))
    net.until(lambda: (f"{net.prefix}/alive/agent/1", True) in events, "the existing token")
    late = b.declare_token(f"{net.prefix}/alive/agent/2")
    net.until(lambda: (f"{net.prefix}/alive/agent/2", True) in events, "the new token")
    early.close()
    net.until(lambda: (f"{net.prefix}/alive/agent/1", False) in events, "the token's end")
    assert (f"{net.prefix}/alive/agent/2", False) not in events
    late.close()


def test_query_and_reply(net):
    a, b = net.transport(), net.transport()
    b.serve(f"{net.prefix}/join", lambda req: b"granted:" + req)
    net.ready(a, b, "queryable")
    if net.kind == "zenoh":
        # the queryable runs on b's loop: answer from a helper thread that pumps b
        import threading

        stop = threading.Event()
        th = threading.Thread(target=lambda: [b.pump(0.02) for _ in iter(stop.is_set, True)])
        th.start()
        try:
            assert a.query(f"{net.prefix}/join", b"7", timeout=5.0) == b"granted:7"
        finally:
            stop.set()
            th.join()
    else:
        assert a.query(f"{net.prefix}/join", b"7", timeout=5.0) == b"granted:7"
    with pytest.raises(TransportError):
        a.query(f"{net.prefix}/nobody", b"", timeout=1.0)


def test_closed_subscription_gets_nothing_more(net):
    a, b = net.transport(), net.transport()
    got = []
    sub = b.subscribe(f"{net.prefix}/c", lambda k, p: got.append(p))
    net.ready(a, b, "c")
    a.put(f"{net.prefix}/c", b"1")
    net.until(lambda: got == [b"1"], "the first sample")
    sub.close()
    marker = []
    b.subscribe(f"{net.prefix}/d", lambda k, p: marker.append(p))
    net.ready(a, b, "d")
    a.put(f"{net.prefix}/c", b"2")
    a.put(f"{net.prefix}/d", b"after")  # sent after: once it is in, "2" had its chance
    net.until(lambda: marker == [b"after"], "the marker")
    assert got == [b"1"]


def test_close_is_idempotent_and_final(net):
    t = net.transport()
    t.close()
    t.close()
    with pytest.raises(TransportError):
        t.put(f"{net.prefix}/x", b"")


def test_await_subscribers_names_the_keys_nobody_listens_to_and_then_none(net):
    a, b = net.transport(), net.transport()
    key, lonely = f"{net.prefix}/x/1", f"{net.prefix}/nobody/1"
    assert a.await_subscribers([key, lonely], 0.3) == [key, lonely]
    got = []
    b.subscribe(f"{net.prefix}/x/*", lambda k, p: got.append(p))
    # no token, no sleep: the wait itself is what tells a put will arrive
    assert a.await_subscribers([key], 15.0) == []
    a.put(key, b"first")
    net.until(lambda: got == [b"first"], "the first put after the wait")
    assert a.await_subscribers([lonely], 0.2) == [lonely]


def test_tokens_follow_links_for_clients_and_peers_that_listen_nowhere():
    """A role's grace on lost tokens hangs on this: true only where every link of the session
    goes through a router."""
    import zenoh

    from runtime.zenoh_transport import make_config, tokens_follow_links

    router = ["tcp/127.0.0.1:7447"]
    assert tokens_follow_links(make_config("client", router, [], 2000))
    assert tokens_follow_links(make_config("peer", router, [], 2000))
    assert not tokens_follow_links(make_config("peer", router, ["tcp/127.0.0.1:0"], 2000))
    assert not tokens_follow_links(zenoh.Config())  # Zenoh's default: a peer that listens


def test_a_login_is_refused_after_three_failures_at_a_listening_endpoint(monkeypatch):
    """Three attempts that fail while the endpoint accepts TCP: the router is up and refuses
    us. A probe with no answer (a loaded machine) neither counts nor clears them; an endpoint
    that never answers is a timeout that says how many attempts there were."""
    import runtime.zenoh_transport as zt

    def fails(conf):
        raise RuntimeError("Timeout!")

    monkeypatch.setattr(zt.zenoh, "open", fails)
    probes = iter([True, False, True, False, True])
    monkeypatch.setattr(zt, "_accepts_tcp", lambda endpoint: next(probes))
    with pytest.raises(TransportError, match="refused this session"):
        zt.open_session(None, retry_for=60.0, endpoint="tls/127.0.0.1:1")
    assert next(probes, "all probed") == "all probed"  # the fifth attempt was the third refusal

    monkeypatch.setattr(zt, "_accepts_tcp", lambda endpoint: False)
    with pytest.raises(TransportError, match=r"\(\d+ attempts in .* s, 0 of them at an "
                                             r"endpoint that accepts TCP\): Timeout!"):
        zt.open_session(None, retry_for=0.3, endpoint="tls/127.0.0.1:1")


# -- bounded waits --------------------------------------------------------------------------------

_WAIT_SCRIPT = r"""
import os, signal, sys, threading, time
from runtime.shell import install_signals
from runtime.zenoh_transport import ZenohTransport, make_config

flag = {}
install_signals(flag)
t = ZenohTransport.open(make_config("peer", [sys.argv[1]], [], 2000), inbox="bounded/t/**")
t._ticker_stop.set()  # the ticker, which bounds pump's wait, stops for good
t._ticker.join()
case = sys.argv[2]
if case == "dead-ticker":  # and the one that would replace it never wakes: a broken waker
    class Broken:
        def put(self, payload):
            raise RuntimeError("the waker is broken")
    t._ticker_stop.clear()
    t._waker = Broken()
    t._ticker = threading.Thread(target=lambda: None)  # dead: pump starts a real one again
start = time.monotonic()
threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGTERM)).start()
pumps = 0
while not flag.get("stop"):
    t.pump(0.05)
    pumps += 1
print(f"stopped {flag['stop']} after {time.monotonic() - start:.2f} s, {pumps} pumps", flush=True)
t.close()
"""


@pytest.mark.parametrize("case", ["stopped-ticker", "dead-ticker"])
def test_a_pump_whose_ticker_fails_still_ends_on_sigterm(router, case):
    """runtime/zenoh_transport.ZenohTransport.pump: with no wake-up to end its inbox wait (the
    ticker stopped; or dead and its waker broken) and no message coming, a SIGTERM still ends
    the wait, and the role's loop sees its stop flag within the signal check's bound."""
    proc = subprocess.Popen([sys.executable, "-c", _WAIT_SCRIPT, router, case],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    took = float(out.split(" after ")[1].split(" s")[0])
    assert out.startswith("stopped SIGTERM") and took < 3.0, out
    if case == "dead-ticker":  # found dead and started again, said once
        assert err.count("ticker thread died; started again") == 1
