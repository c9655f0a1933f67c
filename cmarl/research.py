"""Research commands, registered into the `cmarl` CLI by ``add_commands``:

- ``cmarl sweep``: several seeds (and optionally a grid over named config keys, and the baseline
  modes) in parallel spawned worker processes, one progress display, a run directory per run and
  an aggregate over seeds (median and interquartile range): aggregate.csv, aggregate.md,
  curves.csv and aggregate.png.
- ``cmarl bench``: rounds/s of the fast path and of the per-agent loopback runtime against N,
  peak memory of each, the exact evaluator's time against N and, where cmarl.bench_zenoh exists,
  the Zenoh multi-process figures and the raw Zenoh round trip.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import sys
import time

import numpy as np

from .config import ConfigError, check_lambda_max, load_config, parse_override

ENGINES = ("fast", "loopback")


# -- argument helpers -----------------------------------------------------------------------------


MAX_SEEDS = 10_000  # seeds one sweep may name


def writable_dir(path: str, what: str) -> None:
    """Refuse, before any work, a directory argument that names a file or cannot be made."""
    try:
        os.makedirs(path, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ConfigError(f"{what} {path} is not a directory") from None
    except OSError as exc:
        raise ConfigError(f"cannot make {what} {path}: {exc.strerror}") from None


def parse_seeds(text: str) -> list[int]:
    """``0-4`` or ``0,3,7`` or a mix (``0-2,9``) -> ascending distinct seeds."""
    seeds: set[int] = set()
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                if hi - lo >= MAX_SEEDS:
                    raise ConfigError(f"--seeds names more than {MAX_SEEDS} seeds: {part!r}")
                seeds.update(range(lo, hi + 1))
            elif part:
                seeds.add(int(part))
    except ConfigError:
        raise
    except ValueError:
        raise ConfigError(f"--seeds takes a list like 0-4 or 0,3,7, got {text!r}") from None
    if len(seeds) > MAX_SEEDS:
        raise ConfigError(f"--seeds names more than {MAX_SEEDS} seeds")
    if not seeds or min(seeds) < 0:
        raise ConfigError(f"--seeds must name seeds >= 0, got {text!r}")
    return sorted(seeds)


def parse_grid(items: list[str]) -> list[tuple[str, list]]:
    """``key=v1,v2`` (repeatable) -> [(key, [v1, v2])], values read as TOML values."""
    grid = []
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--grid takes key=v1,v2,..., got {item!r}")
        key, raw = (s.strip() for s in item.split("=", 1))
        values = [parse_override(f"{key}={v.strip()}")[1] for v in raw.split(",") if v.strip()]
        if not values:
            raise ConfigError(f"--grid {key}= names no values")
        grid.append((key, values))
    return grid


def point_name(point: dict) -> str:
    if not point:
        return "base"
    return ",".join(f"{k}={v}" for k, v in point.items()).replace("/", "_")


# -- sweep ----------------------------------------------------------------------------------------


def plan_sweep(preset, config_path, overrides: dict, seeds, steps, grid, modes, engine):
    """Every run of the sweep as a dict (validated configs; nothing written yet)."""
    if engine not in ENGINES:
        raise ConfigError(f"--engine must be one of {', '.join(ENGINES)}")
    from .fast import MODES

    for m in modes:
        if m not in MODES:
            raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {m!r}")
        if engine == "loopback" and m != "distributed":
            raise ConfigError("the baseline modes run on the fast path only: use --engine fast")
    keys = [k for k, _ in grid]
    if len(set(keys)) != len(keys):
        raise ConfigError("--grid names a key twice")
    for k in ("seed", "steps"):
        if k in keys:
            raise ConfigError(f"--grid cannot vary {k}: use --seeds / --steps")
    runs = []
    combos = list(itertools.product(*[v for _, v in grid])) if grid else [()]
    lp_cache = {}
    for mode in modes:
        for combo in combos:
            point = dict(zip(keys, combo))
            if len(modes) > 1 or mode != "distributed":
                point = {"mode": mode, **point}
            for seed in seeds:
                values = {**overrides, **dict(zip(keys, combo)), "seed": seed}
                if steps is not None:
                    values["steps"] = steps
                cfg = load_config(preset, config_path, values)
                game_key = (cfg.agents, cfg.m, cfg.m_default, cfg.b, cfg.h)
                if game_key not in lp_cache:
                    from .runner import lp_bound

                    try:
                        lp_cache[game_key] = lp_bound(cfg)
                    except RuntimeError as exc:
                        raise ConfigError(f"{point_name(point)}: this game has no LP bound: "
                                          f"{exc}") from None
                check_lambda_max(cfg, lp_cache[game_key][1])
                runs.append({"point": point, "name": point_name(point), "seed": seed,
                             "mode": mode, "cfg": cfg, "engine": engine})
    return runs


_QUEUE = None


def _init_worker(queue):
    global _QUEUE
    _QUEUE = queue


def _run_one(task: dict) -> dict:
    """Worker: one run into its directory; progress goes to the parent through the queue."""
    from .config import Config

    cfg = Config(**{**task["cfg"], "m": tuple(task["cfg"]["m"])})
    index, last = task["index"], [0.0]

    def progress(done):
        now = time.monotonic()
        if _QUEUE is not None and (now - last[0] > 0.5 or done == cfg.steps):
            last[0] = now
            _QUEUE.put((index, done))

    if task["engine"] == "fast":
        from .fast import run_fast

        summary = run_fast(cfg, task["dir"], mode=task["mode"], progress=progress,
                           figures=task["figures"])
    else:
        from .runner import run_loopback

        summary = run_loopback(cfg, task["dir"], progress=progress, quiet=True)
    return {"index": index, "summary": summary}


class SweepProgress:
    """One line for the whole sweep: runs done, rounds done, aggregate rounds/s."""

    def __init__(self, totals: list[int], stream=sys.stderr, quiet=False):
        self.totals = totals
        self.done = [0] * len(totals)
        self.finished = 0
        self.stream, self.quiet = stream, quiet
        self.start = time.perf_counter()
        self.last = 0.0
        self.tty = stream.isatty()

    def update(self, index=None, done=None, finished=False, force=False):
        if index is not None:
            self.done[index] = done
        if finished:
            self.finished += 1
        now = time.perf_counter()
        if self.quiet or (not force and now - self.last < (0.2 if self.tty else 5.0)):
            return
        self.last = now
        total, got = sum(self.totals), sum(self.done)
        rate = got / (now - self.start) if now > self.start else 0.0
        bar = "#" * int(30 * got / total) if total else ""
        line = (f"[{bar:<30}] runs {self.finished}/{len(self.totals)}  rounds {got:,}/{total:,}"
                f"  {rate:,.0f} rounds/s")
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        self.stream.flush()

    def close(self):
        if not self.quiet and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def run_sweep(runs: list[dict], out: str, workers: int = 1, figures: bool = True,
              quiet: bool = False) -> dict:
    """Run every planned run (spawned workers), then write the aggregate. Returns it."""
    import multiprocessing as mp

    os.makedirs(out, exist_ok=True)
    tasks = []
    for i, r in enumerate(runs):
        d = os.path.join(out, r["name"], f"seed{r['seed']}")
        r["dir"] = d
        tasks.append({"index": i, "cfg": r["cfg"].to_dict(), "mode": r["mode"],
                      "engine": r["engine"], "dir": d, "figures": figures})
    bar = SweepProgress([r["cfg"].steps for r in runs], quiet=quiet)
    ctx = mp.get_context("spawn")  # no fork: a worker may open a Zenoh session some day
    queue = ctx.Queue()
    results = {}
    workers = max(1, min(workers, len(tasks)))
    import signal
    import threading

    def stop(signum, frame):  # SIGTERM: leave through the with-block, which ends the workers
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, stop) \
        if threading.current_thread() is threading.main_thread() else None
    try:
        _pool_loop(ctx, workers, queue, tasks, runs, results, bar)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
    bar.update(force=True)
    bar.close()
    for i, r in enumerate(runs):
        r["summary"] = results[i]
    return write_aggregate(runs, out)


def _pool_loop(ctx, workers, queue, tasks, runs, results, bar):
    import multiprocessing as mp

    with ctx.Pool(workers, initializer=_init_worker, initargs=(queue,)) as pool:
        pending = pool.imap_unordered(_run_one, tasks)
        remaining = len(tasks)
        while remaining:
            try:
                res = pending.next(timeout=0.2)
            except mp.TimeoutError:
                res = None
            while not queue.empty():
                i, done = queue.get_nowait()
                bar.update(i, done)
            if res is not None:
                results[res["index"]] = res["summary"]
                remaining -= 1
                bar.update(res["index"], runs[res["index"]]["cfg"].steps, finished=True)
            bar.update()


def _quartiles(x) -> tuple[float, float, float]:
    x = np.asarray(x, dtype=float)
    x = x[~np.isnan(x)]
    if x.size == 0:
        return (math.nan,) * 3
    q = np.percentile(x, [25, 50, 75])
    return float(q[0]), float(q[1]), float(q[2])


def write_aggregate(runs: list[dict], out: str) -> dict:
    """aggregate.csv / aggregate.md (final values: median and IQR over seeds per grid point),
    curves.csv (median and IQR of J, G - b, lambda spread at every evaluated round), and
    aggregate.png. Everything is read back from the run directories' files."""
    from .plots import read_metrics

    points: dict[str, list[dict]] = {}
    for r in runs:
        points.setdefault(r["name"], []).append(r)
    table, curves = [], []
    for name, rs in points.items():
        finals = {"J": [], "J_over_J_star": [], "G_minus_b": [], "lambda_spread": [],
                  "lambda_mean": [], "steps_per_s": []}
        per_run_curves = []
        for r in rs:
            with open(os.path.join(r["dir"], "summary.json")) as fh:
                s = json.load(fh)
            finals["J"].append(s["J"])
            finals["J_over_J_star"].append(s["J_over_J_star"])
            finals["G_minus_b"].append(max(s["G_minus_b"]))
            finals["lambda_spread"].append(s["lambda_spread"])
            finals["lambda_mean"].append(s["lambda_mean"][0])
            finals["steps_per_s"].append(s["steps_per_s"])
            cols = read_metrics(os.path.join(r["dir"], "metrics.csv"))
            ev = ~np.isnan(cols["J"])
            g_cols = [c for c in cols if c == "G" or c.startswith("G_")]
            b = np.asarray(s["b"], dtype=float)
            gb = np.max(np.stack([cols[c] - b[k] for k, c in enumerate(g_cols)]), axis=0)
            per_run_curves.append((cols["round"][ev], cols["J"][ev], gb[ev],
                                   cols["lambda_spread"][ev]))
        j_star = s["lp_bound"]["J_star"]
        row = {"point": name, **rs[0]["point"], "seeds": len(rs), "steps": rs[0]["cfg"].steps,
               "J_star": j_star}
        for key, vals in finals.items():
            lo, med, hi = _quartiles(vals)
            row[f"{key}_median"], row[f"{key}_q25"], row[f"{key}_q75"] = med, lo, hi
        row["G_minus_b_max"] = float(np.max(finals["G_minus_b"]))
        table.append(row)
        rounds = per_run_curves[0][0]
        if all(np.array_equal(c[0], rounds) for c in per_run_curves):
            for i, t in enumerate(rounds):
                entry = {"point": name, "round": int(t)}
                for j, key in enumerate(("J", "G_minus_b", "lambda_spread"), start=1):
                    lo, med, hi = _quartiles([c[j][i] for c in per_run_curves])
                    entry[f"{key}_median"], entry[f"{key}_q25"], entry[f"{key}_q75"] = med, lo, hi
                curves.append(entry)
    _write_csv(os.path.join(out, "aggregate.csv"), table)
    _write_csv(os.path.join(out, "curves.csv"), curves)
    with open(os.path.join(out, "aggregate.md"), "w") as fh:
        fh.write(aggregate_markdown(table))
    figure = _draw_aggregate(out, table, curves)
    result = {"table": table, "curves": curves, "figure": figure}
    with open(os.path.join(out, "sweep.json"), "w") as fh:
        json.dump({"runs": [{"point": r["name"], "seed": r["seed"], "dir": r["dir"]}
                            for r in runs], "table": table}, fh, indent=2)
    return result


def _write_csv(path, rows):
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})


def aggregate_markdown(table) -> str:
    head = ("| point | seeds | rounds | J median [IQR] | J/J* median | G-b median [IQR] | "
            "G-b max | lambda spread median | rounds/s |\n"
            "|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in table:
        lines.append(
            f"| {r['point']} | {r['seeds']} | {r['steps']} | {r['J_median']:.4f} "
            f"[{r['J_q25']:.4f}, {r['J_q75']:.4f}] | {r['J_over_J_star_median']:.4f} | "
            f"{r['G_minus_b_median']:+.4f} [{r['G_minus_b_q25']:+.4f}, {r['G_minus_b_q75']:+.4f}]"
            f" | {r['G_minus_b_max']:+.4f} | {r['lambda_spread_median']:.2e} | "
            f"{r['steps_per_s_median']:,.0f} |")
    j_star = table[0]["J_star"] if table else math.nan
    return (f"LP bound J* = {j_star:.6g}; final values of each run, median and interquartile "
            f"range over seeds.\n\n" + head + "\n".join(lines) + "\n")


def _draw_aggregate(out, table, curves):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(7.5, 8.5), sharex=True)
    for i, r in enumerate(table):
        cs = [c for c in curves if c["point"] == r["point"]]
        if not cs:
            continue
        t = np.array([c["round"] for c in cs])
        for ax, key in zip(axes, ("J", "G_minus_b", "lambda_spread")):
            med = np.array([c[f"{key}_median"] for c in cs])
            lo = np.array([c[f"{key}_q25"] for c in cs])
            hi = np.array([c[f"{key}_q75"] for c in cs])
            if key == "lambda_spread":
                med, lo, hi = (np.where(v > 0, v, np.nan) for v in (med, lo, hi))
            ax.plot(t, med, lw=1.3, color=f"C{i % 10}", label=r["point"])
            ax.fill_between(t, lo, hi, color=f"C{i % 10}", alpha=0.2, lw=0)
    if table:
        axes[0].axhline(table[0]["J_star"], color="k", ls="--", lw=0.8, label="LP bound J*")
        axes[0].axhline(0.9 * table[0]["J_star"], color="k", ls=":", lw=0.8,
                        label="0.9 J*")
    axes[0].set_ylabel("exact J")
    axes[1].axhline(0.0, color="k", ls="--", lw=0.8)
    axes[1].set_ylabel("exact G - b")
    axes[2].set_yscale("log")
    axes[2].set_ylabel(r"$\max_n \lambda_n - \min_n \lambda_n$")
    axes[2].set_xlabel("round t")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7, ncol=2)
    n_seeds = table[0]["seeds"] if table else 0
    fig.suptitle(f"median and interquartile band over {n_seeds} seeds")
    fig.tight_layout()
    path = os.path.join(out, "aggregate.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def cmd_sweep(args) -> int:
    overrides = dict(parse_override(s) for s in args.set)
    if args.agents is not None:
        overrides["agents"] = args.agents
    for name in ("log_every", "eval_every"):
        value = getattr(args, name)
        if value is not None:
            overrides[name] = value
    if "eval_every" in overrides and "log_every" not in overrides:
        overrides["log_every"] = math.gcd(10, overrides["eval_every"])
    seeds = parse_seeds(args.seeds)
    grid = parse_grid(args.grid)
    modes = [m.strip() for m in args.mode.split(",") if m.strip()]
    if args.workers < 1:
        raise ConfigError("--workers must be at least 1")
    runs = plan_sweep(args.preset, args.config, overrides, seeds, args.steps, grid, modes,
                      args.engine)
    writable_dir(args.out, "--out")
    if not args.quiet:
        print(f"cmarl sweep: {len(runs)} runs ({len(runs) // len(seeds)} points x {len(seeds)} "
              f"seeds), {args.engine} engine, {args.workers} workers -> {args.out}")
    result = run_sweep(runs, args.out, workers=args.workers, figures=not args.no_run_figures,
                       quiet=args.quiet)
    if not args.quiet:
        print()
        print(aggregate_markdown(result["table"]))
        print(f"wrote {args.out}/: aggregate.csv aggregate.md curves.csv aggregate.png "
              f"sweep.json and one directory per run")
    return 0


# -- bench ----------------------------------------------------------------------------------------


def feasible_b(n: int, m=None, m_default: float = 0.1) -> float:
    """The b of the N-agent game that puts the uniform policy exactly on the bound, as b = 0.75
    does for the seed's 5 agents (G of the uniform policy is 0.75 there): g = m x grows with N,
    and the default b is infeasible from N = 8 on."""
    from environment.cournot import Cournot

    game = Cournot(n, m=m, m_default=m_default)
    return float(game.exact(np.full((n, 10, 10), 0.1))[1][0])


def bench_config(preset: str, n: int, steps: int, extra: dict | None = None):
    """The bench's config for N agents: b from ``feasible_b``, lambda_max at least 2 lambda*."""
    from .runner import lp_bound

    base = load_config(preset, None, {"agents": n, **(extra or {})})
    b = feasible_b(n, list(base.m), base.m_default)
    cfg = load_config(preset, None, {"agents": n, "b": b, "steps": steps,
                                     "eval_every": steps, "log_every": steps, **(extra or {})})
    j_star, lam = lp_bound(cfg)
    lam_max = max(cfg.lambda_max, 2.0 * float(max(lam)))
    cfg = load_config(preset, None, {"agents": n, "b": b, "steps": steps, "eval_every": steps,
                                     "log_every": steps, "lambda_max": lam_max,
                                     **(extra or {})})
    return cfg, j_star, float(max(lam))


def _bench_child(conn, engine: str, cfg_dict: dict, out_dir: str):
    """In a fresh spawned process: one run, its loop time and this process's peak RSS."""
    import resource

    from .config import Config

    cfg = Config(**{**cfg_dict, "m": tuple(cfg_dict["m"])})
    try:
        if engine == "fast":
            from . import fast
            from .runner import build_game
            from environment.batched import BatchedCournot

            game = build_game(cfg)
            bg = BatchedCournot(game, range(cfg.agents))
            writer = fast.MetricsWriter(out_dir, cfg, game, range(cfg.agents))
            t0, c0 = time.perf_counter(), time.process_time()
            fast._loop(cfg, bg, writer, "distributed", None)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            writer.close()
        else:
            from .runner import run_loopback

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
        row = {"agents": n, "b": cfg.b, "J_star": j_star, "lambda_star": lam_star,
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


def _bench_zenoh(sizes, steps: int, say, preset: str = "paper") -> dict | None:
    try:
        from . import bench_zenoh
    except ImportError:
        say("\nZenoh: cmarl.bench_zenoh is not there; no multi-process figures")
        return None
    out = {"runs": [], "pingpong": None}
    say(f"\nZenoh, one OS process per role (cmarl.bench_zenoh.measure, {steps} rounds, the same "
        f"b and lambda_max as above):")
    for n in sizes:
        try:
            cfg, _j, _lam = bench_config(preset, n, steps)
            res = bench_zenoh.measure(n, steps, preset=preset, b=cfg.b,
                                      lambda_max=cfg.lambda_max)
        except Exception as exc:  # noqa: BLE001
            res = {"error": f"{type(exc).__name__}: {exc}"}
        out["runs"].append({"agents": n, **res})
        say(f"  {n} agents: " + ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else
                                           f"{k} = {v}" for k, v in res.items() if k != "agents"))
    try:
        if hasattr(bench_zenoh, "raw_round_trip"):
            rate = bench_zenoh.raw_round_trip()
        else:
            root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
            if root not in sys.path:
                sys.path.insert(0, root)
            from bench.common import router
            from bench.pingpong import measure

            with router() as endpoint:
                rate = measure(endpoint)
        out["pingpong"] = {"round_trips_per_s": rate, "us_per_round_trip": 1e6 / rate}
        say(f"  raw Zenoh round trip between two processes (bench/pingpong.py): {rate:,.0f} "
            f"round trips/s, {1e6 / rate:.0f} us each")
    except Exception as exc:  # noqa: BLE001
        say(f"  raw Zenoh round trip: not measured ({type(exc).__name__}: {exc})")
    return out


def cmd_bench(args) -> int:
    import tempfile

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
        from .results import atomic_write

        atomic_write(args.json, (json.dumps(result, indent=2, default=float) + "\n").encode())
        print(f"wrote {args.json}")
    return 0


# -- registration ---------------------------------------------------------------------------------


def add_commands(sub) -> dict:
    """Add subparsers to ``sub``; return {command name: function(args) -> exit code}."""
    p = sub.add_parser("sweep", help="seeds x grid of config keys in parallel workers, "
                                     "with an aggregate over seeds")
    p.add_argument("--preset", default="paper", help="paper or tuned")
    p.add_argument("--config", metavar="FILE", help="TOML file of config keys (flat)")
    p.add_argument("--agents", type=int, metavar="N")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key in every run (repeatable)")
    p.add_argument("--seeds", default="0-4", help="seeds, e.g. 0-4 or 0,3,7 (default 0-4)")
    p.add_argument("--steps", type=int, metavar="T", help="learning rounds of every run")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="a config key and its values; several --grid make a product")
    p.add_argument("--mode", default="distributed",
                   help="distributed, centralized, independent, or a comma list of them")
    p.add_argument("--engine", default="fast", choices=ENGINES,
                   help="fast (vectorised, default) or loopback (the per-agent runtime)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="worker processes (default min(2, cores))")
    p.add_argument("--log-every", type=int, metavar="L", help="rounds between metric rows")
    p.add_argument("--eval-every", type=int, metavar="E", help="rounds between exact evals")
    p.add_argument("--no-run-figures", action="store_true",
                   help="no figures in the run directories (the aggregate figure is drawn)")
    p.add_argument("--out", required=True, metavar="DIR", help="sweep directory")
    p.add_argument("--quiet", action="store_true")

    p = sub.add_parser("bench", help="rounds/s and memory of the fast path and the per-agent "
                                     "runtime against N; exact evaluator time; Zenoh")
    p.add_argument("--preset", default="tuned")
    p.add_argument("--sizes", default="5,10,20,50", help="agent counts (default 5,10,20,50)")
    p.add_argument("--steps", type=int, default=20000, help="rounds of each fast-path run")
    p.add_argument("--loopback-steps", type=int, default=2000,
                   help="rounds of each loopback run")
    p.add_argument("--zenoh-steps", type=int, default=500,
                   help="rounds of each Zenoh run (cmarl.bench_zenoh)")
    p.add_argument("--zenoh-sizes", default="5,10",
                   help="agent counts of the Zenoh runs (N + 3 processes each; default 5,10)")
    p.add_argument("--no-zenoh", action="store_true", help="skip the Zenoh figures")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    p.add_argument("--out-dir", metavar="DIR", help="keep the bench runs' directories here")
    return {"sweep": cmd_sweep, "bench": cmd_bench}
