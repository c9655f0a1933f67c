"""`cmarl recorder`: the recorder as its own process (Docker). It writes the run directory and,
when the last round is in, the summary and figures, then tells every role to stop."""

from __future__ import annotations

import os
import sys
import time

from environment import game_from_config
from environment.evaluation import run_bound
from runtime.config import load_config
from runtime.files import atomic_write
from runtime.messages import Stop
from runtime.shell import checkpoint_of, restart_reason, serve, session_for, setup

from .recorder import Recorder
from .summary import finish_interrupted_run, finish_recorded_run


def main(args) -> int:
    flag, keys = setup(args)
    cfg = load_config(None, args.config)
    game = game_from_config(cfg)
    bound = run_bound(cfg, game)  # refuses a lambda_max below what the game needs
    try:
        os.makedirs(args.out, exist_ok=True)
        atomic_write(os.path.join(args.out, "config.toml"), cfg.as_toml().encode())
    except OSError as exc:
        print(f"cmarl recorder: cannot write the run directory {args.out}: {exc.strerror}",
              file=sys.stderr)
        return 2
    path = checkpoint_of(args, "recorder")
    with session_for(args, lease_ms=cfg.lease_ms) as t:
        t.use_inbox(keys.metrics_inbox)
        role = Recorder.from_config(cfg, game, t, keys, args.out, checkpoint=path)
        role.restart_reason = restart_reason()
        clock = {}

        def complete():
            if "start" not in clock and role.last_row >= 0:
                clock["start"] = time.perf_counter()
            return role.complete

        why = serve(role, t, flag, watch_parent=False, until=complete)
        extra = {"run_id": args.run}
        if role.restarts:
            extra["restarts"] = role.restarts
        if why != "finished":
            # the rows still waiting for a report stay unwritten: metrics.csv holds whole rows
            # only, the ones a resume continues after
            role.log(f"exits: {why} at round {role.last_row}")
            # the run cannot complete without us: end every role (and a compose stack's
            # router) rather than leave them waiting
            t.put(keys.stop, Stop(f"the recorder ended: {why}").encode())
            if why in ("SIGTERM", "SIGINT") and role.final is not None:
                # `docker compose down` mid-run: the rows so far, marked as not the run's end
                wall = time.perf_counter() - clock.get("start", time.perf_counter())
                try:
                    s = finish_interrupted_run(cfg, args.out, game, bound, role, wall, why,
                                               extra=extra)
                    role.log(f"summary.json of the rows so far (round {s['round_reached']})")
                except Exception as exc:  # the signal is the news; this is said beside it
                    role.log(f"no summary of the stopped run: {exc}")
            return 1
        wall = time.perf_counter() - clock["start"]
        t.put(keys.stop, Stop("run complete").encode())
        if role.resumed:
            extra["steps_per_s"] = (cfg.steps - max(role.first_row, 0)) / wall \
                if wall > 0 else None
        summary = finish_recorded_run(cfg, args.out, game, bound, role, wall, extra=extra)
        if role.state_log is not None:
            role.state_log.remove()  # the run is complete: a new run may reuse its id
            role.history.remove()
        role.log(f"run complete: J = {summary['J']:.6g}, G - b = {summary['G_minus_b']}, "
                 f"live {summary['live_agents']}, {summary['steps_per_s']:.0f} rounds/s")
    return 0
