"""A tiny constrained game for cmarl, shipped as a plug-in: a shared resource and its congestion.

Rules (K = 1)
-------------
1. State s in {0, 1, 2}: the load of a shared resource (2: congested). Every agent of the market
   idles (action 0) or uses the resource (action 1); u is the fraction of the market using it.
2. The load goes up one level with probability p_up = background + (1 - 2 background) u, else
   down one level, clipped to 0 .. 2: ``background`` is the traffic of the world outside.
3. Costs: c_n = idle_cost (1 - a_n), the value an idle agent forgoes (under-use); the
   constraint cost g_n = 1 if s = 2, the same for every member: the long-run fraction of slots
   the resource is congested must stay at most b.

The market's best policy uses the resource as much as the constraint lets it: with the
defaults (5 agents, background 0.1, idle_cost 1, b = (0.3,)) the LP gives J* = 0.35625 and
lambda* = 0.6875, and the constraint binds (G = 0.3 at the optimum).

Random draws (all from the generator passed in, in this order):
  ``initial_state``: one ``rng.integers(3)``, the load uniform over 0 .. 2;
  ``step``: one ``rng.random()``, whoever is in the market: the load goes up iff it is < p_up.

Features: cmarl's tabular default (environment/features.py, ``OneHotFeatures``): the actor
onehot(s) x onehot(a_n), the critic onehot(s) x (1, share idle, share using), which holds the
expected cost of every (s, a) exactly.

Tables: ``joint_model`` is dense (3 states x 2^N joint actions x 3 next states), so cmarl
evaluates every policy exactly and solves the LP for J* and lambda*, for markets of up to
MAX_MARKET agents (runs of up to MAX_AGENTS, whose joiners take the market to 2 x agents).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from environment.features import OneHotFeatures
from environment.game import JointModel, joint_actions

__all__ = ["TinyGame", "TinyParams"]

N_STATES = 3  # load 0 (free), 1, 2 (congested)
N_ACTIONS = 2  # 0 idle, 1 use the resource
CONGESTED = N_STATES - 1
MAX_AGENTS = 8  # a run's market: joiners take it to max(2 N, N + 4) = 16 members at most
MAX_MARKET = 16  # joint_model enumerates 2^N joint actions: 65,536 columns, 4.7 MB of tables


def _p(default, doc):
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class TinyParams:
    """The keys of the config table ``[game.tiny]``."""

    background: float = _p(0.1, "probability that the load rises when nobody uses the "
                                "resource (and falls when everyone does); in (0, 0.5)")
    idle_cost: float = _p(1.0, "cost an agent pays in a slot it leaves the resource unused "
                               "(under-use); finite, >= 0")
    b: tuple = _p((0.3,), "bound (K = 1) on the long-run fraction of slots the resource is "
                          "congested (load 2)")


def least_congestion(background: float) -> float:
    """The smallest long-run fraction of congested slots any policy reaches: nobody ever using
    the resource, a birth-death chain going up with probability ``background``."""
    r = background / (1.0 - background)
    weights = [r**k for k in range(N_STATES)]
    return weights[-1] / sum(weights)


def _number(name: str, value) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


class TinyGame(OneHotFeatures):
    """The shared-resource game of the module docstring (rules 1-3)."""

    name = "tiny"
    Params = TinyParams
    n_states: int = N_STATES
    n_actions: int = N_ACTIONS
    n_constraints: int = 1

    @classmethod
    def from_params(cls, n_agents: int, params: TinyParams) -> "TinyGame":
        """The game of a run's market; ValueError, saying what to change, for parameters it
        cannot run with."""
        if not isinstance(params, TinyParams):
            raise ValueError(f"params must be a TinyParams, got {type(params).__name__}")
        if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)) \
                or not 1 <= n_agents <= MAX_AGENTS:
            raise ValueError(f"n_agents must be an integer in [1, {MAX_AGENTS}] for the tiny "
                             f"game (its exact evaluator enumerates 2^N joint actions), got "
                             f"{n_agents!r}")
        background = _number("background", params.background)
        if not 0.0 < background < 0.5:
            raise ValueError(f"background must lie in (0, 0.5) (so that every policy's chain "
                             f"reaches every load), got {params.background!r}")
        idle_cost = _number("idle_cost", params.idle_cost)
        if not 0.0 <= idle_cost <= 1e100:
            raise ValueError(f"idle_cost must be a number in [0, 1e100], got "
                             f"{params.idle_cost!r}")
        if isinstance(params.b, (str, bytes)) or not hasattr(params.b, "__len__") \
                or len(params.b) != 1:
            raise ValueError(f"b must hold one bound (K = 1), got {params.b!r}")
        b = _number("b[0]", params.b[0])
        floor = least_congestion(background)
        if b < floor:
            raise ValueError(f"b = {b!r} is below {floor:.6g}, the least congestion any policy "
                             f"reaches (nobody ever using the resource): no policy is "
                             f"feasible; raise b or lower background")
        return cls(int(n_agents), background, idle_cost, b)

    def __init__(self, n_agents: int, background: float, idle_cost: float, b: float) -> None:
        self.n_agents = n_agents
        self.background = background
        self.idle_cost = idle_cost
        self.b = np.array([b], dtype=np.float64)
        self.b.setflags(write=False)
        self.init_features()

    def __repr__(self) -> str:
        return (f"TinyGame(n_agents={self.n_agents}, background={self.background}, "
                f"idle_cost={self.idle_cost}, b={tuple(self.b.tolist())})")

    # ------------------------------------------------------------------ dynamics

    def p_up(self, using: float) -> float:
        """Rule 2: the probability that the load goes up when a share ``using`` uses it."""
        return self.background + (1.0 - 2.0 * self.background) * using

    def initial_state(self, rng: np.random.Generator) -> int:
        """s^0, uniform over the three loads (one ``rng.integers`` draw)."""
        return int(rng.integers(N_STATES))

    def _check_members(self, members) -> tuple[int, ...]:
        try:
            ids = tuple(int(i) for i in members
                        if isinstance(i, (int, np.integer)) and not isinstance(i, bool))
            n = len(members)
        except TypeError:
            raise ValueError(f"members must be a sequence of integer ids, got {members!r}") \
                from None
        if not ids or len(ids) != n or ids[0] < 0 or any(b <= a for a, b in zip(ids, ids[1:])):
            raise ValueError(f"members must be distinct integer ids >= 0 in ascending order, "
                             f"got {members!r}")
        return ids

    def step(self, state, members, actions, rng):
        """One slot (rules 1-3). Returns ``(next_state, c, g)``, c of shape (N,), g (N, 1),
        row i of members[i]. One draw: ``rng.random()``."""
        ids = self._check_members(members)
        self._check_features_input(state, ids, actions)
        acts = np.asarray(actions, dtype=np.int64)
        up = rng.random() < self.p_up(int(acts.sum()) / len(ids))
        next_state = min(state + 1, CONGESTED) if up else max(state - 1, 0)
        c = self.idle_cost * (1.0 - acts.astype(np.float64))
        g = np.full((len(ids), 1), 1.0 if state == CONGESTED else 0.0)
        return int(next_state), c, g

    # ------------------------------------------------------------------ tables

    def joint_model(self, members) -> JointModel:
        """The dense tables of the market ``members``: cmarl's exact evaluator and its LP
        (environment/evaluation.py) work on them."""
        ids = self._check_members(members)
        n = len(ids)
        if n > MAX_MARKET:
            raise ValueError(f"joint_model enumerates 2^N joint actions; use N <= {MAX_MARKET}"
                             f", got {n}")
        using = joint_actions(n, N_ACTIONS).sum(axis=1) / n  # (2^N,)
        cost = np.repeat((self.idle_cost * (1.0 - using))[None, :], N_STATES, axis=0)
        constraint = np.zeros((N_STATES, using.size, 1))
        constraint[CONGESTED] = 1.0
        up = self.p_up(using)
        transition = np.zeros((N_STATES, using.size, N_STATES))
        for s in range(N_STATES):
            transition[s, :, min(s + 1, CONGESTED)] += up
            transition[s, :, max(s - 1, 0)] += 1.0 - up
        return JointModel(ids, N_ACTIONS, cost, constraint, transition=transition)
