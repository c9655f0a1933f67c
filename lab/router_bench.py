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

import os
import sys

from .bench import comparison_args, interleaved, measure_zenoh

MODES = ("peer-1", "peer-2", "client-1", "client-2")


def measure(mode: str, agents: int, steps: int) -> dict:
    zenoh_mode, routers = mode.split("-")
    before = os.environ.get("CMARL_ZENOH_MODE")
    os.environ["CMARL_ZENOH_MODE"] = zenoh_mode  # the launcher and every child read it
    try:
        return measure_zenoh(agents, steps, routers=int(routers))
    finally:
        if before is None:
            del os.environ["CMARL_ZENOH_MODE"]
        else:
            os.environ["CMARL_ZENOH_MODE"] = before


def main(argv=None) -> int:
    args = comparison_args("lab.router_bench", __doc__, argv)
    if args is None:
        return 2
    interleaved(MODES, measure, args.agents, args.steps, args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
