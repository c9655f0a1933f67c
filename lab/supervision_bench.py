"""What the environment's and the topology's checkpoints cost, in one run of this script:

    python3 -m lab.supervision_bench [--agents 5] [--steps 3000] [--repeats 3]

The same `cmarl run` twice, interleaved (A B A B ...) so that a drift of the machine's speed
falls on both alike:
  without  the environment and the topology keep no checkpoint (their loss ends the run);
  with     the default: the environment saves where the game stands every step, the topology
           before every batch of weights, and the launcher restarts either from its file.
The launcher polls each child's exit status in both; only "with" restarts the environment and
the topology. It also times the environment's save alone: one JSON line appended, no fsync.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

from .bench import compare, measure_zenoh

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
    code = compare("lab.supervision_bench", __doc__, MODES, lambda mode, agents, steps:
                   measure_zenoh(agents, steps, role_checkpoints=mode == "with"), argv)
    if code == 0:
        print(f"one environment checkpoint: {save_cost_us():.1f} us")
    return code


if __name__ == "__main__":
    sys.exit(main())
