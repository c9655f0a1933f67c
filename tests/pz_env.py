"""A small constrained PettingZoo ParallelEnv for the tests of environment/pettingzoo.py.

Two agents, each with a local state x_n in {0, 1, 2} that it observes (Discrete(3)) and two
actions (Discrete(2)). Agent n, playing a_n while the other plays a_o:

- reward_n = -COST[x_n, a_n, a_o] (cmarl's c_n is COST);
- constraint costs CONSTRAINT[x_n, a_n] (K = 2) in infos[agent]["costs"] (``cost_key="cost"``:
  the first one alone in infos[agent]["cost"], K = 1, Safety-Gymnasium's convention);
- x'_n ~ TRANSITION[x_n, a_n, a_o], one ``random()`` draw per live agent, agent a_0 first.

With ``max_cycles = 0`` and ``early = 0`` no episode ever ends, so the env is exactly the
tabular game of those tables over s = 3 x_0 + x_1 (``joint_model`` below). ``max_cycles``
truncates both agents after that many steps; ``early`` terminates agent a_1 after that many.
``state()`` is s (in a Discrete(9) state_space). ``start`` shifts every space's first value.
"""

from __future__ import annotations

import functools

import numpy as np
from gymnasium.spaces import Box, Discrete
from pettingzoo import ParallelEnv

AGENTS = ("a_0", "a_1")
L, A, K = 3, 2, 2
_tables = np.random.default_rng(20240611)
TRANSITION = _tables.dirichlet(np.ones(L), size=(L, A, A))  # [x, a_own, a_other] -> P(x')
COST = _tables.uniform(0.0, 1.0, size=(L, A, A))  # [x, a_own, a_other]
CONSTRAINT = _tables.uniform(0.0, 1.0, size=(L, A, K))  # [x, a_own] -> g (K,)
_CUM = np.cumsum(TRANSITION, axis=-1).tolist()
_CONSTRAINT = CONSTRAINT.tolist()
# ``n_actions`` with a 3: an agent with a third action, over tables of their own (A = 3)
_wide = np.random.default_rng(20261220)
TRANSITION3 = _wide.dirichlet(np.ones(L), size=(L, 3, 3))
COST3 = _wide.uniform(0.0, 1.0, size=(L, 3, 3))
CONSTRAINT3 = _wide.uniform(0.0, 1.0, size=(L, 3, K))
_CUM3 = np.cumsum(TRANSITION3, axis=-1).tolist()
_CONSTRAINT3 = CONSTRAINT3.tolist()


def tables(n_actions=(A, A)):
    """(TRANSITION, COST, CONSTRAINT) of an env with these action space sizes."""
    return (TRANSITION3, COST3, CONSTRAINT3) if max(n_actions) > A else \
        (TRANSITION, COST, CONSTRAINT)


class TabularEnv(ParallelEnv):
    metadata = {"name": "cmarl_tabular_v0", "render_modes": []}

    def __init__(self, max_cycles: int = 0, cost_key: str = "costs", n_actions=(A, A),
                 box_obs: bool = False, early: int = 0, start: int = 0):
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self.render_mode = None
        self.max_cycles = max_cycles
        self.cost_key = cost_key
        self.early = early
        self.start = start
        self._obs_spaces = {
            a: Box(0.0, 1.0, (1,)) if box_obs else Discrete(L, start=start) for a in AGENTS}
        self._act_spaces = {a: Discrete(k, start=start) for a, k in zip(AGENTS, n_actions)}
        wide = max(n_actions) > A
        self._cost, self._g, self._cum = (COST3, _CONSTRAINT3, _CUM3) if wide else \
            (COST, _CONSTRAINT, _CUM)
        self.state_space = Discrete(L * L, start=start)
        self._rng = None
        self.x = [0, 0]
        self.t = 0
        self.resets: list = []  # the seed of every reset

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return self._obs_spaces[agent]

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return self._act_spaces[agent]

    def _obs(self, agent):
        return self.x[AGENTS.index(agent)] + self.start

    def state(self):
        return np.int64(self.x[0] * L + self.x[1] + self.start)

    def reset(self, seed=None, options=None):
        self.resets.append(seed)
        if seed is not None or self._rng is None:
            self._rng = np.random.default_rng(seed)
        self.x = [int(v) for v in self._rng.integers(L, size=2)]
        self.t = 0
        self.agents = list(AGENTS)
        return {a: self._obs(a) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        if set(actions) != set(self.agents):
            raise ValueError(f"actions for {sorted(actions)}, live agents {self.agents}")
        a = [0, 0]
        for n, agent in enumerate(AGENTS):
            if agent in actions:
                a[n] = int(actions[agent]) - self.start
                if not 0 <= a[n] < self._act_spaces[agent].n:
                    raise ValueError(f"action {actions[agent]!r} of {agent} out of its space")
        rewards, infos = {}, {}
        for agent in self.agents:
            n = AGENTS.index(agent)
            rewards[agent] = -float(self._cost[self.x[n], a[n], a[1 - n]])
            g = self._g[self.x[n]][a[n]]
            infos[agent] = ({"costs": list(g)} if self.cost_key == "costs" else
                            {"cost": g[0]} if self.cost_key == "cost" else {})
        nxt = list(self.x)
        for agent in self.agents:
            n = AGENTS.index(agent)
            u, cum = self._rng.random(), self._cum[self.x[n]][a[n]][a[1 - n]]
            nxt[n] = next((x for x in range(L - 1) if u < cum[x]), L - 1)
        self.x = nxt
        self.t += 1
        terms = {ag: ag == "a_1" and self.early > 0 and self.t >= self.early
                 for ag in self.agents}
        truncs = {ag: self.max_cycles > 0 and self.t >= self.max_cycles for ag in self.agents}
        obs = {ag: self._obs(ag) for ag in self.agents}
        self.agents = [ag for ag in self.agents if not (terms[ag] or truncs[ag])]
        return obs, rewards, terms, truncs, infos


def make(**kwargs) -> TabularEnv:
    return TabularEnv(**kwargs)


def make_aec(**kwargs):
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(TabularEnv(**kwargs))


def not_an_env():
    return object()


def total(env, observations) -> int:
    """A state function: x_0 + x_1 (n_states = 5)."""
    return int(sum(int(observations[a]) - env.start for a in AGENTS))


def first_cost(agent, info):
    """A costs function: the first entry of info["costs"] (K = 1)."""
    return info["costs"][:1]


def joint_model(members=(0, 1), n_actions=(A, A), playable_only=True):
    """The tabular game the env is (max_cycles = 0, early = 0), as a JointModel: s = 3 x_0 +
    x_1, joint action a_0 W + a_1 with W = max(n_actions). Where the sizes differ, the model
    says so (``action_counts``); ``playable_only=False`` instead gives every joint action
    beyond them a cost and constraint costs of 100, an LP that cannot want them."""
    from environment.game import JointModel

    T, C, G = tables(n_actions)
    W = max(n_actions)
    S = L * L
    cost = np.zeros((S, W * W))
    constraint = np.zeros((S, W * W, K))
    transition = np.zeros((S, W * W, S))
    for x0 in range(L):
        for x1 in range(L):
            s = x0 * L + x1
            for a0 in range(W):
                for a1 in range(W):
                    j = a0 * W + a1
                    cost[s, j] = (C[x0, a0, a1] + C[x1, a1, a0]) / 2
                    constraint[s, j] = (G[x0, a0] + G[x1, a1]) / 2
                    transition[s, j] = np.outer(T[x0, a0, a1], T[x1, a1, a0]).ravel()
                    if not playable_only and (a0 >= n_actions[0] or a1 >= n_actions[1]):
                        cost[s, j], constraint[s, j] = 100.0, 100.0
    counts = tuple(n_actions) if playable_only and len(set(n_actions)) > 1 else None
    return JointModel(tuple(members), W, cost, constraint, transition=transition,
                      action_counts=counts)
