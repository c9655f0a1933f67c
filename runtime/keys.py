"""Key expressions of one run, all under ``cmarl/<run-id>/``.

Messages are addressed to their recipient (a key per receiving agent), so that an agent decodes
only what is meant for it: SPEC section 6 measured all-to-all delivery to cost N^2.

======================================  ===========================  ==========================
key                                     from -> to                   message
======================================  ===========================  ==========================
cmarl/<run>/agent/<n>/obs               environment -> agent n       Observation (private)
cmarl/<run>/agent/<n>/gossip/<sender>   agent sender -> agent n      Gossip
cmarl/<run>/agent/<n>/weights           topology -> agent n          Weights (row n, ahead)
cmarl/<run>/env/action/<n>              agent n -> environment       Action
cmarl/<run>/tick                        environment -> all roles     Tick (every few rounds)
cmarl/<run>/metrics/report/<n>          agent n -> recorder          Report
cmarl/<run>/metrics/event               topology, env -> recorder    Event (join / leave)
cmarl/<run>/metrics/restart             a resumed role -> recorder   Restart
cmarl/<run>/stop                        launcher -> all roles        Stop
cmarl/<run>/join                        agent -> topology (query)    JoinRequest / JoinReply
cmarl/<run>/config                      anyone -> topology (query)   Document (the run's TOML)
cmarl/<run>/status                      anyone -> recorder (query)   Document (JSON snapshot)
cmarl/<run>/alive/agent/<n>             liveliness token of agent n
cmarl/<run>/alive/<role>                liveliness token of env, topology, recorder
======================================  ===========================  ==========================
"""

from __future__ import annotations

import re

_RUN_ID = re.compile(r"[A-Za-z0-9_.-]{1,64}", re.ASCII)
_ID = re.compile(r"0|[1-9][0-9]{0,8}", re.ASCII)


def check_run_id(run_id: str) -> str:
    if not _RUN_ID.fullmatch(run_id):
        raise ValueError(
            f"run id {run_id!r} must be 1-64 characters of letters, digits, '.', '_' or '-'"
        )
    return run_id


class Keys:
    """All key expressions of run ``run_id``."""

    def __init__(self, run_id: str):
        self.run_id = check_run_id(run_id)
        self.prefix = f"cmarl/{run_id}"

    def agent_inbox(self, n: int) -> str:
        return f"{self.prefix}/agent/{n}/**"

    def obs(self, n: int) -> str:
        return f"{self.prefix}/agent/{n}/obs"

    def gossip(self, recipient: int, sender: int) -> str:
        return f"{self.prefix}/agent/{recipient}/gossip/{sender}"

    def weights(self, n: int) -> str:
        return f"{self.prefix}/agent/{n}/weights"

    def action(self, n: int) -> str:
        return f"{self.prefix}/env/action/{n}"

    @property
    def env_inbox(self) -> str:
        return f"{self.prefix}/env/**"

    @property
    def metrics_inbox(self) -> str:
        return f"{self.prefix}/metrics/**"

    @property
    def actions(self) -> str:
        return f"{self.prefix}/env/action/*"

    @property
    def tick(self) -> str:
        return f"{self.prefix}/tick"

    def report(self, n: int) -> str:
        return f"{self.prefix}/metrics/report/{n}"

    @property
    def reports(self) -> str:
        return f"{self.prefix}/metrics/report/*"

    @property
    def event(self) -> str:
        return f"{self.prefix}/metrics/event"

    @property
    def restart(self) -> str:
        return f"{self.prefix}/metrics/restart"

    @property
    def stop(self) -> str:
        return f"{self.prefix}/stop"

    @property
    def join(self) -> str:
        return f"{self.prefix}/join"

    @property
    def config(self) -> str:
        return f"{self.prefix}/config"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    def alive_agent(self, n: int) -> str:
        return f"{self.prefix}/alive/agent/{n}"

    @property
    def alive_agents(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    def alive_role(self, role: str) -> str:
        return f"{self.prefix}/alive/{role}"

    def agent_of(self, key: str) -> int | None:
        """The agent id at the end of an alive/agent/<n> or action/<n> key, or None."""
        tail = key.rsplit("/", 1)[-1]
        # canonical decimal only: "01" or "²" would alias or crash the roles that watch keys
        return int(tail) if _ID.fullmatch(tail) else None
