"""The dual rules of agent/dual.py: the paper's projected step and the distributed PID
Lagrangian, against hand arithmetic; the tracking invariant as a property test; one round of
the learner with each rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.dual import DualRule, tracking_step
from agent.learner import (LocalResult, consensus, consensus_update, local_update,
                           multiplier_step, restart_tracker)
from runtime.config import ConfigError, load_config
from topology.weights import make_generator

from test_learner import ALPHA, GAMMA, PAPER_STEPS, T, tiny_state, tiny_transition

B = np.array([0.75])
PID = DualRule("pid", lambda_max=30.0, kp=2.0, kd=3.0, margin=0.1, i_margin=0.05)


def test_paper_rule_is_the_seed_step():
    rule = DualRule.from_config(load_config("paper"))
    lam, y, y_prev = np.array([0.5]), np.array([5.0]), np.array([-5.0])
    assert rule.lagrangian_multiplier(lam, y, y_prev, B) is lam  # step 1 uses lambda_n^t
    rng = np.random.default_rng(0)
    for _ in range(200):
        mixed, g = rng.uniform(0, 30, 1), rng.uniform(0, 2, 1)
        gamma = float(rng.uniform(0, 3))
        assert np.array_equal(rule.integral_step(mixed, gamma, g, B),
                              multiplier_step(mixed, gamma, g, B, 30.0))


def test_pid_multiplier_by_hand():
    lam, y, y_prev = np.array([0.5]), np.array([0.8]), np.array([0.7])
    # 0.5 + Kp (0.8 - (0.75 - 0.1)) + Kd (0.8 - 0.7) = 0.5 + 2 * 0.15 + 3 * 0.1 = 1.1
    assert PID.lagrangian_multiplier(lam, y, y_prev, B)[0] == pytest.approx(1.1, abs=1e-14)
    # below the target the P term pulls it down, and P_Lambda stops it at 0
    assert PID.lagrangian_multiplier(lam, np.array([0.3]), np.array([0.3]), B)[0] == 0.0
    # and at lambda_max above
    small = DualRule("pid", lambda_max=1.0, kp=2.0, kd=3.0, margin=0.1)
    assert small.lagrangian_multiplier(lam, y, y_prev, B)[0] == 1.0


def test_pid_integral_step_by_hand():
    # P_Lambda[0.4 + 0.5 (0.9 - (0.75 - 0.05))] = 0.4 + 0.5 * 0.2 = 0.5
    out = PID.integral_step(np.array([0.4]), 0.5, np.array([0.9]), B)
    assert out[0] == pytest.approx(0.5, abs=1e-14)
    assert PID.integral_step(np.array([0.0]), 1.0, np.array([0.1]), B)[0] == 0.0
    assert PID.integral_step(np.array([29.9]), 1.0, np.array([1.0]), B)[0] == 30.0


def test_tracking_step_by_hand():
    np.testing.assert_allclose(tracking_step(np.array([0.6]), np.array([0.9]), np.array([0.7])),
                               [0.8], rtol=1e-14)


def test_one_round_with_the_pid_rule_by_hand():
    state, x = tiny_state(), tiny_transition()  # lambda 0.5, y 0.3, y_prev 0.25, G 0.2, c 2
    res = local_update(state, x, T, PAPER_STEPS, B, math.inf, PID)
    eff = max(0.5 + 2.0 * (0.3 - 0.65) + 3.0 * (0.3 - 0.25), 0.0)  # 0.5 - 0.7 + 0.15 < 0
    assert eff == 0.0
    l = 2.0 + eff * (0.9 - 0.75)  # (1) with lambda_eff
    assert res.state.lagrangian_avg == pytest.approx(0.1 + ALPHA * (l - 0.1), rel=1e-14)
    np.testing.assert_array_equal(res.state.multiplier, [0.5])  # the I term waits for step 11
    # step 11 with a neighbour: mix lambda and y with weights (0.75, 0.25)
    w = np.array([0.75, 0.25])
    new = consensus_update(res, T, w, [res.state.critic, np.zeros(3)], [np.array([0.5]),
                           np.array([1.5])], PAPER_STEPS, B, 30.0,
                           [np.array([0.3]), np.array([0.7])], PID)
    mixed_lam = 0.75 * 0.5 + 0.25 * 1.5
    assert new.multiplier[0] == pytest.approx(mixed_lam + GAMMA * (0.2 - 0.70), abs=1e-14)
    g_new = 0.2 + ALPHA * (0.9 - 0.2)
    assert new.tracker[0] == pytest.approx(0.75 * 0.3 + 0.25 * 0.7 + g_new - 0.2, abs=1e-14)
    assert new.tracker_prev[0] == 0.3  # y^t, for the next round's derivative


def test_the_paper_rule_leaves_a_round_as_it_was():
    state, x = tiny_state(), tiny_transition()
    rule = DualRule.from_config(load_config("paper"))
    a = local_update(state, x, T, PAPER_STEPS, B, math.inf)
    b = local_update(state, x, T, PAPER_STEPS, B, math.inf, rule)
    for name in ("theta", "critic", "multiplier", "constraint_avg"):
        assert np.array_equal(getattr(a.state, name), getattr(b.state, name))
    assert a.state.lagrangian_avg == b.state.lagrangian_avg


# --------------------------------------------------------------------------- tracking invariant


def _track(n_rounds, ids, y, G, rng, gen, changes=None):
    """Rounds of dynamic average consensus over doubly stochastic weights among ``ids``, each
    agent's G moving at random; ``changes`` maps a round to ("join", id) or ("leave", id).
    Yields (round, ids, y, G) after every round."""
    for t in range(n_rounds):
        change = (changes or {}).get(t)
        if change and change[0] == "join":
            ids = sorted(ids + [change[1]])
            y[change[1]], G[change[1]] = np.zeros(1), np.zeros(1)  # a fresh agent: y = G = 0
        elif change:
            ids = [i for i in ids if i != change[1]]
        if change:  # learner.restart_tracker, in every agent of the round
            y = {i: restart_tracker(LocalResult(tiny_state(), G[i])).state.tracker for i in ids}
        xi = gen(len(ids), rng)
        g_new = {i: G[i] + rng.uniform(-0.1, 0.1, 1) for i in ids}
        y = {i: tracking_step(consensus(xi[k], np.array([y[j] for j in ids])), g_new[i], G[i])
             for k, i in enumerate(ids)}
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
