"""The in-process fast path: all N agents' states as arrays, one Python loop over rounds.

The learning rule is agent/rule.py's, the one every agent process runs with N = 1, here called
once a round for all N agents; tests/test_fast.py checks whole runs against
``cmarl.loopback_run.run_loopback``. What the per-agent runtime spreads over messages is here one
round of straight-line code, in the runtime's order:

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
import numpy as np

from agent.dual import DualRule
from agent.policy import policy_from_config
from agent.rule import State, StepSizes, Transitions, consensus_update, local_update, sample
from environment import game_from_config
from environment.batched import batched_view
from environment.game import action_counts
from environment.evaluation import evaluator, run_bound
from recorder.metrics import MetricsFile
from recorder.summary import finish_run
from runtime.config import Config, ConfigError, max_agents
from runtime.seeds import ROLE_AGENT, ROLE_ENV, ROLE_TOPOLOGY, role_rng
from topology.weights import check_doubly_stochastic_batch, generator_from_config

MODES = ("distributed", "centralized", "independent")
UNIFORM_BLOCK = 4096  # action uniforms drawn ahead per agent (the same stream as one by one)
WEIGHT_BLOCK = 256  # consensus matrices generated ahead


# -- the baselines' step 11 -----------------------------------------------------------------------


def baseline_consensus(local: State, constraint_before, gamma: float, b, dual: DualRule,
                       mode: str) -> State:
    """Step 11 of the baselines that are not the paper's method (the method itself is
    agent/rule.py's ``consensus_update``): ``centralized`` shares one multiplier stepped on the
    exact mean of the G_n^t, averages the critics exactly, and its tracker is the exact mean of
    the G_n^{t+1}; ``independent`` steps each multiplier on its own G_n^t, mixes nothing, and its
    tracker is its own G_n^{t+1}."""
    G = local.constraint_avg  # G^{t+1}
    if mode == "centralized":
        n = local.critic.shape[0]
        critic = np.broadcast_to(local.critic.mean(axis=0), local.critic.shape).copy()
        one = dual.integral_step(local.multiplier[0], gamma, constraint_before.mean(axis=0), b)
        multiplier = np.broadcast_to(one, (n, one.size)).copy()
        tracker = np.broadcast_to(G.mean(axis=0), G.shape).copy()
    else:
        critic = local.critic
        multiplier = dual.integral_step(local.multiplier, gamma, constraint_before, b)
        tracker = G.copy()
    return State(local.theta, critic, multiplier, G, local.lagrangian_avg, tracker,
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


def run_fast(cfg: Config, out_dir: str, mode: str = "distributed", progress=None,
             figures: bool = True, bound=None) -> dict:
    """One run of cfg on the fast path; writes the run directory of run_loopback (config.toml,
    metrics.csv, summary.json, policy.npy, figures) and returns the summary."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if cfg.faulty_agent >= 0:
        raise ConfigError("the fast path runs honest agents only: run a faulty_agent on the "
                          "loopback or Zenoh transport")
    if cfg.consensus == "trimmed" and mode != "distributed":
        raise ConfigError(f"the {mode} baseline mixes nothing to trim: consensus = trimmed "
                          f"runs in the distributed mode")
    game = game_from_config(cfg)
    bound = run_bound(cfg, game) if bound is None else bound
    ids = list(range(cfg.agents))
    bg = batched_view(game, ids)
    writer = MetricsFile(out_dir, max_agents(cfg), game.n_constraints,
                         effective=cfg.dual != "paper")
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
    theta_max = cfg.theta_max
    dual = DualRule.from_config(cfg)
    policy = policy_from_config(cfg, bg.actor_dim, action_counts(bg.game, bg.ids),
                                bg.game.n_actions)
    trim_f = cfg.trim_f if cfg.consensus == "trimmed" else 0
    env_rng = role_rng(cfg.seed, ROLE_ENV)
    uniforms = Uniforms([role_rng(cfg.seed, ROLE_AGENT, i) for i in range(n)])
    weights = WeightStream(cfg, n, role_rng(cfg.seed, ROLE_TOPOLOGY)) \
        if mode == "distributed" else None
    psi = bg.actor_table
    psi_at = [np.ascontiguousarray(psi[:, s]) for s in range(bg.n_states)]  # psi_n(s, .)
    state = State.initial(policy.initial(bg.ids, cfg.seed), bg.critic_dim,
                          bg.game.n_constraints, cfg.lambda_init)
    log_every, eval_every = cfg.log_every, cfg.eval_every
    rows = bg.rows

    def act(theta, s):
        return sample(policy.forward(theta, psi_at[s])[0], uniforms.next(), policy.last)

    s0 = bg.game.initial_state(env_rng)
    a0 = act(state.theta, s0)
    exact, ids = evaluator(bg.game), bg.ids

    def row(r, tables):
        eff = None if dual.kind == "paper" else dual.lagrangian_multiplier(
            state.multiplier, state.tracker, state.tracker_prev, b)  # the next round's step 1
        writer.write(r, ids, state.multiplier, state.critic, tables, exact, eff)

    row(0, policy.tables(state.theta, psi))  # the agents' first report
    s1, c1, g1 = bg.step(s0, a0, env_rng)
    a1 = act(state.theta, s1)
    s_now, a_now = s0, a0
    s_next, a_next, c_next, g_next = s1, a1, c1, g1
    alts_now = bg.critic_alternatives(s_now, a_now)
    alts_next = bg.critic_alternatives(s_next, a_next)
    for t in range(T):
        if t + 1 < T:  # the environment's step k = t + 1
            s_after, c_after, g_after = bg.step(s_next, a_next, env_rng)
        x = Transitions(c_next, g_next, alts_now, alts_next[rows, a_next], psi_at[s_now], a_now)
        local, g_before = local_update(state, x, t, steps, b, theta_max, policy, dual)
        if t + 2 <= T:
            a_after = act(local.theta, s_after)
        if weights is not None:
            state = consensus_update(local, g_before, t, weights.next(), steps, b, dual,
                                     trim_f=trim_f)
        else:
            state = baseline_consensus(local, g_before, steps.at(t)[2], b, dual, mode)
        done = t + 1
        if done % log_every == 0 or done == T:
            evaluate = done % eval_every == 0 or done == T
            row(done, policy.tables(state.theta, psi) if evaluate else None)
            if progress is not None:
                progress(done)
        if done < T:
            s_now, a_now, alts_now = s_next, a_next, alts_next
            s_next, a_next, c_next, g_next = s_after, a_after, c_after, g_after
            alts_next = bg.critic_alternatives(s_next, a_next)
