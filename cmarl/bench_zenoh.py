"""Figures of the multi-process runtime: rounds per second of `cmarl run --transport zenoh`,
CPU per round of all its processes, peak memory per process; and the raw Zenoh round trip
between two processes as the reference. Used by bench/zenoh_bench.py and `cmarl bench`."""

from __future__ import annotations

import os
import resource
import tempfile


def cpu_times() -> dict | None:
    """Machine-wide CPU seconds by kind from /proc/stat (Linux), or None: the busy and the
    stolen time during a measurement say how much of the machine the run really had."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu" or len(fields) < 9:
        return None
    tick = os.sysconf("SC_CLK_TCK")
    user, nice, system, idle, iowait, irq, softirq, steal = (int(v) / tick for v in fields[1:9])
    return {"busy": user + nice + system + irq + softirq, "idle": idle + iowait, "steal": steal}


def share(before: dict | None, after: dict | None, kind: str) -> float | None:
    """Fraction of all CPU time between two cpu_times() spent as ``kind``."""
    if before is None or after is None:
        return None
    total = sum(after[k] - before[k] for k in after)
    return (after[kind] - before[kind]) / total if total > 0 else None


def measure(n_agents: int = 5, steps: int = 4000, preset: str = "paper", **overrides) -> dict:
    """One multi-process run on this machine; CPU and memory from the reaped children."""
    from .config import load_config
    from .launcher import run_zenoh

    over = {"agents": n_agents, "steps": steps, "transport": "zenoh",
            "eval_every": max(steps, 10), "log_every": 10, **overrides}
    cfg = load_config(preset, None, over)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    machine_before = cpu_times()
    with tempfile.TemporaryDirectory(prefix="cmarl-bench-") as out:
        s = run_zenoh(cfg, out, quiet=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    machine_after = cpu_times()
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {
        "agents": n_agents,
        "steps": steps,
        "rounds_per_s": s["steps_per_s"],
        "wall_s": s["wall_s"],
        # start-up (imports, sessions) included: an upper bound on the per-round cost
        "cpu_ms_per_round_all_processes": 1e3 * cpu / steps,
        "peak_rss_mb_per_process": after.ru_maxrss / 1024.0,
        "processes": n_agents + 3,
        # of the machine's CPU time during the run: stolen by the hypervisor (a VM's noisy
        # neighbours) and left idle; None where /proc/stat does not exist
        "steal_share": share(machine_before, machine_after, "steal"),
        "idle_share": share(machine_before, machine_after, "idle"),
    }


def raw_round_trip(n: int = 5000) -> float:
    """Raw Zenoh round trips per second between this process and a spawned ponger."""
    import sys

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if repo not in sys.path:
        sys.path.insert(0, repo)
    from bench.common import router
    from bench.pingpong import measure as pingpong

    with router() as endpoint:
        return pingpong(endpoint, n)
