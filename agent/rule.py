"""The learning rule of SPEC section 2, written once, as pure array code over a leading agent axis.

An agent process calls it with N = 1 (agent/learner.py); the fast path (lab/fast.py) with all
N agents of a run at once. Nothing here does I/O, reads a clock or keeps globals. One round t
reads top to bottom as the paper's algorithm does: ``local_update`` does steps 1 and 4-10
(everything an agent can do alone: ``actor_update``, steps 8-10, then ``critic_update``, steps
1 and 4-7, both from the state of round t), ``consensus_update`` step 11 once the neighbours'
vectors of round t are in. Arrays, row n for agent n:

    state.theta (N, P)   state.critic (N, dC)   state.multiplier (N, K)   ... (``State``)
    x.cost (N,)   x.constraint_costs (N, K)   x.phi_alternatives (N, A, dC): row a' is
    phi(s^t, (a', a^t_-n))   x.phi_next (N, dC) = phi(s^{t+1}, a^{t+1})   x.psi_now (N, A, dA)
    x.own (N,) = a_n^t

The leading agent axis may also be absent: one agent's arrays, theta (P,), cost and L scalars,
own an integer. That is how an agent process calls it (agent/learner.py): the same operations,
and its per-agent scalars (the TD error, the advantage) cost what numpy scalars cost rather than
what arrays of one element cost.

The policy pi_theta is a parameterization of agent/policy.py; the multiplier rule one of
agent/dual.py; the mixing the paper's weighted mean or the trimmed W-MSR one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dual import DualRule, tracking_step
from .policy import pick as _pick

_add = np.add.reduce


@dataclass(frozen=True)
class StepSizes:
    """alpha_t = alpha0 (t + t0)^-a etc. (SPEC 2); three timescales, critic fastest."""

    alpha0: float
    alpha_exp: float
    alpha_t0: float
    beta0: float
    beta_exp: float
    beta_t0: float
    gamma0: float
    gamma_exp: float
    gamma_t0: float

    @staticmethod
    def from_config(cfg) -> "StepSizes":
        """The schedule of a run's config (its fields of the same names)."""
        return StepSizes(**{f: getattr(cfg, f) for f in StepSizes.__dataclass_fields__})

    def at(self, t: int) -> tuple[float, float, float]:
        last = self.__dict__.get("_last")
        if last is not None and last[0] == t:  # each round asks three times
            return last[1]
        out = (
            self.alpha0 * (t + self.alpha_t0) ** -self.alpha_exp,
            self.beta0 * (t + self.beta_t0) ** -self.beta_exp,
            self.gamma0 * (t + self.gamma_t0) ** -self.gamma_exp,
        )
        object.__setattr__(self, "_last", (t, out))  # a memo of the last round, not a field
        return out


@dataclass(slots=True)
class State:
    """What each agent owns and nobody else sees whole: theta_n, w_n, lambda_n, G_n, L_n, and
    y_n, its tracking estimate of the network-average constraint estimate (agent/dual.py).
    Every function returns a new State; none changes its inputs or a State it was given."""

    theta: np.ndarray  # policy parameters (N, P)
    critic: np.ndarray  # w_n (N, dC)
    multiplier: np.ndarray  # lambda_n (N, K)
    constraint_avg: np.ndarray  # G_n, running estimate of its constraint costs (N, K)
    lagrangian_avg: np.ndarray  # L_n, running estimate of its Lagrangian cost (N,)
    tracker: np.ndarray  # y_n^t (N, K)
    tracker_prev: np.ndarray  # y_n^{t-1} (N, K), for the derivative term
    tracker_smooth: np.ndarray  # z_n^t (N, K): y_n low-pass filtered, for the P term

    @staticmethod
    def initial(theta: np.ndarray, critic_dim: int, n_constraints: int,
                lambda_init: float) -> "State":
        """Agents at round 0: policy parameters ``theta`` (N, P), or (P,) for one agent without
        the agent axis; w = 0, lambda = lambda_init, G = L = 0, y^0 = z^0 = G^0 = 0."""
        n = theta.shape[:-1]
        k = n + (n_constraints,)
        return State(np.array(theta, dtype=float), np.zeros(n + (critic_dim,)),
                     np.full(k, float(lambda_init)), np.zeros(k),
                     np.zeros(n) if n else np.float64(0.0), np.zeros(k), np.zeros(k),
                     np.zeros(k))


@dataclass(slots=True)
class Transitions:
    """Round t's inputs for every agent, as features: (s^t, a^t) -> (s^{t+1}, a^{t+1})."""

    cost: np.ndarray  # c_n^{t+1} (N,)
    constraint_costs: np.ndarray  # g_n^{t+1} (N, K)
    phi_alternatives: np.ndarray  # phi(s^t, (a', a^t_-n)) (N, A, dC)
    phi_next: np.ndarray  # phi(s^{t+1}, a^{t+1}) (N, dC)
    psi_now: np.ndarray  # psi_n(s^t, a') (N, A, dA)
    own: np.ndarray  # a_n^t (N,) integers


def sample(pi: np.ndarray, u: np.ndarray, last=None) -> np.ndarray:
    """a_n ~ pi_n from one uniform u_n each: the number of cumulative probabilities <= u_n
    sum(pi_n) (the inverse CDF), capped at A - 1, or at ``last`` (each agent's largest action,
    where action sets differ: the rounding of the sums must not reach beyond them)."""
    cs = np.cumsum(pi, axis=-1)
    idx = _add(cs <= (u * _add(pi, axis=-1))[..., None], axis=-1)
    return np.minimum(idx, pi.shape[-1] - 1 if last is None else last)


def actor_update(state: State, x: Transitions, t: int, steps: StepSizes, theta_max: float,
                 policy) -> tuple[np.ndarray, np.ndarray]:
    """Steps 8-10 of round t for every agent: theta^{t+1}, and Q(s^t, a^t; w^t), which the
    critic's steps reuse. Everything the next action needs: an agent process sends its action
    after this half and does ``critic_update`` after it."""
    _alpha, beta, _gamma = steps.at(t)
    q_alt = np.matmul(x.phi_alternatives, state.critic[..., None])[..., 0]  # w^t
    q_now = _pick(q_alt, x.own)  # Q(s^t, a^t; w^t)
    pi, cache = policy.forward(state.theta, x.psi_now)
    adv = q_now - _add(pi * q_alt, axis=-1)  # (8), with w^t and pi(.|s^t)
    score = policy.score(state.theta, x.psi_now, pi, cache, x.own)  # (9) grad log pi
    theta = state.theta - (beta * adv)[..., None] * score  # (10) descent: costs are minimised
    if theta_max != np.inf:
        theta = np.minimum(np.maximum(theta, -theta_max), theta_max)  # P_Theta, a box
    return theta, q_now


def critic_update(state: State, x: Transitions, t: int, steps: StepSizes, b: np.ndarray,
                  theta: np.ndarray, q_now: np.ndarray, dual: DualRule | None = None
                  ) -> tuple[State, np.ndarray]:
    """Steps 1 and 4-7 of round t for every agent, with the new ``theta`` and ``q_now`` of
    ``actor_update``; step 1 with the multiplier of ``dual`` (default the paper's: lambda_n^t).
    Returns (the state with theta^{t+1}, w~ as its critic and lambda^t still, G^t: what the
    multiplier step of this round uses)."""
    alpha, _beta, _gamma = steps.at(t)
    w, L, G = state.critic, state.lagrangian_avg, state.constraint_avg
    lam = state.multiplier if dual is None else \
        dual.lagrangian_multiplier(state, b)
    l = x.cost + _add(lam * (x.constraint_costs - b), axis=-1)  # (1) c + lambda . (g - b)
    q_next = _add(x.phi_next * w, axis=-1)  # Q(s^{t+1}, a^{t+1}; w^t)
    delta = l - L + q_next - q_now  # (4) average-cost TD error
    lagrangian_avg = L + alpha * (l - L)  # (5)
    critic = w + (alpha * delta)[..., None] * _pick(x.phi_alternatives, x.own)  # (6) w~
    constraint_avg = G + alpha * (x.constraint_costs - G)  # (7)
    return State(theta, critic, state.multiplier, constraint_avg, lagrangian_avg,
                 state.tracker, state.tracker_prev, state.tracker_smooth), G


def local_update(state: State, x: Transitions, t: int, steps: StepSizes, b: np.ndarray,
                 theta_max: float, policy, dual: DualRule | None = None
                 ) -> tuple[State, np.ndarray]:
    """Steps 1 and 4-10 of round t for every agent: ``actor_update``, then ``critic_update``.
    Returns (the state with w~ as its critic and lambda^t still, G^t)."""
    theta, q_now = actor_update(state, x, t, steps, theta_max, policy)
    return critic_update(state, x, t, steps, b, theta, q_now, dual)


def restart_tracker(state: State, constraint_avg_before: np.ndarray) -> State:
    """A change of the market restarts the tracking: y_n^t := G_n^t (and y_n^{t-1} and z_n^t
    too, so the derivative and the filter restart), in the round whose two steps saw different markets. Every agent of
    that round sees the same two markets, so all restart together, and sum y = sum G holds
    again over the new market (a departed agent would otherwise take its y_n - G_n with it)."""
    g = constraint_avg_before
    return State(state.theta, state.critic, state.multiplier, state.constraint_avg,
                 state.lagrangian_avg, g, g, g)


def shared(state: State) -> np.ndarray:
    """What each agent gossips in step 11, one row per agent: [w~ | lambda^t | y^t]."""
    return np.concatenate((state.critic, state.multiplier, state.tracker), axis=-1)


def mix(weights: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """The paper's mixing: row n is sum_j xi_nj v_j, weights (N, M), vectors (M, D) in
    ascending agent id. Accumulated in ascending j one term at a time, whatever the arrays'
    layout (a numpy reduction may sum pairwise), so every engine and transport gives the same
    bits for the same neighbours; a zero weight adds an exact zero. Weights (S, N, M) and
    vectors (S, M, D) mix S separate networks (the fast path's seeds), each as alone."""
    if weights.ndim == 3:
        total = weights[:, :, 0, None] * vectors[:, None, 0]
        for j in range(1, weights.shape[-1]):
            total = total + weights[:, :, j, None] * vectors[:, None, j]
        return total
    total = weights[..., 0, None] * vectors[0]
    for j in range(1, weights.shape[-1]):
        total = total + weights[..., j, None] * vectors[j]
    return total


def _trimmed_row(w: np.ndarray, v: np.ndarray, own: int, f: int) -> np.ndarray:
    m = len(w)
    mine = v[own]
    keep = np.ones(v.shape, dtype=bool)
    others = np.array([i for i in range(m) if i != own], dtype=int)
    if len(others):
        ov = v[others]  # (m-1, D)
        # each value's rank among the others' of its coordinate, ties in id order: how many
        # come before it largest first (for the values above ours) or smallest first (below)
        a, b = ov[:, None, :], ov[None, :, :]  # [i, j, c]: value i against value j
        ids = np.arange(len(others))
        tie = (b == a) & (ids[None, :] < ids[:, None])[:, :, None]
        rank_down = ((b > a) | tie).sum(axis=1)
        rank_up = ((b < a) | tie).sum(axis=1)
        keep[others] = ~(((ov > mine) & (rank_down < f)) | ((ov < mine) & (rank_up < f)))
    kw = np.where(keep, w[:, None], 0.0)
    kw[own] += (w[:, None] * ~keep).sum(axis=0)
    return _weighted_sum(kw, v)


def _weighted_sum(kw: np.ndarray, v: np.ndarray) -> np.ndarray:
    """sum_i kw_i * v_i, coordinate-wise weights, one term at a time in ascending id."""
    total = kw[0] * v[0]
    for i in range(1, len(kw)):
        total = total + kw[i] * v[i]
    return total


def trimmed_mix(weights: np.ndarray, vectors: np.ndarray, own: np.ndarray, f: int) -> np.ndarray:
    """W-MSR mixing (LeBlanc, Zhang, Koutsoukos and Sundaram, IEEE JSAC 2013; applied to
    consensus actor-critic by Figura et al., arXiv 2111.06776): for row n, coordinate by
    coordinate, the neighbour values (positive weight) above row ``own[n]``'s value are ranked and
    up to ``f`` of the largest dropped, as are up to ``f`` of the smallest below it; a dropped
    value's weight goes to the agent's own value, so that each coordinate's weights still sum to
    one. Ties are broken by ascending id.

    With F faulty neighbours at most, an honest value stays within the honest values' range on
    a (2F+1)-robust graph; the price is the exact average: after trimming the weights are no
    longer doubly stochastic."""
    if weights.ndim == 1:
        return trimmed_mix(weights[None], vectors, np.array([own]), f)[0]
    out = np.empty((weights.shape[0], vectors.shape[1]))
    for n in range(weights.shape[0]):
        idx = np.flatnonzero((weights[n] > 0) | (np.arange(weights.shape[1]) == own[n]))
        out[n] = _trimmed_row(weights[n, idx], vectors[idx], int(np.searchsorted(idx, own[n])),
                              f)
    return out


def consensus_update(local: State, constraint_avg_before: np.ndarray, t: int,
                     weights: np.ndarray, steps: StepSizes, b: np.ndarray, dual: DualRule,
                     vectors: np.ndarray | None = None, own: np.ndarray | None = None,
                     trim_f: int = 0) -> State:
    """Step 11 of round t for every agent: mix [w~ | lambda^t | y^t] over the round-t
    neighbours, then the projected multiplier step with G_n^t (the integral term of ``dual``:
    P_Lambda[mixed + gamma_t (G_n^t - b)]) and the tracking step y^{t+1} = mixed y + G^{t+1} -
    G^t, and the filter of the tracker z^{t+1} = smooth z^t + (1 - smooth) y^{t+1}.

    ``weights`` (N, M) mixes ``vectors`` (M, D), the neighbours' ``shared`` rows in ascending
    id, agent n's own at column ``own[n]``; without ``vectors`` the M = N agents mix their own
    rows (the fast path). ``trim_f`` > 0 mixes by ``trimmed_mix`` instead of the weighted mean.
    Weights (S, N, N) mix S separate networks of N agents whose rows are ``local``'s S N rows
    in order (the fast path's seeds; mean mixing only)."""
    _alpha, _beta, gamma = steps.at(t)
    k = local.multiplier.shape[-1]
    if weights.ndim == 3:
        if vectors is not None or trim_f > 0:
            raise ValueError("separate networks mix their own rows, by the weighted mean")
        v = shared(local)
        mixed = mix(weights, v.reshape(weights.shape[0], weights.shape[2], -1)).reshape(v.shape)
    else:
        if vectors is None:
            vectors = shared(local)
            own = np.arange(weights.shape[0]) if own is None else own
        elif own is None and trim_f > 0:
            raise ValueError("trimmed mixing of given vectors needs each row's own position")
        mixed = mix(weights, vectors) if trim_f <= 0 else \
            trimmed_mix(weights, vectors, own, trim_f)
    critic, lam, y = mixed[..., :-2 * k], mixed[..., -2 * k:-k], mixed[..., -k:]
    multiplier = dual.integral_step(lam, gamma, constraint_avg_before, b)
    tracker = tracking_step(y, local.constraint_avg, constraint_avg_before)
    return State(local.theta, critic, multiplier, local.constraint_avg, local.lagrangian_avg,
                 tracker, local.tracker, dual.smoothing_step(local.tracker_smooth, tracker))
