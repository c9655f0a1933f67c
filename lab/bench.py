"""``cmarl bench``: rounds/s of the fast path and of the per-agent loopback runtime against N,
peak memory of each, the exact evaluator's time against N, the multi-process Zenoh runtime
(rounds/s, CPU per round of all its processes, peak memory per process) and the raw Zenoh round
trip between two processes as the reference. lab/prototypes/zenoh_bench.py prints the Zenoh
figures beside the bare lockstep prototype."""

from __future__ import annotations

import contextlib
import json
import os
import resource
import sys
import tempfile
import time

import numpy as np

from runtime.config import ConfigError, load_config

from environment import game_from_config
from environment.evaluation import lp_bound

from .sweep import writable_dir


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


def measure_zenoh(n_agents: int = 5, steps: int = 4000, preset: str = "paper",
                  secure: bool = False, role_checkpoints: bool = True, routers: int = 1,
                  **overrides) -> dict:
    """One multi-process run on this machine; CPU and memory from the reaped children.
    ``secure``: as `cmarl run --secure` (clients over mutual TLS, through the ACL router).
    ``routers``: as `cmarl run --routers R`."""
    from cmarl.launcher import run_zenoh

    over = {"agents": n_agents, "steps": steps, "transport": "zenoh",
            "eval_every": max(steps, 10), "log_every": 10, **overrides}
    cfg = load_config(preset, None, over)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    machine_before = cpu_times()
    with tempfile.TemporaryDirectory(prefix="cmarl-bench-") as out:
        s = run_zenoh(cfg, out, quiet=True, secure=secure, role_checkpoints=role_checkpoints,
                      routers=routers)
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
        "processes": n_agents + 2 + routers,
        # of the machine's CPU time during the run: stolen by the hypervisor (a VM's noisy
        # neighbours) and left idle; None where /proc/stat does not exist
        "steal_share": share(machine_before, machine_after, "steal"),
        "idle_share": share(machine_before, machine_after, "idle"),
    }


def raw_round_trip(n: int = 5000) -> float:
    """Raw Zenoh round trips per second between this process and a spawned ponger."""
    from .prototypes.common import router
    from .prototypes.pingpong import measure as pingpong

    with router() as endpoint:
        return pingpong(endpoint, n)


# -- the engines against N ----------------------------------------------------------------------------------------


def feasible_b(n: int, m=None, m_default: float = 0.1) -> float:
    """The b of the N-agent game that puts the uniform policy exactly on the bound, as b = 0.75
    does for the seed's 5 agents (G of the uniform policy is 0.75 there): g = m x grows with N,
    and the default b is infeasible from N = 8 on."""
    from environment.cournot import Cournot

    game = Cournot(n, m=m, m_default=m_default)
    return float(game.exact(np.full((n, 10, 10), 0.1))[1][0])


def bench_config(preset: str, n: int, steps: int, extra: dict | None = None):
    """The bench's config for N agents: b from ``feasible_b``, lambda_max at least 2 lambda*."""
    base = load_config(preset, None, {"agents": n, **(extra or {})})
    b = feasible_b(n, list(base.param("m")), base.param("m_default"))
    cfg = load_config(preset, None, {"agents": n, "game.cournot.b": b, "steps": steps,
                                     "eval_every": steps, "log_every": steps, **(extra or {})})
    j_star, lam = lp_bound(game_from_config(cfg)).as_tuple()
    lam_max = max(cfg.lambda_max, 2.0 * float(max(lam)))
    cfg = load_config(preset, None, {"agents": n, "game.cournot.b": b, "steps": steps,
                                     "eval_every": steps,
                                     "log_every": steps, "lambda_max": lam_max,
                                     **(extra or {})})
    return cfg, j_star, float(max(lam))


def _bench_child(conn, engine: str, cfg_dict: dict, out_dir: str):
    """In a fresh spawned process: one run, its loop time and this process's peak RSS."""
    import resource

    cfg = load_config(None, None, cfg_dict)
    try:
        if engine == "fast":
            from environment.batched import batched_view
            from recorder.metrics import MetricsFile
            from runtime.config import max_agents

            from . import fast

            game = game_from_config(cfg)
            bg = batched_view(game, range(cfg.agents))
            writer = MetricsFile(out_dir, max_agents(cfg), game.n_constraints,
                                 effective=cfg.dual != "paper")
            t0, c0 = time.perf_counter(), time.process_time()
            fast._loop([cfg], [bg], [writer], "distributed", None)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            writer.close()
        else:
            from cmarl.loopback_run import run_loopback

            c0 = time.process_time()
            s = run_loopback(cfg, out_dir, quiet=True, figures=False)  # time the run, not plots
            wall, cpu = s["wall_s"], time.process_time() - c0  # cpu includes the LP and setup
        rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        conn.send({"wall_s": wall, "cpu_s": cpu, "rounds_per_s": cfg.steps / wall,
                   "rounds_per_cpu_s": cfg.steps / cpu if cpu > 0 else None,
                   "peak_rss_mb": rss_kb / 1024.0})
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which prints it
        conn.send({"error": f"{type(exc).__name__}: {exc}"})
    finally:
        conn.close()


def measure_child(engine: str, cfg, out_dir: str) -> dict:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_bench_child, args=(child, engine, cfg.to_dict(), out_dir))
    p.start()
    child.close()
    try:
        result = parent.recv()
    except EOFError:
        result = {"error": f"the benchmark child exited with code {p.exitcode}"}
    p.join()
    return result


def exact_time(n: int, repeats: int = 5) -> float:
    """Seconds per call of Cournot.exact on a random product policy of N agents."""
    from environment.cournot import Cournot

    game = Cournot(n)
    pt = np.random.default_rng(0).dirichlet(np.ones(10), size=(n, 10))
    game.exact(pt)
    t0 = time.perf_counter()
    for _ in range(repeats):
        game.exact(pt)
    return (time.perf_counter() - t0) / repeats


def run_bench(sizes, steps: int, loopback_steps: int, preset: str, out_dir: str,
              zenoh: bool = True, zenoh_steps: int = 500, stream=None,
              zenoh_sizes=(5, 10)) -> dict:
    import platform

    stream = stream or sys.stdout

    def say(text=""):
        stream.write(text + "\n")
        stream.flush()

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            names = [ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")]
        cpu = f"{names[0]} x {len(names)}" if names else cpu
    except OSError:
        pass
    say(f"cmarl bench: {preset} preset, Python {platform.python_version()}, numpy "
        f"{np.__version__}, {cpu}, load average {os.getloadavg()[0]:.2f}")
    say("b is scaled with N so that the uniform policy sits exactly on the bound (as b = 0.75 "
        "does for 5 agents); lambda_max = max(preset, 2 lambda*)")
    rows = []
    for n in sizes:
        cfg, j_star, lam_star = bench_config(preset, n, steps)
        lcfg = load_config(preset, None, {**cfg.to_dict(), "steps": loopback_steps,
                                          "eval_every": loopback_steps,
                                          "log_every": loopback_steps})
        fast = measure_child("fast", cfg, os.path.join(out_dir, f"fast-{n}"))
        loop = measure_child("loopback", lcfg, os.path.join(out_dir, f"loopback-{n}"))
        row = {"agents": n, "b": cfg.param("b")[0], "J_star": j_star, "lambda_star": lam_star,
               "lambda_max": cfg.lambda_max, "fast": fast, "loopback": loop,
               "fast_steps": steps, "loopback_steps": loopback_steps,
               "exact_s": exact_time(n)}
        rows.append(row)
    say()
    say("| agents | b | J* | lambda* | fast rounds/s (wall, cpu) | fast peak MB | "
        "loopback rounds/s (wall, cpu) | loopback peak MB | speed-up | exact eval ms |")
    say("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        f, lo = r["fast"], r["loopback"]

        def fmt(x):
            if "error" in x:
                return f"error: {x['error']}", "-"
            return (f"{x['rounds_per_s']:,.0f}, {x['rounds_per_cpu_s']:,.0f}",
                    f"{x['peak_rss_mb']:.0f}")

        fr, fm = fmt(f)
        lr, lm = fmt(lo)
        speed = (f"{f['rounds_per_s'] / lo['rounds_per_s']:.1f}x"
                 if "error" not in f and "error" not in lo else "-")
        say(f"| {r['agents']} | {r['b']:.4f} | {r['J_star']:.4f} | {r['lambda_star']:.3f} | "
            f"{fr} | {fm} | {lr} | {lm} | {speed} | {1000 * r['exact_s']:.2f} |")
    result = {"preset": preset, "cpu": cpu, "rows": rows}
    if zenoh:
        result["zenoh"] = _bench_zenoh(zenoh_sizes, zenoh_steps, say, preset)
    return result


def _bench_zenoh(sizes, steps: int, say, preset: str = "paper") -> dict:
    out = {"runs": [], "pingpong": None}
    say(f"\nZenoh, one OS process per role (lab.bench.measure_zenoh, {steps} rounds, the same "
        f"b and lambda_max as above):")
    for n in sizes:
        try:
            cfg, _j, _lam = bench_config(preset, n, steps)
            res = measure_zenoh(n, steps, preset=preset, lambda_max=cfg.lambda_max,
                                **{"game.cournot.b": cfg.param("b")[0]})
        except Exception as exc:  # noqa: BLE001
            res = {"error": f"{type(exc).__name__}: {exc}"}
        out["runs"].append({"agents": n, **res})
        say(f"  {n} agents: " + ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else
                                           f"{k} = {v}" for k, v in res.items() if k != "agents"))
    try:
        rate = raw_round_trip()
        out["pingpong"] = {"round_trips_per_s": rate, "us_per_round_trip": 1e6 / rate}
        say(f"  raw Zenoh round trip between two processes (lab/prototypes/pingpong.py): "
            f"{rate:,.0f} round trips/s, {1e6 / rate:.0f} us each")
    except Exception as exc:  # noqa: BLE001
        say(f"  raw Zenoh round trip: not measured ({type(exc).__name__}: {exc})")
    return out


def cmd_bench(args) -> int:
    try:
        sizes = [int(x) for x in args.sizes.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--sizes takes a list like 5,10,20,50, got {args.sizes!r}") from None
    if not sizes or min(sizes) < 1:
        raise ConfigError("--sizes must name agent counts >= 1")
    try:
        zenoh_sizes = [int(x) for x in args.zenoh_sizes.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--zenoh-sizes takes a list like 5,10, got {args.zenoh_sizes!r}") \
            from None
    for name in ("steps", "loopback_steps", "zenoh_steps"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be at least 1")
    if args.json:  # before the bench's minutes of work, not after
        writable_dir(os.path.dirname(os.path.abspath(args.json)), "the folder of --json")
        if os.path.isdir(args.json):
            raise ConfigError(f"--json {args.json} is a directory")
    if args.out_dir:
        writable_dir(args.out_dir, "--out-dir")
    with tempfile.TemporaryDirectory(prefix="cmarl-bench-") as tmp:
        result = run_bench(sizes, args.steps, args.loopback_steps, args.preset,
                           args.out_dir or tmp, zenoh=not args.no_zenoh,
                           zenoh_steps=args.zenoh_steps, zenoh_sizes=zenoh_sizes)
    if args.json:
        from runtime.files import atomic_write

        atomic_write(args.json, (json.dumps(result, indent=2, default=float) + "\n").encode())
        print(f"wrote {args.json}")
    return 0


@contextlib.contextmanager
def zenoh_mode(mode: str):
    """CMARL_ZENOH_MODE set to ``mode`` (peer or client) inside the block: the launcher and
    every child it starts read it."""
    before = os.environ.get("CMARL_ZENOH_MODE")
    os.environ["CMARL_ZENOH_MODE"] = mode
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("CMARL_ZENOH_MODE", None)
        else:
            os.environ["CMARL_ZENOH_MODE"] = before


def comparison_args(prog: str, doc: str, argv=None):
    """The options of a comparison script (--agents, --steps, --repeats); None, said on
    stderr, when they are out of range."""
    import argparse

    p = argparse.ArgumentParser(prog=f"python3 -m {prog}", description=doc)
    p.add_argument("--agents", type=int, default=5)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    if args.agents < 1 or args.steps < 10 or args.repeats < 1:
        print(f"{prog}: --agents >= 1, --steps >= 10, --repeats >= 1", file=sys.stderr)
        return None
    return args


def compare(prog: str, doc: str, modes: tuple, measure, argv=None) -> int:
    """The main of a comparison script: its options, then ``interleaved``; its exit code."""
    args = comparison_args(prog, doc, argv)
    if args is None:
        return 2
    interleaved(modes, measure, args.agents, args.steps, args.repeats)
    return 0


def interleaved(modes: tuple, measure, agents: int, steps: int, repeats: int) -> None:
    """Runs ``measure(mode, agents, steps)`` for every mode in turn, ``repeats`` times
    (A B A B ...: a drift of the machine's speed falls on every mode alike), printing each
    result and then the medians, with each mode's rounds/s against the first's."""
    import statistics

    got = {m: [] for m in modes}
    for r in range(repeats):
        for mode in modes:
            res = measure(mode, agents, steps)
            got[mode].append(res)
            print(f"repeat {r + 1} {mode:8s} {res['rounds_per_s']:7.1f} rounds/s  "
                  f"{res['cpu_ms_per_round_all_processes']:6.2f} ms CPU/round", flush=True)
    base = statistics.median(x["rounds_per_s"] for x in got[modes[0]])
    print(f"\n{agents} agents, {steps} rounds, paper preset, median of {repeats}, load "
          f"average {os.getloadavg()[0]:.2f}")
    print(f"{'mode':8s} {'rounds/s':>9s} {'vs ' + modes[0]:>11s} {'CPU ms/round':>13s}")
    for mode in modes:
        rps = statistics.median(x["rounds_per_s"] for x in got[mode])
        cpu = statistics.median(x["cpu_ms_per_round_all_processes"] for x in got[mode])
        print(f"{mode:8s} {rps:9.1f} {rps / base:11.2f} {cpu:13.2f}")
