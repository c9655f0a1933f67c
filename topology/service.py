"""The topology service role: owns membership and the consensus weights Xi^t.

It generates one matrix per round, in round order, over the current members, checks it doubly
stochastic, and sends each member its row, ``weights_ahead`` rounds ahead of the environment (the
environment's Tick says where it is). Rows once sent are final: a change of membership affects
the rounds not sent yet, and the agents fold the weight of a neighbour that is not there (SPEC 6).

Joining is a query on ``cmarl/<run>/join``: the service grants the asked id (a restart) or the
smallest free one, and answers with the first round whose rows list the joiner.

With a checkpoint path, the service saves its membership, its generator and the rows it has out
before it sends a batch or changes the members, and a service started on that file resumes
there: it sends each live agent its rows again and goes on drawing the same matrices.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from runtime import snapshots
from runtime.config import Config, max_agents
from runtime.files import StateFileError, StateLog, fields_of
from runtime.keys import Keys
from runtime.messages import (JOIN_AGAIN, JoinReply, JoinRequest, MessageError, Restart, Tick,
                              Weights, decode)
from runtime.role import Role, TokenGrace
from runtime.seeds import ROLE_TOPOLOGY, generator_at, role_rng
from runtime.transport import Transport

from .weights import WeightGenerator, check_doubly_stochastic_batch, generator_from_config


EXPIRY_MARGIN = 1.0  # seconds an id whose grace ended is refused still (JOIN_AGAIN)


class TopologyService(Role):
    name = "topology"

    KIND = "cmarl-topology"

    @classmethod
    def from_config(cls, cfg: Config, transport: Transport, keys: Keys,
                    log=None, checkpoint: str | None = None) -> "TopologyService":
        """The run's topology service: its configured generator over the initial agents, or,
        when ``checkpoint`` names a saved one of this run, resumed from it."""
        service = cls(cfg, generator_from_config(cfg), transport, keys,
                      role_rng(cfg.seed, ROLE_TOPOLOGY), range(cfg.agents), max_agents(cfg),
                      log=log, checkpoint=checkpoint)
        saved = service.state_log.load(keys.run_id) if service.state_log else None
        if saved is not None:
            service._restore(saved, checkpoint)
        return service

    def __init__(self, cfg: Config, generator: WeightGenerator, transport: Transport, keys: Keys,
                 rng: np.random.Generator, initial_agents, max_agents: int, log=None,
                 clock=time.monotonic, checkpoint: str | None = None):
        super().__init__(transport, keys, log)
        self.cfg = cfg
        self.generator = generator
        self.rng = rng
        self.members: list[int] = sorted(initial_agents)
        self.initial = frozenset(initial_agents)
        self.max_agents = max_agents
        self.live: set[int] = set()
        self.granted: dict[int, float] = {}  # id -> when granted, until its token is up
        self.clock = clock
        self.sent_until = 0  # rows of rounds < sent_until are out
        self.env_round = 0
        self.batch = max(1, cfg.weights_ahead // 2)
        self.sent: dict[int, dict[int, tuple]] = {}  # agent -> round -> (ids, weights) not stale
        self.matrices_checked = 0
        self.state_log = StateLog(checkpoint, self.KIND) if checkpoint else None
        self.snapshots = snapshots.folder(os.path.dirname(os.path.abspath(checkpoint))) \
            if checkpoint else None
        self.resumed_at: float | None = None  # when a resumed service started
        self.resume_wait = cfg.round_deadline  # how long it then waits for its members
        self.restart_reason = ""  # why we were restarted, as our supervisor tells it
        self.grace = TokenGrace.of(cfg, transport)
        self.expired_at: dict[int, float] = {}  # when an agent's grace ended (client mode)

    # -- checkpoint -------------------------------------------------------------------------------

    def _save(self) -> None:
        if self.state_log is None:
            return
        self.state_log.save({
            "run": self.keys.run_id, "seed": self.cfg.seed, "members": self.members,
            "sent_until": self.sent_until, "env_round": self.env_round,
            "rng": self.rng.bit_generator.state,
            "sent": {str(n): {str(r): [ids, np.asarray(w, float).tolist()]
                              for r, (ids, w) in rows.items()} for n, rows in self.sent.items()}})

    def _snapshot(self) -> None:
        """Before the batch of rounds from ``sent_until`` is drawn, when it holds a resume
        point: what draws the same rows from there on (runtime/snapshots.py). The rows out
        before it are not needed: a resumed run starts at the resume point."""
        first = self.sent_until
        snapshots.write_doc(snapshots.topology_path(self.snapshots, first), {
            "run": self.keys.run_id, "seed": self.cfg.seed, "members": self.members,
            "sent_until": first, "env_round": min(self.env_round, first),
            "rng": self.rng.bit_generator.state, "sent": {}})
        snapshots.prune(self.snapshots, "topology", snapshots.KEEP_TOPOLOGY)

    def _restore(self, doc: dict, path: str) -> None:
        with fields_of(path):
            if doc["seed"] != self.cfg.seed:
                raise StateFileError(f"{path} was saved by a run of seed {doc['seed']}, not "
                                     f"{self.cfg.seed}")
            members = [int(n) for n in doc["members"]]
            sent_until, env_round = int(doc["sent_until"]), int(doc["env_round"])
            if members != sorted(set(members)) or any(n >= self.max_agents for n in members) \
                    or not 0 <= env_round <= sent_until:
                raise StateFileError(f"{path} holds impossible members or rounds")
            sent = {int(n): {int(r): ([int(j) for j in ids], np.asarray(w, dtype=float))
                             for r, (ids, w) in rows.items()} for n, rows in doc["sent"].items()}
            rng = generator_at(doc["rng"])
        self.members, self.sent_until, self.env_round = members, sent_until, env_round
        self.sent, self.rng = sent, rng
        self.resumed_at = self.clock()
        self.log(f"resumes from {path}: rows out to round {sent_until}, members {members}")

    def start(self) -> None:
        t = self.transport
        self._handles = [
            t.subscribe(self.keys.tick, self.on_tick),
            t.subscribe(self.keys.stop, self.on_stop),
            t.watch_liveliness(self.keys.alive_agents, self.on_liveliness),
            t.serve(self.keys.join, self.on_join),
            t.declare_token(self.keys.alive_role("topology")),
        ]
        if self.resumed_at is not None:
            # the recorder keeps the restarts; a put nobody is known to hear is lost
            t.await_subscribers([self.keys.restart], self.cfg.round_deadline / 2)
            t.put(self.keys.restart, Restart("topology", self.env_round,
                                             self.restart_reason or "resumed").encode())
        self._send_ahead()

    def on_tick(self, key: str, payload: bytes) -> None:
        msg = self.decode(payload, Tick)
        if msg is None:
            return
        if msg.round > self.sent_until + self.cfg.weights_ahead or msg.round > self.cfg.steps + 1:
            # the environment cannot be past the rows it has, nor the run's end: not this run's
            return self.drop("tick beyond the rounds sent", f"step {msg.round}")
        self.env_round = max(self.env_round, msg.round)
        for rows in self.sent.values():
            for r in [r for r in rows if r < self.env_round - 1]:
                del rows[r]
        self._send_ahead()

    def on_liveliness(self, key: str, alive: bool) -> None:
        n = self.keys.agent_of(key)
        if n is None:
            return
        if alive:
            self.grace.back(n, self.clock())  # if it never left, rows sent to it may be lost
            self.live.add(n)
            self.granted.pop(n, None)
            self._resend(n)  # its rows may have gone out before it subscribed
        elif not self.grace.hold(n, self.clock()):
            self._gone(n)

    def _gone(self, n: int) -> None:
        self.live.discard(n)
        if n in self.members:
            self.members.remove(n)
            self._save()
            self.log(f"agent {n} left: out of the weights from round {self.sent_until}")

    def on_join(self, payload: bytes) -> bytes:
        try:
            req = decode(payload, JoinRequest)
        except MessageError as exc:
            self.drop("invalid join request", str(exc))
            return JoinReply(0, False, f"invalid request: {exc}", self.env_round).encode()
        if req.agent is not None:
            n = req.agent
            if n >= self.max_agents:
                return JoinReply(n, False, f"id {n} is beyond max_agents={self.max_agents}",
                                 self.env_round).encode()
            if self._settling(n):
                return JoinReply(n, False, f"{JOIN_AGAIN}: agent {n}'s token is gone, and it "
                                 f"counts as live for token_grace = {self.grace.seconds:g} s",
                                 self.env_round).encode()
            if n in self.live:
                return JoinReply(n, False, f"agent {n} is live already", self.env_round).encode()
        else:
            # first the start-up slots still waiting for their agent, then ids never used
            taken = self.live | self.granted.keys()
            free = [i for i in self.members if i not in taken] + \
                [i for i in range(self.max_agents) if i not in self.members and i not in taken
                 and not self._settling(i)]
            if not free:
                return JoinReply(0, False, f"no free id below max_agents={self.max_agents}",
                                 self.env_round).encode()
            n = free[0]
        self.granted[n] = self.clock()  # until its token appears, nobody else gets this id
        if n in self.members:
            first = 0  # listed in every row sent so far: a member from the start
        else:
            self.members = sorted(self.members + [n])
            first = self._rows_since_left(n)
            self._save()
            self.log(f"agent {n} joins: in the weights from round {first}")
        return JoinReply(n, True, "", first).encode()

    def _settling(self, n: int) -> bool:
        """Whether agent n's token went and may yet come back, or its grace ended here just
        now and perhaps not yet at the environment: a new process given n now would have its
        token taken for the old one's return."""
        return n in self.grace.since or \
            self.clock() - self.expired_at.get(n, -math.inf) < EXPIRY_MARGIN

    def _rows_since_left(self, n: int) -> int:
        """The first round of a (re)joiner's rows. An agent back soon after it left is still in
        the rows sent before it left for the rounds not played yet (rows once sent are final),
        and its neighbours count on its gossip there once the environment admits it again: it
        takes those rows too, rather than mixing alone until ``sent_until``. The rounds sent
        while it was out do not list it: there its row is itself alone. The rows go out when
        its token appears (``_resend``)."""
        rows = self.sent.get(n)
        if not rows:
            return self.sent_until
        first = min(rows)
        for r in range(first, self.sent_until):
            if r not in rows:
                rows[r] = ([n], np.ones(1))
        return first

    def poll(self, now: float) -> None:
        """A granted id whose agent never declared its token is freed again, and leaves the
        weights not sent yet (it would be a neighbour that never gossips). A resumed service
        drops, after the same wait, the members that left while it was down. A token lost
        for longer than the grace counts as its agent's leave."""
        for n in self.grace.expired(now):
            self.expired_at[n] = now
            self._gone(n)
        for n in self.grace.due(now):
            self._resend(n)
        if self.resumed_at is not None and now - self.resumed_at > self.resume_wait:
            self.resumed_at = None
            gone = [n for n in self.members if n not in self.live and n not in self.granted]
            if gone:
                self.members = [n for n in self.members if n not in gone]
                self._save()
                self.log(f"agents {gone} left while the service was down: out of the weights "
                         f"from round {self.sent_until}")
        for n, since in list(self.granted.items()):
            if n not in self.live and now - since > self.cfg.round_deadline:
                del self.granted[n]
                if n in self.members and n not in self.initial:  # start-up slots stay
                    self.members.remove(n)
                    self._save()
                    self.log(f"agent {n} was granted its id but never came: out of the weights "
                             f"from round {self.sent_until}")

    def _send_ahead(self) -> None:
        """Keep rows out for every round below env_round + weights_ahead."""
        target = self.env_round + self.cfg.weights_ahead
        batches = []
        while self.sent_until < target and not self.finished:
            if self.snapshots is not None and \
                    snapshots.points_in(self.cfg, self.sent_until, self.sent_until + self.batch):
                self._snapshot()
            batches.append(self._draw_batch(self.sent_until, self.batch))
            self.sent_until += self.batch
        if batches:
            self._save()  # before any of them goes out: what was sent is always on file
        for messages in batches:
            for n, msg in messages:
                self.transport.put(self.keys.weights(n), msg.encode())

    def _draw_batch(self, first: int, count: int) -> list:
        """The rows of rounds first..first+count-1, kept in ``sent``; the messages to send."""
        members = self.members
        if not members:
            return []
        xis = self.generator.batch(len(members), count, self.rng)
        check_doubly_stochastic_batch(xis, tol=1e-9)
        self.matrices_checked += count
        positive = xis > 0
        messages = []
        for i, n in enumerate(members):
            ids, ws = [], []
            flat = xis[:, i][positive[:, i]]  # the positive weights of every round, in order
            at = 0
            for pos in positive[:, i].tolist():
                row = [m for m, p in zip(members, pos) if p]
                ids.append(row)
                ws.append(flat[at:at + len(row)])
                at += len(row)
            cache = self.sent.setdefault(n, {})
            for k in range(count):
                cache[first + k] = (ids[k], ws[k])
            messages.append((n, Weights(n, first, ids, ws)))
        return messages

    def _resend(self, n: int) -> None:
        rows = self.sent.get(n)
        if not rows:
            return
        first = min(rows)
        rounds = range(first, max(rows) + 1)
        if any(r not in rows for r in rounds):
            return
        for start in range(first, rounds.stop, self.batch):  # no larger than a batch sent ahead
            part = range(start, min(start + self.batch, rounds.stop))
            self.transport.put(self.keys.weights(n),
                               Weights(n, start, [rows[r][0] for r in part],
                                       [rows[r][1] for r in part]).encode())

    def close(self) -> None:
        super().close()
        if self.state_log is not None:
            self.state_log.close()
