"""The per-agent learning rule of SPEC section 2, as pure functions over a small state.

One round t of agent n reads top to bottom as the paper's algorithm does:
``local_update`` does steps 1 and 4-10 (everything agent n can do alone), ``consensus_update``
does step 11 once the neighbours' vectors of round t have arrived. Nothing here does I/O, reads a
clock or keeps globals; the agent role (agent/role.py) only moves bytes to and from them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .dual import DualRule, tracking_step


@dataclass(frozen=True)
class AgentState:
    """What agent n owns and nobody else sees whole: theta_n, w_n, lambda_n, G_n, L_n, and y_n,
    its tracking estimate of the network-average constraint estimate (agent/dual.py)."""

    theta: np.ndarray  # actor parameters (actor_dim,)
    critic: np.ndarray  # w_n (critic_dim,)
    multiplier: np.ndarray  # lambda_n (K,)
    constraint_avg: np.ndarray  # G_n, running estimate of its constraint costs (K,)
    lagrangian_avg: float  # L_n, running estimate of its Lagrangian cost
    tracker: np.ndarray  # y_n^t (K,)
    tracker_prev: np.ndarray  # y_n^{t-1} (K,), for the derivative term

    @staticmethod
    def initial(actor_dim: int, critic_dim: int, n_constraints: int, lambda_init: float):
        return AgentState(
            theta=np.zeros(actor_dim),
            critic=np.zeros(critic_dim),
            multiplier=np.full(n_constraints, float(lambda_init)),
            constraint_avg=np.zeros(n_constraints),
            lagrangian_avg=0.0,
            tracker=np.zeros(n_constraints),  # y^0 = G^0
            tracker_prev=np.zeros(n_constraints),
        )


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
        return (
            self.alpha0 * (t + self.alpha_t0) ** -self.alpha_exp,
            self.beta0 * (t + self.beta_t0) ** -self.beta_exp,
            self.gamma0 * (t + self.gamma_t0) ** -self.gamma_exp,
        )


@dataclass(frozen=True)
class Transition:
    """One round's inputs, as features: agent n's view of (s^t, a^t) -> (s^{t+1}, a^{t+1})."""

    cost: float  # c_n^{t+1}
    constraint_costs: np.ndarray  # g_n^{t+1} (K,)
    phi_now: np.ndarray  # phi(s^t, a^t) (critic_dim,)
    phi_next: np.ndarray  # phi(s^{t+1}, a^{t+1})
    phi_alternatives: np.ndarray  # phi(s^t, (a', a^t_{-n})) for every a' (n_actions, critic_dim)
    psi_now: np.ndarray  # psi_n(s^t, a') for every a' (n_actions, actor_dim)
    own_action: int  # a_n^t


# -- policy ---------------------------------------------------------------------------------------


def softmax_policy(theta: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """pi_theta(a|s) proportional to exp(theta . psi(s, a)); psi holds one row per action."""
    z = psi @ theta
    z = np.exp(z - z.max())
    return z / z.sum()


def sample_action(pi: np.ndarray, rng: np.random.Generator) -> int:
    """One draw a ~ pi from one uniform of the agent's own generator."""
    return int(min(np.searchsorted(np.cumsum(pi), rng.random() * pi.sum(), side="right"), len(pi) - 1))


def log_policy_gradient(pi: np.ndarray, psi: np.ndarray, action: int) -> np.ndarray:
    """Step 9: grad_theta log pi(a|s) = psi(s,a) - sum_a' pi(a'|s) psi(s,a')."""
    return psi[action] - pi @ psi


# -- the pieces of one round ----------------------------------------------------------------------


def lagrangian_cost(cost: float, g: np.ndarray, multiplier: np.ndarray, b: np.ndarray) -> float:
    """Step 1: l = c_n^{t+1} + lambda_n^t . (g_n^{t+1} - b)."""
    return float(cost + multiplier @ (g - b))


def td_error(l: float, lagrangian_avg: float, q_next: float, q_now: float) -> float:
    """Step 4: delta = l - L_n^t + Q(s^{t+1}, a^{t+1}; w) - Q(s^t, a^t; w) (average cost TD)."""
    return l - lagrangian_avg + q_next - q_now


def running_average(avg, target, alpha: float):
    """Steps 5 and 7: x^{t+1} = x^t + alpha_t (target - x^t)."""
    return avg + alpha * (target - avg)


def critic_step(critic: np.ndarray, alpha: float, delta: float, phi_now: np.ndarray) -> np.ndarray:
    """Step 6: w~_n = w_n^t + alpha_t delta phi(s^t, a^t)."""
    return critic + alpha * delta * phi_now


def advantage(critic: np.ndarray, q_now: float, phi_alternatives: np.ndarray, pi: np.ndarray) -> float:
    """Step 8: A = Q(s^t, a^t; w) - sum_a' pi(a'|s^t) Q(s^t, (a', a^t_{-n}); w)."""
    return q_now - float(pi @ (phi_alternatives @ critic))


def project_box(x: np.ndarray, low: float, high: float) -> np.ndarray:
    """Euclidean projection onto the box [low, high]^d (P_Theta and P_Lambda of SPEC 2)."""
    return np.clip(x, low, high)


def actor_step(theta, beta: float, adv: float, score: np.ndarray, theta_max: float) -> np.ndarray:
    """Step 10: theta^{t+1} = P_Theta[theta^t - beta_t A psi] (descent: costs are minimised)."""
    step = theta - beta * adv * score
    return step if np.isinf(theta_max) else project_box(step, -theta_max, theta_max)


def consensus(weights: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """sum_{n'} xi_{n n'} v_{n'}: rows of ``vectors`` in ascending agent id, as ``weights``.

    Summed in that fixed order, one term at a time, so that every transport gives the same bits.
    """
    total = weights[0] * vectors[0]
    for i in range(1, len(weights)):
        total = total + weights[i] * vectors[i]
    return total


def trimmed_consensus(weights: np.ndarray, vectors: np.ndarray, own: int, f: int) -> np.ndarray:
    """W-MSR mixing (LeBlanc, Zhang, Koutsoukos and Sundaram, IEEE JSAC 2013; applied to
    consensus actor-critic by Figura et al., arXiv 2111.06776): coordinate by coordinate, the
    neighbour values above row ``own``'s value are ranked and up to ``f`` of the largest are
    dropped, as are up to ``f`` of the smallest below it; a dropped value's weight goes to the
    agent's own value, so that each coordinate's weights still sum to one. Rows are in
    ascending agent id, as ``weights``; ties are broken by that order.

    With F faulty neighbours at most, an honest value stays within the honest values' range on
    a (2F+1)-robust graph; the price is the exact average: after trimming the weights are no
    longer doubly stochastic."""
    v = np.asarray(vectors, dtype=float)
    w = np.asarray(weights, dtype=float)
    m = len(w)
    mine = v[own]
    keep = np.ones(v.shape, dtype=bool)
    others = np.array([i for i in range(m) if i != own], dtype=int)
    if len(others):
        ov = v[others]  # (m-1, d)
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
    total = kw[0] * v[0]
    for i in range(1, m):
        total = total + kw[i] * v[i]
    return total


def multiplier_step(mixed: np.ndarray, gamma: float, constraint_avg: np.ndarray, b: np.ndarray,
                    lambda_max: float) -> np.ndarray:
    """Step 11 (second line): lambda^{t+1} = P_Lambda[mixed + gamma_t (G_n^t - b)],
    Lambda = [0, lambda_max]^K: the dual ascent on the local constraint estimate."""
    return project_box(mixed + gamma * (constraint_avg - b), 0.0, lambda_max)


# -- one round ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LocalResult:
    """What steps 1-10 produce: the new local state (critic still unmixed: w~) and what the
    consensus step needs of the old one."""

    state: AgentState  # theta^{t+1}, w~ (as critic), lambda^t, G^{t+1}, L^{t+1}
    constraint_avg_before: np.ndarray  # G_n^t, used by the multiplier step of this round


def local_update(state: AgentState, x: Transition, t: int, steps: StepSizes, b: np.ndarray,
                 theta_max: float, dual: DualRule | None = None) -> LocalResult:
    """Steps 1 and 4-10 of round t for one agent; step 1 with the multiplier of ``dual``
    (default the paper's: lambda_n^t)."""
    alpha, beta, _gamma = steps.at(t)
    w = state.critic
    lam = state.multiplier if dual is None else \
        dual.lagrangian_multiplier(state.multiplier, state.tracker, state.tracker_prev, b)
    l = lagrangian_cost(x.cost, x.constraint_costs, lam, b)  # (1)
    q_now = float(x.phi_now @ w)
    q_next = float(x.phi_next @ w)
    delta = td_error(l, state.lagrangian_avg, q_next, q_now)  # (4)
    lagrangian_avg = running_average(state.lagrangian_avg, l, alpha)  # (5)
    critic = critic_step(w, alpha, delta, x.phi_now)  # (6) w~
    constraint_avg = running_average(state.constraint_avg, x.constraint_costs, alpha)  # (7)
    pi = softmax_policy(state.theta, x.psi_now)
    adv = advantage(w, q_now, x.phi_alternatives, pi)  # (8), with w^t and pi(.|s^t)
    score = log_policy_gradient(pi, x.psi_now, x.own_action)  # (9)
    theta = actor_step(state.theta, beta, adv, score, theta_max)  # (10)
    new = AgentState(theta, critic, state.multiplier, constraint_avg, lagrangian_avg,
                     state.tracker, state.tracker_prev)
    return LocalResult(new, state.constraint_avg)


def consensus_update(local: LocalResult, t: int, weights: np.ndarray, critics: np.ndarray,
                     multipliers: np.ndarray, steps: StepSizes, b: np.ndarray,
                     lambda_max: float, trackers: np.ndarray | None = None,
                     dual: DualRule | None = None, trim: tuple[int, int] | None = None
                     ) -> AgentState:
    """Step 11: mix w~, lambda^t and y^t over the round-t neighbours (rows in ascending id, own
    included), then the projected multiplier step with G_n^t (the integral term of ``dual``)
    and the tracking step y^{t+1} = mixed y + G^{t+1} - G^t. Without ``trackers`` the agent's
    tracker mixes with itself alone. ``trim`` = (own row, F) mixes by ``trimmed_consensus``
    instead of the paper's weighted average."""
    _alpha, _beta, gamma = steps.at(t)
    s = local.state
    if trim is None:
        mix = consensus
    else:
        def mix(w, vectors):
            return trimmed_consensus(w, vectors, trim[0], trim[1])
    critic = mix(weights, critics)
    mixed = mix(weights, multipliers)
    dual = DualRule("paper", lambda_max) if dual is None else dual
    multiplier = dual.integral_step(mixed, gamma, local.constraint_avg_before, b)
    mixed_y = s.tracker if trackers is None else mix(weights, trackers)
    tracker = tracking_step(mixed_y, s.constraint_avg, local.constraint_avg_before)
    return AgentState(s.theta, critic, multiplier, s.constraint_avg, s.lagrangian_avg,
                      tracker, s.tracker)


def restart_tracker(local: LocalResult) -> LocalResult:
    """A change of the market restarts the tracking: y_n^t := G_n^t (and y_n^{t-1} too, so
    the derivative restarts), in the round whose two steps saw different markets. Every agent
    of that round sees the same two markets, so all restart together, and sum y = sum G holds
    again over the new market (a departed agent would otherwise take its y_n - G_n with it)."""
    g = local.constraint_avg_before
    return LocalResult(replace(local.state, tracker=g, tracker_prev=g), g)


def policy_table(theta: np.ndarray, psi_of_state) -> np.ndarray:
    """pi_theta(.|s) for every state, shape (n_states, n_actions); psi_of_state(s) -> (A, d)."""
    return np.stack([softmax_policy(theta, psi) for psi in psi_of_state])
