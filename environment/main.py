"""`cmarl env`: the environment server as its own process."""

from __future__ import annotations

from runtime.config import load_config
from runtime.shell import (checkpoint_of, restart_reason, resume_wait, serve, session_for,
                           setup)

from . import game_from_config
from .server import EnvironmentServer


def main(args) -> int:
    flag, keys = setup(args)
    cfg = load_config(None, args.config)
    game = game_from_config(cfg)
    path = checkpoint_of(args, "environment")
    with session_for(args, lease_ms=cfg.lease_ms) as t:
        t.use_inbox(keys.env_inbox)
        role = EnvironmentServer.from_config(cfg, game, t, keys, checkpoint=path)
        role.restart_reason = restart_reason()
        role.resume_wait = resume_wait(cfg.round_deadline)
        why = serve(role, t, flag)
        role.log(f"exits: {why}; dropped {dict(role.dropped) or 'nothing'}")
    done = why == "finished" and not role.stopped
    if done and role.state_log is not None:
        role.state_log.remove()  # a game played to its end is not resumed (a run id is reused)
    # 0 only when the game was played to its end: the launcher takes that exit for finished
    return 0 if done else 1
