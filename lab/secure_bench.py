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

import sys

from .bench import compare, measure_zenoh, zenoh_mode

MODES = ("peers", "clients", "secure")


def measure(mode: str, agents: int, steps: int) -> dict:
    with zenoh_mode("client" if mode == "clients" else "peer"):
        return measure_zenoh(agents, steps, secure=mode == "secure")


def main(argv=None) -> int:
    return compare("lab.secure_bench", __doc__, MODES, measure, argv)


if __name__ == "__main__":
    sys.exit(main())
