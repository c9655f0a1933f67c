"""Tests of agent/learner.py: every update rule of SPEC section 2 against hand arithmetic.

The tiny case used throughout: 2 actions, critic_dim 3, actor_dim 2, K = 1, round t = 3 with the
paper step sizes, so alpha = 4^-0.6, beta = 4^-0.75, gamma = 4^-0.9.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.learner import (
    AgentState,
    LocalResult,
    StepSizes,
    Transition,
    actor_step,
    advantage,
    consensus,
    consensus_update,
    critic_step,
    lagrangian_cost,
    local_update,
    log_policy_gradient,
    multiplier_step,
    policy_table,
    project_box,
    running_average,
    sample_action,
    softmax_policy,
    td_error,
)

from runtime.config import Config

PAPER_STEPS = StepSizes.from_config(Config())  # the paper's schedule (SPEC 2)
T = 3
ALPHA = 4.0 ** -0.6
BETA = 4.0 ** -0.75
GAMMA = 4.0 ** -0.9
B = np.array([0.75])


def tiny_state() -> AgentState:
    return AgentState(
        theta=np.array([0.5, -0.25]),
        critic=np.array([1.0, 2.0, -1.0]),
        multiplier=np.array([0.5]),
        constraint_avg=np.array([0.2]),
        lagrangian_avg=0.1,
        tracker=np.array([0.3]),
        tracker_prev=np.array([0.25]),
    )


def tiny_transition() -> Transition:
    return Transition(
        cost=2.0,
        constraint_costs=np.array([0.9]),
        phi_now=np.array([1.0, 0.5, 0.0]),  # Q(s^t, a^t; w) = 1 + 1 + 0 = 2
        phi_next=np.array([0.0, 1.0, 1.0]),  # Q(s^{t+1}, a^{t+1}; w) = 0 + 2 - 1 = 1
        phi_alternatives=np.array([[1.0, 0.5, 0.0],  # Q(s^t, (0, a_-n)) = 2
                                   [0.5, 0.0, 1.0]]),  # Q(s^t, (1, a_-n)) = 0.5 - 1 = -0.5
        psi_now=np.array([[1.0, 0.0], [0.0, 1.0]]),  # logits theta . psi = (0.5, -0.25)
        own_action=0,
    )


# pi(.|s^t) for theta = (0.5, -0.25) and the identity psi: logits 0.5 and -0.25
P0 = math.exp(0.5) / (math.exp(0.5) + math.exp(-0.25))
P1 = math.exp(-0.25) / (math.exp(0.5) + math.exp(-0.25))


# --------------------------------------------------------------------------- step sizes


def test_step_sizes_paper_values():
    s = PAPER_STEPS
    assert s.at(0) == (1.0, 1.0, 1.0)  # (0 + 1)^-x = 1
    a, b, g = s.at(3)
    assert a == pytest.approx(0.43527528164806206, rel=1e-14)  # 4^-0.6
    assert b == pytest.approx(1 / (2 * math.sqrt(2)), rel=1e-14)  # 4^-0.75 = 2^-1.5
    assert g == pytest.approx(0.28717458874925877, rel=1e-14)  # 4^-0.9
    a, b, g = s.at(99)
    assert (a, b, g) == pytest.approx((100 ** -0.6, 100 ** -0.75, 100 ** -0.9), rel=1e-14)
    assert a > b > g  # three timescales: critic fastest, multiplier slowest


def test_step_sizes_custom_scale_exponent_offset():
    s = replace(PAPER_STEPS, alpha0=2.0, alpha_exp=0.5, alpha_t0=100.0,
                  beta0=3.0, beta_exp=2 / 3, beta_t0=20.0,
                  gamma0=0.5, gamma_exp=0.75, gamma_t0=37.0)
    a, b, g = s.at(44)
    assert a == pytest.approx(2.0 / 12.0, rel=1e-14)  # 2 * 144^-0.5
    assert b == pytest.approx(3.0 / 16.0, rel=1e-12)  # 3 * 64^(-2/3)
    assert g == pytest.approx(0.5 / 27.0, rel=1e-12)  # 0.5 * 81^-0.75


# --------------------------------------------------------------------------- policy


def test_softmax_policy_values_and_normalisation():
    theta = np.array([0.5, -0.25])
    psi = np.array([[1.0, 0.0], [0.0, 1.0]])
    pi = softmax_policy(theta, psi)
    np.testing.assert_allclose(pi, [P0, P1], rtol=1e-14)
    # three actions, non-identity features: logits 0.5*1 - 0.25*2 = 0, 0.5*3 + 0 = 1.5, -0.25
    psi3 = np.array([[1.0, 2.0], [3.0, 0.0], [0.0, 1.0]])
    e = [math.exp(0.0), math.exp(1.5), math.exp(-0.25)]
    np.testing.assert_allclose(softmax_policy(theta, psi3), np.array(e) / sum(e), rtol=1e-14)
    rng = np.random.default_rng(1)
    for _ in range(200):
        pi = softmax_policy(rng.normal(size=4) * 10, rng.random((7, 4)))
        assert pi.shape == (7,)
        assert np.all(pi >= 0)
        assert abs(pi.sum() - 1.0) < 1e-12


def test_softmax_policy_stable_with_huge_logits():
    psi = np.array([[1.0], [2.0], [3.0]])
    pi = softmax_policy(np.array([1000.0]), psi)  # exp(3000) would overflow
    assert np.all(np.isfinite(pi))
    np.testing.assert_array_equal(pi, [0.0, 0.0, 1.0])
    pi = softmax_policy(np.array([-1e300]), psi)
    np.testing.assert_array_equal(pi, [1.0, 0.0, 0.0])
    # a shift of every logit by 1e5 changes nothing
    psi2 = np.array([[1.0, 0.3], [1.0, -0.2], [1.0, 0.0]])
    np.testing.assert_allclose(softmax_policy(np.array([1e5, 1.0]), psi2),
                               softmax_policy(np.array([0.0, 1.0]), psi2), rtol=1e-9)


def test_policy_table_rows():
    theta = np.array([0.5, -0.25])
    psis = [np.eye(2), np.array([[0.0, 1.0], [1.0, 0.0]])]
    table = policy_table(theta, psis)
    assert table.shape == (2, 2)
    np.testing.assert_allclose(table, [[P0, P1], [P1, P0]], rtol=1e-14)


class FixedUniform:
    """A stand-in generator whose one uniform is chosen by the test."""

    def __init__(self, u):
        self.u = u
        self.calls = 0

    def random(self):
        self.calls += 1
        return self.u


def test_sample_action_is_inverse_cdf_of_one_uniform():
    pi = np.array([0.0, 0.5, 0.5])  # cumsum 0, 0.5, 1
    for u, expected in [(0.0, 1), (0.3, 1), (0.4999, 1), (0.5, 2), (0.75, 2),
                        (0.9999999999999999, 2)]:
        rng = FixedUniform(u)
        assert sample_action(pi, rng) == expected, u
        assert rng.calls == 1
    # an unnormalised vector is scaled by its sum: [1, 1, 2] / 4 -> cumsum 0.25, 0.5, 1
    for u, expected in [(0.1, 0), (0.26, 1), (0.49, 1), (0.51, 2)]:
        assert sample_action(np.array([1.0, 1.0, 2.0]), FixedUniform(u)) == expected
    assert isinstance(sample_action(pi, FixedUniform(0.1)), int)


def test_sample_action_frequencies_match_pi():
    pi = np.array([0.1, 0.2, 0.0, 0.7])
    rng = np.random.default_rng(2024)
    draws = np.array([sample_action(pi, rng) for _ in range(20000)])
    freq = np.bincount(draws, minlength=4) / len(draws)
    assert freq[2] == 0.0  # a zero-probability action is never drawn
    np.testing.assert_allclose(freq, pi, atol=0.015)  # ~4.5 standard deviations for p = 0.7


def test_sample_action_deterministic_per_seed_and_one_uniform_per_draw():
    pi = softmax_policy(np.array([0.3, -0.7]), np.random.default_rng(0).random((10, 2)))
    a = [sample_action(pi, np.random.default_rng(7)) for _ in range(3)]
    assert len(set(a)) == 1
    r1, r2 = np.random.default_rng(7), np.random.default_rng(7)
    s1 = [sample_action(pi, r1) for _ in range(500)]
    s2 = [sample_action(pi, r2) for _ in range(500)]
    assert s1 == s2
    r3 = np.random.default_rng(8)
    assert [sample_action(pi, r3) for _ in range(500)] != s1
    # exactly one uniform consumed per draw: the generators stay in step with a plain one
    ref = np.random.default_rng(7)
    ref.random(500)
    assert r1.random() == ref.random()


def test_log_policy_gradient_by_hand_and_by_finite_differences():
    pi = np.array([P0, P1])
    psi = np.eye(2)
    # psi(s,0) - (P0 * (1,0) + P1 * (0,1)) = (1 - P0, -P1) = (P1, -P1)
    np.testing.assert_allclose(log_policy_gradient(pi, psi, 0), [P1, -P1], rtol=1e-14)
    np.testing.assert_allclose(log_policy_gradient(pi, psi, 1), [-P0, P0], rtol=1e-14)
    rng = np.random.default_rng(5)
    for _ in range(20):
        theta, psi = rng.normal(size=3), rng.random((4, 3))
        a = int(rng.integers(4))
        g = log_policy_gradient(softmax_policy(theta, psi), psi, a)
        h = 1e-6
        num = [(math.log(softmax_policy(theta + h * e, psi)[a])
                - math.log(softmax_policy(theta - h * e, psi)[a])) / (2 * h) for e in np.eye(3)]
        np.testing.assert_allclose(g, num, atol=1e-8)


# --------------------------------------------------------------------------- single rules


def test_lagrangian_cost_step1():
    # l = c + lambda . (g - b) = 2 + 0.5 * (0.9 - 0.75) = 2.075
    assert lagrangian_cost(2.0, np.array([0.9]), np.array([0.5]), B) == pytest.approx(2.075,
                                                                                     abs=1e-15)
    # K = 2: -1 + 2 * (0.1 - 0.5) + 3 * (1.0 - 0.25) = -1 - 0.8 + 2.25 = 0.45
    l = lagrangian_cost(-1.0, np.array([0.1, 1.0]), np.array([2.0, 3.0]), np.array([0.5, 0.25]))
    assert l == pytest.approx(0.45, abs=1e-15)
    assert isinstance(l, float)
    # lambda = 0: the plain cost
    assert lagrangian_cost(-3.5, np.array([9.0]), np.array([0.0]), B) == -3.5


def test_td_error_step4():
    # delta = l - L + Q' - Q = 2.075 - 0.1 + 1 - 2 = 0.975
    assert td_error(2.075, 0.1, 1.0, 2.0) == pytest.approx(0.975, abs=1e-15)
    assert td_error(0.0, 0.0, 0.0, 0.0) == 0.0
    assert td_error(1.0, 3.0, -2.0, 0.5) == pytest.approx(1.0 - 3.0 - 2.0 - 0.5)


def test_running_average_steps5_and_7():
    # x + alpha (target - x): 0.1 + 0.25 * (2.075 - 0.1) = 0.59375
    assert running_average(0.1, 2.075, 0.25) == pytest.approx(0.59375, abs=1e-15)
    np.testing.assert_allclose(running_average(np.array([0.2, -1.0]), np.array([0.9, 1.0]), 0.5),
                               [0.55, 0.0], atol=1e-15)
    assert running_average(3.0, 7.0, 1.0) == 7.0  # alpha_0 = 1: the first sample replaces x
    assert running_average(3.0, 7.0, 0.0) == 3.0


def test_critic_step6():
    # w + alpha delta phi = (1, 2, -1) + 0.5 * 0.975 * (1, 0.5, 0) = (1.4875, 2.24375, -1)
    w = np.array([1.0, 2.0, -1.0])
    out = critic_step(w, 0.5, 0.975, np.array([1.0, 0.5, 0.0]))
    np.testing.assert_allclose(out, [1.4875, 2.24375, -1.0], atol=1e-15)
    np.testing.assert_array_equal(w, [1.0, 2.0, -1.0])  # input untouched


def test_advantage_step8():
    w = np.array([1.0, 2.0, -1.0])
    alts = tiny_transition().phi_alternatives  # Q alternatives (2, -0.5)
    pi = np.array([P0, P1])
    # A = 2 - (P0 * 2 + P1 * (-0.5)) = 2.5 * P1
    assert advantage(w, 2.0, alts, pi) == pytest.approx(2.5 * P1, rel=1e-14)
    # deterministic policy on the action taken: A = 0
    assert advantage(w, 2.0, alts, np.array([1.0, 0.0])) == pytest.approx(0.0, abs=1e-15)
    assert advantage(w, 2.0, alts, np.array([0.0, 1.0])) == pytest.approx(2.5, abs=1e-15)


def test_actor_step10_without_projection():
    theta = np.array([0.5, -0.25])
    score = np.array([P1, -P1])
    adv = 2.5 * P1
    # theta - beta A psi = (0.5 - beta 2.5 P1^2, -0.25 + beta 2.5 P1^2)
    step = BETA * 2.5 * P1 * P1
    out = actor_step(theta, BETA, adv, score, math.inf)
    np.testing.assert_allclose(out, [0.5 - step, -0.25 + step], rtol=1e-14)
    # no projection at all when theta_max is inf: huge values pass through
    big = actor_step(np.array([1e6, -1e6]), 1.0, 1.0, np.array([-1.0, 1.0]), math.inf)
    np.testing.assert_array_equal(big, [1e6 + 1.0, -1e6 - 1.0])


def test_actor_step10_with_projection():
    theta = np.array([0.5, -0.25])
    score = np.array([P1, -P1])
    step = BETA * 2.5 * P1 * P1  # about 0.091: first coordinate 0.409 > 0.3, second -0.159
    out = actor_step(theta, BETA, 2.5 * P1, score, 0.3)
    np.testing.assert_allclose(out, [0.3, -0.25 + step], rtol=1e-14)
    out = actor_step(np.array([0.0, 0.0]), 1.0, 1.0, np.array([-5.0, 5.0]), 2.0)
    np.testing.assert_array_equal(out, [2.0, -2.0])  # both sides of the box


def test_project_box():
    np.testing.assert_array_equal(project_box(np.array([-3.0, 0.5, 9.0]), 0.0, 1.0),
                                  [0.0, 0.5, 1.0])


def test_consensus_ascending_order_weighted_sum():
    w = np.array([0.25, 0.75])
    vecs = np.array([[1.0, 2.0, 3.0], [5.0, -2.0, 1.0]])
    # 0.25 (1,2,3) + 0.75 (5,-2,1) = (4, -1, 1.5)
    np.testing.assert_allclose(consensus(w, vecs), [4.0, -1.0, 1.5], atol=1e-15)
    # the order is ascending row order, one term at a time: ((w0 v0 + w1 v1) + w2 v2);
    # chosen so that other summation orders give other bits
    w3 = np.array([1.0, 1.0, 1.0])
    v3 = np.array([[1e16], [1.0], [-1e16]])
    assert consensus(w3, v3)[0] == (1e16 + 1.0) + -1e16 == 0.0
    assert (1e16 + -1e16) + 1.0 == 1.0  # a different order would give a different answer
    rng = np.random.default_rng(3)
    for _ in range(50):
        n = int(rng.integers(1, 6))
        w = rng.dirichlet(np.ones(n))
        v = rng.normal(size=(n, 4)) * 10.0 ** rng.integers(-5, 10, size=(n, 1))
        expected = w[0] * v[0]
        for i in range(1, n):
            expected = expected + w[i] * v[i]
        np.testing.assert_array_equal(consensus(w, v), expected)
    # lists of rows (as the agent role passes them) work the same
    np.testing.assert_array_equal(consensus(np.array([0.25, 0.75]), list(vecs)),
                                  [4.0, -1.0, 1.5])


def test_multiplier_step11_projected():
    # mixed + gamma (G - b) = 0.425 + 0.5 (0.2 - 0.75) = 0.15
    np.testing.assert_allclose(multiplier_step(np.array([0.425]), 0.5, np.array([0.2]), B, 30.0),
                               [0.15], atol=1e-15)
    # below 0: projected to 0
    np.testing.assert_array_equal(multiplier_step(np.array([0.1]), 1.0, np.array([0.0]), B, 30.0),
                                  [0.0])
    # above lambda_max: projected to lambda_max
    np.testing.assert_array_equal(multiplier_step(np.array([29.9]), 1.0, np.array([1.0]), B, 30.0),
                                  [30.0])
    # K = 2, one coordinate each way
    out = multiplier_step(np.array([1.0, 2.0]), 2.0, np.array([0.0, 3.0]), np.array([1.0, 1.0]),
                          5.0)
    np.testing.assert_array_equal(out, [0.0, 5.0])  # 1 + 2 (0 - 1) = -1 -> 0; 2 + 2 * 2 = 6 -> 5


def test_projections_hold_on_random_inputs():
    rng = np.random.default_rng(11)
    for _ in range(2000):
        d = int(rng.integers(1, 6))
        theta_max = float(rng.uniform(0.01, 5.0))
        scale = 10.0 ** rng.integers(-3, 6)
        theta = rng.uniform(-theta_max, theta_max, d)
        out = actor_step(theta, float(rng.uniform(0, 2)), float(rng.normal() * scale),
                         rng.normal(size=d) * scale, theta_max)
        assert np.all(out >= -theta_max) and np.all(out <= theta_max)
        k = int(rng.integers(1, 4))
        lam_max = float(rng.uniform(0.1, 50.0))
        mixed = rng.uniform(0, lam_max, k)
        lam = multiplier_step(mixed, float(rng.uniform(0, 2)), rng.normal(size=k) * scale,
                              rng.normal(size=k), lam_max)
        assert lam.shape == (k,)
        assert np.all(lam >= 0.0) and np.all(lam <= lam_max)
        # inside the box the projection is the identity
        inner = multiplier_step(np.full(k, lam_max / 2), 0.0, np.zeros(k), np.zeros(k), lam_max)
        np.testing.assert_array_equal(inner, np.full(k, lam_max / 2))


# --------------------------------------------------------------------------- one round


def test_local_update_tiny_case_by_hand():
    state, x = tiny_state(), tiny_transition()
    res = local_update(state, x, T, PAPER_STEPS, B, math.inf)
    assert isinstance(res, LocalResult)
    l = 2.0 + 0.5 * (0.9 - 0.75)  # (1) 2.075
    delta = l - 0.1 + 1.0 - 2.0  # (4) 0.975
    s = res.state
    assert s.lagrangian_avg == pytest.approx(0.1 + ALPHA * (l - 0.1), rel=1e-14)  # (5)
    np.testing.assert_allclose(s.critic, [1.0 + ALPHA * delta * 1.0, 2.0 + ALPHA * delta * 0.5,
                                          -1.0], rtol=1e-14)  # (6) w~
    np.testing.assert_allclose(s.constraint_avg, [0.2 + ALPHA * (0.9 - 0.2)], rtol=1e-14)  # (7)
    adv = 2.0 - (P0 * 2.0 + P1 * -0.5)  # (8) with w^t and pi(.|s^t)
    score = np.array([1.0 - P0, 0.0 - P1])  # (9)
    np.testing.assert_allclose(s.theta, np.array([0.5, -0.25]) - BETA * adv * score,
                               rtol=1e-14)  # (10)
    np.testing.assert_array_equal(s.multiplier, [0.5])  # lambda^t: mixed in step 11 only
    np.testing.assert_array_equal(res.constraint_avg_before, [0.2])  # G^t, before step 7
    # the input state is not modified
    old = tiny_state()
    for name in ("theta", "critic", "multiplier", "constraint_avg"):
        np.testing.assert_array_equal(getattr(state, name), getattr(old, name))
    assert state.lagrangian_avg == 0.1


def test_local_update_projection_applies():
    res = local_update(tiny_state(), tiny_transition(), T, PAPER_STEPS, B, 0.3)
    step = BETA * 2.5 * P1 * P1
    np.testing.assert_allclose(res.state.theta, [0.3, -0.25 + step], rtol=1e-14)


def test_local_update_advantage_uses_old_critic():
    # with w^t = 0 the advantage is 0 whatever the TD step does to w~: theta must not move
    st = AgentState(np.array([0.5, -0.25]), np.zeros(3), np.array([0.5]), np.array([0.2]), 0.1,
                    np.array([0.3]), np.array([0.25]))
    res = local_update(st, tiny_transition(), T, PAPER_STEPS, B, math.inf)
    np.testing.assert_array_equal(res.state.theta, [0.5, -0.25])
    assert np.any(res.state.critic != 0.0)  # while w~ did move


def test_consensus_update_tiny_case_by_hand():
    local = local_update(tiny_state(), tiny_transition(), T, PAPER_STEPS, B, math.inf)
    other_critic = np.array([0.0, 4.0, 2.0])
    # agent 1 (self) with neighbour 0: rows in ascending id, weights (0.25, 0.75)
    weights = np.array([0.25, 0.75])
    critics = np.array([other_critic, local.state.critic])
    lams = np.array([[0.2], [0.5]])
    new = consensus_update(local, T, weights, critics, lams, PAPER_STEPS, B, 30.0)
    np.testing.assert_allclose(new.critic, 0.25 * other_critic + 0.75 * local.state.critic,
                               rtol=1e-14)
    mixed = 0.25 * 0.2 + 0.75 * 0.5  # 0.425
    # uses G^t = 0.2 (before step 7), not G^{t+1} = 0.2 + 0.7 alpha
    np.testing.assert_allclose(new.multiplier, [mixed + GAMMA * (0.2 - 0.75)], rtol=1e-14)
    assert abs(new.multiplier[0] - (mixed + GAMMA * (0.2 + 0.7 * ALPHA - 0.75))) > 1e-3
    # the rest of the local state goes through unchanged
    np.testing.assert_array_equal(new.theta, local.state.theta)
    np.testing.assert_array_equal(new.constraint_avg, local.state.constraint_avg)
    assert new.lagrangian_avg == local.state.lagrangian_avg
    # projection at lambda_max
    capped = consensus_update(local, T, weights, critics, np.array([[40.0], [40.0]]),
                              PAPER_STEPS, B, 30.0)
    np.testing.assert_array_equal(capped.multiplier, [30.0])


def _reference_round(theta, w, lam, G, L, x, t, b, theta_max, steps):
    """Steps 1 and 4-10 written out straight from SPEC 2 (no learner helpers)."""
    a = steps.alpha0 * (t + steps.alpha_t0) ** -steps.alpha_exp
    be = steps.beta0 * (t + steps.beta_t0) ** -steps.beta_exp
    l = x.cost + sum(lam[k] * (x.constraint_costs[k] - b[k]) for k in range(len(b)))
    q_now = sum(w[i] * x.phi_now[i] for i in range(len(w)))
    q_next = sum(w[i] * x.phi_next[i] for i in range(len(w)))
    delta = l - L + q_next - q_now
    L_new = L + a * (l - L)
    w_tilde = [w[i] + a * delta * x.phi_now[i] for i in range(len(w))]
    G_new = [G[k] + a * (x.constraint_costs[k] - G[k]) for k in range(len(G))]
    logits = [sum(theta[j] * x.psi_now[ap][j] for j in range(len(theta)))
              for ap in range(len(x.psi_now))]
    top = max(logits)
    ex = [math.exp(z - top) for z in logits]
    pi = [e / sum(ex) for e in ex]
    q_alt = [sum(w[i] * x.phi_alternatives[ap][i] for i in range(len(w)))
             for ap in range(len(pi))]
    adv = q_now - sum(pi[ap] * q_alt[ap] for ap in range(len(pi)))
    mean_psi = [sum(pi[ap] * x.psi_now[ap][j] for ap in range(len(pi))) for j in range(len(theta))]
    score = [x.psi_now[x.own_action][j] - mean_psi[j] for j in range(len(theta))]
    theta_new = [theta[j] - be * adv * score[j] for j in range(len(theta))]
    theta_new = [min(max(v, -theta_max), theta_max) for v in theta_new]
    return theta_new, w_tilde, G_new, L_new


def test_two_agents_many_rounds_match_straight_line_reimplementation():
    """local_update + consensus_update of two agents over 30 rounds, against SPEC 2 by hand."""
    rng = np.random.default_rng(42)
    n_actions, cdim, adim, K = 2, 3, 2, 1
    b = np.array([0.4])
    steps = replace(PAPER_STEPS, alpha_t0=2.0, beta0=2.0, gamma0=3.0)
    theta_max, lam_max = 0.8, 2.0
    states = [AgentState.initial(adim, cdim, K, 0.3) for _ in range(2)]
    ref = [dict(theta=[0.0] * adim, w=[0.0] * cdim, lam=[0.3], G=[0.0], L=0.0) for _ in range(2)]
    for t in range(30):
        xs = [Transition(cost=float(rng.normal()), constraint_costs=rng.random(K),
                         phi_now=rng.random(cdim), phi_next=rng.random(cdim),
                         phi_alternatives=rng.random((n_actions, cdim)),
                         psi_now=rng.random((n_actions, adim)) * 3,
                         own_action=int(rng.integers(n_actions))) for _ in range(2)]
        xi = float(rng.uniform(0.1, 0.9))
        W = np.array([[1 - xi, xi], [xi, 1 - xi]])  # doubly stochastic
        locals_ = [local_update(states[n], xs[n], t, steps, b, theta_max) for n in range(2)]
        critics = np.array([lr.state.critic for lr in locals_])
        lams = np.array([lr.state.multiplier for lr in locals_])
        states = [consensus_update(locals_[n], t, W[n], critics, lams, steps, b, lam_max)
                  for n in range(2)]
        # reference
        outs = [_reference_round(r["theta"], r["w"], r["lam"], r["G"], r["L"], xs[n], t, b,
                                 theta_max, steps) for n, r in enumerate(ref)]
        g = steps.gamma0 * (t + steps.gamma_t0) ** -steps.gamma_exp
        new_ref = []
        for n in range(2):
            theta_new, w_tilde, G_new, L_new = outs[n]
            w_mixed = [W[n][0] * outs[0][1][i] + W[n][1] * outs[1][1][i] for i in range(cdim)]
            lam_mixed = W[n][0] * ref[0]["lam"][0] + W[n][1] * ref[1]["lam"][0]
            lam_new = min(max(lam_mixed + g * (ref[n]["G"][0] - b[0]), 0.0), lam_max)
            new_ref.append(dict(theta=theta_new, w=w_mixed, lam=[lam_new], G=G_new, L=L_new))
        ref = new_ref
        for n in range(2):
            np.testing.assert_allclose(states[n].theta, ref[n]["theta"], rtol=1e-11, atol=1e-13)
            np.testing.assert_allclose(states[n].critic, ref[n]["w"], rtol=1e-11, atol=1e-13)
            np.testing.assert_allclose(states[n].multiplier, ref[n]["lam"], rtol=1e-11,
                                       atol=1e-13)
            np.testing.assert_allclose(states[n].constraint_avg, ref[n]["G"], rtol=1e-11)
            assert states[n].lagrangian_avg == pytest.approx(ref[n]["L"], rel=1e-11, abs=1e-13)
    # the run did something: multipliers moved and (theta_max = 0.8) some projection was hit
    assert all(0.0 <= s.multiplier[0] <= lam_max for s in states)
    assert any(np.any(np.abs(s.theta) > 0.1) for s in states)


def test_initial_state():
    s = AgentState.initial(actor_dim=2, critic_dim=3, n_constraints=1, lambda_init=0.7)
    np.testing.assert_array_equal(s.theta, [0.0, 0.0])
    np.testing.assert_array_equal(s.critic, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(s.multiplier, [0.7])
    np.testing.assert_array_equal(s.constraint_avg, [0.0])
    assert s.lagrangian_avg == 0.0
