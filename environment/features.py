"""The default feature map, for a game that brings none of its own: tabular in the state.

- actor psi_n(s, a_n) = onehot(s) (x) onehot(a_n): S A numbers, a softmax policy that can be any
  policy of agent n (the paper's linear softmax at its most expressive);
- critic phi(s, a) = onehot(s) (x) (1, h_1, ..., h_A), h_j the fraction of the market playing
  action j: S (A + 1) numbers, the same for every agent. It sees the joint action only through
  how many play each action, so it grows with S A and not with A^N; a game where who plays what
  matters should declare features of its own.

A game takes it by inheriting ``OneHotFeatures`` and calling ``init_features()`` once its
``n_states`` and ``n_actions`` are set.
"""

from __future__ import annotations

import numpy as np

__all__ = ["OneHotFeatures"]


class OneHotFeatures:
    n_states: int
    n_actions: int

    def init_features(self) -> None:
        S, A = self.n_states, self.n_actions
        self.actor_dim = S * A
        self.critic_dim = S * (A + 1)
        table = np.zeros((S, A, S * A))
        for s in range(S):
            table[s, np.arange(A), s * A + np.arange(A)] = 1.0
        table.setflags(write=False)
        self._actor_table = table

    def _check_features_input(self, state, members, actions) -> None:
        if not (isinstance(state, (int, np.integer)) and 0 <= state < self.n_states):
            raise ValueError(f"state must be an index in [0, {self.n_states}), got {state!r}")
        if len(members) != len(actions) or not members:
            raise ValueError(f"one action per member, got {members!r} and {actions!r}")
        if any(not 0 <= int(a) < self.n_actions for a in actions):
            raise ValueError(f"actions must lie in [0, {self.n_actions}), got {actions!r}")

    def critic_features(self, state, members, actions) -> np.ndarray:
        self._check_features_input(state, members, actions)
        counts = np.bincount(np.asarray(actions, dtype=np.int64), minlength=self.n_actions)
        return self._critic_row(state, counts[None, :], len(actions))[0]

    def critic_features_alternatives(self, state, members, actions, index) -> np.ndarray:
        self._check_features_input(state, members, actions)
        if not 0 <= index < len(actions):
            raise ValueError(f"index must be a member position in [0, {len(actions)}), "
                             f"got {index!r}")
        counts = np.bincount(np.asarray(actions, dtype=np.int64), minlength=self.n_actions)
        counts[int(actions[index])] -= 1
        alts = np.repeat(counts[None, :], self.n_actions, axis=0)
        alts[np.arange(self.n_actions), np.arange(self.n_actions)] += 1
        return self._critic_row(state, alts, len(actions))

    def _critic_row(self, state: int, counts: np.ndarray, n: int) -> np.ndarray:
        """Rows of phi for action counts (R, A) at ``state``: the same arithmetic for a single
        call and for the alternatives, so both give the same bits."""
        A = self.n_actions
        out = np.zeros((counts.shape[0], self.n_states * (A + 1)))
        out[:, state * (A + 1)] = 1.0
        out[:, state * (A + 1) + 1:(state + 1) * (A + 1)] = counts / n
        return out

    def actor_features(self, agent_id: int, state: int) -> np.ndarray:
        if not (isinstance(state, (int, np.integer)) and 0 <= state < self.n_states):
            raise ValueError(f"state must be an index in [0, {self.n_states}), got {state!r}")
        return self._actor_table[state]
