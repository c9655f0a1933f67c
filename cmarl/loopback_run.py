"""A run with every role on one in-process loopback bus: deterministic for a given config.

The same role objects as a distributed run, each built by its ``from_config``, each with its own
LoopbackTransport on one LoopbackBus; the bus delivers in FIFO order on this thread.
"""

from __future__ import annotations

import os
import time

from agent import checkpoint as ckpt
from agent.learner import learner_from_config
from agent.role import AgentRole
from environment import game_from_config
from environment.evaluation import Bound, run_bound
from environment.server import EnvironmentServer
from recorder.recorder import Recorder
from recorder.summary import finish_run
from runtime.config import Config
from runtime.keys import Keys
from runtime.loopback import LoopbackBus, LoopbackTransport
from runtime.messages import JoinReply, JoinRequest, decode
from topology.service import TopologyService


class LoopbackRun:
    """Every role on one in-process bus; deterministic for a given config.

    ``advance(until)`` delivers messages until the environment reaches step ``until`` (or the
    run ends); tests use it to act on a run between steps (kill, freeze or add an agent)."""

    def __init__(self, cfg: Config, out_dir: str, quiet: bool = False, clock=None,
                 bound: Bound | None = None, checkpoints: str | None = None,
                 tokens_follow_links: bool = False, resume=None):
        self.cfg = cfg
        self.out_dir = out_dir
        self.log = (lambda text: None) if quiet else None
        self.game = game_from_config(cfg)
        self.bound = run_bound(cfg, self.game) if bound is None else bound
        self.bus = LoopbackBus()
        self.keys = Keys("loopback")
        self.checkpoints = checkpoints
        # with ``tokens_follow_links``, every role's transport behaves as a Zenoh client's
        # (``LoopbackTransport.link``), and the roles give a lost token the config's grace
        self.tokens_follow_links = tokens_follow_links
        self.recorder = self._recorder()
        if resume is not None:
            from .resume import mark

            mark(self.recorder, resume)
        # ``resume`` (a cmarl/resume.Plan, prepared): every role from its snapshot of the point
        self.agents = [self._agent(n, resume) for n in
                       (range(cfg.agents) if resume is None else resume.market)]
        # with ``checkpoints`` (a folder), the environment, the topology and the recorder save
        # where they stand there, and ``restart`` can replace one by one resumed from its file
        self.topology = self._topology()
        self.env = self._env()
        if clock is not None:
            for role in (self.env, self.topology, self.recorder, *self.agents):
                role.clock = clock
        self.wall = 0.0

    def _transport(self) -> LoopbackTransport:
        t = LoopbackTransport(self.bus)
        t.tokens_follow_links = self.tokens_follow_links
        return t

    def _agent(self, n: int, resume=None) -> AgentRole:
        """Agent n; with ``checkpoints``, saving its checkpoints and resume points there as a
        process does; with ``resume``, from its snapshot of that point."""
        state = rng = fields = None
        if resume is not None:
            state, rng, fields = ckpt.load_point(
                self.checkpoints, n, resume.point,
                learner_from_config(n, self.cfg, self.game), self.keys.run_id, self.cfg)
        agent = AgentRole.from_config(self.cfg, self.game, self._transport(), self.keys, n,
                                      state=state, rng=rng, log=self.log,
                                      checkpoint=self._save_agent if self.checkpoints else None)
        if fields is not None:
            agent.resume_at(fields)
        return agent

    def _save_agent(self, agent: AgentRole, resume=None) -> None:
        ckpt.save_role(self.checkpoints, agent, self.keys.run_id, self.cfg, resume)

    def _path(self, name: str) -> str | None:
        return None if self.checkpoints is None else os.path.join(self.checkpoints, name)

    def _topology(self) -> TopologyService:
        return TopologyService.from_config(self.cfg, self._transport(), self.keys,
                                           log=self.log, checkpoint=self._path("topology.jsonl"))

    def _env(self) -> EnvironmentServer:
        return EnvironmentServer.from_config(self.cfg, self.game, self._transport(),
                                             self.keys, log=self.log,
                                             checkpoint=self._path("environment.jsonl"))

    def _recorder(self) -> Recorder:
        return Recorder.from_config(self.cfg, self.game, self._transport(), self.keys,
                                    self.out_dir, log=self.log,
                                    checkpoint=self._path("recorder.jsonl"))

    def restart(self, role: str, away: int = 0) -> None:
        """The ``env``, ``topology`` or ``recorder`` dies (its transport closes, its messages in
        flight are lost); the others go on for ``away`` deliveries; then a new one resumes from
        its checkpoint, as a supervisor restarts one."""
        old = getattr(self, role)
        old.close()
        old.transport.close()
        if away:
            self.bus.run(max_deliveries=away)
        new = {"env": self._env, "topology": self._topology, "recorder": self._recorder}[role]()
        if role == "env":
            new.clock = old.clock
        setattr(self, role, new)
        new.start()

    def start(self) -> None:
        self.recorder.start()
        for a in self.agents:
            a.start()
        self.topology.start()
        self.env.start()

    def add_agent(self, agent_id: int | None = None, resume=None):
        """A new agent joins as over Zenoh: a join query for an id, then its role starts;
        ``resume`` = (state, rng) from its checkpoint (agent/checkpoint.load), as a restarted
        agent does."""
        state, rng = resume if resume is not None else (None, None)
        t = self._transport()
        reply = decode(t.query(self.keys.join, JoinRequest(agent_id).encode(), 1.0),
                       JoinReply)
        if not reply.accepted:
            raise RuntimeError(reply.reason)
        agent = AgentRole.from_config(self.cfg, self.game, t, self.keys, reply.agent,
                                      state=state, rng=rng, log=self.log,
                                      first_gossip_round=reply.round,
                                      checkpoint=self._save_agent if self.checkpoints else None)
        agent.clock = self.env.clock
        self.agents.append(agent)
        agent.start()
        return agent

    def advance(self, until: int | None = None, progress=None) -> None:
        started = time.perf_counter()
        while self.bus.pending() and (until is None or self.env.k < until):
            self.bus.run(max_deliveries=20000 if until is None else 1)
            if progress is not None:
                progress(min(self.env.k, self.cfg.steps))
        self.wall += time.perf_counter() - started

    def roles(self):
        return [self.recorder, *self.agents, self.topology, self.env]

    def finish(self, figures: bool = True) -> dict:
        self.recorder.flush_all()
        for r in self.roles():
            r.close()
        if not self.recorder.complete:
            failed = [r for r in self.roles() if r.failed]
            why = ""
            if failed:
                more = f"; and {len(failed) - 1} more" if len(failed) > 1 else ""
                why = f" ({failed[0].name}: {failed[0].failed}{more})"
            raise RuntimeError(f"the loopback run stopped at round {self.recorder.last_row} of "
                               f"{self.cfg.steps}{why}")
        dropped = sum(sum(r.dropped.values()) for r in self.roles())
        events = [(e["round"], e["agent"], e["event"], e["reason"]) for e in self.recorder.events]
        return finish_run(self.cfg, self.out_dir, self.game, self.bound, self.recorder, self.wall,
                          transport="loopback", live=self.recorder.final["ids"],
                          events=events, dropped=dropped, figures=figures,
                          extra={"restarts": self.recorder.restarts}
                          if self.recorder.restarts else None)


def run_loopback(cfg: Config, out_dir: str, progress=None, quiet: bool = False,
                 figures: bool = True, bound: Bound | None = None) -> dict:
    """Every role on one in-process bus; deterministic for a given config."""
    run = LoopbackRun(cfg, out_dir, quiet=quiet, bound=bound)
    run.start()
    run.advance(progress=progress)
    return run.finish(figures=figures)
