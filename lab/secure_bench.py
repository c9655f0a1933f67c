"""Rounds/s of a secure run against the default, in one run of this script:

    python3 -m lab.secure_bench [--agents 5] [--steps 3000] [--repeats 3]

Three ways to run the same experiment, interleaved (A B C A B C ...) so that a drift of the
machine's speed falls on all three alike:
  peers    the default: every role a Zenoh peer, gossip sent peer to peer;
  clients  every role a client of the router (CMARL_ZENOH_MODE=client): every message makes
           two hops, through the router, over plain TCP;
  secure   `cmarl run --secure`: clients over mutual TLS with usrpwd logins, through a router
           that checks every message against the run's access control.
Each figure is the median over the repeats; CPU is that of all the run's processes per round
(start-up included).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

from .bench import measure_zenoh

MODES = ("peers", "clients", "secure")


def measure(mode: str, agents: int, steps: int) -> dict:
    old = os.environ.get("CMARL_ZENOH_MODE")
    if mode == "clients":
        os.environ["CMARL_ZENOH_MODE"] = "client"  # read by every child the launcher starts
    try:
        return measure_zenoh(agents, steps, secure=mode == "secure")
    finally:
        if old is None:
            os.environ.pop("CMARL_ZENOH_MODE", None)
        else:
            os.environ["CMARL_ZENOH_MODE"] = old


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m lab.secure_bench", description=__doc__)
    p.add_argument("--agents", type=int, default=5)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    if args.agents < 1 or args.steps < 10 or args.repeats < 1:
        print("secure_bench: --agents >= 1, --steps >= 10, --repeats >= 1", file=sys.stderr)
        return 2
    got = {m: [] for m in MODES}
    for r in range(args.repeats):
        for mode in MODES:
            res = measure(mode, args.agents, args.steps)
            got[mode].append(res)
            print(f"repeat {r + 1} {mode:8s} {res['rounds_per_s']:7.1f} rounds/s  "
                  f"{res['cpu_ms_per_round_all_processes']:6.2f} ms CPU/round", flush=True)
    base = statistics.median(x["rounds_per_s"] for x in got["peers"])
    print(f"\n{args.agents} agents, {args.steps} rounds, paper preset, median of "
          f"{args.repeats}, load average {os.getloadavg()[0]:.2f}")
    print(f"{'mode':8s} {'rounds/s':>9s} {'vs peers':>9s} {'CPU ms/round':>13s}")
    for mode in MODES:
        rps = statistics.median(x["rounds_per_s"] for x in got[mode])
        cpu = statistics.median(x["cpu_ms_per_round_all_processes"] for x in got[mode])
        print(f"{mode:8s} {rps:9.1f} {rps / base:9.2f} {cpu:13.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
