"""Time to target: the rounds (and, at the run's own rate, the wall time) a run needs to reach
J within (1 - level) |J*| of the LP bound (J - J* <= (1 - level) |J*|: J/J* >= level where
J* < 0, as in Cournot; J <= (2 - level) J* where J* > 0, a cost such as wireless's) with
|G_k - b_k| <= tol for every constraint k at an evaluation, and the round from which it holds
there to the end of the run. Read from a run directory's metrics.csv and summary.json, so it
judges any engine's run; `cmarl sweep` reports it per grid point.

It also judges the multipliers (``multipliers``): the round from which every live agent's
gossiped multiplier lies within 10 % of an equilibrium multiplier (the LP's lambda*, or one
given with --lambda-ref, such as the oracle preset's long run), their mean and spread at the
end, and how far the agents' effective multipliers (what step 1 uses) lie apart over the last
10 % of rows.

    python3 -m lab.targets RUN_DIR [RUN_DIR ...] [--tol 0.005] [--lambda-ref 13.3]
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
    if not s.get("lp_bound"):
        raise ValueError("its summary has no LP bound to judge J against")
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


def _per_agent(cols: dict, prefix: str, k: int) -> np.ndarray:
    """(agents, rows) of ``prefix``<n> (K = 1) or ``prefix``<n>_<k>, every agent id logged."""
    from recorder.metrics import multiplier_columns

    found = multiplier_columns(cols, effective=prefix == "eff_lambda_")
    names = [name for (_n, kk), name in sorted(found.items()) if kk == k]
    return np.stack([cols[c] for c in names]) if names else np.empty((0, len(cols["round"])))


def multipliers(run_dir: str, ref=None, within: float = 0.10, tail: float = 0.10) -> list[dict]:
    """Per constraint k: ``consensus_reached`` (the first logged round at which every live
    agent's gossiped lambda_n lies within ``within`` of the reference ``ref[k]``, default the
    LP's lambda*_k) and ``consensus_held_from``, the final ``mean`` and ``spread`` (max - min)
    of the gossiped multipliers, and ``eff_apart``: over the last ``tail`` of rows, the
    median and the largest of (max - min) / mean of the effective multipliers (None where the
    rule uses the gossiped ones)."""
    from recorder.plots import read_metrics

    with open(os.path.join(run_dir, "summary.json")) as fh:
        s = json.load(fh)
    cols = read_metrics(os.path.join(run_dir, "metrics.csv"))
    K = len(s["b"])
    if ref is None:
        ref = (s.get("lp_bound") or {}).get("lambda_star")
    ref = None if ref is None else np.broadcast_to(np.asarray(ref, dtype=float), (K,))
    rounds = cols["round"].astype(int)
    out = []
    for k in range(K):
        lam = _per_agent(cols, "lambda_", k)
        eff = _per_agent(cols, "eff_lambda_", k)
        live = ~np.isnan(lam)
        last = lam[live[:, -1], -1]
        row = {"mean": float(last.mean()), "spread": float(np.ptp(last)), "reference": None,
               "consensus_reached": None, "consensus_held_from": None, "eff_apart": None}
        if ref is not None and ref[k] > 0:
            near = np.where(live, np.abs(lam - ref[k]) <= within * ref[k], True).all(axis=0)
            near &= live.any(axis=0)
            row["reference"] = float(ref[k])
            if near.any():
                row["consensus_reached"] = int(rounds[np.argmax(near)])
            if near[-1]:
                bad = np.flatnonzero(~near)
                row["consensus_held_from"] = int(rounds[bad[-1] + 1] if bad.size else rounds[0])
        if eff.size and not np.all(np.isnan(eff[:, -1])):
            t = eff[:, int(len(rounds) * (1 - tail)):]
            mean = np.nanmean(t, axis=0)
            apart = (np.nanmax(t, axis=0) - np.nanmin(t, axis=0)) / np.where(mean > 0, mean,
                                                                             np.nan)
            row["eff_apart"] = (float(np.nanmedian(apart)), float(np.nanmax(apart)))
        out.append(row)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dirs", nargs="+", metavar="RUN_DIR")
    ap.add_argument("--tol", type=float, default=TOL, help="|G - b| allowed (default 0.005)")
    ap.add_argument("--lambda-ref", type=float, action="append", metavar="L",
                    help="the equilibrium multiplier to judge consensus against, once per "
                         "constraint (default: the LP's lambda*)")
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
    print()
    print("| run | k | reference | within 10 % from (held from) | final mean | spread / mean | "
          "effective apart, last 10 % (median, max) |")
    print("|---|---|---|---|---|---|---|")
    for d in args.dirs:
        for k, m in enumerate(multipliers(d, args.lambda_ref)):
            ref = "-" if m["reference"] is None else f"{m['reference']:.4g}"
            held = "-" if m["consensus_held_from"] is None else str(m["consensus_held_from"])
            got = "-" if m["consensus_reached"] is None else str(m["consensus_reached"])
            eff = "-" if m["eff_apart"] is None else \
                f"{100 * m['eff_apart'][0]:.1f} %, {100 * m['eff_apart'][1]:.1f} %"
            rel = m["spread"] / m["mean"] if m["mean"] > 0 else float("nan")
            print(f"| {d} | {k + 1} | {ref} | {got} ({held}) | {m['mean']:.4g} | "
                  f"{100 * rel:.2f} % | {eff} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
