"""One agent's learner: what a role needs of the learning rule, and nothing more.

The agent role (agent/role.py), its checkpoint and the messages see a learner only through
this interface; they never reach into theta or w. A learner:

- ``act(s, rng)``: draws a_n ~ pi_theta_n(.|s) from one uniform of the agent's generator;
- ``local(...)``: steps 1 and 4-10 of round t from agent n's view of the transition;
- ``shared()``: the vectors it gossips for the round in progress, by name (``Shared``);
- ``mix(t, weights, vectors, own)``: step 11 from the neighbours' vectors and the weights;
- ``policy_table()``: pi_theta_n(.|s) of every state, for exact evaluation;
- ``state_arrays()`` / ``Learner.restore``: the state to save and load.

The rule itself is agent/rule.py, called here with one agent (N = 1) and by the fast path
with all of them; the policy parameterization is agent/policy.py's, chosen by ``policy``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from environment.game import action_counts

from .dual import DualRule
from .policy import policy_from_config
from .rule import (State, StepSizes, Transitions, actor_update, consensus_update, critic_update,
                   restart_tracker)
from .rule import sample as sample_actions
from .rule import shared as shared_rows


@dataclass(frozen=True)
class Shared:
    """What an agent gossips in step 11: w~, lambda^t and its tracker y^t (1-D arrays)."""

    critic: np.ndarray
    multiplier: np.ndarray
    tracker: np.ndarray


class Learner:
    """Agent ``agent_id``'s learning state and rule (SPEC 2) for the run of ``cfg`` on ``game``."""

    SAVED = ("theta", "critic", "multiplier", "constraint_avg", "lagrangian_avg")

    def __init__(self, agent_id: int, cfg, game, state: State | None = None):
        self.id = agent_id
        counts = action_counts(game, (agent_id,))
        self.policy = policy_from_config(cfg, game.actor_dim, counts and counts[0],
                                         game.n_actions)
        self.steps = StepSizes.from_config(cfg)
        self.dual = DualRule.from_config(cfg)
        self.b = np.asarray(game.b, dtype=float)
        self.theta_max = cfg.theta_max
        self.trim_f = cfg.trim_f if cfg.consensus == "trimmed" else 0
        self.n_states, self.n_actions = game.n_states, game.n_actions
        self.critic_dim = game.critic_dim
        # psi_n(s, .) of every state, (S, A, dA); the rule runs without the agent axis
        self._psi = np.stack([game.actor_features(agent_id, s) for s in range(game.n_states)])
        self._psi_at = list(self._psi)
        self._state = state if state is not None else State.initial(
            self.policy.initial([agent_id], cfg.seed)[0], game.critic_dim, game.n_constraints,
            cfg.lambda_init)
        self._before = None  # G^t of the round between local and mix
        self._row = None  # its shared row of that round
        self._pending = None  # what the critic's steps of that round need, until they run

    # -- acting and learning ----------------------------------------------------------------------

    def act(self, s: int, rng: np.random.Generator) -> int:
        """a_n ~ pi_theta_n(.|s), from one uniform of ``rng``."""
        pi, _ = self.policy.forward(self._state.theta, self._psi_at[s])
        return int(sample_actions(pi, rng.random(), self.policy.last))

    def local(self, t: int, cost: float, g: np.ndarray, s_now: int, own_now: int,
              alternatives_now: np.ndarray, phi_next: np.ndarray, restart: bool) -> None:
        """Steps 1 and 4-10 of round t: cost c_n^{t+1}, constraint costs g_n^{t+1} (K,), the
        critic features phi(s^t, (a', a^t_-n)) of every a' (A, dC) and phi(s^{t+1}, a^{t+1})
        (dC,). ``restart``: the market changed between the two steps (the tracker restarts).
        The actor's steps run at once, so that the next ``act`` can go out; the critic's when
        something first needs them (``shared``, ``mix``, ``finite``)."""
        self._settle()
        x = Transitions(np.float64(cost), np.asarray(g, dtype=float), alternatives_now, phi_next,
                        self._psi_at[s_now], own_now)
        theta, q_now = actor_update(self._state, x, t, self.steps, self.theta_max, self.policy)
        self._pending = (self._state, x, t, theta, q_now, restart)
        s = self._state
        self._state = State(theta, s.critic, s.multiplier, s.constraint_avg, s.lagrangian_avg,
                           s.tracker, s.tracker_prev, s.tracker_smooth)

    def _settle(self) -> None:
        """The critic's steps of the round ``local`` began, once."""
        if self._pending is None:
            return
        old, x, t, theta, q_now, restart = self._pending
        self._pending = None
        state, before = critic_update(old, x, t, self.steps, self.b, theta, q_now, self.dual)
        self._state = restart_tracker(state, before) if restart else state
        self._before = before
        self._row = shared_rows(self._state)  # [w~ | lambda^t | y^t]: gossiped, and mixed

    def _shared_row(self) -> np.ndarray:
        """[w~ | lambda^t | y^t] of the round in progress (kept from ``_settle``), else now's."""
        return shared_rows(self._state) if self._row is None else self._row

    def shared(self) -> Shared:
        """The vectors of the round in progress (after ``local``), to gossip."""
        self._settle()
        row = self._shared_row()
        k = self.b.size
        return Shared(row[:-2 * k], row[-2 * k:-k], row[-k:])

    def mix(self, t: int, weights, neighbours: list[Shared], own: int) -> None:
        """Step 11 of round t: ``weights`` over the neighbours' vectors and this agent's own (at
        position ``own``), in ascending id; ``neighbours`` holds the others', in that order."""
        self._settle()
        row = self._shared_row()
        k = self.b.size
        rows = np.empty((len(neighbours) + 1, row.size))
        rows[own] = row  # its own, honest whatever it gossips
        for i, v in enumerate(neighbours):
            r = rows[i + (i >= own)]
            r[:-2 * k], r[-2 * k:-k], r[-k:] = v.critic, v.multiplier, v.tracker
        self._state = consensus_update(self._state, self._before, t,
                                      np.asarray(weights, dtype=float), self.steps, self.b,
                                      self.dual, rows, own, self.trim_f)
        self._before = self._row = None

    # -- what others may read ---------------------------------------------------------------------

    @property
    def state(self) -> State:
        """The whole state (the critic's steps of a round begun by ``local`` done first)."""
        self._settle()
        return self._state

    @state.setter
    def state(self, value: State) -> None:
        self._settle()
        self._state = value

    @property
    def multiplier(self) -> np.ndarray:
        return self._state.multiplier

    @property
    def critic(self) -> np.ndarray:
        return self.state.critic

    def effective_multiplier(self) -> np.ndarray | None:
        """The multiplier the next round's step 1 uses, where the dual rule makes it differ
        from the gossiped one (the PID's lambda_eff); None for the paper's rule."""
        if self.dual.kind == "paper":
            return None
        s = self.state
        return self.dual.lagrangian_multiplier(s, self.b)

    def finite(self) -> bool:
        """Whether everything it holds is still a finite number (a diverged run is not)."""
        self._settle()
        row = self._shared_row()
        return math.isfinite(float(row.sum()) + float(self._state.theta.sum()))

    def policy_table(self) -> np.ndarray:
        """pi_theta_n(.|s) for every state, (n_states, n_actions)."""
        return self.policy.tables(self._state.theta[None], self._psi[None])[0]

    # -- saving and loading -----------------------------------------------------------------------

    # besides SAVED, what a resume point keeps (runtime/snapshots.py): the run goes on exactly
    WHOLE = ("tracker", "tracker_prev", "tracker_smooth")

    def state_arrays(self, state: State | None = None, whole: bool = False
                     ) -> dict[str, np.ndarray]:
        """``state`` (default the current one) as named arrays, for a checkpoint; ``whole``:
        the tracker and its filter too."""
        s = self._state if state is None else state
        out = {name: np.asarray(getattr(s, name)) for name in
               self.SAVED + (self.WHOLE if whole else ())}
        out["policy"] = np.array(self.policy.name)
        return out

    def restore(self, arrays: dict, whole: bool = False) -> State:
        """The state saved by ``state_arrays``, checked against this learner's shapes. The
        tracker and its filter restart from the agent's own estimate, y_n := z_n := G_n (the
        agents in the market restarted theirs when it left or as it comes back, agent/dual.py,
        so sum y = sum G holds again with it); with ``whole`` (a resume point, where every agent
        goes on as it stood) they are the saved ones. Raises ValueError naming what does not
        fit."""
        policy = str(arrays.get("policy", "linear_softmax"))
        if policy != self.policy.name:
            raise ValueError(f"its policy is {policy}, this run's is {self.policy.name}")
        theta = np.array(arrays["theta"], dtype=float)
        critic = np.array(arrays["critic"], dtype=float)
        lam = np.array(arrays["multiplier"], dtype=float)
        g = np.array(arrays["constraint_avg"], dtype=float)
        dims = (theta.size, critic.size, lam.size)
        want = (self.policy.n_params, self.critic_dim, self.b.size)
        if dims != want or theta.ndim != 1 or critic.ndim != 1:
            raise ValueError(f"it has dimensions {dims}, this run needs {want}")
        if g.shape != lam.shape:
            raise ValueError(f"constraint_avg has {g.size} entries, the multiplier {lam.size}")
        for name, v in (("theta", theta), ("critic", critic), ("multiplier", lam),
                        ("constraint_avg", g)):
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{name} is not finite")
        L = np.float64(arrays["lagrangian_avg"])
        if not whole:
            return State(theta, critic, lam, g, L, g.copy(), g.copy(), g.copy())
        trackers = []
        for name in self.WHOLE:
            if name not in arrays:
                raise ValueError(f"it holds no {name}")
            v = np.array(arrays[name], dtype=float)
            if v.shape != lam.shape or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} is not {lam.size} finite values")
            trackers.append(v)
        return State(theta, critic, lam, g, L, *trackers)


class FaultyLearner(Learner):
    """A robustness experiment (config ``faulty_agent``): learns honestly, but gossips a
    multiplier that is plausible, inside [0, lambda_max], and not its own."""

    def __init__(self, agent_id: int, cfg, game, state: State | None = None):
        super().__init__(agent_id, cfg, game, state)
        self.lambda_max, self.kind, self.bias = cfg.lambda_max, cfg.faulty_gossip, cfg.faulty_bias

    def shared(self) -> Shared:
        honest = super().shared()
        lam = honest.multiplier
        lam = np.full_like(lam, self.lambda_max) if self.kind == "lambda_max" else \
            np.clip(lam + self.bias, 0.0, self.lambda_max)
        return Shared(honest.critic, lam, honest.tracker)


def learner_from_config(agent_id: int, cfg, game, state: State | None = None) -> Learner:
    """Agent ``agent_id``'s learner: the faulty one for ``cfg.faulty_agent``, else honest."""
    cls = FaultyLearner if agent_id == cfg.faulty_agent else Learner
    return cls(agent_id, cfg, game, state)
