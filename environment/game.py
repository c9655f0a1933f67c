"""The interface every constrained Markov game offers to the agent and environment-server roles.

A game is defined over the agents *in the market* at a step: ``members`` is the tuple of their ids
in ascending order (N = len(members)), and ``actions[i]`` is the action index of ``members[i]``.
States and actions are integer indices (0 .. n_states-1, 0 .. n_actions-1).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["ConstrainedMarkovGame"]


@runtime_checkable
class ConstrainedMarkovGame(Protocol):
    """Typed interface of a constrained Markov game (SPEC section 1).

    Attributes
    ----------
    n_states, n_actions:
        Sizes of the state set and of every agent's action set.
    n_constraints:
        K, the number of constraints.
    b:
        Constraint bounds, float array of shape (K,).
    critic_dim, actor_dim:
        Lengths of the critic features phi(s, a) and of the actor features psi_n(s, a_n).
    """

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
        """One transition.

        Returns ``(next_state, costs, constraint_costs)`` with ``costs`` of shape (N,) and
        ``constraint_costs`` of shape (N, K); row i belongs to ``members[i]``.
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
