"""`cmarl env`: the environment server as its own process."""

from __future__ import annotations

from runtime.config import load_config
from runtime.shell import serve, session_for, setup

from . import game_from_config
from .server import EnvironmentServer


def main(args) -> int:
    flag, keys = setup(args)
    cfg = load_config(None, args.config)
    game = game_from_config(cfg)
    with session_for(args, lease_ms=cfg.lease_ms) as t:
        t.use_inbox(keys.env_inbox)
        role = EnvironmentServer.from_config(cfg, game, t, keys)
        why = serve(role, t, flag)
        role.log(f"exits: {why}; dropped {dict(role.dropped) or 'nothing'}")
    # 0 only when the game was played to its end: the launcher takes that exit for finished
    return 0 if why == "finished" and not role.stopped else 1
