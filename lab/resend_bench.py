"""How long an agent's resend of its kept reports holds its thread, into a slow recorder.

An agent keeps up to ``reports_kept`` reports (at most 20,000) and puts them all again when the
recorder's token comes back (agent/role.py). Puts are reliable with BLOCK congestion control: a
recorder that drains slower than they come could hold the agent's thread for the whole burst.
This puts K kept reports (Cournot's size, a policy table every 50th) from this process to a
subscriber process that sleeps D ms per report, through a router, and prints how long the
resend held the putting thread, and (unless --no-drain) how long the subscriber took.

    python3 -m lab.resend_bench --reports 20000 --delay-ms 10
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

KEY = "bench/resend/report"

SUBSCRIBER = """
import sys, time
from runtime.zenoh_transport import ZenohTransport, make_config
endpoint, want, delay = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]) / 1000
t = ZenohTransport.open(make_config("peer", [endpoint], ["tcp/127.0.0.1:0"]))
got = [0]
def on(key, payload):
    got[0] += 1
    time.sleep(delay)
t.subscribe(%r, on)
print("ready", flush=True)
while got[0] < want:
    t.pump(0.05)
print("drained", flush=True)
""" % KEY


def main(argv=None) -> int:
    import numpy as np

    from cmarl.launcher import free_port, start_router, stop_process
    from runtime.messages import Report
    from runtime.role import Resend
    from runtime.zenoh_transport import ZenohTransport, make_config

    p = argparse.ArgumentParser(prog="python3 -m lab.resend_bench", description=__doc__)
    p.add_argument("--reports", type=int, default=20000, metavar="K")
    p.add_argument("--delay-ms", type=float, default=10.0, metavar="D")
    p.add_argument("--no-drain", action="store_true", help="do not wait for the subscriber")
    args = p.parse_args(argv)
    if not 1 <= args.reports <= 20000 or not 0 <= args.delay_ms <= 1000:
        print("lab.resend_bench: --reports must lie in 1..20000 and --delay-ms in 0..1000",
              file=sys.stderr)
        return 2
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(endpoint)
    slow = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, str(args.reports),
                             str(args.delay_ms)], stdout=subprocess.PIPE)
    t = None
    try:
        if not slow.stdout.readline().startswith(b"ready"):
            print("lab.resend_bench: the subscriber did not start", file=sys.stderr)
            return 1
        t = ZenohTransport.open(make_config("peer", [endpoint], ["tcp/127.0.0.1:0"]))
        if t.await_subscribers([KEY], 30.0):
            print("lab.resend_bench: the subscriber is not reachable", file=sys.stderr)
            return 1
        plain = Report(10, 1, np.ones(1), np.ones(40), None, 10, 5, None).encode()
        evaluated = Report(500, 1, np.ones(1), np.ones(40), np.ones(50), 10, 5, None).encode()
        kept = Resend(KEY, args.reports)
        for i in range(args.reports):
            kept.kept.append(evaluated if i % 50 == 0 else plain)
        started = time.perf_counter()
        kept.again(t)
        held = time.perf_counter() - started
        print(f"{args.reports} reports ({len(plain)} B, {len(evaluated)} B every 50th) into a "
              f"subscriber taking {args.delay_ms:g} ms each: the resend held the thread "
              f"{held * 1000:.1f} ms", flush=True)
        if not args.no_drain:
            slow.stdout.readline()
            print(f"the subscriber had them all after {time.perf_counter() - started:.1f} s")
    finally:
        if t is not None:
            t.close()
        stop_process(slow)
        stop_process(router)
    return 0


if __name__ == "__main__":
    sys.exit(main())
