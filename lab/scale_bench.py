"""Scale over Zenoh: `cmarl run` with N agents, each its own process, measured in its steady
state. For each N it prints rounds/s, agent-rounds/s, the CPU an agent-round costs (all
processes, and each kind of role) and peak resident memory, from /proc of every role's pid
between the rows at a quarter and at three quarters of the run: start-up (imports, sessions,
the first gossip) is left out, so that a figure that grows with N is a per-round cost.

    python3 -m lab.scale_bench [--sizes 5,10,20,50,100] [--seconds 40] [--mode auto|peer|client]
                               [--set KEY=VALUE] [--json FILE]

Each run is the `paper` preset with b from ``lab.bench.feasible_b`` (the game stays feasible at
every N) and the default topology (Erdos-Renyi, expected degree capped at ``mean_degree``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from runtime.config import ConfigError, parse_override

from .bench import bench_config, cpu_times, share

TICK = os.sysconf("SC_CLK_TCK")
ROLES = ("agent", "env", "topology", "recorder", "router")


def proc_sample(pid: int) -> tuple[float, float] | None:
    """(CPU seconds so far, peak resident MB) of a live process, or None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        with open(f"/proc/{pid}/status") as fh:
            hwm = next((int(ln.split()[1]) for ln in fh if ln.startswith("VmHWM:")), 0)
    except (OSError, StopIteration, IndexError, ValueError):
        return None
    return (int(fields[11]) + int(fields[12])) / TICK, hwm / 1024.0


def rows_written(path: str) -> int:
    try:
        with open(path, "rb") as fh:
            return max(0, fh.read().count(b"\n") - 1)
    except OSError:
        return 0


class Window:
    """CPU of every pid of ``pids`` (role name -> list of pids) between two calls of mark()."""

    def __init__(self, pids: dict[str, list[int]]):
        self.pids = pids
        self.marks: list[tuple[float, dict, dict]] = []

    def mark(self) -> None:
        cpu, mem = {}, {}
        for role, ps in self.pids.items():
            for pid in ps:
                s = proc_sample(pid)
                if s is not None:
                    cpu[pid], mem[pid] = s
        self.marks.append((time.monotonic(), cpu, mem))

    def per_role(self) -> tuple[float, dict[str, float], dict[str, float]]:
        """(seconds, CPU seconds by role, peak MB by role: the largest process of it)."""
        (t0, c0, _), (t1, c1, m1) = self.marks[0], self.marks[-1]
        cpu, mem = {}, {}
        for role, ps in self.pids.items():
            cpu[role] = sum(c1[p] - c0[p] for p in ps if p in c0 and p in c1)
            mem[role] = max((m1[p] for p in ps if p in m1), default=0.0)
        return t1 - t0, cpu, mem


def _pids(out_dir: str, launcher: int) -> dict[str, list[int]]:
    with open(os.path.join(out_dir, "processes.json")) as fh:
        procs = json.load(fh)
    pids: dict[str, list[int]] = {"recorder": [launcher]}  # the launcher records
    for p in procs:
        pids.setdefault(p["role"], []).append(int(p["pid"]))
    return pids


def steps_for(n: int, seconds: float, guess_rps: float) -> int:
    return max(200, int(seconds * guess_rps / 10) * 10)


def measure(n: int, seconds: float = 40.0, mode: str = "auto", extra: dict | None = None,
            guess_rps: float | None = None, timeout: float = 1800.0,
            faults: bool = False) -> dict:
    """One `cmarl run` of N agents over Zenoh; figures of its middle half. ``faults``: at the
    start of that half, agent 1 is killed (SIGKILL, by its pid) and a new agent started; the
    summary's events must then show agent 1's leave and the newcomer's join."""
    guess = guess_rps if guess_rps is not None else max(2.0, 600.0 / n)
    steps = steps_for(n, seconds, guess)
    cfg, _j, _lam = bench_config("paper", n, steps, {"log_every": 10, **(extra or {})})
    with tempfile.TemporaryDirectory(prefix="cmarl-scale-") as tmp:
        conf = os.path.join(tmp, "config.toml")
        with open(conf, "w") as fh:
            fh.write(cfg.as_toml())
        out = os.path.join(tmp, "run")
        env = dict(os.environ)
        if mode == "auto":
            from cmarl.launcher import zenoh_mode

            env.pop("CMARL_ZENOH_MODE", None)
            mode = zenoh_mode(cfg)  # what `cmarl run` chooses for N agents
        env["CMARL_ZENOH_MODE"] = mode
        argv = [sys.executable, "-m", "cmarl.cli", "run", "--config", conf, "--transport",
                "zenoh", "--out", out, "--quiet", "--print-ready", "--no-figures"]
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                                start_new_session=True)
        started = time.monotonic()
        joiner = None
        try:
            line = proc.stdout.readline().decode()
            if not line.startswith("cmarl: ready"):
                proc.wait(timeout=60)
                raise RuntimeError(f"N = {n}: the run did not start: "
                                   f"{proc.stderr.read().decode().strip()[-400:]}")
            ready = time.monotonic() - started
            fields = dict(kv.split("=", 1) for kv in line.split()[2:])
            pids = _pids(out, proc.pid)
            win = Window(pids)
            metrics = os.path.join(out, "metrics.csv")
            r0 = r1 = None
            machine = [None, None]
            while proc.poll() is None:
                rows = rows_written(metrics) * cfg.log_every
                if r0 is None and rows >= steps // 4:
                    win.mark()
                    r0, machine[0] = rows, cpu_times()
                    if faults:
                        joiner = _kill_and_add(pids["agent"][1], fields, env)
                elif r0 is not None and rows >= 3 * steps // 4:
                    win.mark()
                    r1, machine[1] = rows, cpu_times()
                    break
                if time.monotonic() - started > timeout:
                    raise RuntimeError(f"N = {n}: no end within {timeout:g} s")
                time.sleep(0.2)
            code = proc.wait(timeout=timeout)
            if code != 0 or r1 is None:
                raise RuntimeError(f"N = {n}: the run exited with {code}: "
                                   f"{proc.stderr.read().decode().strip()[-400:]}")
        finally:
            if joiner is not None and joiner.poll() is None:
                try:
                    joiner.wait(timeout=60)  # it ends with the run's Stop
                except subprocess.TimeoutExpired:
                    joiner.kill()
                    joiner.wait()
            if proc.poll() is None:
                os.killpg(proc.pid, 15)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, 9)
                    proc.wait()
        secs, cpu, mem = win.per_role()
        rounds = r1 - r0
        agent_rounds = rounds * n
        with open(os.path.join(out, "summary.json")) as fh:
            summary = json.load(fh)
    return {
        "agents": n, "mode": mode, "steps": steps, "start_s": round(ready, 1),
        "rounds_per_s": rounds / secs, "agent_rounds_per_s": agent_rounds / secs,
        "cpu_ms_per_agent_round": 1e3 * sum(cpu.values()) / agent_rounds,
        "cpu_ms_per_agent_round_by_role": {r: 1e3 * c / agent_rounds for r, c in cpu.items()},
        "peak_mb_by_role": mem,
        "steal_share": share(*machine, "steal"),
        "idle_share": share(*machine, "idle"),
        "J_over_J_star": summary.get("J_over_J_star"),
        "live_agents": len(summary.get("live_agents", [])),
        "events": [(e["event"], e["agent"], e["round"]) for e in summary.get("events", [])],
        **({} if not extra else {"extra": extra}),
    }


def draw(series: dict[str, list[dict]], path: str) -> None:
    """Agent-rounds/s and CPU per agent-round against N, one line per labelled series of
    ``measure`` results, to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for label, results in series.items():
        ns = [r["agents"] for r in results]
        left.plot(ns, [r["agent_rounds_per_s"] for r in results], "o-", label=label)
        right.plot(ns, [r["cpu_ms_per_agent_round"] for r in results], "o-", label=label)
        right.plot(ns, [r["cpu_ms_per_agent_round_by_role"]["agent"] for r in results], "o--",
                   alpha=0.6, label=f"{label}: agents alone")
    for ax, title in ((left, "agent-rounds per second"), (right, "CPU ms per agent-round")):
        ax.set_xscale("log")
        ax.set_xticks([5, 10, 20, 50, 100], ["5", "10", "20", "50", "100"])
        ax.set_xlabel("agents N (one process each)")
        ax.set_title(title)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("cmarl over Zenoh on 2 cores: steady state of `cmarl run --agents N`")
    fig.tight_layout()
    tmp = f"{path}.tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def _kill_and_add(victim: int, ready: dict, env: dict) -> subprocess.Popen:
    os.kill(victim, 9)
    return subprocess.Popen(
        [sys.executable, "-m", "cmarl.cli", "agent", "--connect", ready["endpoint"], "--run",
         ready["run"]], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m lab.scale_bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="5,10,20,50,100")
    p.add_argument("--seconds", type=float, default=40.0,
                   help="rough length of each run's measured half")
    p.add_argument("--mode", choices=("auto", "peer", "client"), default="auto",
                   help="the roles' Zenoh mode (auto: what `cmarl run` chooses for N)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--faults", action="store_true",
                   help="kill agent 1 and add an agent at the start of the measured half")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--figure", metavar="PNG", help="draw the figures of --from files to PNG "
                   "(no runs)")
    p.add_argument("--from", dest="sources", action="append", default=[],
                   metavar="LABEL=FILE", help="a --json file of an earlier bench, for --figure")
    args = p.parse_args(argv)
    if args.figure:
        try:
            series = {}
            for src in args.sources:
                label, _, path = src.rpartition("=")
                with open(path) as fh:
                    series[label] = json.load(fh)
            if not series:
                raise ValueError("--figure needs at least one --from LABEL=FILE")
            draw(series, args.figure)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"lab.scale_bench: {exc}", file=sys.stderr)
            return 2
        return 0
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
        if not sizes or min(sizes) < 2:
            raise ValueError("sizes must be integers >= 2")
        extra = dict(parse_override(kv) for kv in args.set)
    except (ValueError, ConfigError) as exc:
        print(f"lab.scale_bench: {exc}", file=sys.stderr)
        return 2
    print("| N | mode | rounds/s | agent-rounds/s | CPU ms / agent-round (all) | agent | env | "
          "topology | recorder | router | peak MB: agent / env / recorder / router | "
          "start s | steal |", flush=True)
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|", flush=True)
    results = []
    for n in sizes:
        try:
            r = measure(n, args.seconds, args.mode, extra, faults=args.faults)
        except ConfigError as exc:
            print(f"lab.scale_bench: {exc}", file=sys.stderr)
            return 2
        except RuntimeError as exc:
            print(f"lab.scale_bench: {exc}", file=sys.stderr)
            return 1
        results.append(r)
        by, mem = r["cpu_ms_per_agent_round_by_role"], r["peak_mb_by_role"]
        print(f"| {n} | {r['mode']} | {r['rounds_per_s']:.1f} | {r['agent_rounds_per_s']:.0f} | "
              f"{r['cpu_ms_per_agent_round']:.2f} | "
              + " | ".join(f"{by.get(k, 0.0):.2f}" for k in ROLES)
              + f" | {mem.get('agent', 0):.0f} / {mem.get('env', 0):.0f} / "
                f"{mem.get('recorder', 0):.0f} / {mem.get('router', 0):.0f} | {r['start_s']} | "
                f"{(r['steal_share'] or 0):.0%} |", flush=True)
        if args.faults:
            print(f"  N = {n}: events " + ", ".join(f"{e} {a}@{k}" for e, a, k in r["events"])
                  + f"; {r['live_agents']} agents live at the end", flush=True)
    if args.json:
        from runtime.files import write_json

        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
