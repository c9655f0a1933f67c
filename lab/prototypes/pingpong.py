"""Raw Zenoh round trip between two processes: the reference a cmarl round is measured against.

A pinger puts on ping/<n>, a ponger echoes on pong/<n>, both peers of one router, both in
fresh spawned processes. Prints round trips per second and microseconds per round trip.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

from lab.prototypes.common import peer_session


def ponger(endpoint, run, lease_ms):
    """Echo every ping from the role's own thread (a FIFO channel, as cmarl's roles read)."""
    import zenoh

    s = peer_session(endpoint, lease_ms)
    pub = s.declare_publisher(f"{run}/pong", congestion_control=zenoh.CongestionControl.BLOCK)
    sub = s.declare_subscriber(f"{run}/ping", zenoh.handlers.FifoChannel(1024))
    token = s.liveliness().declare_token(f"{run}/alive/ponger")  # after the subscription
    while True:
        payload = sub.recv().payload.to_bytes()
        if payload == b"stop":
            break
        pub.put(payload)
    token.undeclare()
    s.close()


def measure(endpoint: str, n: int = 5000, lease_ms: int = 2000) -> float:
    """Round trips per second between this process and a spawned ponger."""
    import zenoh

    run = f"pingpong{int(time.time() * 1000) % 100000}"
    ctx = mp.get_context("spawn")
    p = ctx.Process(target=ponger, args=(endpoint, run, lease_ms), daemon=True)
    p.start()
    s = peer_session(endpoint, lease_ms)
    try:
        alive = s.liveliness().declare_subscriber(f"{run}/alive/ponger",
                                                  zenoh.handlers.FifoChannel(16), history=True)
        alive.recv()  # the ponger is subscribed: no sleeps
        sub = s.declare_subscriber(f"{run}/pong", zenoh.handlers.FifoChannel(1024))
        pub = s.declare_publisher(f"{run}/ping", congestion_control=zenoh.CongestionControl.BLOCK)
        # warm up until a reply comes back (the subscription has spread)
        while True:
            pub.put(b"warm")
            if sub.try_recv() is not None:
                break
            time.sleep(0.01)
        while sub.try_recv() is not None:
            pass
        payload = b"x" * 64
        t0 = time.perf_counter()
        for _ in range(n):
            pub.put(payload)
            sub.recv()
        rate = n / (time.perf_counter() - t0)
        pub.put(b"stop")
    finally:
        s.close()
        p.join(timeout=5)
        if p.is_alive():
            p.kill()
            p.join()
    return rate


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--connect", help="router endpoint (default: start one here)")
    ap.add_argument("-n", type=int, default=5000)
    args = ap.parse_args(argv)
    from lab.prototypes.common import router

    with router(args.connect) as endpoint:
        rate = measure(endpoint, args.n)
    print(f"raw Zenoh round trip: {rate:,.0f} round trips/s ({1e6 / rate:.0f} us each)")


if __name__ == "__main__":
    main()
