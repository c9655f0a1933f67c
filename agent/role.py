"""The agent role: drives agent/learner.py from messages, and owns agent n's state alone.

Message flow of agent n (SPEC 6, pipelined):

- ``Observation(k)`` brings a^{k-1}, s^k, c_n^k, g_n^k. With a^{k-1} round t = k-2 is complete:
  the local update (steps 1, 4-10) runs, then a_n^k ~ pi_{theta^{k-1}}(.|s^k) goes out at once,
  then the gossip of round t starts. The round-t update needs lambda^t and w^t, the result of the
  gossip of round t-1: that had a whole environment round trip to finish.
- ``Weights`` brings rows of Xi^t ahead of need; ``Gossip(t)`` from a neighbour brings its w~,
  lambda^t and tracker y^t. When every neighbour of round t has spoken, step 11 mixes them.

Who takes part in the gossip of round t: exactly the agents that did the update of round t, that
is the agents in the market at steps t and t+1 (every agent sees those two joint actions). A
neighbour of the topology's row outside that set, or one whose liveliness is gone, has its weight
folded into agent n's own weight for that round (SPEC 6). The matrix stays symmetric, so the
mixing stays doubly stochastic among those who take part.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from runtime import snapshots
from runtime.config import Config, max_agents
from runtime.keys import Keys
from runtime.messages import Action, Gossip, Observation, Report, Weights
from runtime.role import Resend, Role, TokenGrace
from runtime.seeds import ROLE_AGENT, role_rng
from runtime.transport import Transport

from .learner import Learner, Shared, learner_from_config
from .pipeline import Pipeline, Round, observation_fault, same_step
from .rule import State

RECORDER = "recorder"  # in our TokenGrace's schedule beside the neighbours' ids
GOSSIP_WINDOW = 64  # rounds ahead a neighbour's gossip is buffered; further ahead is refused
# Of the round deadline, the share an agent waits for a live neighbour's gossip. The environment
# waits the whole deadline for our next action, which waits on this mixing: with the same wait,
# the two deadlines expire together, and the environment dropped the agents that waited for a
# silent neighbour rather than the silent one (every agent but it, one by one).
GOSSIP_SHARE = 0.5
# Reports kept to send again to a recorder that comes back. The environment starts no step while
# the recorder is away, so only those of the steps in flight when it went are missed: a lease's
# worth at most (a frozen or cut-off recorder). Kept: two leases at 1000 rounds/s, at least 256,
# at most 20,000 (some 30 MB).
def reports_kept(cfg) -> int:
    return min(20_000, max(256, 2 * cfg.lease_ms // cfg.log_every))


@dataclass
class _Mixing:
    """The gossip of one round in progress."""

    round: int
    participants: frozenset  # agents that did the update of this round
    row: tuple | None = None  # (ids, weights) after folding; None until the weights arrive
    expected: set = field(default_factory=set)
    started: float = 0.0


def observation_fields(obs: Observation) -> dict:
    """An observation's fields as JSON keeps them exactly (floats by their repr)."""
    return {"round": obs.round, "members": None if obs.members is None else list(obs.members),
            "actions": None if obs.actions is None else list(obs.actions), "state": obs.state,
            "cost": obs.cost, "g": None if obs.constraint_costs is None else
            [float(x) for x in obs.constraint_costs]}


def observation_from(agent: int, f: dict) -> Observation:
    return Observation(f["round"], agent, None if f["members"] is None else tuple(f["members"]),
                       None if f["actions"] is None else tuple(f["actions"]), f["state"],
                       f["cost"], None if f["g"] is None else np.asarray(f["g"], dtype=float))


def fold_row(me: int, ids, weights, present) -> tuple[list, list, int]:
    """Agent ``me``'s row of Xi^t restricted to the neighbours in ``present``: an absent
    neighbour's weight folds into ``me``'s own (SPEC 6), summed in ascending id. The matrix
    stays symmetric, so the mixing stays doubly stochastic among those who take part. Returns
    (ids, weights, the position of ``me``), ascending id, ``me`` included."""
    keep_ids, keep_w, own = [], [], 0.0
    for j, xi in zip(ids, weights):
        if j != me and j in present:
            keep_ids.append(j)
            keep_w.append(xi)
        else:
            own += xi
    pos = sum(1 for j in keep_ids if j < me)
    keep_ids.insert(pos, me)
    keep_w.insert(pos, own)
    return keep_ids, keep_w, pos


class AgentRole(Role):
    name = "agent"

    def __init__(self, agent_id: int, cfg: Config, game, transport: Transport, keys: Keys,
                 rng: np.random.Generator, state: State | None = None,
                 first_gossip_round: int = 0, log=None, clock=time.monotonic,
                 checkpoint=None, max_agents: int = 1 << 16, env_timeout: float | None = None,
                 learner: Learner | None = None):
        super().__init__(transport, keys, log)
        self.name = f"agent {agent_id}"
        self.id = agent_id
        self.cfg = cfg
        self.game = game
        self.rng = rng
        self.b = np.asarray(game.b, dtype=float)
        # the learning rule and agent n's private state: the role only moves bytes to and from it
        self.learner = learner if learner is not None else \
            learner_from_config(agent_id, cfg, game, state)
        # Rows of Xi^t before this round do not list us (we were not a member yet): alone there.
        self.first_gossip_round = first_gossip_round
        self.clock = clock
        self.checkpoint = checkpoint  # callable(agent) or None
        self.rows: dict[int, tuple] = {}
        self.inbox: dict[int, dict[int, tuple]] = {}
        self.dead: set[int] = set()
        self.mixing: _Mixing | None = None
        self.waiting: list[Observation] = []  # observations held until the mixing is done
        self.pipeline = Pipeline()  # which round each observation completes
        self._actions_of = getattr(game, "actions_of", None)  # agents' own action set sizes
        self.last_action = None
        self.acted_on: Observation | None = None  # the observation last_action answered
        self.rounds_done = 0
        self.resumed_round: int | None = None  # set by resume_at
        # the state after the last completed round: what a checkpoint saves (mid-round, the
        # live state holds an unmixed critic and a multiplier not yet stepped)
        self.committed = (self.learner.state, first_gossip_round)
        self.max_agents = max_agents
        self.reports = Resend(keys.report(agent_id), reports_kept(cfg))
        self.recorder_gone: int | None = None  # reports sent when the recorder's token went
        self.recents = 0  # how many of the last reports go again while the recorder is due
        self._alts_cache = None
        # A missing environment must not leave us waiting forever: with ``env_timeout`` set
        # (process runs), give up when its token has not been seen for env_timeout seconds
        # before our first observation, or has been gone for a round deadline mid-run.
        self.env_timeout = env_timeout
        self.env_since = clock()  # since when the environment's token has not been up; None: up
        self.grace = TokenGrace.of(cfg, transport)
        # With a grace: our gossip of the last two rounds, per neighbour, to send again to one
        # whose token comes back (a neighbour is at most one mixing behind us).
        self.sent_gossip: dict[int, Resend] | None = {} if self.grace.seconds > 0 else None

    @classmethod
    def from_config(cls, cfg: Config, game, transport: Transport, keys: Keys, agent_id: int,
                    state: State | None = None, rng: np.random.Generator | None = None,
                    **kw) -> "AgentRole":
        """Agent ``agent_id`` of the run: a fresh generator from the run's seed unless one is
        resumed from a checkpoint with ``state``."""
        rng = rng if rng is not None else role_rng(cfg.seed, ROLE_AGENT, agent_id)
        return cls(agent_id, cfg, game, transport, keys, rng, state=state,
                   max_agents=max_agents(cfg), **kw)

    # -- wiring -----------------------------------------------------------------------------------

    def start(self) -> None:
        t = self.transport
        self._handles = [
            t.subscribe(self.keys.agent_inbox(self.id), self.on_message),
            t.subscribe(self.keys.stop, self.on_stop),
            t.watch_liveliness(self.keys.alive_agents, self.on_liveliness),
            t.watch_liveliness(self.keys.alive_role("recorder"), self.on_recorder),
        ]
        if self.env_timeout is not None:
            self._handles.append(t.watch_liveliness(self.keys.alive_role("env"), self.on_env))
            self.env_since = self.clock()
            if not self._await_reach():
                return
        # our token lets the game start with us: last, once what we send can arrive
        self._handles.append(t.declare_token(self.keys.alive_agent(self.id)))
        if self.resumed_round is not None:
            self._report(self.resumed_round)

    def _await_reach(self) -> bool:
        """A put that no known subscriber matches is lost: before our token says we are here,
        our first action and report must reach the environment and the recorder, and (at the
        start of a run) our first gossip the other initial agents."""
        t, run, wait = self.transport, self.keys.run_id, self.env_timeout
        if t.await_subscribers([self.keys.action(self.id)], wait):
            self.fail(self._no_env(wait))
            return False
        if t.await_subscribers([self.keys.report(self.id)], wait):
            self.fail(f"no recorder of run {run!r} within {wait:g} s; giving up")
            return False
        if self.first_gossip_round == 0 and self.id < self.cfg.agents:
            peers = [self.keys.gossip(j, self.id) for j in range(self.cfg.agents) if j != self.id]
            missing = t.await_subscribers(peers, wait)
            if missing:  # they may have gone already: the deadline covers them
                self.log(f"no subscriber yet for {', '.join(missing)}; going on")
        return True

    @property
    def env_up(self) -> bool:
        return self.env_since is None

    def on_recorder(self, key: str, alive: bool) -> None:
        """A recorder that comes back (restarted, resumed from its checkpoint) gets our recent
        reports again: it keeps those of the rows it has not written. With a grace (client
        mode), those sent since it went, and a few before, go again for a grace period."""
        if not alive:
            if self.recorder_gone is None:
                self.recorder_gone = self.reports.sent
        elif self.recorder_gone is not None:
            self.recents = self.reports.sent - self.recorder_gone + 8
            self.recorder_gone = None
            self.reports.again(self.transport)
            self.grace.again(RECORDER, self.clock())

    def on_env(self, key: str, alive: bool) -> None:
        self.env_since = None if alive else self.clock()

    def _no_env(self, waited: float) -> str:
        return f"no environment of run {self.keys.run_id!r} within {waited:g} s; giving up"

    def on_message(self, key: str, payload: bytes) -> None:
        if self.finished:
            return
        kind = key.rsplit("/", 2)
        if kind[-1] == "obs":
            msg = self.decode(payload, Observation)
            if msg is not None:
                self.on_observation(msg)
        elif kind[-1] == "weights":
            msg = self.decode(payload, Weights)
            if msg is not None:
                self.on_weights(msg)
        elif kind[-2] == "gossip":
            msg = self.decode(payload, Gossip)
            if msg is not None:
                if str(msg.sender) != kind[-1]:
                    self.drop("gossip sender differs from its key")
                else:
                    self.on_gossip(msg)
        else:
            self.drop("unknown key", key)

    def on_liveliness(self, key: str, alive: bool) -> None:
        n = self.keys.agent_of(key)
        if n is None or n == self.id:
            return
        if alive:
            if self.grace.back(n, self.clock()):  # it never left; our gossip may be lost
                self._gossip_again(n)
            self.dead.discard(n)
        elif not self.grace.hold(n, self.clock()):
            self._gone(n)

    def _gone(self, n: int) -> None:
        self.dead.add(n)
        if self.mixing is not None and n in self.mixing.expected:
            self.mixing.expected.discard(n)
            self._try_finish_mixing()

    def _gossip_again(self, n: int) -> None:
        sent = self.sent_gossip.get(n) if self.sent_gossip is not None else None
        if sent is not None:
            sent.again(self.transport)

    # -- observations: the environment's step -----------------------------------------------------

    def on_observation(self, obs: Observation) -> None:
        if obs.agent != self.id:
            return self.drop("observation for another agent")
        if obs.round > self.cfg.steps + 1:
            return self.drop("observation beyond the run's last step", f"step {obs.round}")
        if self.acted_on is not None and same_step(obs, self.acted_on):
            # a restarted environment asks for step k again: the same action, not a new draw
            k, a = self.last_action
            self.transport.put(self.keys.action(self.id), Action(k, self.id, a).encode())
            return
        if any(same_step(obs, held) for held in self.waiting):
            return self.drop("duplicate observation", f"step {obs.round}")
        if obs.first and self.last_action is not None:
            if obs.round < self.last_action[0]:  # a step before the last we played: stale
                return self.drop("first observation of a step already played",
                                 f"step {obs.round}")
            # The environment admits us anew (at the step we last played, if the market
            # emptied then, or later): it had dropped us (frozen, or cut off for longer
            # than the lease) and our token came back. Our round is stale and the topology has
            # no rows for us: end, and let a restart resume from our checkpoint.
            return self.fail(f"readmitted at step {obs.round} after being dropped from the "
                             f"market after step {self.last_action[0]} (frozen or cut off for "
                             f"longer than the lease); restart this agent to rejoin: it resumes "
                             f"from its checkpoint")
        fault = observation_fault(obs, self.game.n_states, self.game.n_actions, self.b.size,
                                  self.last_action, self._actions_of)
        if fault is not None:
            return self.drop(*fault)
        if self.mixing is not None or self.waiting:
            self.waiting.append(obs)
            return
        self._process(obs)

    def _process(self, obs: Observation) -> None:
        self.acted_on = None if obs.final else obs
        completed = self.pipeline.take(obs)
        if obs.first:  # the start (or restart) of our pipeline at step k: nothing to update
            self._act(obs.round, obs.state)
            return
        if completed is not None:
            self._local_round(completed)  # round t = k-2
        if not obs.final:
            self._act(obs.round, obs.state)  # the critical path: out before the gossip
        if self.mixing is not None:
            self._start_mixing()
        elif obs.final:
            self._finish()

    def _act(self, k: int, s: int) -> None:
        """a_n^k ~ pi_{theta}( . | s^k), sent before any further learning work."""
        a = self.learner.act(s, self.rng)
        self.last_action = (k, a)
        self.transport.put(self.keys.action(self.id), Action(k, self.id, a).encode())
        if k == 0 and self.rounds_done == 0:
            self._report(0)

    def _local_round(self, r: Round) -> None:
        i = r.members.index(self.id)
        j = r.next_members.index(self.id)
        # phi(s, a) is the row a_n of phi(s, (a', a_{-n})): one feature evaluation per round,
        # and this round's alternatives at (s^{t+1}, a^{t+1}) are the next round's at s^t.
        alts_now = self._alternatives(r.state, r.members, r.actions, i)
        alts_next = self._alternatives(r.next_state, r.next_members, r.next_actions, j)
        # theta^{t+1} from here on; the critic is w~ until the mixing
        self.learner.local(r.t, r.cost, r.constraint_costs, r.state, r.actions[i], alts_now,
                           alts_next[r.next_actions[j]], restart=r.next_members != r.members)
        self.mixing = _Mixing(r.t, frozenset(r.members) & frozenset(r.next_members))

    def _alternatives(self, s, members, actions, i):
        key = (s, members, actions)
        if self._alts_cache is not None and self._alts_cache[0] == key:
            return self._alts_cache[1]
        alts = self.game.critic_features_alternatives(s, members, actions, i)
        self._alts_cache = (key, alts)
        return alts

    # -- gossip: step 11 ---------------------------------------------------------------------------

    def on_weights(self, msg: Weights) -> None:
        if msg.agent != self.id:
            return self.drop("weights for another agent")
        if self.mixing is not None:
            floor = self.mixing.round
        elif self.pipeline.round is not None:
            floor = self.pipeline.round
        else:  # not started yet: the rows we need begin where the service put us in
            floor = self.first_gossip_round
        ceiling = floor + 4 * self.cfg.weights_ahead  # the service is never further ahead
        for i, (ids, w) in enumerate(zip(msg.ids, msg.weights)):
            r = msg.first_round + i
            if floor <= r < ceiling:
                self.rows[r] = (ids, w)
            elif r >= ceiling:
                self.drop("weights too far ahead", f"round {r}")
                break
        if self.mixing is not None and self.mixing.row is None:
            self._start_mixing()

    def on_gossip(self, msg: Gossip) -> None:
        if msg.recipient != self.id:
            return self.drop("gossip for another agent")
        if msg.critic.shape != (self.learner.critic_dim,) or msg.multiplier.shape != self.b.shape \
                or msg.tracker.shape != self.b.shape:
            return self.drop("gossip vectors of the wrong size")
        current = self.mixing.round if self.mixing is not None else (self.pipeline.round or 0)
        if msg.round < current:
            return self.drop("gossip of a past round")
        if msg.round > current + GOSSIP_WINDOW:
            return self.drop("gossip too far ahead")
        if msg.sender >= self.max_agents:
            return self.drop("gossip from an id beyond max_agents")
        box = self.inbox.setdefault(msg.round, {})
        if msg.sender in box:
            return self.drop("duplicate gossip")
        box[msg.sender] = Shared(msg.critic, msg.multiplier, msg.tracker)
        if self.mixing is not None and self.mixing.round == msg.round:
            self._try_finish_mixing()

    def _row(self, t: int):
        if t < self.first_gossip_round:
            return (self.id,), np.ones(1)
        return self.rows.get(t)

    def _start_mixing(self) -> None:
        m = self.mixing
        row = self._row(m.round)
        if row is None:
            return  # weights not here yet: on_weights resumes
        self.rows.pop(m.round, None)
        ids, weights, _own = fold_row(self.id, *row, m.participants - self.dead)
        if not self.learner.finite():
            # gossip of it would be refused by every neighbour: say why, rather than stall
            return self.fail(f"the learning diverged at round {m.round}: the critic, the "
                             f"multiplier or the policy parameters are no longer finite "
                             f"(step sizes alpha0, beta0 or gamma0 too large?)")
        sh = self.learner.shared()
        for j in ids:
            if j == self.id:
                continue
            payload = Gossip(m.round, self.id, j, sh.critic, sh.multiplier, sh.tracker).encode()
            if self.sent_gossip is None:
                self.transport.put(self.keys.gossip(j, self.id), payload)
            else:
                if j not in self.sent_gossip:
                    self.sent_gossip[j] = Resend(self.keys.gossip(j, self.id), 2)
                self.sent_gossip[j].put(self.transport, payload)
        m.row = (ids, weights)
        m.expected = set(ids) - {self.id}
        m.started = self.clock()  # the deadline counts from when we could first gossip
        self._try_finish_mixing()

    def _try_finish_mixing(self) -> None:
        m = self.mixing
        if m is None or m.row is None:
            return
        box = self.inbox.get(m.round, {})
        if not m.expected <= box.keys():
            return
        # neighbours that left after the row was made fold into our weight too
        ids, weights, own = fold_row(self.id, *m.row, box.keys())
        self.learner.mix(m.round, weights, [box[j] for j in ids if j != self.id], own)
        self.committed = (self.learner.state, m.round + 1)
        self.inbox.pop(m.round, None)
        for r in [r for r in self.inbox if r <= m.round]:
            del self.inbox[r]
        self.mixing = None
        self.rounds_done += 1
        done = m.round + 1
        if done % self.cfg.log_every == 0 or done == self.cfg.steps:
            self._report(done)
        if self.checkpoint is not None and self.cfg.checkpoint_every and \
                done % self.cfg.checkpoint_every == 0:
            # at a resume point, what restarts this agent exactly here with the whole run
            self.checkpoint(self, self.resume_fields() if snapshots.is_point(self.cfg, done)
                            else None)
        if self.pipeline.done and not self.waiting:
            self._finish()
            return
        while self.waiting and self.mixing is None and not self.finished:
            self._process(self.waiting.pop(0))

    def poll(self, now: float) -> None:
        """A live neighbour that does not gossip within the round deadline is left out of
        this round, like a departed one; the run must not stall on a hung peer. Nor on a
        missing environment (``env_timeout``). A neighbour's token lost for longer than the
        grace counts as its leave."""
        for n in self.grace.expired(now):
            self._gone(n)
        for n in self.grace.due(now):
            if n == RECORDER:
                self.reports.again(self.transport, self.recents)
            else:
                self._gossip_again(n)
        if self.env_timeout is not None and not self.finished and self.env_since is not None:
            started = self.pipeline.round is not None
            limit = self.cfg.round_deadline if started else self.env_timeout
            if now - self.env_since > limit:
                return self.fail(
                    f"the environment of run {self.keys.run_id!r} has been gone for "
                    f"{limit:g} s since round {self.pipeline.round}; giving up" if started else
                    self._no_env(limit))
        m = self.mixing
        if m is None or m.row is None or not m.expected:
            return
        wait = GOSSIP_SHARE * self.cfg.round_deadline
        if now - m.started > wait:
            box = self.inbox.get(m.round, {})
            late = sorted(m.expected - box.keys())
            self.log(f"round {m.round}: no gossip from {late} within {wait:g} s; mixing "
                     f"without them")
            m.expected -= set(late)
            self._try_finish_mixing()

    # -- resume points (runtime/snapshots.py) ------------------------------------------------------

    def resume_fields(self) -> dict:
        """Right after the commit of round R - 1: besides the learner's state and the
        generator, what this agent holds of the game. Observation R + 1 (the one it acted on
        last), its action, and its pipeline. A run resumed at R sends observation R + 1 again,
        and the agent answers it as now."""
        obs, p = self.acted_on, self.pipeline
        return {
            "round": self.committed[1], "first_gossip_round": self.first_gossip_round,
            "last_action": list(self.last_action),
            "acted_on": None if obs is None else observation_fields(obs),
            "pipeline": {"round": p.round,
                         "before": None if p.before is None else
                         [p.before[0], list(p.before[1]), list(p.before[2])],
                         "after": None if p.after is None else
                         [p.after[0], p.after[1],
                          None if p.after[2] is None else [float(x) for x in p.after[2]]]}}

    def resume_at(self, fields: dict) -> None:
        """Take up what ``resume_fields`` saved (checked by agent/checkpoint.py): round R
        committed, observation R + 1 answered. The report of round R goes again once we start
        (the recorder writes that row anew)."""
        p = fields["pipeline"]
        self.pipeline.round = p["round"]
        b, a = p["before"], p["after"]
        self.pipeline.before = None if b is None else (b[0], tuple(b[1]), tuple(b[2]))
        self.pipeline.after = None if a is None else (
            a[0], a[1], None if a[2] is None else np.asarray(a[2], dtype=float))
        self.last_action = tuple(fields["last_action"])
        self.acted_on = None if fields["acted_on"] is None else \
            observation_from(self.id, fields["acted_on"])
        self.first_gossip_round = fields["first_gossip_round"]
        self.committed = (self.learner.state, fields["round"])
        self.resumed_round = fields["round"]

    # -- reporting --------------------------------------------------------------------------------

    def policy(self) -> np.ndarray:
        return self.learner.policy_table()

    def _report(self, done: int) -> None:
        evaluate = done % self.cfg.eval_every == 0 or done == self.cfg.steps
        table = self.policy() if evaluate else None
        payload = Report(done, self.id, self.learner.multiplier, self.learner.critic,
                         None if table is None else table.ravel(), self.game.n_states,
                         self.game.n_actions, self.learner.effective_multiplier()).encode()
        self.reports.put(self.transport, payload)

    def _finish(self) -> None:
        if self.checkpoint is not None:
            self.checkpoint(self)
        self.finished = True
