"""`cmarl router`: a Zenoh router, the rendezvous point of a run."""

from __future__ import annotations

import os
import sys
import time

import zenoh

from runtime.shell import Health, install_signals, parent_to_watch
from runtime.zenoh_transport import make_config


def main(args) -> int:
    flag: dict = {}
    install_signals(flag)
    listen = args.listen or ["tcp/127.0.0.1:7447"]
    zenoh.try_init_log_from_env()  # RUST_LOG, e.g. zenoh::net::routing::interceptor=trace
    conf = make_config("router", None, listen, args.lease_ms, args.zenoh_config)
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        print(f"cmarl router: cannot listen on {', '.join(listen)}: {exc}", file=sys.stderr)
        return 1
    with session:
        print(f"cmarl router: ready on {', '.join(listen)}", flush=True)
        health = Health()
        parent, watch = parent_to_watch(True)
        while not flag.get("stop"):
            time.sleep(0.2)  # the router works on Zenoh's threads; this thread waits for a signal
            health.beat()
            if watch and os.getppid() != parent:
                break  # the launcher that started us is gone: do not hold the port forever
    return 0
