"""`cmarl topology`: the topology service as its own process; it also answers the run's
config query (agents that join by hand fetch the config from it)."""

from __future__ import annotations

from runtime.config import load_config
from runtime.messages import Document
from runtime.shell import (checkpoint_of, restart_reason, resume_wait, serve, session_for,
                           setup)

from .service import TopologyService


def main(args) -> int:
    flag, keys = setup(args)
    cfg = load_config(None, args.config)
    path = checkpoint_of(args, "topology")
    with session_for(args, lease_ms=cfg.lease_ms) as t:
        role = TopologyService.from_config(cfg, t, keys, checkpoint=path)
        role.restart_reason = restart_reason()
        role.resume_wait = resume_wait(cfg.round_deadline)
        text = cfg.as_toml()
        t.serve(keys.config, lambda _req: Document("config", text).encode())
        why = serve(role, t, flag)
        role.log(f"exits: {why}; {role.matrices_checked} matrices checked doubly stochastic; "
                 f"dropped {dict(role.dropped) or 'nothing'}")
    if role.stopped and role.state_log is not None:
        role.state_log.remove()  # the run is over: a new run may reuse its id
    return 0
