"""The interface every constrained Markov game offers to cmarl's roles, engines and evaluators.

A game is defined over the agents *in the market* at a step: ``members`` is the tuple of their ids
in ascending order (N = len(members)), and ``actions[i]`` is the action index of ``members[i]``.
States and actions are integer indices (0 .. n_states-1, 0 .. n_actions-1). Agents may have
action sets of their own sizes: a game that says so has ``actions_of(agent_id)``, agent n's
number of actions A_n <= n_actions, and agent n's actions are then 0 .. A_n-1 (``n_actions`` is
the largest A_n). Policies give the actions A_n .. n_actions-1 probability 0, the environment
refuses them, and the evaluators and the LP leave joint actions with them out; a game's
features and tables are still indexed over 0 .. n_actions-1 (what they hold there is never used,
but must be finite). Games are continuing
tasks: there are no episodes, no terminations and no resets after the first state; every
quantity is a long-run average (SPEC 1).

What a game must offer (``ConstrainedMarkovGame``): its sizes, K and the bounds b, the initial
state, one ``step`` and its features. What it may offer, for judging runs:

- ``joint_model(members) -> JointModel``: its tables over (state, joint action), dense or in the
  factored form below. environment/evaluation.py then evaluates any product policy exactly and
  solves the occupancy-measure LP for J* and lambda*, for every game small enough to enumerate.
- ``exact(tables, members)`` and ``lp_bound(members)``: a faster specialised evaluator of its
  own (Cournot's aggregate (s, Q) grid); it must agree with the generic one to 1e-9.

A game with neither is judged by Monte Carlo rollouts of the frozen joint policy, with no LP
bound. A game module registers a class (``GameClass``) under a name: built in, or by a plug-in
package through the entry-point group ``cmarl.games``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["ConstrainedMarkovGame", "GameClass", "JointModel", "joint_index", "joint_actions",
           "action_counts", "playable_joint", "action_mask", "is_index", "check_members",
           "check_joint"]


@runtime_checkable
class ConstrainedMarkovGame(Protocol):
    """Typed interface of a constrained Markov game (SPEC section 1).

    Attributes
    ----------
    name:
        The name it is registered under.
    n_agents:
        The size of the market the run starts with (ids 0 .. n_agents-1).
    n_states, n_actions:
        Sizes of the state set and of every agent's action set.
    n_constraints:
        K, the number of constraints.
    b:
        Constraint bounds, read-only float array of shape (K,).
    critic_dim, actor_dim:
        Lengths of the critic features phi(s, a) and of the actor features psi_n(s, a_n).
    """

    name: str
    n_agents: int
    n_states: int
    n_actions: int
    n_constraints: int
    b: np.ndarray
    critic_dim: int
    actor_dim: int

    def initial_state(self, rng: np.random.Generator) -> int:
        """Draw s^0."""
        ...

    def step(
        self,
        state: int,
        members: tuple[int, ...],
        actions: tuple[int, ...],
        rng: np.random.Generator,
    ) -> tuple[int, np.ndarray, np.ndarray]:
        """One transition, its random draws all from ``rng``.

        Returns ``(next_state, costs, constraint_costs)`` with ``costs`` of shape (N,) and
        ``constraint_costs`` of shape (N, K), float64; row i belongs to ``members[i]`` and only
        that agent is ever shown it.
        """
        ...

    def critic_features(
        self, state: int, members: tuple[int, ...], actions: tuple[int, ...]
    ) -> np.ndarray:
        """phi(s, a), shape (critic_dim,)."""
        ...

    def critic_features_alternatives(
        self, state: int, members: tuple[int, ...], actions: tuple[int, ...], index: int
    ) -> np.ndarray:
        """Shape (n_actions, critic_dim): row a' is phi(s, (a', a_{-i})) where the action of
        ``members[index]`` is replaced by a'. Bit-identical to calling ``critic_features`` per row."""
        ...

    def actor_features(self, agent_id: int, state: int) -> np.ndarray:
        """psi_n(s, a) for every action a, shape (n_actions, actor_dim)."""
        ...

    # Optional: ``actions_of(agent_id) -> int``, agent n's number of actions A_n in
    # [1, n_actions] (``action_counts`` reads it); without it every agent has n_actions.


class GameClass(Protocol):
    """What the registry holds under a game's name (and a ``cmarl.games`` entry point names):
    a class with its parameters as a frozen dataclass, built from them for a run's market.

    ``Params``' fields are the keys of the config table ``[game.<name>]``, each with a ``doc``
    in its metadata, their defaults the game's defaults; ``b`` among them is the tuple of the K
    bounds. ``from_params`` raises ValueError, with a message that says what to change, for
    parameters the game cannot run with.
    """

    Params: type

    @classmethod
    def from_params(cls, n_agents: int, params) -> ConstrainedMarkovGame:
        ...


@dataclass(frozen=True)
class JointModel:
    """A game's tables for the fixed market ``members`` over (state, joint action).

    Joint actions are numbered in row-major order of the members' actions (``members[0]``
    slowest): ``joint_index`` and ``joint_actions`` convert. ``cost[s, a]`` is
    E[(1/N) sum_n c_n | s, a] and ``constraint[s, a, k]`` is E[(1/N) sum_n g_{n,k} | s, a].

    The transition is given in one of two forms:

    - ``transition``, dense, shape (S, A^N, S): P(s' | s, a);
    - ``factors``, shape (S, A^N, M, S_local), for a state that is a tuple of M local states
      of S_local values each, s = sum_m s_m S_local^(M-1-m) (the first most significant),
      whose local states move independently given (s, a):
      P(s' | s, a) = prod_m factors[s, a, m, s'_m]. M need not be N: a game of places may keep
      an empty place for an agent that left.
    """

    members: tuple[int, ...]
    n_actions: int
    cost: np.ndarray  # (S, A^N)
    constraint: np.ndarray  # (S, A^N, K)
    transition: np.ndarray | None = None  # (S, A^N, S)
    factors: np.ndarray | None = None  # (S, A^N, M, S_local)
    # A_n of each member where action sets differ (the game's ``action_counts``); the joint
    # actions with an action a_n >= A_n are not played: their entries are never read
    action_counts: tuple[int, ...] | None = None

    def __post_init__(self):
        if (self.transition is None) == (self.factors is None):
            raise ValueError("a JointModel has exactly one of transition and factors")
        if self.action_counts is not None and len(self.action_counts) != len(self.members):
            raise ValueError("a JointModel's action_counts has one count per member")

    @property
    def playable(self) -> np.ndarray | None:
        """Which joint actions can be played, (A^N,) bool; None: all of them."""
        return None if self.action_counts is None else \
            playable_joint(self.action_counts, self.n_actions)

    @property
    def n_states(self) -> int:
        return self.cost.shape[0]

    @property
    def n_joint(self) -> int:
        return self.cost.shape[1]


def joint_index(actions, n_actions: int) -> int:
    """The joint action number of ``actions`` (one per member, ``members[0]`` slowest)."""
    k = 0
    for a in actions:
        k = k * n_actions + int(a)
    return k


def joint_actions(n: int, n_actions: int) -> np.ndarray:
    """Every joint action of n members, shape (A^n, n), row k the actions of joint action k."""
    return np.array(np.unravel_index(np.arange(n_actions**n), (n_actions,) * n)).T.reshape(-1, n)


def action_counts(game, members) -> tuple[int, ...] | None:
    """A_n of each of ``members`` for a game whose agents' action sets differ in size (it has
    ``actions_of``), or None when every agent has ``game.n_actions``."""
    of = getattr(game, "actions_of", None)
    if of is None:
        return None
    counts = tuple(int(of(int(n))) for n in members)
    if all(c == game.n_actions for c in counts):
        return None
    return counts


def playable_joint(counts, n_actions: int) -> np.ndarray:
    """(A^N,) bool: the joint actions whose every member's action is below its count."""
    acts = joint_actions(len(counts), n_actions)
    return np.all(acts < np.asarray(counts)[None, :], axis=1)


def action_mask(counts, n_actions: int) -> np.ndarray:
    """(N, A) bool: action a of member i is in its set (a < counts[i])."""
    return np.arange(n_actions)[None, :] < np.asarray(counts)[:, None]


def is_index(x) -> bool:
    """An integer (Python's or numpy's), not a bool."""
    return type(x) is int or (isinstance(x, (int, np.integer))
                              and not isinstance(x, (bool, np.bool_)))


def check_members(members, places: int | None = None) -> list[int]:
    """``members`` as the interface defines them: a non-empty sequence of distinct ids >= 0 in
    ascending order (below ``places``, for a game of fixed places); as ints, or a ValueError
    that says what is wrong."""
    try:
        ids = [int(i) for i in members if is_index(i)]
        n_members = len(members)
    except TypeError:
        raise ValueError(f"members must be a sequence of integer ids, got {members!r}") from None
    if not ids or len(ids) != n_members:
        raise ValueError(f"members must be a non-empty sequence of integer ids, got {members!r}")
    if ids[0] < 0 or any(b <= a for a, b in zip(ids, ids[1:])):
        raise ValueError(f"members must be distinct ids >= 0 in ascending order, got {members!r}")
    if places is not None and ids[-1] >= places:
        raise ValueError(f"member id {ids[-1]} is not a place of this game: ids must be below "
                         f"n_agents = {places}")
    return ids


def check_joint(state, members, actions, n_states: int, n_actions: int,
                places: int | None = None, actions_hint: str = "", actions_of=None
                ) -> tuple[int, list[int], list[int]]:
    """The inputs of ``step`` and the features: ``state`` an index in [0, n_states), the
    ``members`` of ``check_members`` and one action in [0, n_actions) per member (in
    [0, actions_of(member)) where that is given). Returns them as ints; a ValueError that says
    what is wrong otherwise."""
    if not is_index(state) or not 0 <= state < n_states:
        raise ValueError(f"state must be an integer index in [0, {n_states}), got {state!r}")
    ids = check_members(members, places)
    try:
        acts = [int(a) for a in actions if is_index(a)]
        n_acts = len(actions)
    except TypeError:
        raise ValueError(f"actions must be a sequence of integers, got {actions!r}") from None
    if len(acts) != n_acts or n_acts != len(ids):
        raise ValueError(
            f"actions must be integer indices, one per member ({len(ids)}), got {actions!r}")
    if min(acts) < 0 or max(acts) >= n_actions:
        raise ValueError(f"actions must be in [0, {n_actions}){actions_hint}, got {actions!r}")
    if actions_of is not None:
        for n, a in zip(ids, acts):
            if a >= actions_of(n):
                raise ValueError(f"agent {n} has {actions_of(n)} actions: its action must be "
                                 f"in [0, {actions_of(n)}), got {a}")
    return int(state), ids, acts
