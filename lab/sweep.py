"""``cmarl sweep``: several seeds (and optionally a grid over named config keys, and the baseline
  modes) in parallel spawned worker processes, one progress display, a run directory per run and
  an aggregate over seeds (median and interquartile range): aggregate.csv, aggregate.md,
  curves.csv and aggregate.png.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import time

import numpy as np

from cmarl.progress import Progress
from environment import game_from_config
from environment.evaluation import bound_key, lp_bound
from lab.targets import LEVELS, TOL, times_to_target
from runtime.config import (ConfigError, align_log_every, check_lambda_max, default_preset,
                            load_config, parse_override)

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
    from lab.fast import MODES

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
                game_key = bound_key(cfg)  # the game, every one of its parameters, N
                if game_key not in lp_cache:
                    try:
                        lp_cache[game_key] = lp_bound(game_from_config(cfg), key=game_key)
                    except ConfigError as exc:
                        raise ConfigError(f"{point_name(point)}: {exc}") from None
                if lp_cache[game_key] is not None:
                    check_lambda_max(cfg, lp_cache[game_key].lambda_star)
                runs.append({"point": point, "name": point_name(point), "seed": seed,
                             "mode": mode, "cfg": cfg, "engine": engine,
                             "bound": lp_cache[game_key]})
    return runs


_QUEUE = None


def _init_worker(queue):
    global _QUEUE
    _QUEUE = queue


def _run_one(task: dict) -> dict:
    """Worker: the runs of one task (seeds of one point: one batch on the fast path, one run on
    loopback) into their directories; progress goes to the parent through the queue."""
    cfgs = [load_config(None, None, c) for c in task["cfgs"]]
    bound = task["bound"]
    indices, last = task["indices"], [0.0]
    steps = cfgs[0].steps

    def progress(done):
        now = time.monotonic()
        if _QUEUE is not None and (now - last[0] > 0.5 or done == steps):
            last[0] = now
            for index in indices:
                _QUEUE.put((index, done))

    if task["engine"] == "fast":
        from lab.fast import run_fast_seeds

        summaries = run_fast_seeds(cfgs, task["dirs"], mode=task["mode"], progress=progress,
                                   figures=task["figures"], bound=bound)
    else:
        from cmarl.loopback_run import run_loopback

        summaries = [run_loopback(cfgs[0], task["dirs"][0], progress=progress, quiet=True,
                                  bound=bound)]
    return {"indices": indices, "summaries": summaries}


def plan_tasks(runs: list[dict], workers: int) -> list[list[int]]:
    """The runs' indices in tasks: on the fast path the seeds of one point run as one batch
    (lab/fast.run_fast_seeds: the rule steps them at once), split so that ``workers`` have
    work; on loopback one run each."""
    if not runs or runs[0]["engine"] != "fast":
        return [[i] for i in range(len(runs))]
    most = max(1, math.ceil(len(runs) / max(1, workers)))
    groups: dict[tuple, list[int]] = {}
    for i, r in enumerate(runs):
        groups.setdefault((r["name"], r["mode"]), []).append(i)
    tasks = []
    for members in groups.values():
        parts = math.ceil(len(members) / most)
        size = math.ceil(len(members) / parts)
        tasks += [members[k:k + size] for k in range(0, len(members), size)]
    return tasks


def run_sweep(runs: list[dict], out: str, workers: int = 1, figures: bool = True,
              quiet: bool = False) -> dict:
    """Run every planned run (spawned workers), then write the aggregate. Returns it."""
    import multiprocessing as mp

    os.makedirs(out, exist_ok=True)
    for r in runs:
        r["dir"] = os.path.join(out, r["name"], f"seed{r['seed']}")
    tasks = []
    for indices in plan_tasks(runs, workers):
        first = runs[indices[0]]
        tasks.append({"indices": indices, "cfgs": [runs[i]["cfg"].to_dict() for i in indices],
                      "mode": first["mode"], "engine": first["engine"],
                      "dirs": [runs[i]["dir"] for i in indices], "figures": figures,
                      "bound": first["bound"]})
    bar = SweepBar([r["cfg"].steps for r in runs], quiet=quiet)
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
    bar.close()
    for i, r in enumerate(runs):
        r["summary"] = results[i]
    return write_aggregate(runs, out)


class SweepBar:
    """The run's progress display over every run of a sweep: rounds done in all of them, and
    how many runs have finished."""

    def __init__(self, totals: list[int], quiet: bool = False):
        self.done = [0] * len(totals)
        self.finished = 0
        self.bar = Progress(sum(totals), quiet=quiet)
        self.bar.note(f"runs 0/{len(totals)}")

    def update(self, index: int, done: int, finished: bool = False) -> None:
        self.done[index] = done
        if finished:
            self.finished += 1
            self.bar.note(f"runs {self.finished}/{len(self.done)}")
        self.bar(sum(self.done))

    def close(self) -> None:
        self.bar.close()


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
                remaining -= 1
                for index, summary in zip(res["indices"], res["summaries"]):
                    results[index] = summary
                    bar.update(index, runs[index]["cfg"].steps, finished=True)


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
    from recorder.plots import read_metrics

    points: dict[str, list[dict]] = {}
    for r in runs:
        points.setdefault(r["name"], []).append(r)
    table, curves = [], []
    for name, rs in points.items():
        finals = {"J": [], "J_over_J_star": [], "G_minus_b": [], "lambda_spread": [],
                  "lambda_mean": [], "steps_per_s": []}
        per_run_curves = []
        each = []  # G_k - b_k of every run, every constraint
        for r in rs:
            with open(os.path.join(r["dir"], "summary.json")) as fh:
                s = json.load(fh)
            finals["J"].append(s["J"])
            finals["J_over_J_star"].append(s["J_over_J_star"])
            finals["G_minus_b"].append(max(s["G_minus_b"]))  # the worst constraint's
            finals["lambda_spread"].append(s["lambda_spread"])
            finals["lambda_mean"].append(s["lambda_mean"][0])
            each.append(s["G_minus_b"])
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
        if len(each[0]) > 1:  # several constraints: each one's median too
            for k, med in enumerate(np.median(np.array(each), axis=0)):
                row[f"G{k + 1}_minus_b{k + 1}_median"] = float(med)
        targets = [times_to_target(r["dir"]) for r in rs]
        for level in LEVELS:  # time to target: a run that never gets there counts as inf
            reached = [t[level]["reached"] for t in targets]
            row[f"to_{level}_median"] = float(np.median([math.inf if x is None else x
                                                          for x in reached]))
            row[f"to_{level}_runs"] = sum(x is not None for x in reached)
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
            "G-b max | lambda spread median | rounds/s | rounds to 0.95 | rounds to 0.98 |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|\n")

    def to(r, level):
        med = r.get(f"to_{level}_median", math.inf)
        got = r.get(f"to_{level}_runs", 0)
        return f"{med:,.0f} ({got}/{r['seeds']})" if math.isfinite(med) else f"- ({got}/{r['seeds']})"

    several = [k for k in (table[0] if table else {}) if k.startswith("G") and
               k.endswith("_median") and k[1].isdigit()]
    if several:  # one column more: the median of every constraint's G_k - b_k
        head = head.replace(" | G-b max |", " | G-b max | G_k-b_k medians |", 1).replace(
            "|---|---|---|---|---|---|---|", "|---|---|---|---|---|---|---|---|", 1)
    lines = []
    for r in table:
        extra = (" | " + ", ".join(f"{r[k]:+.4f}" for k in several)) if several else ""
        lines.append(
            f"| {r['point']} | {r['seeds']} | {r['steps']} | {r['J_median']:.4f} "
            f"[{r['J_q25']:.4f}, {r['J_q75']:.4f}] | {r['J_over_J_star_median']:.4f} | "
            f"{r['G_minus_b_median']:+.4f} [{r['G_minus_b_q25']:+.4f}, {r['G_minus_b_q75']:+.4f}]"
            f" | {r['G_minus_b_max']:+.4f}{extra} | {r['lambda_spread_median']:.2e} | "
            f"{r['steps_per_s_median']:,.0f} | {to(r, 0.95)} | {to(r, 0.98)} |")
    j_star = table[0]["J_star"] if table else math.nan
    return (f"LP bound J* = {j_star:.6g}; final values of each run, median and interquartile "
            f"range over seeds (G - b: the worst constraint's); rounds to J within 5 % (2 %) "
            f"of J* (lab/targets.py) with every |G_k - b_k| <= {TOL} at an "
            f"evaluation: median over seeds, a run that never got there counting as never "
            f"(in brackets: how many got there).\n\n" + head + "\n".join(lines) + "\n")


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
    if args.preset is None:  # the chosen game's own default preset, as `cmarl run` takes
        args.preset = default_preset(load_config("tuned", args.config, dict(overrides)).game)
    align_log_every(args.preset, overrides)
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
