"""Time to target: the rounds (and, at the run's own rate, the wall time) a run needs to reach
J within (1 - level) |J*| of the LP bound (J - J* <= (1 - level) |J*|: J/J* >= level where
J* < 0, as in Cournot; J <= (2 - level) J* where J* > 0, a cost such as wireless's) with
|G_k - b_k| <= tol for every constraint k at an evaluation, and the round from which it holds
there to the end of the run. Read from a run directory's metrics.csv and summary.json, so it
judges any engine's run; `cmarl sweep` reports it per grid point.

    python3 -m lab.targets RUN_DIR [RUN_DIR ...] [--tol 0.005]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

LEVELS = (0.95, 0.98)
TOL = 0.005


def times_to_target(run_dir: str, levels=LEVELS, tol: float = TOL) -> dict:
    """{level: {"reached": first evaluated round on target or None, "held_from": the round from
    which every evaluation to the end is on target, or None}}, the run's files read once."""
    from recorder.plots import read_metrics

    with open(os.path.join(run_dir, "summary.json")) as fh:
        s = json.load(fh)
    cols = read_metrics(os.path.join(run_dir, "metrics.csv"))
    ev = ~np.isnan(cols["J"])
    b = np.asarray(s["b"], dtype=float)
    g_cols = [c for c in cols if c == "G" or c.startswith("G_")]
    gb = np.max(np.abs(np.stack([cols[c][ev] - b[k] for k, c in enumerate(g_cols)])), axis=0)
    j_star = s["lp_bound"]["J_star"]
    gap = cols["J"][ev] - j_star
    rounds = cols["round"][ev].astype(int)
    out = {}
    for level in levels:
        ok = (gap <= (1 - level) * abs(j_star)) & (gb <= tol)
        reached = int(rounds[np.argmax(ok)]) if ok.any() else None
        held = None
        if ok.size and ok[-1]:
            bad = np.flatnonzero(~ok)
            held = int(rounds[bad[-1] + 1]) if bad.size else int(rounds[0])
        out[level] = {"reached": reached, "held_from": held}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dirs", nargs="+", metavar="RUN_DIR")
    ap.add_argument("--tol", type=float, default=TOL, help="|G - b| allowed (default 0.005)")
    args = ap.parse_args(argv)
    print("| run | level | reached (rounds) | held from (rounds) | wall time to reach (s) |")
    print("|---|---|---|---|---|")
    for d in args.dirs:
        try:
            with open(os.path.join(d, "summary.json")) as fh:
                rate = json.load(fh).get("steps_per_s")
            for level, t in times_to_target(d, LEVELS, args.tol).items():
                wall = "-" if t["reached"] is None or not rate else f"{t['reached'] / rate:.0f}"
                print(f"| {d} | {level} | {t['reached'] if t['reached'] is not None else '-'} | "
                      f"{t['held_from'] if t['held_from'] is not None else '-'} | {wall} |")
        except (OSError, ValueError, KeyError) as exc:
            print(f"lab.targets: {d} is not a finished run directory: {exc}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
