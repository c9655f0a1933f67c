"""`cmarl router`: a Zenoh router, the rendezvous point of a run."""

from __future__ import annotations

import os
import sys
import time

import zenoh

from runtime.keys import Keys
from runtime.messages import MessageError, Stop, decode
from runtime.shell import Health, install_signals, parent_to_watch
from runtime.zenoh_transport import make_config, unlinger_zenoh_sockets


def main(args) -> int:
    flag: dict = {}
    install_signals(flag)
    if args.exit_on_stop and not args.run:
        print("cmarl router: --exit-on-stop needs --run", file=sys.stderr)
        return 2
    # a config file's own listen endpoints stand unless --listen names others
    listen = args.listen or (None if args.zenoh_config else ["tcp/127.0.0.1:7447"])
    zenoh.try_init_log_from_env()  # RUST_LOG, e.g. zenoh::net::routing::interceptor=trace
    conf = make_config("router", args.connect, listen, args.lease_ms, args.zenoh_config)
    try:
        session = zenoh.open(conf)
        unlinger_zenoh_sockets()
    except Exception as exc:
        print(f"cmarl router: cannot listen on {', '.join(listen) if listen else args.zenoh_config}: {exc}", file=sys.stderr)
        return 1
    with session:
        if args.exit_on_stop:
            # a deployment whose router is its own service (compose) ends with the run: once
            # every role has its Stop, nothing is left for the router to carry
            def on_stop(sample):
                try:
                    decode(sample.payload.to_bytes(), Stop)
                except MessageError:
                    return
                flag.setdefault("stop", "the run's Stop")

            session.declare_subscriber(Keys(args.run).stop, on_stop)
        print(f"cmarl router: ready on {', '.join(listen) if listen else args.zenoh_config}", flush=True)
        health = Health()
        parent, watch = parent_to_watch(True)
        while not flag.get("stop"):
            time.sleep(0.2)  # the router works on Zenoh's threads; this thread waits for a signal
            health.beat()
            if watch and os.getppid() != parent:
                break  # the launcher that started us is gone: do not hold the port forever
    return 0
