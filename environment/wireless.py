"""Wireless random access with deadlines (SPEC section 9), a constrained game with K = 2.

After Qu, Lin, Wierman and Li (NeurIPS 2020: packets with deadlines, access points, collisions)
and the constrained variant of Ying, Zhang, Ding, Koppel and Lavaei (NeurIPS 2023).

Rules
-----
1. Layout. ``n_agents`` places on a line, place n = agent id n, and ``n_agents - 1`` access
   points (APs); AP k sits between places k and k + 1. The "left" AP of place n is n - 1
   (missing for n = 0), its "right" AP is n (missing for n = n_agents - 1). The APs stay where
   they are whoever is in the market.
2. State. Place n holds x_n = e_n + 2 l_n in {0, 1, 2, 3}: e_n = 1 if it holds a packet that
   expires this slot, l_n = 1 if it holds a packet with 2 slots left. The state index is
   s = sum_n x_n 4^(n_agents-1-n) (place 0 most significant); n_states = 4^n_agents.
3. Actions. a_n in {0: idle, 1: send to the left AP, 2: send to the right AP}.
4. Transmission. Place n transmits (T_n = 1) if a_n != 0 and x_n > 0; it sends its
   earliest-deadline packet (the expiring one if e_n = 1, else the 2-slot one). A send toward
   a missing AP fails but costs energy (T_n = 1). A send to an AP that exactly one place
   transmits to succeeds with probability q_k (one coin per AP); two transmitters collide and
   both fail.
5. Next state. drop_n = e_n (1 - success_n); e'_n = l_n unless the 2-slot packet was the one
   sent and it was delivered; l'_n ~ Bernoulli(p), independently per place.
6. Costs. c_n = drop_n (J: the mean deadline misses per user and slot); g_n = (T_n, energy;
   drop_n if n is an end place 0 or n_agents - 1, else 0). Averages run over the members.
7. Membership. ``members`` (ascending ids below n_agents) are the users in the market. An
   absent place is silent: its buffer empties at once and stays empty (no arrivals), it never
   transmits and nothing of it is reported. The end places of rule 6 are places 0 and
   n_agents - 1 of the line, present or not (an absent end place reports nothing).
8. Defaults (WirelessParams): p = 0.6, the APs at the two ends of the line q_edge = 0.4, the
   others q_inner = 0.9 (n_agents = 5: q = (0.4, 0.9, 0.9, 0.4); n_agents = 2 and 3: every AP is
   an end AP), b = (0.5, 0.14).
9. Size. n_agents lies in [2, MAX_AGENTS = 8]: 4^8 = 65,536 states is the most a policy table
   (N, n_states, 3) of the evaluators and recorder stays small at. ``joint_model`` enumerates
   3^N joint actions per state and refuses markets whose factor table would exceed
   MODEL_LIMIT_BYTES (N = 5 takes 40 MB, N = 6 570 MB, N = 7 is refused): judge those by
   Monte Carlo.

Random draws
------------
``initial_state``: one ``rng.integers(n_states)`` (uniform over the states).
``step``, always the same two draws, in this order, whoever is in the market:
  1. ``rng.random(n_agents - 1)`` -- the AP coins: AP k delivers a lone transmission iff
     coin_k < q_k (a coin of an AP with no or two transmitters is drawn and unused);
  2. ``rng.random(n_agents)`` -- the arrivals: place n gets a new packet iff u_n < p (unused
     for absent places).

Features ("local")
------------------
Critic phi(s, a), the same for every agent: for every place n in the market a one-hot block of
24 = 4 x 3 x 2 numbers at (x_n, a_n, o_n), o_n = 1 if another member transmits toward the AP
that n aims at (0 when n is idle or aims at a missing AP); absent places leave their block zero:
critic_dim = 24 n_agents. Why: the expected one-step Lagrangian cost is a sum over users of a
function of exactly (x_n, a_n, o_n) -- whether n transmits, which packet, toward which AP, and
whether it collides -- so the linear critic represents it exactly, and the value's dependence
on the next state is per-user too; the map stays linear in N, not exponential.
Actor psi_n(s, a_n) = onehot(x_{n-1}, x_n, x_{n+1}) (x) onehot(a_n), missing neighbours as
x = 0: actor_dim = 64 x 3 = 192 (tabular in the local view, the localized policies of Qu et al.).
Every feature is 0 or 1, so alternatives and single calls are bit-identical by construction.

No scipy at import: role processes import this module.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from .game import JointModel, check_joint, check_members, is_index, joint_actions

__all__ = ["Wireless", "WirelessParams", "MAX_AGENTS"]

N_LOCAL = 4  # x_n in {0, 1, 2, 3}
N_ACTIONS = 3  # idle, left, right
IDLE, LEFT, RIGHT = 0, 1, 2
MIN_AGENTS, MAX_AGENTS = 2, 8
FEATURE_NAMES = ("local",)
CRITIC_BLOCK = N_LOCAL * N_ACTIONS * 2  # (x_n, a_n, o_n)
ACTOR_LOCAL = N_LOCAL**3  # (x_{n-1}, x_n, x_{n+1})
MODEL_LIMIT_BYTES = 1 << 30  # joint_model's factor table at most this large


@dataclass(frozen=True)
class WirelessParams:
    """The parameters of the wireless game: the keys of the config table ``[game.wireless]``."""

    p: float = field(default=0.6, metadata={
        "doc": "probability that a new packet (2 slots to live) arrives at a user in a slot"})
    q: tuple = field(default=(), metadata={
        "doc": "success probability of a lone transmission at each access point of the full "
               "market, n_agents - 1 numbers in [0, 1] (AP k between users k and k+1); "
               "empty: the q_edge/q_inner pattern"})
    q_edge: float = field(default=0.4, metadata={
        "doc": "success probability of the two access points at the ends of the line "
               "(used when q is empty)"})
    q_inner: float = field(default=0.9, metadata={
        "doc": "success probability of the other access points (used when q is empty)"})
    b: tuple = field(default=(0.5, 0.14), metadata={
        "doc": "bounds (energy: transmissions per user and slot; deadline misses of the two "
               "end users, per user of the market and slot)"})
    features: str = field(default="local", metadata={
        "doc": "feature family: 'local' (one-hot blocks per user; see environment/wireless.py)"})


def _probability(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}") from None
    if not 0.0 <= v <= 1.0:  # also refuses nan
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
    return v


def _float_tuple(name: str, value) -> tuple:
    if isinstance(value, (str, bytes)):
        raise ValueError(f"{name} must be a sequence of numbers, got {value!r}")
    try:
        return tuple(value)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of numbers, got {value!r}") from None


class Wireless:
    """Wireless random access with deadlines (module docstring: rules 1-9).

    Build it with ``Wireless.from_params(n_agents, WirelessParams(...))`` or with the same
    keywords: ``Wireless(5, p=0.6, q=(), q_edge=0.4, q_inner=0.9, b=(0.5, 0.14))``.
    """

    name = "wireless"
    Params = WirelessParams
    n_actions: int = N_ACTIONS
    n_constraints: int = 2

    def __init__(
        self,
        n_agents: int = 5,
        *,
        p: float = 0.6,
        q=(),
        q_edge: float = 0.4,
        q_inner: float = 0.9,
        b=(0.5, 0.14),
        features: str = "local",
    ) -> None:
        if not is_index(n_agents) or not MIN_AGENTS <= n_agents <= MAX_AGENTS:
            raise ValueError(
                f"n_agents must be an integer in [{MIN_AGENTS}, {MAX_AGENTS}] for the wireless "
                f"game (users on a line with n_agents - 1 access points, 4^n_agents states), "
                f"got {n_agents!r}")
        self.n_agents = int(n_agents)
        self.n_aps = self.n_agents - 1
        self.n_states = N_LOCAL**self.n_agents

        self.p = _probability("p", p)
        self.q_edge = _probability("q_edge", q_edge)
        self.q_inner = _probability("q_inner", q_inner)
        q = _float_tuple("q", q)
        if q:
            if len(q) != self.n_aps:
                raise ValueError(
                    f"q must hold n_agents - 1 = {self.n_aps} success probabilities (one per "
                    f"access point), got {len(q)}: {q!r}; or leave it empty for the "
                    f"q_edge/q_inner pattern")
            q_vals = [_probability(f"q[{k}]", v) for k, v in enumerate(q)]
        else:
            q_vals = [self.q_edge if k in (0, self.n_aps - 1) else self.q_inner
                      for k in range(self.n_aps)]
        self.q = np.array(q_vals, dtype=np.float64)
        self.q.setflags(write=False)
        self._q_list = q_vals

        b = _float_tuple("b", b)
        if len(b) != self.n_constraints:
            raise ValueError(f"b must hold 2 bounds (energy, end-user deadline misses), "
                             f"got {b!r}")
        try:
            b_arr = np.array([float(v) for v in b], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"b must hold 2 real numbers, got {b!r}") from None
        if not np.all(np.isfinite(b_arr)):
            raise ValueError(f"b must be finite, got {b!r}")
        self.b = b_arr
        self.b.setflags(write=False)

        if features not in FEATURE_NAMES:
            raise ValueError(f"features must be one of {FEATURE_NAMES}, got {features!r}")
        self.features = features
        self.critic_dim = CRITIC_BLOCK * self.n_agents
        self.actor_dim = ACTOR_LOCAL * N_ACTIONS

        # psi for every local view j = 16 x_{n-1} + 4 x_n + x_{n+1}: row a is onehot(3 j + a)
        actor = np.zeros((ACTOR_LOCAL, N_ACTIONS, self.actor_dim))
        j = np.arange(ACTOR_LOCAL)[:, None]
        a = np.arange(N_ACTIONS)[None, :]
        actor[j, a, N_ACTIONS * j + a] = 1.0
        actor.setflags(write=False)
        self._actor = actor
        self._shifts = [2 * (self.n_agents - 1 - n) for n in range(self.n_agents)]
        self._ends = (0, self.n_agents - 1)

    @classmethod
    def from_params(cls, n_agents: int, params: WirelessParams) -> "Wireless":
        """The game of ``n_agents`` users with ``params``; ValueError saying what to change."""
        if not isinstance(params, WirelessParams):
            raise ValueError(f"params must be a WirelessParams, got {type(params).__name__}")
        return cls(n_agents, **{f.name: getattr(params, f.name) for f in fields(params)})

    def __repr__(self) -> str:
        return (f"Wireless(n_agents={self.n_agents}, p={self.p}, q={tuple(self._q_list)}, "
                f"b={tuple(self.b.tolist())}, features={self.features!r})")

    # ------------------------------------------------------------------ basics

    def local_states(self, state: int) -> list[int]:
        """x_n of every place n of ``state`` (rule 2)."""
        return [(state >> sh) & 3 for sh in self._shifts]

    def state_index(self, xs) -> int:
        """The state index of the local states ``xs`` (one per place)."""
        s = 0
        for x in xs:
            s = s * N_LOCAL + int(x)
        return s

    def initial_state(self, rng: np.random.Generator) -> int:
        """s^0, uniform over the 4^n_agents states (one ``rng.integers`` draw)."""
        return int(rng.integers(self.n_states))

    def _check_state(self, state) -> int:
        if not is_index(state) or not 0 <= state < self.n_states:
            raise ValueError(f"state must be an integer index in [0, {self.n_states}), "
                             f"got {state!r}")
        return int(state)

    def _check_members(self, members) -> list[int]:
        return check_members(members, self.n_agents)

    def _check_joint(self, state, members, actions) -> tuple[int, list[int], list[int]]:
        """Validate (state, members, actions); the state, ids and actions as ints."""
        return check_joint(state, members, actions, self.n_states, N_ACTIONS, self.n_agents,
                           " (0 idle, 1 send left, 2 send right)")

    def _aim(self, n: int, a: int) -> int:
        """The AP place n aims at with action a; -1 for idle or a missing AP."""
        k = n - 1 if a == LEFT else (n if a == RIGHT else -1)
        return k if k < self.n_aps else -1

    # ---------------------------------------------------------------- dynamics

    def step(
        self,
        state: int,
        members: tuple[int, ...],
        actions: tuple[int, ...],
        rng: np.random.Generator,
    ) -> tuple[int, np.ndarray, np.ndarray]:
        """One slot of the market ``members`` playing ``actions`` in ``state`` (rules 4-7).

        Returns ``(next_state, c, g)``, c of shape (N,), g of shape (N, 2); row i is
        members[i]. Draws: ``rng.random(n_agents - 1)`` (AP coins), then
        ``rng.random(n_agents)`` (arrivals).
        """
        state, ids, acts = self._check_joint(state, members, actions)
        coins = rng.random(self.n_aps).tolist()
        arrivals = rng.random(self.n_agents).tolist()
        xs = self.local_states(state)
        q, p = self._q_list, self.p
        aims = []
        load = [0] * self.n_aps
        for n, a in zip(ids, acts):
            k = self._aim(n, a)
            aims.append(k)
            if k >= 0 and xs[n]:
                load[k] += 1
        nxt = [0] * self.n_agents
        c = np.zeros(len(ids))
        g = np.zeros((len(ids), 2))
        for i, (n, a, k) in enumerate(zip(ids, acts, aims)):
            x = xs[n]
            e, l = x & 1, x >> 1
            sent = a != IDLE and x > 0
            success = sent and k >= 0 and load[k] == 1 and coins[k] < q[k]
            drop = e and not success
            e_next = l and not (success and not e)
            nxt[n] = int(e_next) + 2 * int(arrivals[n] < p)
            c[i] = float(drop)
            g[i, 0] = float(sent)
            g[i, 1] = float(drop) if n in self._ends else 0.0
        return self.state_index(nxt), c, g

    # ---------------------------------------------------------------- features

    def _critic_ones(self, xs, ids, acts) -> list[int]:
        """The positions of phi(s, a)'s ones: one per member (module docstring)."""
        aims = [self._aim(n, a) for n, a in zip(ids, acts)]
        load = [0] * self.n_aps
        for n, k in zip(ids, aims):
            if k >= 0 and xs[n]:
                load[k] += 1
        ones = []
        for n, a, k in zip(ids, acts, aims):
            x = xs[n]
            other = k >= 0 and load[k] - (1 if x else 0) > 0
            ones.append(CRITIC_BLOCK * n + 2 * (N_ACTIONS * x + a) + int(other))
        return ones

    def critic_features(
        self, state: int, members: tuple[int, ...], actions: tuple[int, ...]
    ) -> np.ndarray:
        """phi(s, a), shape (critic_dim,), a fresh float64 array of zeros and ones."""
        state, ids, acts = self._check_joint(state, members, actions)
        out = np.zeros(self.critic_dim)
        out[self._critic_ones(self.local_states(state), ids, acts)] = 1.0
        return out

    def critic_features_alternatives(
        self, state: int, members: tuple[int, ...], actions: tuple[int, ...], index: int
    ) -> np.ndarray:
        """Shape (3, critic_dim): row a' = phi(s, (a', a_{-i})), i = ``index`` (the position of
        the member in ``members``); bit-identical to ``critic_features`` per row."""
        state, ids, acts = self._check_joint(state, members, actions)
        if not is_index(index) or not 0 <= index < len(ids):
            raise ValueError(f"index must be a member position in [0, {len(ids)}), "
                             f"got {index!r}")
        xs = self.local_states(state)
        out = np.zeros((N_ACTIONS, self.critic_dim))
        for alt in range(N_ACTIONS):
            acts[index] = alt
            out[alt, self._critic_ones(xs, ids, acts)] = 1.0
        return out

    def actor_features(self, agent_id: int, state: int) -> np.ndarray:
        """psi_n(s, a) for every a, shape (3, actor_dim); a read-only view of a shared table."""
        if not is_index(agent_id) or not 0 <= agent_id < self.n_agents:
            raise ValueError(f"agent_id must be an integer in [0, {self.n_agents}), "
                             f"got {agent_id!r}")
        state = self._check_state(state)
        n = int(agent_id)
        xs = self.local_states(state)
        left = xs[n - 1] if n > 0 else 0
        right = xs[n + 1] if n + 1 < self.n_agents else 0
        return self._actor[16 * left + 4 * xs[n] + right]

    # ---------------------------------------------------------------- tables

    def joint_model(self, members=None) -> JointModel:
        """The market's tables in the factored form (environment.game.JointModel):
        factors (S, 3^N, n_agents, 4), P(s'|s,a) = prod_n factors[s, a, n, x'_n]; cost (S, 3^N)
        and constraint (S, 3^N, 2), the expectations of the members' means. ValueError for a
        market too large to enumerate (MODEL_LIMIT_BYTES)."""
        ids = self._check_members(tuple(range(self.n_agents)) if members is None else members)
        P, N, S = self.n_agents, len(ids), self.n_states
        nj = N_ACTIONS**N
        size = S * nj * P * N_LOCAL * 8
        if size > MODEL_LIMIT_BYTES:
            raise ValueError(
                f"the joint model of {N} users on {P} places would take {size / 2**30:.1f} GiB "
                f"(more than {MODEL_LIMIT_BYTES / 2**30:.0f} GiB): judge this market by "
                "Monte Carlo")
        shifts = np.array(self._shifts)
        xs = (np.arange(S)[:, None] >> shifts[None, :]) & 3  # (S, P)
        e = (xs & 1).astype(np.float64)[:, None, :]  # (S, 1, P)
        l = (xs >> 1).astype(np.float64)[:, None, :]
        act = np.zeros((nj, P), dtype=np.int64)
        act[:, ids] = joint_actions(N, N_ACTIONS)  # absent places idle
        place = np.arange(P)[None, :]
        aim = np.where(act == LEFT, place - 1, np.where(act == RIGHT, place, -1))
        aim = np.where(aim >= self.n_aps, -1, aim)  # (nj, P), -1: idle or a missing AP
        sent = (act[None, :, :] > 0) & (xs[:, None, :] > 0)  # (S, nj, P): T_n
        aimed = sent & (aim[None, :, :] >= 0)
        load = np.zeros((S, nj, self.n_aps), dtype=np.int64)
        for k in range(self.n_aps):
            load[:, :, k] = np.sum(aimed & (aim[None, :, :] == k), axis=2)
        aim_c = np.maximum(aim, 0)
        load_at = np.take_along_axis(load, np.broadcast_to(aim_c[None], sent.shape), axis=2)
        sigma = np.where(aimed & (load_at == 1), self.q[aim_c][None, :, :], 0.0)  # P(success)
        drop = e * (1.0 - sigma)
        r = l * (1.0 - sigma * (1.0 - e))  # P(e'_n = 1)
        p = self.p
        factors = np.stack([(1 - r) * (1 - p), r * (1 - p), (1 - r) * p, r * p], axis=-1)
        absent = [n for n in range(P) if n not in ids]
        factors[:, :, absent, :] = np.array([1.0, 0.0, 0.0, 0.0])
        cost = drop[:, :, ids].sum(axis=2) / N
        constraint = np.empty((S, nj, 2))
        constraint[:, :, 0] = sent[:, :, ids].sum(axis=2) / N
        ends = [n for n in self._ends if n in ids]
        constraint[:, :, 1] = drop[:, :, ends].sum(axis=2) / N
        return JointModel(members=tuple(ids), n_actions=N_ACTIONS, cost=cost,
                          constraint=constraint, factors=factors)

