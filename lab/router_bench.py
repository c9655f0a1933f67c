"""What meshed routers cost, in one run of this script:

    python3 -m lab.router_bench [--agents 5] [--steps 3000] [--repeats 3]

The same `cmarl run` four ways, interleaved (A B C D A B C D ...) so that a drift of the
machine's speed falls on all alike:
  peer-1    the default: peers that talk directly, one router to find each other by;
  peer-2    the same with `--routers 2`: two meshed routers, every role connected to both;
  client-1  CMARL_ZENOH_MODE=client: every message through the one router;
  client-2  client mode with two meshed routers: each role attached to one of them, half of
            the messages crossing both.
"""

from __future__ import annotations

import sys

from .bench import compare, measure_zenoh, zenoh_mode

MODES = ("peer-1", "peer-2", "client-1", "client-2")


def measure(mode: str, agents: int, steps: int) -> dict:
    kind, routers = mode.split("-")
    with zenoh_mode(kind):
        return measure_zenoh(agents, steps, routers=int(routers))


def main(argv=None) -> int:
    return compare("lab.router_bench", __doc__, MODES, measure, argv)


if __name__ == "__main__":
    sys.exit(main())
