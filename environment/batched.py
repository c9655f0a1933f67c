"""Batched views of a game for the in-process fast path (lab/fast.py): Cournot's own, and one
derived from any game's per-agent calls.

The per-agent runtime asks the game one agent at a time; the fast path holds all N agents'
states as arrays and asks once per round for all of them. Everything here computes the same
numbers as ``Cournot.critic_features_alternatives`` and ``Cournot.actor_features``
(tests/test_fast.py checks them equal, bit for bit), and steps with ``Cournot.step`` itself, for
a fixed market ``ids`` (no joins or leaves: the fast path models a run without faults).
"""

from __future__ import annotations

import numpy as np

from .cournot import N_LEVELS, Cournot, _mix, _to_unit

_sum = np.add.reduce


class BatchedCournot:
    """The game over the fixed market ``ids`` (ascending), every agent at once."""

    def __init__(self, game: Cournot, ids):
        self.game = game
        self.ids = tuple(int(i) for i in ids)
        self.n = len(self.ids)
        self.n_states, self.n_actions = game.n_states, game.n_actions
        self.critic_dim, self.actor_dim = game.critic_dim, game.actor_dim
        self.structured = game.features == "structured"
        self.rows = np.arange(self.n)
        self._alt_offsets = np.arange(self.n_actions)
        if self.structured:
            # phi(s, q) for every state and integer action total 0..9N, computed as
            # critic_features_alternatives does: q = total / (9 N), then (1, q, q^2) at state s
            totals = np.arange(N_LEVELS * self.n + 1)
            q = totals.astype(np.float64) / (N_LEVELS * self.n)
            self._phi_by_total = np.stack([game._structured_critic(s, q)
                                           for s in range(self.n_states)])
        if not self.structured:
            # term(id, a) of every member, (N, A) uint64: the critic key of a joint action is a
            # modular sum of these (environment/cournot.py), so all N alternatives at once are
            # ``rest_n + term[n, :]`` with rest_n = total - term[n, a_n].
            self.terms = np.stack([game._terms_row(i)[0] for i in self.ids])
            self.state_keys = game._state_keys
            self.feat_offsets = game._feat_offsets
        # psi_n(s, a) of every agent, (N, S, A, actor_dim); the same numbers as actor_features
        self.actor_table = np.stack([np.stack([game.actor_features(i, s)
                                               for s in range(self.n_states)])
                                     for i in self.ids])

    # -- dynamics ---------------------------------------------------------------------------------

    def step(self, state: int, actions: np.ndarray, rng: np.random.Generator):
        """``Cournot.step`` itself, on the fixed market: the one step of the game (a few
        microseconds of Python for a market of a few agents)."""
        return self.game.step(state, self.ids, tuple(actions.tolist()), rng)

    # -- features ---------------------------------------------------------------------------------

    def critic_alternatives(self, state: int, actions: np.ndarray) -> np.ndarray:
        """(N, A, critic_dim): row [n, a'] = phi(s, (a', a_{-n})), as
        ``critic_features_alternatives(s, ids, actions, n)`` for every n."""
        if self.structured:
            rest = int(_sum(actions)) - actions
            return self._phi_by_total[state][rest[:, None] + self._alt_offsets[None, :]]
        own = self.terms[self.rows, actions]  # (N,)
        total = own.sum(dtype=np.uint64)  # modular: uint64 array sums wrap
        rest = total - own
        sums = rest[:, None] + self.terms
        keys = _mix(self.state_keys[state] ^ sums)  # (N, A)
        return _to_unit(_mix(keys[:, :, None] + self.feat_offsets[None, None, :]))


class BatchedGame:
    """Any game over the fixed market ``ids``, every agent at once, derived from its per-agent
    calls: the same numbers as the roles compute, by construction (and the same draws)."""

    def __init__(self, game, ids):
        self.game = game
        self.ids = tuple(int(i) for i in ids)
        self.n = len(self.ids)
        self.n_states, self.n_actions = game.n_states, game.n_actions
        self.critic_dim, self.actor_dim = game.critic_dim, game.actor_dim
        self.rows = np.arange(self.n)
        self.actor_table = np.stack([np.stack([game.actor_features(i, s)
                                               for s in range(self.n_states)])
                                     for i in self.ids])

    def step(self, state: int, actions: np.ndarray, rng: np.random.Generator):
        return self.game.step(state, self.ids, tuple(int(a) for a in actions), rng)

    def critic_alternatives(self, state: int, actions: np.ndarray) -> np.ndarray:
        acts = tuple(int(a) for a in actions)
        return np.stack([self.game.critic_features_alternatives(state, self.ids, acts, i)
                         for i in range(self.n)])


def batched_view(game, ids):
    """The fast path's view of ``game`` over ``ids``: the game's own batched form where it has
    one (``game.batched(ids)``), else ``BatchedGame``."""
    own = getattr(game, "batched", None)
    return own(ids) if own is not None else BatchedGame(game, ids)
