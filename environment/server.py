"""The environment server role: owns the game, its generator and the market.

Each step k it sends agent n only agent n's observation (a^{k-1}, s^k, c_n^k, g_n^k), gathers
the actions a^k of the agents in the market, and moves the game on. The market is who acts: an
agent enters it when its liveliness token appears (at the start, or when it joins) and leaves it
when its token goes or when it misses the round deadline. N in the price is the market's size.

With a checkpoint path, the server saves where the game stands (step, state, generator, market,
the observations of the step) before it sends anything of a new step, and a server started on
that file resumes there: it sends the step's observations again, and an agent that had already
acted on them sends its action again (agent/role.py). With no change of membership the game
goes on exactly as if nothing had happened.
"""

from __future__ import annotations

import os
import time
from collections import deque

import numpy as np

from runtime import snapshots
from runtime.config import Config
from runtime.files import StateFileError, StateLog, fields_of
from runtime.keys import Keys
from runtime.messages import TICK_EVERY, Action, Event, Observation, Restart, Tick
from runtime.role import Role, TokenGrace
from runtime.seeds import ROLE_ENV, generator_at, role_rng
from runtime.transport import Transport

RECENT_EVENTS = 1000


class EnvironmentServer(Role):
    name = "environment"

    KIND = "cmarl-environment"

    @classmethod
    def from_config(cls, cfg: Config, game, transport: Transport, keys: Keys,
                    log=None, checkpoint: str | None = None) -> "EnvironmentServer":
        """The run's environment over its initial market 0..agents-1, or, when ``checkpoint``
        names a saved one of this run, resumed from it (StateFileError if it is unusable)."""
        env = cls(cfg, game, transport, keys, role_rng(cfg.seed, ROLE_ENV), range(cfg.agents),
                  log=log, checkpoint=checkpoint)
        saved = env.state_log.load(keys.run_id) if env.state_log else None
        if saved is not None:
            env._restore(saved, checkpoint)
        return env

    def __init__(self, cfg: Config, game, transport: Transport, keys: Keys,
                 rng: np.random.Generator, initial_agents, log=None, clock=time.monotonic,
                 checkpoint: str | None = None):
        super().__init__(transport, keys, log)
        self.cfg = cfg
        self.game = game
        self.rng = rng
        self.clock = clock
        self.initial = frozenset(initial_agents)
        self.live: set[int] = set()  # agents whose token is up
        self.market: list[int] = []  # ascending ids expected to act at step k
        self.joining: set[int] = set()
        self.started = False
        self.roles_live: set[str] = set()
        self.k = 0
        self.s = None
        self.actions: dict[int, int] = {}
        self.step_started = 0.0
        # the latest events it announced, for its log and tests: the run's record of them is the
        # recorder's (summary.json), so this one is bounded
        self.events: deque[tuple[int, int, str, str]] = deque(maxlen=RECENT_EVENTS)
        self.recorder_lost = None  # the step at which the recorder's token went
        self.state_log = StateLog(checkpoint, self.KIND) if checkpoint else None
        # the resume points' folder, beside the checkpoint
        self.snapshots = snapshots.folder(os.path.dirname(os.path.abspath(checkpoint))) \
            if checkpoint else None
        self.last = None  # (members, actions, costs, g) of the step that led to s^k
        self.fresh: set[int] = set()  # admitted at step k with a first observation
        self.final_pending = False  # resumed after the last step: its observations to resend
        self.resumed: int | None = None  # the step a resumed server starts at
        self.restart_reason = ""  # why we were restarted, as our supervisor tells it
        self.held = False  # a step was complete while the recorder was away
        self.resume_since = 0.0
        self.resume_wait = cfg.round_deadline  # how long a resumed server waits for its market
        self.grace = TokenGrace.of(cfg, transport)
        self._actions_of = getattr(game, "actions_of", None)  # agents' own action set sizes

    # -- checkpoint -------------------------------------------------------------------------------

    def _save(self) -> None:
        if self.state_log is not None:
            self.state_log.save(self._doc())

    def _doc(self) -> dict:
        last = None
        if self.last is not None:
            members, actions, costs, g = self.last
            last = {"members": list(members), "actions": list(actions),
                    "costs": None if costs is None else [float(c) for c in costs],
                    "g": None if g is None else np.asarray(g, float).tolist()}
        return {
            "run": self.keys.run_id, "seed": self.cfg.seed, "steps": self.cfg.steps,
            "k": self.k, "s": self.s, "rng": self.rng.bit_generator.state,
            "market": list(self.market), "last": last, "fresh": sorted(self.fresh),
            "finished": self.finished}

    def _snapshot(self) -> None:
        """At step R + 1 of a resume point R, before anything of it is sent: where a resumed
        run restarts the game (runtime/snapshots.py)."""
        r = self.k - 1
        if self.snapshots is None or not snapshots.is_point(self.cfg, r):
            return
        snapshots.write_doc(snapshots.env_path(self.snapshots, r), self._doc())
        snapshots.prune(self.snapshots, "env", snapshots.KEEP_ENV)

    def _restore(self, doc: dict, path: str) -> None:
        with fields_of(path):
            if doc["seed"] != self.cfg.seed or doc["steps"] != self.cfg.steps:
                raise StateFileError(f"{path} was saved by a run of seed {doc['seed']} and "
                                     f"{doc['steps']} steps, not this config's")
            k, s, market = int(doc["k"]), int(doc["s"]), [int(n) for n in doc["market"]]
            if not (0 <= k <= self.cfg.steps and 0 <= s < self.game.n_states
                    and market == sorted(set(market))):
                raise StateFileError(f"{path} holds an impossible step, state or market")
            finished = doc["finished"]
            last = doc["last"]
            if finished is True and last is None:
                raise StateFileError(f"{path}: a finished game without its last step")
            if last is not None:
                members = tuple(int(n) for n in last["members"])
                actions = tuple(int(a) for a in last["actions"])
                if len(members) != len(actions):
                    raise StateFileError(f"{path}: the last step's fields differ in length")
                costs = g = None
                if not finished:
                    costs = [float(c) for c in last["costs"]]
                    g = np.asarray(last["g"], dtype=float).reshape(len(members), -1)
                    if len(costs) != len(members) or g.shape[1] != self.game.n_constraints:
                        raise StateFileError(f"{path}: the last step's costs do not fit its "
                                             f"members")
                self.last = (members, actions, costs, g)
            fresh = {int(n) for n in doc["fresh"]}
            if not fresh <= set(market):
                raise StateFileError(f"{path}: admitted agents outside the market")
            rng = generator_at(doc["rng"])
        if not isinstance(finished, bool):
            raise StateFileError(f"{path} is missing or has bad fields: finished")
        self.rng, self.k, self.s, self.market, self.fresh = rng, k, s, market, fresh
        self.final_pending = finished
        self.resumed = k
        self.log(f"resumes at step {k} from {path}, market {market}")

    def start(self) -> None:
        t = self.transport
        self._handles = [
            t.subscribe(self.keys.actions, self.on_action),
            t.subscribe(self.keys.stop, self.on_stop),
            t.watch_liveliness(self.keys.alive_agents, self.on_liveliness),
            t.watch_liveliness(self.keys.alive_role("recorder"), self.on_role),
            t.watch_liveliness(self.keys.alive_role("topology"), self.on_role),
        ]
        # our token first: the agents give up on an environment gone for a round deadline
        self._handles.append(t.declare_token(self.keys.alive_role("env")))
        if self.resumed is not None:
            # a put nobody is known to hear is lost: know the market's inboxes first (an agent
            # gone meanwhile is left out at the round deadline)
            self.resume_since = self.clock()
            members = self.last[0] if self.final_pending else self.market
            missing = t.await_subscribers([self.keys.obs(n) for n in members],
                                          self.cfg.round_deadline / 2)
            if missing:
                self.log(f"no subscriber yet for {', '.join(missing)}; going on")

    def on_role(self, key: str, alive: bool) -> None:
        """No round runs before the recorder listens (its metrics would be lost) and the
        topology service is up (agents would wait for weights past the round deadline)."""
        role = key.rsplit("/", 1)[-1]
        (self.roles_live.add if alive else self.roles_live.discard)(role)
        if role == "recorder":
            if not alive and self.recorder_lost is None:
                self.recorder_lost = self.k
            elif alive and self.recorder_lost is not None:
                # the events of the steps it may have missed (those since its token went, and
                # the step before, which its loss may have overtaken) go to it again: it keeps
                # the ones it has not seen
                for e in [e for e in self.events if e[0] >= self.recorder_lost - 1]:
                    self.transport.put(self.keys.event, Event(*e).encode())
                self.recorder_lost = None
        if alive and not self.started and self._ready():
            self._begin()
        elif alive and role == "topology" and self.started and not self.finished:
            self._tick()  # a restarted topology service learns where we are at once
        elif alive and role == "recorder" and self.held:
            self.held = False
            if not self.finished and self._complete():  # the market may have changed since
                self._advance()

    def _ready(self) -> bool:
        if self.resumed is not None:
            return set(self.market) <= self.live and {"recorder", "topology"} <= self.roles_live
        return self.initial <= self.live and {"recorder", "topology"} <= self.roles_live

    # -- membership -------------------------------------------------------------------------------

    def on_liveliness(self, key: str, alive: bool) -> None:
        n = self.keys.agent_of(key)
        if n is None or self.finished:
            return
        if alive:
            if self.grace.back(n, self.clock()):  # it never left: what we sent may be lost
                return self._send_again(n)
            self.live.add(n)
            if not self.started:
                if self._ready():
                    self._begin()
            elif n not in self.market:
                self.joining.add(n)
                if not self.market:  # everyone had left: the new agent restarts the game
                    self._admit_joiners()
        elif not self.grace.hold(n, self.clock()):
            self._gone(n)

    def _gone(self, n: int) -> None:
        self.live.discard(n)
        self.joining.discard(n)
        if self.started and n in self.market and not self.finished:
            self._leave([n], "liveliness lost")

    def _send_again(self, n: int) -> None:
        """Agent n's token went and came back within the grace (a router restarted or failed
        over): the observation of step k may not have reached it, nor its action us. It gets
        the observation again; an agent that had acted on it sends its action again."""
        if not self.started or self.finished or n not in self.market or n in self.actions:
            return self.grace.settle(n)  # it has answered this step (or is out of it)
        self.transport.put(self.keys.obs(n), self._observation(n).encode())

    def _event(self, agent: int, what: str, reason: str) -> None:
        self.events.append((self.k, agent, what, reason))
        self.log(f"step {self.k}: agent {agent} {what}s ({reason})")
        self.transport.put(self.keys.event, Event(self.k, agent, what, reason).encode())

    def _leave(self, agents, reason: str) -> None:
        for n in agents:
            self.market.remove(n)
            self.actions.pop(n, None)  # a departed agent produces nothing
            self.fresh.discard(n)
        self._save()
        for n in agents:
            self._event(n, "leave", reason)
        self._tick()
        if self.market and len(self.actions) == len(self.market):
            self._advance()

    def _admit_joiners(self) -> None:
        """Joiners enter at step k with a first observation of s^k (their pipeline start)."""
        joiners = sorted(self.joining)
        self.market = sorted(self.market + joiners)
        self.fresh |= set(joiners)
        self.joining.clear()
        self._save()
        for n in joiners:
            self._event(n, "join", "liveliness token")
            self.transport.put(self.keys.obs(n),
                               Observation(self.k, n, None, None, self.s, None, None).encode())
        self.step_started = self.clock()
        self._tick()

    # -- the game loop ----------------------------------------------------------------------------

    def _begin(self) -> None:
        if self.resumed is not None:
            return self._resume()
        self.started = True
        self.market = sorted(self.initial)
        self.s = self.game.initial_state(self.rng)
        self.step_started = self.clock()
        self._save()
        for n in self.market:
            self.transport.put(self.keys.obs(n),
                               Observation(0, n, None, None, self.s, None, None).encode())
        self._tick()
        self.joining = self.live - self.initial

    def _resume(self) -> None:
        """Step k once more: every agent of the market gets the observation it got (or was
        about to get) before the restart; the others' tokens make them joiners as usual."""
        self.started = True
        self.step_started = self.clock()
        self.actions = {}
        self._save()
        self.transport.put(self.keys.restart,
                           Restart("env", self.k, self.restart_reason or "resumed").encode())
        if self.final_pending:  # the last step was played: its observations, once more
            members, actions = self.last[0], self.last[1]
            for n in members:
                self.transport.put(self.keys.obs(n), Observation(
                    self.k + 1, n, members, actions, None, None, None).encode())
            self._tick()
            self.finished = True
            return
        for n in self.market:
            self.transport.put(self.keys.obs(n), self._observation(n).encode())
        self._tick()
        self.joining = self.live - set(self.market)
        if self.joining and len(self.market) == 0:
            self._admit_joiners()

    def _observation(self, n: int) -> Observation:
        if self.last is not None and n in self.last[0] and n not in self.fresh:
            members, actions, costs, g = self.last
            i = members.index(n)
            return Observation(self.k, n, members, actions, self.s, float(costs[i]), g[i])
        return Observation(self.k, n, None, None, self.s, None, None)

    def on_action(self, key: str, payload: bytes) -> None:
        msg = self.decode(payload, Action)
        if msg is None or self.finished:
            return
        if self.keys.agent_of(key) != msg.agent:
            return self.drop("action sender differs from its key")
        if msg.round != self.k or not self.started:
            return self.drop("action of another step", f"step {msg.round}, at {self.k}")
        if msg.agent not in self.market:
            return self.drop("action from an agent outside the market")
        if not 0 <= msg.action < (self.game.n_actions if self._actions_of is None
                                  else self._actions_of(msg.agent)):
            return self.drop("action out of range")
        if msg.agent in self.actions:
            return self.drop("duplicate action")
        self.actions[msg.agent] = msg.action
        if len(self.actions) == len(self.market):
            self._advance()

    def _complete(self) -> bool:
        return bool(self.market) and len(self.actions) == len(self.market)

    def _advance(self) -> None:
        """All of a^k is in: publish it with the next observations and move the game on; not
        while the recorder is away (the agents' reports of the step would be lost)."""
        if "recorder" not in self.roles_live:
            if not self.held:
                self.held = True
                self.log(f"step {self.k}: the recorder is away; waiting for it")
            return
        members = tuple(self.market)
        actions = tuple(self.actions[n] for n in members)
        self.actions = {}
        if self.k == self.cfg.steps:
            self.last, self.finished = (members, actions, None, None), True
            self._save()  # before they go: a restart sends them again
            for n in members:
                self.transport.put(self.keys.obs(n),
                                   Observation(self.k + 1, n, members, actions, None, None,
                                               None).encode())
            self._tick()  # the last: leaves after it are not announced (see the recorder)
            self.log(f"all {self.cfg.steps} rounds done")
            return
        s_next, costs, g = self.game.step(self.s, members, actions, self.rng)
        self.k += 1
        self.s = s_next
        self.last = (members, actions, costs, g)
        self.fresh = set()
        self._save()
        self._snapshot()
        for i, n in enumerate(members):
            self.transport.put(
                self.keys.obs(n),
                Observation(self.k, n, members, actions, s_next, float(costs[i]), g[i]).encode())
        self.step_started = self.clock()
        if self.joining:
            self._admit_joiners()
        elif self.k % TICK_EVERY == 0:
            self._tick()

    def _tick(self) -> None:
        self.transport.put(self.keys.tick, Tick(self.k, tuple(self.market)).encode())

    def poll(self, now: float) -> None:
        """Round deadline: a live agent that does not act in time leaves the market. A resumed
        server waits as long for the market's tokens, then goes on with those it has. A token
        lost for longer than the grace counts as its agent's leave."""
        for n in self.grace.expired(now):
            self._gone(n)
        for n in self.grace.due(now):
            self._send_again(n)
        if not self.started and self.resumed is not None and not self.finished \
                and {"recorder", "topology"} <= self.roles_live \
                and now - self.resume_since > self.resume_wait:
            gone = [n for n in self.market if n not in self.live]
            self.market = [n for n in self.market if n in self.live]
            self.fresh -= set(gone)
            self._save()  # before the events go: a restart now would not announce them twice
            for n in gone:
                self._event(n, "leave", "not back after the environment's restart")
            self._resume()
            return
        if not self.started or self.finished or not self.market:
            return
        if self.held and self._complete():
            self.step_started = now  # the agents have acted: nobody is late
            return
        if now - self.step_started > self.cfg.round_deadline:
            late = [n for n in self.market if n not in self.actions]
            self._leave(late, f"no action within the round deadline {self.cfg.round_deadline} s")

    def close(self) -> None:
        super().close()
        if self.state_log is not None:
            self.state_log.close()
