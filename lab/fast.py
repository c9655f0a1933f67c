"""The in-process fast path: all N agents' states as arrays, one Python loop over rounds.

The learning rule is the one of agent/learner.py (SPEC 2), written over a leading agent axis:
``batched_local_update`` is ``local_update`` for every agent at once and ``batched_consensus``
is ``consensus_update`` for every agent at once; tests/test_fast.py checks both against the
per-agent functions, and whole runs against ``cmarl.loopback_run.run_loopback``. What the per-agent
runtime spreads over messages is here one round of straight-line code, in the runtime's order:

    round t: env step k = t+1 (s^{t+2}, c^{t+2}, g^{t+2})   -- the environment's generator
             local update of round t (steps 1, 4-10)          -- needs (s^t, a^t) -> (s^{t+1}, a^{t+1})
             a_n^{t+2} ~ pi_{theta_n^{t+1}}(.|s^{t+2})        -- one uniform of agent n's generator
             consensus of round t with Xi^t (step 11)         -- the topology's generator

The random streams are the runtime's: ``role_rng(seed, ROLE_AGENT, n)`` gives agent n one uniform
per action, ``role_rng(seed, ROLE_ENV)`` the initial state and one binomial per step,
``role_rng(seed, ROLE_TOPOLOGY)`` one weight matrix per round over the agents in ascending id.
With no faults the market never changes, so the topology service's batches of weights_ahead // 2
rounds are simply the matrices of consecutive rounds, and no neighbour weight is ever folded.

Modes (the baselines of docs/results.md):

- ``distributed``: the paper's method (gossip with Xi^t).
- ``centralized``: one shared multiplier, updated with the exact average of the agents' constraint
  estimates; the critics are averaged exactly (what a centralized trainer could do).
- ``independent``: Xi = identity, no gossip: each agent its own multiplier from its own
  constraint costs, and its own critic.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from agent.dual import DualRule, tracking_step
from agent.learner import StepSizes
from environment import game_from_config
from environment.batched import batched_view
from environment.evaluation import evaluator, run_bound
from recorder.metrics import MetricsFile
from recorder.summary import finish_run
from runtime.config import Config, ConfigError, max_agents
from runtime.seeds import ROLE_AGENT, ROLE_ENV, ROLE_TOPOLOGY, role_rng
from topology.weights import check_doubly_stochastic_batch, generator_from_config

MODES = ("distributed", "centralized", "independent")
UNIFORM_BLOCK = 4096  # action uniforms drawn ahead per agent (the same stream as one by one)
WEIGHT_BLOCK = 256  # consensus matrices generated ahead


# -- the learning rule over an agent axis ---------------------------------------------------------


@dataclass(slots=True)
class BatchState:
    """AgentState of every agent stacked on axis 0 (row n = agent ids[n])."""

    theta: np.ndarray  # (N, actor_dim)
    critic: np.ndarray  # (N, critic_dim)
    multiplier: np.ndarray  # (N, K)
    constraint_avg: np.ndarray  # (N, K)
    lagrangian_avg: np.ndarray  # (N,)
    tracker: np.ndarray  # (N, K)
    tracker_prev: np.ndarray  # (N, K)

    @staticmethod
    def initial(n: int, actor_dim: int, critic_dim: int, n_constraints: int,
                lambda_init: float) -> "BatchState":
        return BatchState(np.zeros((n, actor_dim)), np.zeros((n, critic_dim)),
                          np.full((n, n_constraints), float(lambda_init)),
                          np.zeros((n, n_constraints)), np.zeros(n),
                          np.zeros((n, n_constraints)), np.zeros((n, n_constraints)))


_add, _max = np.add.reduce, np.maximum.reduce


def batched_softmax(theta: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """softmax_policy for every agent: theta (N, d), psi (N, A, d) -> pi (N, A)."""
    z = np.matmul(psi, theta[:, :, None])[:, :, 0]
    z = np.exp(z - _max(z, axis=1, keepdims=True))
    return z / _add(z, axis=1, keepdims=True)


def batched_sample(pi: np.ndarray, u: np.ndarray) -> np.ndarray:
    """sample_action for every agent from its uniform u_n: the number of cumulative
    probabilities <= u_n sum(pi_n) (searchsorted, side right), capped at A - 1."""
    cs = np.cumsum(pi, axis=1)
    idx = _add(cs <= (u * _add(pi, axis=1))[:, None], axis=1)
    return np.minimum(idx, pi.shape[1] - 1)


def batched_local_update(state: BatchState, cost, g, phi_alternatives, phi_next, psi_now, own,
                         alpha: float, beta: float, b, theta_max: float, rows=None,
                         dual: DualRule | None = None):
    """Steps 1 and 4-10 of round t for every agent (agent/learner.py ``local_update``), with
    (alpha, beta) = StepSizes.at(t)[:2].

    cost (N,), g (N, K), phi_alternatives (N, A, dC) at (s^t, a^t), phi_next (N, dC),
    psi_now (N, A, dA) at s^t, own (N,) = a^t. Returns (state with w~ as critic, G^t).
    """
    rows = np.arange(len(own)) if rows is None else rows
    w = state.critic
    L = state.lagrangian_avg
    lam = state.multiplier if dual is None else \
        dual.lagrangian_multiplier(state.multiplier, state.tracker, state.tracker_prev, b)
    l = cost + _add(lam * (g - b), axis=1)  # (1)
    q_alt = np.matmul(phi_alternatives, w[:, :, None])[:, :, 0]  # Q(s^t, (a', a_-n); w^t)
    q_now = q_alt[rows, own]  # Q(s^t, a^t; w^t)
    q_next = _add(phi_next * w, axis=1)
    delta = l - L + q_next - q_now  # (4)
    lagrangian_avg = L + alpha * (l - L)  # (5)
    critic = w + (alpha * delta)[:, None] * phi_alternatives[rows, own]  # (6) w~
    G = state.constraint_avg
    constraint_avg = G + alpha * (g - G)  # (7)
    pi = batched_softmax(state.theta, psi_now)
    adv = q_now - _add(pi * q_alt, axis=1)  # (8), with w^t and pi(.|s^t)
    score = psi_now[rows, own] - np.matmul(pi[:, None, :], psi_now)[:, 0, :]  # (9)
    theta = state.theta - (beta * adv)[:, None] * score  # (10)
    if theta_max != np.inf:
        theta = np.minimum(np.maximum(theta, -theta_max), theta_max)  # P_Theta
    return BatchState(theta, critic, state.multiplier, constraint_avg, lagrangian_avg,
                      state.tracker, state.tracker_prev), G


def mix(weights: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Row n: sum_j xi_{nj} v_j, accumulated in ascending j one term at a time (a reduction
    over a non-contiguous axis runs in index order), as learner.consensus does; zero weights
    add exact zeros."""
    return _add(weights[:, :, None] * vectors[None, :, :], axis=1)


def batched_consensus(local: BatchState, constraint_before, weights, gamma: float, b,
                      lambda_max: float, mode: str = "distributed",
                      dual: DualRule | None = None) -> BatchState:
    """Step 11 for every agent (learner ``consensus_update``), or its baseline variants: the
    multiplier step P_Lambda[mixed + gamma_t (G_n^t - b)] with Lambda = [0, lambda_max] (the
    integral term of ``dual``), and the tracking step of agent/dual.py.

    Baselines: ``centralized`` shares one multiplier stepped on the exact mean of the G_n^t, and
    its tracker is the exact mean of the G_n^{t+1}; ``independent`` steps each multiplier on its
    own G_n^t, and its tracker is its own G_n^{t+1}."""
    G = local.constraint_avg  # G^{t+1}
    rule = DualRule("paper", lambda_max) if dual is None else dual

    def step(mixed, g_before):
        return rule.integral_step(mixed, gamma, g_before, b)

    if mode == "centralized":
        n = local.critic.shape[0]
        critic = np.broadcast_to(local.critic.mean(axis=0), local.critic.shape).copy()
        shared = step(local.multiplier[0], constraint_before.mean(axis=0))
        multiplier = np.broadcast_to(shared, (n, shared.size)).copy()
        tracker = np.broadcast_to(G.mean(axis=0), G.shape).copy()
    elif mode == "independent":
        critic = local.critic
        multiplier = step(local.multiplier, constraint_before)
        tracker = G.copy()
    else:
        k = local.multiplier.shape[1]
        mixed = mix(weights, np.concatenate((local.critic, local.multiplier, local.tracker),
                                            axis=1))
        critic, lam, y = mixed[:, :-2 * k], mixed[:, -2 * k:-k], mixed[:, -k:]
        multiplier = step(lam, constraint_before)
        tracker = tracking_step(y, G, constraint_before)
    return BatchState(local.theta, critic, multiplier, G, local.lagrangian_avg, tracker,
                      local.tracker)


# -- the random streams ---------------------------------------------------------------------------


class WeightStream:
    """Xi^0, Xi^1, ... over n agents from the topology's generator, in round order: the
    matrices topology/service.py would emit for a market that never changes (its batches, drawn
    and checked as it does)."""

    def __init__(self, cfg: Config, n: int, rng: np.random.Generator):
        self.generator = generator_from_config(cfg)
        self.n, self.rng = n, rng
        self.block, self.i = None, 0

    def next(self) -> np.ndarray:
        if self.block is None or self.i == len(self.block):
            self.block, self.i = self.generator.batch(self.n, WEIGHT_BLOCK, self.rng), 0
            check_doubly_stochastic_batch(self.block, tol=1e-9)
        xi = self.block[self.i]
        self.i += 1
        return xi


class Uniforms:
    """Agent n's uniforms, one per action, drawn ahead in blocks from role_rng(seed, AGENT, n)."""

    def __init__(self, rngs):
        self.rngs = rngs
        self.block, self.i = None, 0

    def next(self) -> np.ndarray:
        if self.block is None or self.i == self.block.shape[1]:
            self.block = np.stack([r.random(UNIFORM_BLOCK) for r in self.rngs])
            self.i = 0
        u = self.block[:, self.i]
        self.i += 1
        return u


# -- the run --------------------------------------------------------------------------------------


def policy_tables(theta: np.ndarray, actor_table: np.ndarray) -> np.ndarray:
    """pi_theta_n(.|s) of every agent and state, (N, S, A): learner.policy_table, batched."""
    n, S, A, d = actor_table.shape
    z = np.matmul(actor_table.reshape(n, S * A, d), theta[:, :, None]).reshape(n, S, A)
    z = np.exp(z - z.max(axis=2, keepdims=True))
    return z / z.sum(axis=2, keepdims=True)


def run_fast(cfg: Config, out_dir: str, mode: str = "distributed", progress=None,
             figures: bool = True, bound=None) -> dict:
    """One run of cfg on the fast path; writes the run directory of run_loopback (config.toml,
    metrics.csv, summary.json, policy.npy, figures) and returns the summary."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if cfg.consensus != "mean" or cfg.faulty_agent >= 0:
        raise ConfigError("the fast path mixes by the paper's mean with honest agents only: "
                          "run consensus = trimmed or a faulty_agent on the loopback or Zenoh "
                          "transport")
    game = game_from_config(cfg)
    bound = run_bound(cfg, game) if bound is None else bound
    ids = list(range(cfg.agents))
    bg = batched_view(game, ids)
    writer = MetricsFile(out_dir, max_agents(cfg), game.n_constraints)
    started = time.perf_counter()
    try:
        _loop(cfg, bg, writer, mode, progress)
    finally:
        writer.close()
    wall = time.perf_counter() - started
    extra = {"engine": "fast", "mode": mode}
    return finish_run(cfg, out_dir, game, bound, writer, wall, transport="fast", live=ids,
                      events=[], dropped=0, extra=extra, figures=figures)


def _loop(cfg: Config, bg, writer: MetricsFile, mode: str, progress) -> None:
    n, T = bg.n, cfg.steps
    steps = StepSizes.from_config(cfg)
    b = np.asarray(bg.game.b, dtype=float)
    theta_max, lambda_max = cfg.theta_max, cfg.lambda_max
    dual = DualRule.from_config(cfg)
    env_rng = role_rng(cfg.seed, ROLE_ENV)
    uniforms = Uniforms([role_rng(cfg.seed, ROLE_AGENT, i) for i in range(n)])
    weights = WeightStream(cfg, n, role_rng(cfg.seed, ROLE_TOPOLOGY)) \
        if mode == "distributed" else None
    psi = bg.actor_table
    psi_at = [np.ascontiguousarray(psi[:, s]) for s in range(bg.n_states)]  # psi_n(s, .)
    state = BatchState.initial(n, bg.actor_dim, bg.critic_dim, bg.game.n_constraints,
                               cfg.lambda_init)
    log_every, eval_every = cfg.log_every, cfg.eval_every
    rows = bg.rows

    def act(s):
        return batched_sample(batched_softmax(state.theta, psi_at[s]), uniforms.next())

    s0 = bg.game.initial_state(env_rng)
    a0 = act(s0)
    exact, ids = evaluator(bg.game), bg.ids

    def row(r, tables):
        writer.write(r, ids, state.multiplier, state.critic, tables, exact)

    row(0, policy_tables(state.theta, psi))  # the agents' first report
    s1, c1, g1 = bg.step(s0, a0, env_rng)
    a1 = act(s1)
    s_now, a_now = s0, a0
    s_next, a_next, c_next, g_next = s1, a1, c1, g1
    alts_now = bg.critic_alternatives(s_now, a_now)
    alts_next = bg.critic_alternatives(s_next, a_next)
    for t in range(T):
        if t + 1 < T:  # the environment's step k = t + 1
            s_after, c_after, g_after = bg.step(s_next, a_next, env_rng)
        alpha, beta, gamma = steps.at(t)
        local, g_before = batched_local_update(
            state, c_next, g_next, alts_now, alts_next[rows, a_next], psi_at[s_now], a_now,
            alpha, beta, b, theta_max, rows, dual)
        if t + 2 <= T:
            a_after = batched_sample(batched_softmax(local.theta, psi_at[s_after]),
                                     uniforms.next())
        xi = weights.next() if weights is not None else None
        state = batched_consensus(local, g_before, xi, gamma, b, lambda_max, mode, dual)
        done = t + 1
        if done % log_every == 0 or done == T:
            evaluate = done % eval_every == 0 or done == T
            row(done, policy_tables(state.theta, psi) if evaluate else None)
            if progress is not None:
                progress(done)
        if done < T:
            s_now, a_now, alts_now = s_next, a_next, alts_next
            s_next, a_next, c_next, g_next = s_after, a_after, c_after, g_after
            alts_next = bg.critic_alternatives(s_next, a_next)
