"""Agent n's observation pipeline (SPEC 6): which observations it can take, and which round of
the learning rule each one completes. Pure: no transport, no clock, no learner.

Observation k brings a^{k-1} (the joint action of step k-1), s^k and agent n's c_n^k, g_n^k.
Round t of the rule needs (s^t, a^t), (s^{t+1}, c^{t+1}, g^{t+1}) and a^{t+1}, so observation k
completes round t = k - 2. A first observation (the start of a run, a join, a readmission)
starts the pipeline at step k with nothing to update: the round after it is k.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from runtime.messages import Observation


class Round(NamedTuple):
    """What one local update of round ``t`` reads: the step t (``state``, its ``members`` and
    their ``actions``), what followed (``next_state``, agent n's ``cost`` and
    ``constraint_costs``), and who played what at step t+1 (``next_members``,
    ``next_actions``)."""

    t: int
    state: int
    members: tuple
    actions: tuple
    next_state: int
    cost: float
    constraint_costs: np.ndarray
    next_members: tuple
    next_actions: tuple


class Pipeline:
    """The sequencing of one agent's observations: ``take`` each well-formed one, in order."""

    def __init__(self):
        self.before = None  # (s^t, members^t, actions^t) of the next round to update
        self.after = None  # (s^{t+1}, c^{t+1}, g^{t+1}), waiting for a^{t+1}
        self.round: int | None = None  # index t of the next local update

    @property
    def done(self) -> bool:
        """The final observation has been taken: no round is left to complete."""
        return self.round is not None and self.after is None

    def take(self, obs: Observation) -> Round | None:
        """The round that ``obs`` completes, or None (the pipeline's start, or its second
        step)."""
        if obs.first:
            self.before, self.after = None, (obs.state, None, None)
            self.round = obs.round
            return None
        out = None
        if self.before is not None:
            out = Round(self.round, *self.before, *self.after, obs.members, obs.actions)
            self.round += 1
        self.before = (self.after[0], obs.members, obs.actions)
        self.after = None if obs.final else (obs.state, obs.cost, obs.constraint_costs)
        return out


def observation_fault(obs: Observation, n_states: int, n_actions: int, n_constraints: int,
                      last_action: tuple | None, actions_of=None) -> tuple | None:
    """Why agent ``obs.agent`` cannot take a well-formed observation, as Role.drop takes it (a
    reason, and a detail or nothing), or None: a state or an action outside the game (or
    outside its player's own action set, ``actions_of``), constraint costs of another K, or a
    joint action that is not the step after the one it played (``last_action`` = (step,
    action) it last sent; its own action must be there)."""
    if obs.state is not None and not 0 <= obs.state < n_states:
        return ("observation state out of range",)
    if obs.constraint_costs is not None and obs.constraint_costs.shape != (n_constraints,):
        return ("observation constraint costs of the wrong length",)
    if obs.actions is not None:
        if max(obs.actions) >= n_actions:
            return ("observation action out of range",)
        if actions_of is not None and any(a >= actions_of(m)
                                          for m, a in zip(obs.members, obs.actions)):
            return ("observation action outside its player's action set",)
    if not obs.first:
        own = obs.actions[obs.members.index(obs.agent)]
        if last_action is None or own != last_action[1] or obs.round != last_action[0] + 1:
            return ("observation out of sequence", f"round {obs.round}")
    return None


def same_step(a: Observation, b: Observation) -> bool:
    """The same observation of the same step (an environment resumed from its checkpoint sends
    its step's observations again, bit for bit)."""
    if (a.round, a.agent, a.members, a.actions, a.state, a.cost) != \
            (b.round, b.agent, b.members, b.actions, b.state, b.cost):
        return False
    if a.constraint_costs is None or b.constraint_costs is None:
        return a.constraint_costs is None and b.constraint_costs is None
    return bool(np.array_equal(a.constraint_costs, b.constraint_costs))
