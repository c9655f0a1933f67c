"""The environment server role: owns the game, its generator and the market.

Each step k it sends agent n only agent n's observation (a^{k-1}, s^k, c_n^k, g_n^k), gathers
the actions a^k of the agents in the market, and moves the game on. The market is who acts: an
agent enters it when its liveliness token appears (at the start, or when it joins) and leaves it
when its token goes or when it misses the round deadline. N in the price is the market's size.
"""

from __future__ import annotations

import time

import numpy as np

from runtime.config import Config
from runtime.keys import Keys
from runtime.messages import TICK_EVERY, Action, Event, Observation, Tick
from runtime.role import Role
from runtime.seeds import ROLE_ENV, role_rng
from runtime.transport import Transport


class EnvironmentServer(Role):
    name = "environment"

    @classmethod
    def from_config(cls, cfg: Config, game, transport: Transport, keys: Keys,
                    log=None) -> "EnvironmentServer":
        """The run's environment over its initial market 0..agents-1."""
        return cls(cfg, game, transport, keys, role_rng(cfg.seed, ROLE_ENV), range(cfg.agents),
                   log=log)

    def __init__(self, cfg: Config, game, transport: Transport, keys: Keys,
                 rng: np.random.Generator, initial_agents, log=None, clock=time.monotonic):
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
        self.events: list[tuple[int, int, str, str]] = []

    def start(self) -> None:
        t = self.transport
        self._handles = [
            t.subscribe(self.keys.actions, self.on_action),
            t.subscribe(self.keys.stop, self.on_stop),
            t.watch_liveliness(self.keys.alive_agents, self.on_liveliness),
            t.watch_liveliness(self.keys.alive_role("recorder"), self.on_role),
            t.watch_liveliness(self.keys.alive_role("topology"), self.on_role),
            t.declare_token(self.keys.alive_role("env")),
        ]

    def on_role(self, key: str, alive: bool) -> None:
        """No round runs before the recorder listens (its metrics would be lost) and the
        topology service is up (agents would wait for weights past the round deadline)."""
        role = key.rsplit("/", 1)[-1]
        (self.roles_live.add if alive else self.roles_live.discard)(role)
        if alive and not self.started and self._ready():
            self._begin()

    def _ready(self) -> bool:
        return self.initial <= self.live and {"recorder", "topology"} <= self.roles_live

    # -- membership -------------------------------------------------------------------------------

    def on_liveliness(self, key: str, alive: bool) -> None:
        n = self.keys.agent_of(key)
        if n is None or self.finished:
            return
        if alive:
            self.live.add(n)
            if not self.started:
                if self._ready():
                    self._begin()
            elif n not in self.market:
                self.joining.add(n)
                if not self.market:  # everyone had left: the new agent restarts the game
                    self._admit_joiners()
        else:
            self.live.discard(n)
            self.joining.discard(n)
            if self.started and n in self.market:
                self._leave([n], "liveliness lost")

    def _event(self, agent: int, what: str, reason: str) -> None:
        self.events.append((self.k, agent, what, reason))
        self.log(f"step {self.k}: agent {agent} {what}s ({reason})")
        self.transport.put(self.keys.event, Event(self.k, agent, what, reason).encode())

    def _leave(self, agents, reason: str) -> None:
        for n in agents:
            self.market.remove(n)
            self.actions.pop(n, None)  # a departed agent produces nothing
            self._event(n, "leave", reason)
        self._tick()
        if self.market and len(self.actions) == len(self.market):
            self._advance()

    def _admit_joiners(self) -> None:
        """Joiners enter at step k with a first observation of s^k (their pipeline start)."""
        for n in sorted(self.joining):
            self.market.append(n)
            self._event(n, "join", "liveliness token")
            self.transport.put(self.keys.obs(n),
                               Observation(self.k, n, None, None, self.s, None, None).encode())
        self.market.sort()
        self.joining.clear()
        self.step_started = self.clock()
        self._tick()

    # -- the game loop ----------------------------------------------------------------------------

    def _begin(self) -> None:
        self.started = True
        self.market = sorted(self.initial)
        self.s = self.game.initial_state(self.rng)
        self.step_started = self.clock()
        for n in self.market:
            self.transport.put(self.keys.obs(n),
                               Observation(0, n, None, None, self.s, None, None).encode())
        self._tick()
        self.joining = self.live - self.initial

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
        if not 0 <= msg.action < self.game.n_actions:
            return self.drop("action out of range")
        if msg.agent in self.actions:
            return self.drop("duplicate action")
        self.actions[msg.agent] = msg.action
        if len(self.actions) == len(self.market):
            self._advance()

    def _advance(self) -> None:
        """All of a^k is in: publish it with the next observations and move the game on."""
        members = tuple(self.market)
        actions = tuple(self.actions[n] for n in members)
        self.actions = {}
        if self.k == self.cfg.steps:
            for n in members:
                self.transport.put(self.keys.obs(n),
                                   Observation(self.k + 1, n, members, actions, None, None,
                                               None).encode())
            self._tick()  # the last: leaves after it are not announced (see the recorder)
            self.finished = True
            self.log(f"all {self.cfg.steps} rounds done")
            return
        s_next, costs, g = self.game.step(self.s, members, actions, self.rng)
        self.k += 1
        self.s = s_next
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
        """Round deadline: a live agent that does not act in time leaves the market."""
        if not self.started or self.finished or not self.market:
            return
        if now - self.step_started > self.cfg.round_deadline:
            late = [n for n in self.market if n not in self.actions]
            self._leave(late, f"no action within the round deadline {self.cfg.round_deadline} s")
