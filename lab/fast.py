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
from dataclasses import replace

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
                 local.tracker, dual.smoothing_step(local.tracker_smooth, tracker))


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
    return run_fast_seeds([cfg], [out_dir], mode, progress, figures, bound)[0]


def run_fast_seeds(cfgs: list[Config], out_dirs: list[str], mode: str = "distributed",
                   progress=None, figures: bool = True, bound=None) -> list[dict]:
    """The runs of ``cfgs``, configs that differ in their seed at most, as one batch: the rule
    steps all S x N agents at once (agent/rule.py over a leading axis of S N), each seed's
    game, generators, weights and run directory its own. Every run directory is byte for byte
    the one ``run_fast`` writes for its seed alone. ``progress(done)`` counts rounds of the
    batch (each round of every seed)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if not cfgs or len(cfgs) != len(out_dirs):
        raise ValueError("one run directory per config, and at least one config")
    cfg = cfgs[0]
    for other in cfgs[1:]:
        if replace(other, seed=cfg.seed) != cfg:
            raise ValueError("a batch of fast runs differs in the seed only")
    if cfg.faulty_agent >= 0:
        raise ConfigError("the fast path runs honest agents only: run a faulty_agent on the "
                          "loopback or Zenoh transport")
    if cfg.consensus == "trimmed" and mode != "distributed":
        raise ConfigError(f"the {mode} baseline mixes nothing to trim: consensus = trimmed "
                          f"runs in the distributed mode")
    games = [game_from_config(c) for c in cfgs]  # one each: a game may hold a simulator
    bound = run_bound(cfg, games[0]) if bound is None else bound
    ids = list(range(cfg.agents))
    bgs = [batched_view(g, ids) for g in games]
    writers = [MetricsFile(d, max_agents(cfg), games[0].n_constraints,
                           effective=cfg.dual != "paper") for d in out_dirs]
    started = time.perf_counter()
    try:
        _loop(cfgs, bgs, writers, mode, progress)
    finally:
        for w in writers:
            w.close()
    wall = time.perf_counter() - started
    extra = {"engine": "fast", "mode": mode}
    if len(cfgs) > 1:  # wall_s and steps_per_s are then the batch's: every seed's rounds at once
        extra["batch_seeds"] = [c.seed for c in cfgs]
    return [finish_run(c, d, g, bound, w, wall, transport="fast", live=ids, events=[],
                       dropped=0, extra=extra, figures=figures)
            for c, d, g, w in zip(cfgs, out_dirs, games, writers)]


class _Seeds:
    """S runs of N agents as one agent axis of S N: seed k's agents are rows k N .. k N + N-1."""

    def __init__(self, S: int, n: int):
        self.S, self.n = S, n
        self.parts = [slice(k * n, (k + 1) * n) for k in range(S)]

    def state(self, state: State, k: int) -> State:
        part = self.parts[k]
        return State(*(getattr(state, f)[part] for f in State.__slots__))

    def states(self, parts: list[State]) -> State:
        return parts[0] if self.S == 1 else \
            State(*(np.concatenate([getattr(p, f) for p in parts]) for f in State.__slots__))


def _loop(cfgs: list[Config], bgs: list, writers: list, mode: str, progress) -> None:
    cfg, bg = cfgs[0], bgs[0]
    n, T, S = bg.n, cfg.steps, len(cfgs)
    seeds = _Seeds(S, n)
    steps = StepSizes.from_config(cfg)
    b = np.asarray(bg.game.b, dtype=float)
    theta_max = cfg.theta_max
    dual = DualRule.from_config(cfg)
    counts = action_counts(bg.game, bg.ids)
    policy = policy_from_config(cfg, bg.actor_dim, None if counts is None else counts * S,
                                bg.game.n_actions)
    one = policy_from_config(cfg, bg.actor_dim, counts, bg.game.n_actions)  # a seed's tables
    trim_f = cfg.trim_f if cfg.consensus == "trimmed" else 0
    env_rngs = [role_rng(c.seed, ROLE_ENV) for c in cfgs]
    uniforms = Uniforms([role_rng(c.seed, ROLE_AGENT, i) for c in cfgs for i in range(n)])
    weights = [WeightStream(c, n, role_rng(c.seed, ROLE_TOPOLOGY)) for c in cfgs] \
        if mode == "distributed" else None
    psi = bg.actor_table
    psi_at = [np.ascontiguousarray(psi[:, s]) for s in range(bg.n_states)]  # psi_n(s, .)
    state = State.initial(np.concatenate([policy.initial(bg.ids, c.seed) for c in cfgs]),
                          bg.critic_dim, bg.game.n_constraints, cfg.lambda_init)
    log_every, eval_every = cfg.log_every, cfg.eval_every
    rows = np.arange(S * n)
    parts = seeds.parts

    if S == 1:  # one run: no lists to build and join a round (it is the common case)
        view, rng1 = bg, env_rngs[0]

        def psi_of(states):
            return psi_at[states[0]]

        def step(states, actions):
            nxt, c, g = view.step(states[0], actions, rng1)
            return (nxt,), c, g

        def alternatives(states, actions):
            return view.critic_alternatives(states[0], actions)
    else:
        def psi_of(states):
            return np.concatenate([psi_at[s] for s in states])

        def step(states, actions):
            out = [g.step(s, actions[part], rng) for g, s, part, rng in
                   zip(bgs, states, parts, env_rngs)]
            return ([o[0] for o in out], np.concatenate([o[1] for o in out]),
                    np.concatenate([o[2] for o in out]))

        def alternatives(states, actions):
            return np.concatenate([g.critic_alternatives(s, actions[part])
                                   for g, s, part in zip(bgs, states, parts)])

    def act(theta, states):
        return sample(policy.forward(theta, psi_of(states))[0], uniforms.next(), policy.last)

    s0 = [g.game.initial_state(rng) for g, rng in zip(bgs, env_rngs)]
    a0 = act(state.theta, s0)
    exact, ids = evaluator(bg.game), bg.ids

    def row(r, evaluate):
        eff = None if dual.kind == "paper" else dual.lagrangian_multiplier(
            state, b)  # the next round's step 1
        for k, part in enumerate(parts):
            tables = one.tables(state.theta[part], psi) if evaluate else None
            writers[k].write(r, ids, state.multiplier[part], state.critic[part], tables, exact,
                             None if eff is None else eff[part])

    row(0, True)  # the agents' first report
    s1, c1, g1 = step(s0, a0)
    a1 = act(state.theta, s1)
    s_now, a_now = s0, a0
    s_next, a_next, c_next, g_next = s1, a1, c1, g1
    alts_now = alternatives(s_now, a_now)
    alts_next = alternatives(s_next, a_next)
    for t in range(T):
        if t + 1 < T:  # the environment's step k = t + 1
            s_after, c_after, g_after = step(s_next, a_next)
        x = Transitions(c_next, g_next, alts_now, alts_next[rows, a_next], psi_of(s_now), a_now)
        local, g_before = local_update(state, x, t, steps, b, theta_max, policy, dual)
        if t + 2 <= T:
            a_after = act(local.theta, s_after)
        if weights is None:
            state = seeds.states([
                baseline_consensus(seeds.state(local, k), g_before[part], steps.at(t)[2], b,
                                   dual, mode) for k, part in enumerate(parts)])
        elif trim_f > 0 and S > 1:  # trimmed mixing goes row by row anyway
            state = seeds.states([
                consensus_update(seeds.state(local, k), g_before[part], t, w.next(), steps, b,
                                 dual, trim_f=trim_f) for k, (part, w) in
                enumerate(zip(parts, weights))])
        else:
            xi = weights[0].next() if S == 1 else np.stack([w.next() for w in weights])
            state = consensus_update(local, g_before, t, xi, steps, b, dual, trim_f=trim_f)
        done = t + 1
        if done % log_every == 0 or done == T:
            row(done, done % eval_every == 0 or done == T)
            if progress is not None:
                progress(done)
        if done < T:
            s_now, a_now, alts_now = s_next, a_next, alts_next
            s_next, a_next, c_next, g_next = s_after, a_after, c_after, g_after
            alts_next = alternatives(s_next, a_next)
