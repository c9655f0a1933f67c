"""The end of a run: its summary.json, config.toml, policy.npy and figures, and the table
`cmarl run` prints. One writer for every engine: loopback, Zenoh (in the launcher or in the
recorder's own process) and the fast path."""

from __future__ import annotations

import os

import numpy as np

from environment.evaluation import Bound
from runtime.config import Config
from runtime.files import atomic_write, write_json, write_npy

from .metrics import multiplier_spread


def finish_run(cfg: Config, out_dir: str, game, bound: Bound, metrics, wall: float,
               transport: str, live, events, dropped: int, extra: dict | None = None,
               figures: bool = True) -> dict:
    """config.toml, summary.json, policy.npy and (unless ``figures`` is off) the two figures,
    from the final row of ``metrics`` (a MetricsFile, or the recorder that holds one).
    ``events`` are (round, agent, event, reason) tuples."""
    from environment.evaluation import evaluation_kind

    final = metrics.final
    lams = final["multipliers"]
    J, G = final["J"], final["G"]
    market = sorted(int(x) for x in (final.get("ids") or live))
    bound = final_bound(cfg, game, bound, market)
    summary = {
        "steps": cfg.steps,
        "agents": cfg.agents,
        "seed": cfg.seed,
        "transport": transport,
        "game": cfg.game,
        "evaluation": evaluation_kind(game),
        "features": dict(cfg.game_params).get("features"),
        "J": J,
        "G": None if G is None else [float(g) for g in G],
        "b": [float(x) for x in np.atleast_1d(game.b)],
        "G_minus_b": None if G is None else [float(g - bb) for g, bb in zip(G, np.atleast_1d(game.b))],
        "lambda_mean": [float(x) for x in lams.mean(axis=0)],
        "lambda_spread": multiplier_spread(lams),
        "lp_bound": None if bound is None else
        {"J_star": bound.j_star, "lambda_star": [float(x) for x in bound.lambda_star]},
        "lp_market": market,  # the agents whose LP bound judges the final J: the last row's
        "J_over_J_star": None if J is None or bound is None or bound.j_star == 0
        else J / bound.j_star,
        "steps_per_s": cfg.steps / wall if wall > 0 else None,
        "wall_s": wall,
        "live_agents": sorted(int(x) for x in live),
        "events": [{"round": r, "agent": a, "event": w, "reason": why}
                   for (r, a, w, why) in events],
        "dropped_messages": dropped,
        "metrics_rows": metrics.rows_written,
        "completed": True,
    }
    if final.get("effective") is not None:  # the PID's lambda_eff, what step 1 uses
        eff = final["effective"]
        summary["eff_lambda_mean"] = [float(x) for x in eff.mean(axis=0)]
        summary["eff_lambda_spread"] = multiplier_spread(eff)
    if summary["evaluation"] == "monte carlo" and final.get("policy") is not None:
        # the final J and G were estimated: the same rollouts again, for their intervals
        from environment.evaluation import monte_carlo

        mc = monte_carlo(game, np.asarray(final["policy"]), tuple(final["ids"]))
        summary["monte_carlo"] = {"rollouts": mc.rollouts, "rounds": mc.rounds,
                                  "J_ci95": float(mc.J_half_width),
                                  "G_ci95": [float(x) for x in mc.G_half_width]}
    if extra:
        summary.update(extra)
    atomic_write(os.path.join(out_dir, "config.toml"), cfg.as_toml().encode())
    if final.get("policy") is not None:
        write_npy(os.path.join(out_dir, "policy.npy"), final["policy"])
    write_json(os.path.join(out_dir, "summary.json"), summary)
    if figures:
        from .plots import draw_figures

        draw_figures(out_dir)
    return summary


def final_bound(cfg: Config, game, bound: Bound, market) -> Bound | None:
    """The LP bound of the market the run ended with: ``bound`` (the starting market's) when
    that is the market of agents 0..agents-1, else the LP of ``market``, or None where that
    market has no bound (its constraint infeasible, or no tables)."""
    if bound is None or list(market) == list(range(cfg.agents)) or not market:
        return bound
    import sys

    from environment.evaluation import bound_key, lp_bound, slow_bound
    from runtime.config import ConfigError

    if slow_bound(cfg, game, market):
        print(f"cmarl: solving the LP of the final market (agents "
              f"{', '.join(map(str, market))}) to judge J; a game this size may take minutes",
              file=sys.stderr, flush=True)
    try:
        return lp_bound(game, members=tuple(market), key=bound_key(cfg))
    except ConfigError:
        return None


def finish_recorded_run(cfg: Config, out_dir: str, game, bound: Bound, recorder, wall: float,
                        extra: dict | None = None, figures: bool = True) -> dict:
    """finish_run for a Zenoh run, from what its recorder saw: who reported the last row,
    the join and leave events, the messages it refused."""
    events = [(e["round"], e["agent"], e["event"], e["reason"]) for e in recorder.events]
    return finish_run(cfg, out_dir, game, bound, recorder, wall, transport="zenoh",
                      live=recorder.final["ids"], events=events,
                      dropped=sum(recorder.dropped.values()), extra=extra, figures=figures)


def finish_interrupted_run(cfg: Config, out_dir: str, game, bound: Bound, recorder,
                           wall: float, why: str, extra: dict | None = None,
                           figures: bool = True) -> dict:
    """summary.json (and the figures) of a run stopped before its last round, from a recorder
    that has written a row, marked ``"completed": false``: the round its last whole row
    reached, and the exact J and G of its last evaluation with the round they are of."""
    last = recorder.last_eval  # (round, J, G) or None
    final = {**recorder.final, "J": last[1] if last else None,
             "G": None if last is None else np.asarray(last[2], dtype=float), "policy": None}
    reached = recorder.last_row
    return finish_recorded_run(cfg, out_dir, game, bound, _WithFinal(recorder, final), wall,
                               figures=figures, extra={
                                   **(extra or {}), "completed": False, "interrupted": why,
                                   "round_reached": reached,
                                   "evaluated_at": last[0] if last else None,
                                   # over the rounds this recorder saw (one resumed saw fewer)
                                   "steps_per_s": (reached - max(recorder.first_row, 0)) / wall
                                   if wall > 0 else None})


class _WithFinal:
    """A recorder as finish_recorded_run reads it, with another ``final`` row."""

    def __init__(self, recorder, final: dict):
        self._recorder, self.final = recorder, final

    def __getattr__(self, name):
        return getattr(self._recorder, name)


def _market_note(s: dict) -> str:
    market = s.get("lp_market")
    if market is None or market == list(range(s["agents"])):
        return ""
    return f" (of the final market: agents {', '.join(map(str, market))})"


def print_summary(s: dict, out: str, figures: bool = True) -> None:
    def f(x, spec=".6g"):
        return "-" if x is None else format(x, spec)

    def each(xs, spec=".6g"):
        return "-" if not xs else ", ".join(f(x, spec) for x in xs)

    lp = s.get("lp_bound")
    kind = {"monte carlo": "Monte Carlo"}.get(s.get("evaluation"), "exact")
    mc = s.get("monte_carlo")  # estimated: each with its 95 % interval
    ci = f" (95 %: {mc['rollouts']} rollouts x {mc['rounds']} rounds)" if mc else ""
    rows = [
        ("rounds", f(s["steps"], "d")),
        ("agents live at the end", ", ".join(map(str, s["live_agents"]))),
        (f"{kind} J (final joint policy)", f(s["J"]) + (f" +- {mc['J_ci95']:.2g}{ci}" if mc
                                                        else "")),
        ("LP bound J*", (f(lp["J_star"]) + _market_note(s)) if lp else
         "none (no tables to solve it on, or an infeasible final market)"),
        ("J / J*", f(s.get("J_over_J_star"), ".4f")),
        (f"{kind} G", each(s.get("G")) + (" +- " + each(mc["G_ci95"], ".2g") if mc else "")),
        ("G - b", each(s.get("G_minus_b"), "+.5f")),
        ("mean multiplier", each(s["lambda_mean"])),
        ("LP multiplier lambda*", each(lp["lambda_star"]) if lp else "-"),
        ("multiplier spread", f(s["lambda_spread"], ".3e")),
        ("rounds per second", f(s["steps_per_s"], ".1f")),
        ("wall time (s)", f(s["wall_s"], ".2f")),
        ("join/leave events", str(len(s.get("events", [])))),
        ("messages dropped", str(s.get("dropped_messages", 0))),
    ]
    resumed = [r["round"] for r in s.get("restarts", []) if r.get("role") == "run"]
    if resumed:  # cmarl run --resume: the rate and time are those since the last resume
        rows.append(("resumed at round", ", ".join(map(str, resumed))))
    width = max(len(k) for k, _ in rows)
    print()
    print("-" * (width + 24))
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    print("-" * (width + 24))
    print(f"wrote {out}/: config.toml metrics.csv summary.json policy.npy"
          + (" multipliers.png objective.png" if figures else ""))
