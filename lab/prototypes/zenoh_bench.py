"""Speed of the multi-process runtime against the loopback run, the raw Zenoh round trip and
the bare lockstep prototype (lab/prototypes/lockstep.py: cmarl's message pattern without cmarl's
runtime, with and without its learning code), measured in one script on one machine at one
time:

    python3 -m lab.prototypes.zenoh_bench [--agents 5] [--steps 4000]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", type=int, default=5)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--preset", default="paper")
    args = ap.parse_args(argv)
    from runtime.config import ConfigError

    try:
        return _bench(args)
    except (ConfigError, RuntimeError) as exc:  # a bad setting, or a run that failed
        print(f"zenoh_bench: {exc}", file=sys.stderr)
        return 1


def _bench(args) -> int:
    from lab.bench import measure_zenoh, raw_round_trip
    from runtime.config import load_config
    from cmarl.loopback_run import run_loopback

    cfg = load_config(args.preset, None, {"agents": args.agents, "steps": args.steps,
                                          "transport": "loopback"})  # refuses bad settings first

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, {time.strftime('%Y-%m-%d %H:%M')}")
    rtt = raw_round_trip()
    print(f"raw Zenoh round trip (2 processes, peers via a router): {rtt:,.0f}/s = "
          f"{1e6 / rtt:.0f} us")
    from lab.prototypes.common import router
    from lab.prototypes.lockstep import measure as lockstep

    if args.agents < 2:
        print("bare lockstep prototype: needs at least 2 agents (skipped)")
    else:
        with router() as endpoint:
            for learn, what in ((False, "no work"), (True, "cmarl's learning code, no runtime")):
                p = lockstep(endpoint, args.agents, args.steps,
                             degree=min(2, args.agents - 1), learn=learn)
                print(f"bare lockstep prototype, {args.agents} agents, {what}: "
                      f"{p['rounds_per_s']:,.0f} rounds/s; CPU a round: environment "
                      f"{p['env_us']:.0f} us, one agent {p['agent_us']:.0f} us")
    with tempfile.TemporaryDirectory() as out:
        loop = run_loopback(cfg, out, quiet=True)["steps_per_s"]
    print(f"loopback, {args.agents} agents in one process: {loop:,.0f} rounds/s")
    z = measure_zenoh(args.agents, args.steps, args.preset)
    per_round_us = 1e6 / z["rounds_per_s"]
    print(f"zenoh, {z['processes']} processes ({args.agents} agents): "
          f"{z['rounds_per_s']:,.0f} rounds/s = {per_round_us:.0f} us a round = "
          f"{per_round_us * rtt / 1e6:.1f} raw round trips")
    print(f"  CPU of all processes per round (start-up included): "
          f"{z['cpu_ms_per_round_all_processes']:.2f} ms; peak memory of one process "
          f"{z['peak_rss_mb_per_process']:.0f} MB")
    if z["steal_share"] is not None:
        print(f"  of the machine's CPU time during the run: {100 * z['steal_share']:.0f}% "
              f"stolen by the hypervisor, {100 * z['idle_share']:.0f}% idle")
    print(f"  target 1000 rounds/s: {'met' if z['rounds_per_s'] >= 1000 else 'NOT met'}; "
          f"target <= 5 round trips a round: "
          f"{'met' if per_round_us * rtt / 1e6 <= 5 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
