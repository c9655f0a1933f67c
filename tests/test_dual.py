"""The dual rules of agent/dual.py: the paper's projected step and the distributed PID
Lagrangian, against hand arithmetic, one agent (N = 1) and row by row; one round of the rule
with each; the tracker's restart; the tracking invariant as a property test."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.dual import DualRule, tracking_step
from agent.learner import Learner
from agent.rule import State, consensus_update, local_update, restart_tracker, shared
from runtime.config import Config, ConfigError, load_config
from topology.weights import make_generator

from test_learner import (ALPHA, GAMMA, LIN, PAPER_STEPS, T, TinyGame, assert_same, unbatched,
                          local_in_batch, one_state, row_of, stack, tiny_state, tiny_transition)

B = np.array([0.75])
PID = DualRule("pid", lambda_max=30.0, kp=2.0, kd=3.0, margin=0.1, i_margin=0.05)


def _at(lam, y, y_prev, z=None) -> State:
    """A state holding only what lagrangian_multiplier reads: lambda, y, y_prev and z (= y)."""
    zero = np.zeros_like(lam)
    return State(zero, zero, lam, zero, zero[..., 0], y, y_prev, y if z is None else z)


def test_paper_rule_is_the_seed_step():
    """The paper's rule: step 1 uses lambda_n^t itself, and step 11 is
    P_Lambda[mixed + gamma (G^t - b)] on [0, lambda_max], row by row."""
    rule = DualRule.from_config(load_config("paper"))
    assert (rule.kind, rule.lambda_max) == ("paper", 30.0)
    lam, y, y_prev = np.array([[0.5]]), np.array([[5.0]]), np.array([[-5.0]])
    assert rule.lagrangian_multiplier(_at(lam, y, y_prev), B) is lam  # step 1 uses lambda_n^t
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(1, 4))
        mixed, g = rng.uniform(0, 30, (n, 1)), rng.uniform(0, 2, (n, 1))
        gamma = float(rng.uniform(0, 3))
        assert np.array_equal(rule.integral_step(mixed, gamma, g, B),
                              np.minimum(np.maximum(mixed + gamma * (g - B), 0.0), 30.0))


def test_pid_multiplier_by_hand():
    """lambda_eff = P_Lambda[lambda + Kp (y - (b - margin)) + Kd (y - y_prev)], by hand."""
    lam, y, y_prev = np.array([[0.5]]), np.array([[0.8]]), np.array([[0.7]])
    # 0.5 + Kp (0.8 - (0.75 - 0.1)) + Kd (0.8 - 0.7) = 0.5 + 2 * 0.15 + 3 * 0.1 = 1.1
    assert PID.lagrangian_multiplier(_at(lam, y, y_prev), B)[0, 0] == pytest.approx(1.1,
                                                                                  abs=1e-14)
    # below the target the P term pulls it down, and P_Lambda stops it at 0
    low = np.array([[0.3]])
    assert PID.lagrangian_multiplier(_at(lam, low, low), B)[0, 0] == 0.0
    # and at lambda_max above
    small = DualRule("pid", lambda_max=1.0, kp=2.0, kd=3.0, margin=0.1)
    assert small.lagrangian_multiplier(_at(lam, y, y_prev), B)[0, 0] == 1.0


def test_the_p_term_acts_on_the_filtered_tracker():
    """With pid_smooth the P term reads z, not y (the D term still reads y - y_prev); the filter
    z^{t+1} = s z^t + (1 - s) y^{t+1} by hand, and y itself, the same array, when it is off."""
    smooth = DualRule("pid", lambda_max=30.0, kp=2.0, kd=3.0, margin=0.1, smooth=0.75)
    lam, y, y_prev, z = (np.array([[v]]) for v in (0.5, 0.8, 0.7, 0.6))
    # 0.5 + Kp (0.6 - 0.65) + Kd (0.8 - 0.7) = 0.5 - 0.1 + 0.3 = 0.7
    assert smooth.lagrangian_multiplier(_at(lam, y, y_prev, z), B)[0, 0] == pytest.approx(
        0.7, abs=1e-14)
    # 0.75 * 0.6 + 0.25 * 0.8 = 0.65
    assert smooth.smoothing_step(z, y)[0, 0] == pytest.approx(0.65, abs=1e-14)
    assert PID.smoothing_step(z, y) is y  # off: z = y, bit for bit
    with pytest.raises(ConfigError, match="pid_smooth must be a number in \\[0, 1\\)"):
        load_config("tuned", None, {"pid_smooth": 1.0})
    assert DualRule.from_config(load_config("tuned", None, {"pid_smooth": 0.9})).smooth == 0.9


def test_one_round_moves_the_filter_and_a_restart_resets_it():
    """Step 11 moves z to s z + (1 - s) y^{t+1}, from the new tracker; a change of the market
    restarts z with y, at G^t."""
    smooth = DualRule("pid", lambda_max=30.0, kp=2.0, margin=0.1, smooth=0.9)
    state = one_state(z=(0.1,))
    local, before = local_in_batch(state, tiny_transition(), T, PAPER_STEPS, B, math.inf, LIN,
                                   smooth)
    new = consensus_update(local, before, T, np.array([[1.0]]), PAPER_STEPS, B, smooth)
    assert new.tracker_smooth[0, 0] == pytest.approx(0.9 * 0.1 + 0.1 * new.tracker[0, 0],
                                                     abs=1e-15)
    np.testing.assert_array_equal(local.tracker_smooth, [[0.1]])  # the input is not modified
    np.testing.assert_array_equal(restart_tracker(local, before).tracker_smooth, before)


def test_pid_integral_step_by_hand():
    """The I term aims at b - i_margin: P_Lambda[mixed + gamma (G^t - (b - i_margin))]."""
    # P_Lambda[0.4 + 0.5 (0.9 - (0.75 - 0.05))] = 0.4 + 0.5 * 0.2 = 0.5
    out = PID.integral_step(np.array([[0.4]]), 0.5, np.array([[0.9]]), B)
    assert out[0, 0] == pytest.approx(0.5, abs=1e-14)
    assert PID.integral_step(np.array([[0.0]]), 1.0, np.array([[0.1]]), B)[0, 0] == 0.0
    assert PID.integral_step(np.array([[29.9]]), 1.0, np.array([[1.0]]), B)[0, 0] == 30.0


def test_tracking_step_by_hand():
    """y^{t+1} = mixed y + G^{t+1} - G^t: 0.6 + 0.9 - 0.7 = 0.8."""
    np.testing.assert_allclose(tracking_step(np.array([[0.6]]), np.array([[0.9]]),
                                             np.array([[0.7]])), [[0.8]], rtol=1e-14)


def test_dual_rules_act_row_by_row():
    """Three agents (K = 2) at once: each row of lagrangian_multiplier, integral_step and
    tracking_step is that agent's N = 1 call, bit for bit."""
    rng = np.random.default_rng(1)
    b = np.array([0.75, 0.5])
    lam, y, y_prev, g = (rng.uniform(0, 3, (3, 2)) for _ in range(4))
    for rule in (PID, DualRule("paper", 2.0), DualRule("pid", 2.0, 5.0, 0.0, 0.2, 0.0)):
        eff = rule.lagrangian_multiplier(_at(lam, y, y_prev), b)
        step = rule.integral_step(lam, 0.7, g, b)
        for n in range(3):
            r = slice(n, n + 1)
            assert np.array_equal(eff[r], rule.lagrangian_multiplier(
                _at(lam[r], y[r], y_prev[r]), b))
            assert np.array_equal(step[r], rule.integral_step(lam[r], 0.7, g[r], b))
    track = tracking_step(lam, y, g)
    for n in range(3):
        assert np.array_equal(track[n:n + 1], tracking_step(lam[n:n + 1], y[n:n + 1],
                                                            g[n:n + 1]))


def test_one_round_with_the_pid_rule_by_hand():
    """Step 1 with lambda_eff (here projected to 0), then step 11 with a neighbour: the I term
    against b - i_margin with G^t, and the tracker mixed and moved by G^{t+1} - G^t."""
    state, x = tiny_state(), tiny_transition()  # lambda 0.5, y 0.3, y_prev 0.25, G 0.2, c 2
    local, before = local_in_batch(state, x, T, PAPER_STEPS, B, math.inf, LIN, PID)
    eff = max(0.5 + 2.0 * (0.3 - 0.65) + 3.0 * (0.3 - 0.25), 0.0)  # 0.5 - 0.7 + 0.15 < 0
    assert eff == 0.0
    l = 2.0 + eff * (0.9 - 0.75)  # (1) with lambda_eff
    assert local.lagrangian_avg[0] == pytest.approx(0.1 + ALPHA * (l - 0.1), rel=1e-14)
    np.testing.assert_array_equal(local.multiplier, [[0.5]])  # the I term waits for step 11
    # step 11 with a neighbour (agent 1, after it): mix lambda and y with weights (0.75, 0.25)
    other = np.concatenate((np.zeros(3), [1.5], [0.7]))  # [w~ | lambda | y] of agent 1
    vectors = np.stack([shared(local)[0], other])
    new = consensus_update(local, before, T, np.array([[0.75, 0.25]]), PAPER_STEPS, B, PID,
                           vectors, np.array([0]))
    mixed_lam = 0.75 * 0.5 + 0.25 * 1.5
    assert new.multiplier[0, 0] == pytest.approx(mixed_lam + GAMMA * (0.2 - 0.70), abs=1e-14)
    g_new = 0.2 + ALPHA * (0.9 - 0.2)
    assert new.tracker[0, 0] == pytest.approx(0.75 * 0.3 + 0.25 * 0.7 + g_new - 0.2, abs=1e-14)
    assert new.tracker_prev[0, 0] == 0.3  # y^t, for the next round's derivative
    np.testing.assert_allclose(new.critic, 0.75 * local.critic, rtol=1e-14)


def test_the_paper_rule_leaves_a_round_as_it_was():
    """local_update with the paper's DualRule is the default (no rule) bit for bit."""
    state, x = tiny_state(), tiny_transition()
    rule = DualRule.from_config(load_config("paper"))
    a, ga = local_update(state, x, T, PAPER_STEPS, B, math.inf, LIN)
    b, gb = local_update(state, x, T, PAPER_STEPS, B, math.inf, LIN, rule)
    assert_same(a, b)
    assert np.array_equal(ga, gb)


# --------------------------------------------------------------------------- tracker restarts


def test_restart_tracker_by_hand():
    """restart_tracker: y^t := G^t and y^{t-1} := G^t, each agent its own; nothing else moves."""
    local, before = local_update(tiny_state(), tiny_transition(), T, PAPER_STEPS, B, math.inf,
                                 LIN)
    new = restart_tracker(local, before)  # G^t = 0.2, not G^{t+1} = 0.2 + 0.7 alpha
    np.testing.assert_array_equal(new.tracker, [[0.2]])
    np.testing.assert_array_equal(new.tracker_prev, [[0.2]])
    for name in ("theta", "critic", "multiplier", "constraint_avg", "lagrangian_avg"):
        assert np.array_equal(getattr(new, name), getattr(local, name)), name
    np.testing.assert_array_equal(local.tracker, [[0.3]])  # the input is not modified
    # three agents: row n restarts at its own G_n
    many = stack([local, one_state(G=(0.9,)), one_state(G=(0.4,))])
    g = np.array([[0.2], [0.9], [0.4]])
    out = restart_tracker(many, g)
    np.testing.assert_array_equal(out.tracker, g)
    np.testing.assert_array_equal(out.tracker_prev, g)
    for n in range(3):
        assert_same(row_of(out, n), restart_tracker(row_of(many, n), g[n:n + 1]))


def test_learner_restarts_its_tracker_when_the_market_changed():
    """Learner.local(restart=True) restarts y at G^t before step 11; then step 11's derivative
    term starts from there (y^{t-1} = G^t)."""
    x = tiny_transition()
    args = (T, 2.0, np.array([0.9]), 0, 0, x.phi_alternatives[0], x.phi_next[0])
    kept, restarted = (Learner(1, Config(), TinyGame([np.eye(2)]), unbatched(tiny_state()))
                       for _ in range(2))
    kept.local(*args, False)
    restarted.local(*args, True)
    np.testing.assert_array_equal(kept.state.tracker, [0.3])
    np.testing.assert_array_equal(restarted.state.tracker, [0.2])
    np.testing.assert_array_equal(restarted.state.tracker_prev, [0.2])
    assert np.array_equal(kept.state.theta, restarted.state.theta)
    restarted.mix(T, [1.0], [], 0)  # alone: y^{t+1} = 0.2 + G^{t+1} - G^t
    np.testing.assert_allclose(restarted.state.tracker, [0.2 + ALPHA * 0.7], rtol=1e-14)
    np.testing.assert_array_equal(restarted.state.tracker_prev, [0.2])


# --------------------------------------------------------------------------- tracking invariant


def _market(ids, y, G, G_new):
    """The agents of ``ids`` as one batch after their local step: G^{t+1} and y^t as rows."""
    n = len(ids)
    rows = lambda d: np.concatenate([d[i] for i in ids])[:, None]  # noqa: E731
    return State(np.zeros((n, 1)), np.zeros((n, 1)), np.zeros((n, 1)), rows(G_new),
                 np.zeros(n), rows(y), rows(y), rows(y)), rows(G)


def _track(n_rounds, ids, y, G, rng, gen, changes=None):
    """Rounds of dynamic average consensus (consensus_update over the market's own rows, the
    fast path's form) over doubly stochastic weights among ``ids``, each agent's G moving at
    random; ``changes`` maps a round to ("join", id) or ("leave", id). Yields (round, ids, y,
    G) after every round."""
    paper = DualRule("paper", 30.0)
    for t in range(n_rounds):
        change = (changes or {}).get(t)
        if change and change[0] == "join":
            ids = sorted(ids + [change[1]])
            y[change[1]], G[change[1]] = np.zeros(1), np.zeros(1)  # a fresh agent: y = G = 0
        elif change:
            ids = [i for i in ids if i != change[1]]
        xi = gen(len(ids), rng)
        g_new = {i: G[i] + rng.uniform(-0.1, 0.1, 1) for i in ids}
        local, before = _market(ids, y, G, g_new)
        if change:  # rule.restart_tracker, in every agent of the round
            local = restart_tracker(local, before)
        new = consensus_update(local, before, t, xi, PAPER_STEPS, B, paper)
        y = {i: new.tracker[k] for k, i in enumerate(ids)}
        G = {**G, **g_new}
        yield t, ids, y, G


@pytest.mark.parametrize("topology", ["erdos_renyi", "ring", "complete", "pairwise"])
@pytest.mark.parametrize("seed", range(5))
def test_mean_of_trackers_equals_mean_of_estimates(topology, seed):
    rng = np.random.default_rng(seed)
    gen = make_generator(topology)
    ids = list(range(6))
    G = {i: rng.uniform(0, 1, 1) for i in ids}
    y = dict(G)  # y^0 = G^0
    rounds = 0
    for _t, ids, y, G in _track(300, ids, y, G, rng, gen):
        mean_y = np.mean([y[i] for i in ids])
        mean_g = np.mean([G[i] for i in ids])
        assert mean_y == pytest.approx(mean_g, abs=1e-12)
        rounds += 1
    assert rounds == 300
    # and the trackers agree with each other: each tracks the network average
    spread = max(y[i][0] for i in ids) - min(y[i][0] for i in ids)
    assert spread < 0.5


@pytest.mark.parametrize("seed", range(5))
def test_membership_changes_and_the_invariant(seed):
    """Joins and leaves restart the tracking (y_n := G_n in every agent of that round): the
    invariant holds again at once over the new market, which it would not if a leaver took its
    y_n - G_n with it."""
    rng = np.random.default_rng(100 + seed)
    gen = make_generator("erdos_renyi")
    ids = list(range(5))
    G = {i: np.zeros(1) for i in ids}
    y = dict(G)
    changes = {50: ("join", 7), 120: ("leave", 2), 200: ("join", 2), 230: ("leave", 0)}
    shares = []
    for t, ids, y, G in _track(300, ids, y, G, rng, gen, changes):
        gap = float(sum(y[i][0] - G[i][0] for i in ids))  # n (mean(y) - mean(G))
        assert gap == pytest.approx(0.0, abs=1e-12), t
        if t + 1 in changes and changes[t + 1][0] == "leave":
            shares.append(float(y[changes[t + 1][1]][0] - G[changes[t + 1][1]][0]))
    assert ids == [1, 2, 3, 4, 7]
    assert min(abs(x) for x in shares) > 1e-3  # without the restart the gap would be these


# --------------------------------------------------------------------------- config


def test_pid_keys_are_validated():
    for key, bad in (("dual", "pi"), ("pid_kp", -1.0), ("pid_kd", float("nan")),
                     ("pid_margin", float("inf")), ("pid_i_margin", 2e6)):
        with pytest.raises(ConfigError, match=key):
            load_config("paper", None, {key: bad})
