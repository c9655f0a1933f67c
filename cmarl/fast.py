"""The in-process fast path: all N agents' states as arrays, one Python loop over rounds.

The learning rule is the one of agent/learner.py (SPEC 2), written over a leading agent axis:
``batched_local_update`` is ``local_update`` for every agent at once and ``batched_consensus``
is ``consensus_update`` for every agent at once; tests/test_fast.py checks both against the
per-agent functions, and whole runs against ``cmarl.runner.run_loopback``. What the per-agent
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

import os
import time
from dataclasses import dataclass

import numpy as np

from agent.role import step_sizes
from environment.batched import BatchedCournot

from .config import Config, check_lambda_max
from .recorder import _fmt, critic_disagreement, multiplier_spread
from .runner import (ROLE_AGENT, ROLE_ENV, ROLE_TOPOLOGY, build_game, finish_run, lp_bound,
                     max_agents, role_rng)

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

    @staticmethod
    def initial(n: int, actor_dim: int, critic_dim: int, n_constraints: int,
                lambda_init: float) -> "BatchState":
        return BatchState(np.zeros((n, actor_dim)), np.zeros((n, critic_dim)),
                          np.full((n, n_constraints), float(lambda_init)),
                          np.zeros((n, n_constraints)), np.zeros(n))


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
                         alpha: float, beta: float, b, theta_max: float, rows=None):
    """Steps 1 and 4-10 of round t for every agent (agent/learner.py ``local_update``), with
    (alpha, beta) = StepSizes.at(t)[:2].

    cost (N,), g (N, K), phi_alternatives (N, A, dC) at (s^t, a^t), phi_next (N, dC),
    psi_now (N, A, dA) at s^t, own (N,) = a^t. Returns (state with w~ as critic, G^t).
    """
    rows = np.arange(len(own)) if rows is None else rows
    w = state.critic
    L = state.lagrangian_avg
    l = cost + _add(state.multiplier * (g - b), axis=1)  # (1)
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
    return BatchState(theta, critic, state.multiplier, constraint_avg, lagrangian_avg), G


def mix(weights: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Row n: sum_j xi_{nj} v_j, accumulated in ascending j one term at a time (a reduction
    over a non-contiguous axis runs in index order), as learner.consensus does; zero weights
    add exact zeros."""
    return _add(weights[:, :, None] * vectors[None, :, :], axis=1)


def batched_consensus(local: BatchState, constraint_before, weights, gamma: float, b,
                      lambda_max: float, mode: str = "distributed") -> BatchState:
    """Step 11 for every agent (learner ``consensus_update``), or its baseline variants:
    the multiplier step P_Lambda[mixed + gamma_t (G_n^t - b)] with Lambda = [0, lambda_max]."""
    if mode == "centralized":
        n = local.critic.shape[0]
        critic = np.broadcast_to(local.critic.mean(axis=0), local.critic.shape).copy()
        shared = np.clip(local.multiplier[0] + gamma * (constraint_before.mean(axis=0) - b),
                         0.0, lambda_max)
        multiplier = np.broadcast_to(shared, (n, shared.size)).copy()
    elif mode == "independent":
        critic = local.critic
        multiplier = np.minimum(np.maximum(local.multiplier + gamma * (constraint_before - b),
                                           0.0), lambda_max)
    else:
        k = local.multiplier.shape[1]
        both = mix(weights, np.concatenate((local.critic, local.multiplier), axis=1))
        critic, mixed = both[:, :-k], both[:, -k:]
        multiplier = np.minimum(np.maximum(mixed + gamma * (constraint_before - b), 0.0),
                                lambda_max)
    return BatchState(local.theta, critic, multiplier, local.constraint_avg, local.lagrangian_avg)


# -- the random streams ---------------------------------------------------------------------------


class WeightStream:
    """Xi^0, Xi^1, ... over n agents from the topology's generator, in round order: the
    matrices topology/service.py would emit for a market that never changes."""

    def __init__(self, cfg: Config, n: int, rng: np.random.Generator):
        from .runner import weight_generator

        self.generator = weight_generator(cfg)
        self.er = cfg.topology == "erdos_renyi"
        self.p = cfg.edge_prob
        self.n, self.rng = n, rng
        self.block, self.i = None, 0
        self.iu, self.ju = np.triu_indices(n, k=1)

    def next(self) -> np.ndarray:
        if self.block is None or self.i == len(self.block):
            self.block, self.i = self._generate(WEIGHT_BLOCK), 0
        xi = self.block[self.i]
        self.i += 1
        return xi

    def _generate(self, count: int) -> np.ndarray:
        n = self.n
        if not self.er or n == 1:
            mats = np.stack([self.generator(n, self.rng) for _ in range(count)])
        else:
            # ErdosRenyiMetropolis, count times: one rng.random(n(n-1)/2) per matrix is the same
            # stream as one draw of count * n(n-1)/2; Metropolis weights as metropolis_weights.
            u = self.rng.random(count * self.iu.size).reshape(count, self.iu.size)
            adj = np.zeros((count, n, n), dtype=bool)
            adj[:, self.iu, self.ju] = u < self.p
            adj |= adj.transpose(0, 2, 1)
            deg = adj.sum(axis=2)
            pair_max = np.maximum(deg[:, :, None], deg[:, None, :])
            mats = np.where(adj, 1.0 / (1.0 + pair_max), 0.0)
            diag = 1.0 - mats.sum(axis=2)
            mats[:, np.arange(n), np.arange(n)] = diag
        # the service checks every matrix doubly stochastic with a positive diagonal
        if not (np.all(np.abs(mats.sum(axis=2) - 1.0) <= 1e-9)
                and np.all(np.abs(mats.sum(axis=1) - 1.0) <= 1e-9)
                and np.all(mats >= 0) and np.all(np.diagonal(mats, axis1=1, axis2=2) > 0)):
            raise RuntimeError("the weight generator produced a matrix that is not doubly "
                               "stochastic with a positive diagonal")
        return mats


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


# -- metrics.csv as the recorder writes it --------------------------------------------------------


class MetricsWriter:
    """metrics.csv in exactly the format of cmarl/recorder.py, from the arrays; keeps ``final``
    and ``rows_written`` as the recorder does, for runner.finish_run."""

    def __init__(self, out_dir: str, cfg: Config, game, ids):
        self.max_agents = max_agents(cfg)
        self.K = game.n_constraints
        self.ids = list(ids)
        self.evaluate = game.exact
        if self.K == 1:
            lam_cols = [f"lambda_{n}" for n in range(self.max_agents)]
            g = ["G"]
        else:
            lam_cols = [f"lambda_{n}_{k}" for n in range(self.max_agents) for k in range(self.K)]
            g = [f"G_{k}" for k in range(self.K)]
        self.header = ["round", "live", *lam_cols, "lambda_mean", "lambda_spread",
                       "critic_disagreement", "J", *g]
        os.makedirs(out_dir, exist_ok=True)
        self.fh = open(os.path.join(out_dir, "metrics.csv"), "w")
        self.fh.write(",".join(self.header) + "\n")
        self.rows_written = 0
        self.steps = cfg.steps
        self.final = None
        self.last_row = -1

    def row(self, r: int, state: BatchState, tables: np.ndarray | None) -> None:
        lams = state.multiplier
        cells = [""] * (self.max_agents * self.K)
        values = lams.tolist()
        for i, n in enumerate(self.ids):
            for k in range(self.K):
                cells[n * self.K + k] = repr(values[i][k])
        J = G = None
        if tables is not None:
            J, G = self.evaluate(tables, tuple(self.ids))
        row = [str(r), str(len(self.ids)), *cells, _fmt(lams.mean()), _fmt(multiplier_spread(lams)),
               _fmt(critic_disagreement(state.critic)), _fmt(J)]
        row += [_fmt(None if G is None else G[k]) for k in range(self.K)]
        self.fh.write(",".join(row) + "\n")
        self.rows_written += 1
        self.last_row = r
        if tables is not None or r == self.steps:
            self.final = {"round": r, "live": len(self.ids), "ids": self.ids,
                          "multipliers": lams.copy(), "J": J,
                          "G": None if G is None else np.asarray(G, dtype=float),
                          "policy": tables if J is not None else None}

    def close(self) -> None:
        self.fh.close()


# -- the run --------------------------------------------------------------------------------------


def policy_tables(theta: np.ndarray, actor_table: np.ndarray) -> np.ndarray:
    """pi_theta_n(.|s) of every agent and state, (N, S, A): learner.policy_table, batched."""
    n, S, A, d = actor_table.shape
    z = np.matmul(actor_table.reshape(n, S * A, d), theta[:, :, None]).reshape(n, S, A)
    z = np.exp(z - z.max(axis=2, keepdims=True))
    return z / z.sum(axis=2, keepdims=True)


def run_fast(cfg: Config, out_dir: str, mode: str = "distributed", progress=None,
             figures: bool = True) -> dict:
    """One run of cfg on the fast path; writes the run directory of run_loopback (config.toml,
    metrics.csv, summary.json, policy.npy, figures) and returns the summary."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    game = build_game(cfg)
    lp = lp_bound(cfg, game)
    check_lambda_max(cfg, lp[1])
    ids = list(range(cfg.agents))
    bg = BatchedCournot(game, ids)
    writer = MetricsWriter(out_dir, cfg, game, ids)
    started = time.perf_counter()
    try:
        _loop(cfg, bg, writer, mode, progress)
    finally:
        writer.close()
    wall = time.perf_counter() - started
    extra = {"engine": "fast", "mode": mode}
    return finish_run(cfg, out_dir, game, lp, writer, wall, transport="fast", live=ids,
                      events=[], dropped=0, extra=extra, figures=figures)


def _loop(cfg: Config, bg: BatchedCournot, writer: MetricsWriter, mode: str, progress) -> None:
    n, T = bg.n, cfg.steps
    steps = step_sizes(cfg)
    b = np.asarray(bg.game.b, dtype=float)
    theta_max, lambda_max = cfg.theta_max, cfg.lambda_max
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
    writer.row(0, state, policy_tables(state.theta, psi))  # the agents' first report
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
            alpha, beta, b, theta_max, rows)
        if t + 2 <= T:
            a_after = batched_sample(batched_softmax(local.theta, psi_at[s_after]),
                                     uniforms.next())
        xi = weights.next() if weights is not None else None
        state = batched_consensus(local, g_before, xi, gamma, b, lambda_max, mode)
        done = t + 1
        if done % log_every == 0 or done == T:
            evaluate = done % eval_every == 0 or done == T
            writer.row(done, state, policy_tables(state.theta, psi) if evaluate else None)
            if progress is not None:
                progress(done)
        if done < T:
            s_now, a_now, alts_now = s_next, a_next, alts_next
            s_next, a_next, c_next, g_next = s_after, a_after, c_after, g_after
            alts_next = bg.critic_alternatives(s_next, a_next)
