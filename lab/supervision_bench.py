"""What the environment's and the topology's checkpoints cost, in one run of this script:

    python3 -m lab.supervision_bench [--agents 5] [--steps 3000] [--repeats 3]

The same `cmarl run` twice, interleaved (A B A B ...) so that a drift of the machine's speed
falls on both alike:
  without  the environment and the topology keep no checkpoint (their loss ends the run);
  with     the default: the environment saves where the game stands every step, the topology
           before every batch of weights, and the launcher restarts either from its file.
The launcher's supervision (a poll of each child's exit status per loop) is in both. It also
times the environment's save alone: one JSON document replaced by rename, no fsync.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

from .bench import measure_zenoh

MODES = ("without", "with")


def save_cost_us(repeats: int = 2000) -> float:
    """Microseconds per checkpoint of a 5-agent environment, mid-game."""
    from environment import game_from_config
    from environment.server import EnvironmentServer
    from runtime.config import load_config
    from runtime.keys import Keys
    from runtime.loopback import LoopbackBus, LoopbackTransport

    cfg = load_config("paper", None, {})
    game = game_from_config(cfg)
    with tempfile.TemporaryDirectory(prefix="cmarl-bench-") as d:
        env = EnvironmentServer.from_config(cfg, game, LoopbackTransport(LoopbackBus()),
                                            Keys("bench"), checkpoint=os.path.join(d, "e.json"))
        env.market, env.s = list(range(cfg.agents)), 3
        members, actions = tuple(env.market), (1,) * cfg.agents
        s, costs, g = game.step(3, members, actions, env.rng)
        env.last = (members, actions, costs, g)
        started = time.perf_counter()
        for _ in range(repeats):
            env._save()
        return 1e6 * (time.perf_counter() - started) / repeats


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m lab.supervision_bench", description=__doc__)
    p.add_argument("--agents", type=int, default=5)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    if args.agents < 1 or args.steps < 10 or args.repeats < 1:
        print("supervision_bench: --agents >= 1, --steps >= 10, --repeats >= 1",
              file=sys.stderr)
        return 2
    got = {m: [] for m in MODES}
    for r in range(args.repeats):
        for mode in MODES:
            res = measure_zenoh(args.agents, args.steps, role_checkpoints=mode == "with")
            got[mode].append(res)
            print(f"repeat {r + 1} {mode:8s} {res['rounds_per_s']:7.1f} rounds/s  "
                  f"{res['cpu_ms_per_round_all_processes']:6.2f} ms CPU/round", flush=True)
    base = statistics.median(x["rounds_per_s"] for x in got["without"])
    print(f"\n{args.agents} agents, {args.steps} rounds, paper preset, median of "
          f"{args.repeats}, load average {os.getloadavg()[0]:.2f}")
    print(f"{'mode':8s} {'rounds/s':>9s} {'ratio':>6s} {'CPU ms/round':>13s}")
    for mode in MODES:
        rps = statistics.median(x["rounds_per_s"] for x in got[mode])
        cpu = statistics.median(x["cpu_ms_per_round_all_processes"] for x in got[mode])
        print(f"{mode:8s} {rps:9.1f} {rps / base:6.2f} {cpu:13.2f}")
    print(f"one environment checkpoint: {save_cost_us():.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
