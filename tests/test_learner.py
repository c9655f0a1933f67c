"""Tests of agent/rule.py, agent/policy.py and agent/learner.py: every update rule of SPEC
section 2 against hand arithmetic.

The tiny case used throughout, one agent (N = 1, the leading axis of every array): 2 actions,
critic_dim 3, actor_dim 2, K = 1, round t = 3 with the paper step sizes, so alpha = 4^-0.6,
beta = 4^-0.75, gamma = 4^-0.9. The rule is array code over a leading agent axis; each hand case
is also run inside a batch of three agents, whose row must equal the N = 1 call bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import fields, replace

import numpy as np
import pytest

from agent.dual import DualRule
from agent.learner import Learner, Shared
from agent.policy import LinearSoftmax, MlpSoftmax, policy_from_config
from agent.rule import (
    State,
    StepSizes,
    Transitions,
    consensus_update,
    local_update,
    mix,
    sample,
    shared,
)

from runtime.config import Config

PAPER_STEPS = StepSizes.from_config(Config())  # the paper's schedule (SPEC 2)
T = 3
ALPHA = 4.0 ** -0.6
BETA = 4.0 ** -0.75
GAMMA = 4.0 ** -0.9
B = np.array([0.75])
LIN = LinearSoftmax(2)
PAPER = DualRule("paper", 30.0)


def one_state(theta=(0.5, -0.25), critic=(1.0, 2.0, -1.0), lam=(0.5,), G=(0.2,), L=0.1,
              y=(0.3,), y_prev=(0.25,), z=None) -> State:
    """One agent's state (N = 1) from its 1-D rows; the filtered tracker z is y unless given."""
    row = lambda v: np.array(v, dtype=float)[None]  # noqa: E731
    return State(row(theta), row(critic), row(lam), row(G), np.array([float(L)]), row(y),
                 row(y_prev), row(y if z is None else z))


def one_transition(cost=2.0, g=(0.9,), alts=((1.0, 0.5, 0.0), (0.5, 0.0, 1.0)),
                   phi_next=(0.0, 1.0, 1.0), psi=((1.0, 0.0), (0.0, 1.0)), own=0) -> Transitions:
    """One agent's transition (N = 1) from its per-agent arrays."""
    return Transitions(np.array([float(cost)]), np.array(g, dtype=float)[None],
                       np.array(alts, dtype=float)[None], np.array(phi_next, dtype=float)[None],
                       np.array(psi, dtype=float)[None], np.array([own]))


def tiny_state() -> State:
    return one_state()


def tiny_transition() -> Transitions:
    # phi(s^t, (0, a_-n)) = phi(s^t, a^t) = (1, 0.5, 0): Q = 1 + 1 + 0 = 2 (the action taken)
    # phi(s^t, (1, a_-n)) = (0.5, 0, 1): Q = 0.5 - 1 = -0.5
    # phi(s^{t+1}, a^{t+1}) = (0, 1, 1): Q = 0 + 2 - 1 = 1
    # psi the identity: logits theta . psi = (0.5, -0.25)
    return one_transition()


# pi(.|s^t) for theta = (0.5, -0.25) and the identity psi: logits 0.5 and -0.25
P0 = math.exp(0.5) / (math.exp(0.5) + math.exp(-0.25))
P1 = math.exp(-0.25) / (math.exp(0.5) + math.exp(-0.25))


def constant_steps(alpha=None, beta=None, gamma=None) -> StepSizes:
    """The paper's schedule with the given step sizes held constant (exponent 0)."""
    s = PAPER_STEPS
    if alpha is not None:
        s = replace(s, alpha0=alpha, alpha_exp=0.0)
    if beta is not None:
        s = replace(s, beta0=beta, beta_exp=0.0)
    if gamma is not None:
        s = replace(s, gamma0=gamma, gamma_exp=0.0)
    return s


# --------------------------------------------------------------------------- batches of agents


def stack(items):
    """N = 1 States (or Transitions) into one batch, rows in order."""
    cls = type(items[0])
    return cls(*(np.concatenate([getattr(i, f.name) for i in items]) for f in fields(cls)))


def row_of(batch, n):
    """Row n of a batched State (or Transitions), as an N = 1 one."""
    cls = type(batch)
    return cls(*(getattr(batch, f.name)[n:n + 1] for f in fields(cls)))


def unbatched(state: State) -> State:
    """An N = 1 State without its agent axis: as an agent process's Learner holds it."""
    return State(*(getattr(state, f.name)[0] for f in fields(State)))


def assert_same(a, b):
    """Two States (or Transitions) hold the same bits in every field."""
    for f in fields(type(a)):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.shape == y.shape and np.array_equal(x, y), f.name


def companion(state: State, x: Transitions, rng) -> tuple[State, Transitions]:
    """Another agent of the same dimensions, at random, to batch a hand case with."""
    n_actions, dc = x.phi_alternatives.shape[1:]
    da, k = x.psi_now.shape[2], state.multiplier.shape[1]
    p = state.theta.shape[1]
    s = one_state(rng.normal(size=p), rng.normal(size=dc), rng.uniform(0, 2, k),
                  rng.random(k), rng.normal(), rng.random(k), rng.random(k))
    c = one_transition(rng.normal(), rng.random(k), rng.random((n_actions, dc)),
                       rng.random(dc), rng.normal(size=(n_actions, da)),
                       int(rng.integers(n_actions)))
    return s, c


def local_in_batch(state, x, t, steps, b, theta_max, policy=LIN, dual=None, seed=0):
    """local_update of one agent (N = 1), checked against the same agent as row 1 of three:
    the batched call's row 1 must be the N = 1 call, bit for bit (rows are independent)."""
    new, before = local_update(state, x, t, steps, b, theta_max, policy, dual)
    rng = np.random.default_rng(seed)
    (s0, x0), (s2, x2) = companion(state, x, rng), companion(state, x, rng)
    many, before_many = local_update(stack([s0, state, s2]), stack([x0, x, x2]), t, steps, b,
                                     theta_max, policy, dual)
    assert_same(row_of(many, 1), new)
    assert np.array_equal(before_many[1:2], before)
    for n, (s, xx) in ((0, (s0, x0)), (2, (s2, x2))):
        alone, _ = local_update(s, xx, t, steps, b, theta_max, policy, dual)
        assert_same(row_of(many, n), alone)
    return new, before


# --------------------------------------------------------------------------- step sizes


def test_step_sizes_paper_values():
    """alpha_t, beta_t, gamma_t of the paper's schedule at t = 0, 3, 99, and their order."""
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
    """Scale, exponent and offset of each schedule are all used."""
    s = replace(PAPER_STEPS, alpha0=2.0, alpha_exp=0.5, alpha_t0=100.0,
                beta0=3.0, beta_exp=2 / 3, beta_t0=20.0,
                gamma0=0.5, gamma_exp=0.75, gamma_t0=37.0)
    a, b, g = s.at(44)
    assert a == pytest.approx(2.0 / 12.0, rel=1e-14)  # 2 * 144^-0.5
    assert b == pytest.approx(3.0 / 16.0, rel=1e-12)  # 3 * 64^(-2/3)
    assert g == pytest.approx(0.5 / 27.0, rel=1e-12)  # 0.5 * 81^-0.75


# --------------------------------------------------------------------------- linear policy


def pi_of(policy, theta, psi):
    """pi of one agent: theta (P,), psi (A, d) -> (A,)."""
    return policy.forward(np.asarray(theta, dtype=float)[None], np.asarray(psi, dtype=float)[None]
                          )[0][0]


def test_softmax_policy_values_and_normalisation():
    """pi(a|s) proportional to exp(theta . psi(s, a)), by hand; a distribution on random input."""
    theta = np.array([0.5, -0.25])
    np.testing.assert_allclose(pi_of(LIN, theta, np.eye(2)), [P0, P1], rtol=1e-14)
    # three actions, non-identity features: logits 0.5*1 - 0.25*2 = 0, 0.5*3 + 0 = 1.5, -0.25
    psi3 = np.array([[1.0, 2.0], [3.0, 0.0], [0.0, 1.0]])
    e = [math.exp(0.0), math.exp(1.5), math.exp(-0.25)]
    np.testing.assert_allclose(pi_of(LIN, theta, psi3), np.array(e) / sum(e), rtol=1e-14)
    rng = np.random.default_rng(1)
    lin4 = LinearSoftmax(4)
    for _ in range(200):
        pi = pi_of(lin4, rng.normal(size=4) * 10, rng.random((7, 4)))
        assert pi.shape == (7,)
        assert np.all(pi >= 0)
        assert abs(pi.sum() - 1.0) < 1e-12


def test_softmax_policy_rows_are_independent():
    """forward of three agents at once: row n is agent n's own forward, bit for bit."""
    rng = np.random.default_rng(4)
    lin4 = LinearSoftmax(4)
    theta, psi = rng.normal(size=(3, 4)) * 3, rng.random((3, 7, 4))
    pi, _ = lin4.forward(theta, psi)
    assert pi.shape == (3, 7)
    for n in range(3):
        assert np.array_equal(pi[n], lin4.forward(theta[n:n + 1], psi[n:n + 1])[0][0])


def test_softmax_policy_stable_with_huge_logits():
    """The largest logit is subtracted first: no overflow, and a common shift changes nothing."""
    lin1 = LinearSoftmax(1)
    psi = np.array([[1.0], [2.0], [3.0]])
    pi = pi_of(lin1, [1000.0], psi)  # exp(3000) would overflow
    assert np.all(np.isfinite(pi))
    np.testing.assert_array_equal(pi, [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(pi_of(lin1, [-1e300], psi), [1.0, 0.0, 0.0])
    # a shift of every logit by 1e5 changes nothing
    psi2 = np.array([[1.0, 0.3], [1.0, -0.2], [1.0, 0.0]])
    np.testing.assert_allclose(pi_of(LIN, [1e5, 1.0], psi2), pi_of(LIN, [0.0, 1.0], psi2),
                               rtol=1e-9)


def test_policy_table_rows():
    """tables: pi of every state, by hand for two states; rows of a batch are the agents'."""
    theta = np.array([[0.5, -0.25]])
    table = np.stack([np.eye(2), np.array([[0.0, 1.0], [1.0, 0.0]])])[None]  # (1, S, A, d)
    out = LIN.tables(theta, table)
    assert out.shape == (1, 2, 2)
    np.testing.assert_allclose(out[0], [[P0, P1], [P1, P0]], rtol=1e-14)
    rng = np.random.default_rng(6)
    thetas, tables = rng.normal(size=(3, 2)), rng.normal(size=(3, 4, 5, 2))
    many = LIN.tables(thetas, tables)
    for n in range(3):
        assert np.array_equal(many[n], LIN.tables(thetas[n:n + 1], tables[n:n + 1])[0])
        for s in range(4):  # each state's row is forward at that state
            np.testing.assert_allclose(many[n, s], pi_of(LIN, thetas[n], tables[n, s]),
                                       rtol=1e-13, atol=0)


# --------------------------------------------------------------------------- a tiny game


class TinyGame:
    """What a Learner reads of a game: dimensions, b, and psi_n(s, .) of each state (the same
    for every agent)."""

    def __init__(self, psis, critic_dim=3, b=(0.75,)):
        self.psis = [np.asarray(p, dtype=float) for p in psis]
        self.n_states = len(self.psis)
        self.n_actions, self.actor_dim = self.psis[0].shape
        self.critic_dim = critic_dim
        self.b = np.array(b, dtype=float)
        self.n_constraints = len(self.b)

    def actor_features(self, agent_id, s):
        return self.psis[s]


def learner_at(theta, psis, cfg=None, agent_id=0) -> Learner:
    """A linear-softmax Learner of TinyGame(psis) whose theta is ``theta``."""
    game = TinyGame(psis)
    cfg = Config() if cfg is None else cfg
    state = State.initial(np.asarray(theta, dtype=float), game.critic_dim,
                          game.n_constraints, cfg.lambda_init)
    return Learner(agent_id, cfg, game, state)


def test_learner_policy_table_by_hand():
    """Learner.policy_table: pi of every state of the game, (S, A)."""
    learner = learner_at([0.5, -0.25], [np.eye(2), [[0.0, 1.0], [1.0, 0.0]]])
    np.testing.assert_allclose(learner.policy_table(), [[P0, P1], [P1, P0]], rtol=1e-14)


# --------------------------------------------------------------------------- sampling


class FixedUniform:
    """A stand-in generator whose one uniform is chosen by the test."""

    def __init__(self, u):
        self.u = u
        self.calls = 0

    def random(self):
        self.calls += 1
        return self.u


def draw(pi, u) -> int:
    """sample of one agent (N = 1) from the uniform u."""
    out = sample(np.asarray(pi, dtype=float)[None], np.array([u]))
    assert out.shape == (1,) and np.issubdtype(out.dtype, np.integer)
    return int(out[0])


def test_sample_is_inverse_cdf_of_one_uniform():
    """a = the number of cumulative probabilities <= u sum(pi), capped at A - 1."""
    pi = np.array([0.0, 0.5, 0.5])  # cumsum 0, 0.5, 1
    for u, expected in [(0.0, 1), (0.3, 1), (0.4999, 1), (0.5, 2), (0.75, 2),
                        (0.9999999999999999, 2), (1.0, 2)]:
        assert draw(pi, u) == expected, u
    # an unnormalised vector is scaled by its sum: [1, 1, 2] / 4 -> cumsum 0.25, 0.5, 1
    for u, expected in [(0.1, 0), (0.26, 1), (0.49, 1), (0.51, 2)]:
        assert draw([1.0, 1.0, 2.0], u) == expected
    # one agent per row, each with its own uniform
    pis = np.array([[0.0, 0.5, 0.5], [1.0, 1.0, 2.0], [0.2, 0.8, 0.0]])
    us = np.array([0.3, 0.51, 0.1])
    np.testing.assert_array_equal(sample(pis, us), [1, 2, 0])
    assert [draw(pis[n], us[n]) for n in range(3)] == [1, 2, 0]


def test_learner_act_draws_from_one_uniform():
    """Learner.act: one call of rng.random() per draw, the inverse CDF of pi(.|s), an int."""
    learner = learner_at([0.0, 0.0], [[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])  # uniform over 3
    for u, expected in [(0.2, 0), (0.5, 1), (0.9, 2)]:  # cumsum 1/3, 2/3, 1
        rng = FixedUniform(u)
        a = learner.act(0, rng)
        assert a == expected and isinstance(a, int), u
        assert rng.calls == 1


def test_sample_frequencies_match_pi():
    """20000 draws, one uniform each: the frequencies are pi's, a zero is never drawn; and the
    batched draw of 20000 rows is the 20000 one-row draws."""
    pi = np.array([0.1, 0.2, 0.0, 0.7])
    draws = sample(np.tile(pi, (20000, 1)), np.random.default_rng(2024).random(20000))
    freq = np.bincount(draws, minlength=4) / len(draws)
    assert freq[2] == 0.0  # a zero-probability action is never drawn
    np.testing.assert_allclose(freq, pi, atol=0.015)  # ~4.5 standard deviations for p = 0.7
    rng = np.random.default_rng(2024)
    assert np.array_equal(draws, [draw(pi, rng.random()) for _ in range(20000)])


def test_learner_act_deterministic_per_seed_and_one_uniform_per_draw():
    """The same generator state gives the same draws; each draw takes exactly one uniform."""
    psi = np.random.default_rng(0).random((10, 2))
    learner = learner_at([0.3, -0.7], [psi])
    a = [learner.act(0, np.random.default_rng(7)) for _ in range(3)]
    assert len(set(a)) == 1
    r1, r2 = np.random.default_rng(7), np.random.default_rng(7)
    s1 = [learner.act(0, r1) for _ in range(500)]
    s2 = [learner.act(0, r2) for _ in range(500)]
    assert s1 == s2
    r3 = np.random.default_rng(8)
    assert [learner.act(0, r3) for _ in range(500)] != s1
    # exactly one uniform consumed per draw: the generators stay in step with a plain one
    ref = np.random.default_rng(7)
    ref.random(500)
    assert r1.random() == ref.random()
    # and the draws are sample's inverse CDF of those uniforms
    pi = pi_of(LIN, [0.3, -0.7], psi)
    assert s1 == [draw(pi, u) for u in np.random.default_rng(7).random(500)]


# --------------------------------------------------------------------------- score (step 9)


def score_of(policy, theta, psi, a):
    """grad log pi(a|s) of one agent: theta (P,), psi (A, d) -> (P,)."""
    theta, psi = np.asarray(theta, dtype=float)[None], np.asarray(psi, dtype=float)[None]
    pi, cache = policy.forward(theta, psi)
    return policy.score(theta, psi, pi, cache, np.array([a]))[0]


def fd_log_pi(policy, theta, psi, a, h=1e-6):
    """Central differences of log pi(a|s) in every coordinate of theta."""
    out = np.empty(len(theta))
    for i, e in enumerate(np.eye(len(theta))):
        out[i] = (math.log(pi_of(policy, theta + h * e, psi)[a])
                  - math.log(pi_of(policy, theta - h * e, psi)[a])) / (2 * h)
    return out


def test_log_policy_gradient_by_hand_and_by_finite_differences():
    """Step 9 for the linear softmax: psi(s, a) - E_pi psi, by hand and by differences."""
    # psi(s,0) - (P0 * (1,0) + P1 * (0,1)) = (1 - P0, -P1) = (P1, -P1)
    np.testing.assert_allclose(score_of(LIN, [0.5, -0.25], np.eye(2), 0), [P1, -P1], rtol=1e-14)
    np.testing.assert_allclose(score_of(LIN, [0.5, -0.25], np.eye(2), 1), [-P0, P0], rtol=1e-14)
    rng = np.random.default_rng(5)
    lin3 = LinearSoftmax(3)
    for _ in range(20):
        theta, psi = rng.normal(size=3), rng.random((4, 3))
        a = int(rng.integers(4))
        np.testing.assert_allclose(score_of(lin3, theta, psi, a), fd_log_pi(lin3, theta, psi, a),
                                   atol=1e-8)


@pytest.mark.parametrize("policy", [LinearSoftmax(3), MlpSoftmax(3, 4, 1.0)],
                         ids=["linear", "mlp"])
def test_score_rows_are_independent(policy):
    """score of three agents at once, each at its own action: row n is agent n's own call."""
    rng = np.random.default_rng(9)
    theta, psi = rng.normal(size=(3, policy.n_params)), rng.normal(size=(3, 5, 3))
    own = np.array([4, 0, 2])
    pi, cache = policy.forward(theta, psi)
    g = policy.score(theta, psi, pi, cache, own)
    assert g.shape == (3, policy.n_params)
    for n in range(3):
        assert np.array_equal(g[n], score_of(policy, theta[n], psi[n], own[n]))


# --------------------------------------------------------------------------- the MLP policy


MLP = MlpSoftmax(3, 4, 1.0)  # theta = (W 4x3, c 4, u 4): 20 parameters


def test_mlp_score_matches_finite_differences():
    """The MLP's analytic grad log pi (through W, c and u) against central differences."""
    assert MLP.n_params == 4 * (3 + 2)
    rng = np.random.default_rng(12)
    for _ in range(10):
        theta, psi = rng.normal(size=MLP.n_params), rng.normal(size=(5, 3))
        a = int(rng.integers(5))
        np.testing.assert_allclose(score_of(MLP, theta, psi, a), fd_log_pi(MLP, theta, psi, a),
                                   rtol=0, atol=1e-7)


def test_mlp_forward_by_hand():
    """z(s, a) = u . tanh(W psi(s, a) + c), pi proportional to exp z: one hidden unit, by hand."""
    mlp = MlpSoftmax(2, 1, 1.0)
    theta = np.array([0.5, -1.0, 0.25, 2.0])  # W = (0.5, -1), c = 0.25, u = 2
    psi = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    z = [2.0 * math.tanh(0.75), 2.0 * math.tanh(-0.75), 2.0 * math.tanh(-0.25)]
    e = [math.exp(v) for v in z]
    np.testing.assert_allclose(pi_of(mlp, theta, psi), np.array(e) / sum(e), rtol=1e-14)


def test_mlp_tables_rows_are_forward_at_each_state():
    """tables(theta, actor_table)[n, s] is forward of agent n at state s."""
    rng = np.random.default_rng(13)
    thetas, tables = rng.normal(size=(2, MLP.n_params)), rng.normal(size=(2, 4, 5, 3))
    out = MLP.tables(thetas, tables)
    assert out.shape == (2, 4, 5)
    np.testing.assert_allclose(out.sum(axis=2), 1.0, rtol=1e-14)
    for n in range(2):
        assert np.array_equal(out[n], MLP.tables(thetas[n:n + 1], tables[n:n + 1])[0])
        for s in range(4):
            np.testing.assert_allclose(out[n, s], pi_of(MLP, thetas[n], tables[n, s]),
                                       rtol=1e-13, atol=0)


def test_mlp_initial_is_uniform_seeded_per_agent_and_breaks_symmetry():
    """initial(): c = u = 0, so pi is exactly uniform; W is LeCun normal, its own stream per
    (agent id, seed); grad_u log pi is not zero there while grad_W and grad_c are."""
    h, d = MLP.hidden, MLP.actor_dim
    theta = MLP.initial([0, 1, 2], 5)
    assert theta.shape == (3, MLP.n_params)
    np.testing.assert_array_equal(theta[:, h * d:], 0.0)  # c and u
    assert np.all(theta[:, :h * d] != 0.0)
    psi = np.random.default_rng(0).normal(size=(3, 6, d))
    pi, cache = MLP.forward(theta, psi)
    np.testing.assert_array_equal(pi, np.full((3, 6), 1 / 6))
    for i in range(3):
        for j in range(i):
            assert not np.array_equal(theta[i], theta[j])  # a different W per agent
    assert np.array_equal(MLP.initial([1], 5)[0], theta[1])  # the same for the same (id, seed)
    assert np.array_equal(MLP.initial([2, 0], 5), theta[[2, 0]])
    assert not np.array_equal(MLP.initial([1], 6)[0], theta[1])
    g = MLP.score(theta, psi, pi, cache, np.array([0, 3, 5]))
    np.testing.assert_array_equal(g[:, :h * (d + 1)], 0.0)  # u = 0: nothing reaches W or c
    assert np.all(np.any(g[:, h * (d + 1):] != 0.0, axis=1))
    big = MlpSoftmax(8, 64, 2.0).initial([3], 0)[0, :64 * 8]
    assert big.std() == pytest.approx(2.0 / math.sqrt(8), rel=0.15)  # std mlp_init / sqrt(d)
    np.testing.assert_array_equal(LIN.initial([0, 4], 5), 0.0)  # the linear one starts at 0


def test_policy_from_config_and_the_learner_start():
    """policy_from_config picks the parameterization; a Learner starts at its initial()."""
    assert isinstance(policy_from_config(Config(), 2), LinearSoftmax)
    cfg = replace(Config(), policy="mlp_softmax", mlp_hidden=5, mlp_init=0.5, seed=3)
    p = policy_from_config(cfg, 2)
    assert isinstance(p, MlpSoftmax) and (p.hidden, p.init_scale, p.n_params) == (5, 0.5, 20)
    learner = Learner(4, cfg, TinyGame([np.eye(2), np.ones((2, 2))]))
    assert np.array_equal(learner.state.theta, p.initial([4], 3)[0])
    np.testing.assert_array_equal(learner.policy_table(), 0.5)  # uniform at the start


def test_local_update_with_the_mlp_keeps_every_parameter_in_the_box():
    """P_Theta for the MLP: every parameter of W, c and u clipped to [-theta_max, theta_max],
    coordinate by coordinate, round after round, with steps large enough to hit the box."""
    rng = np.random.default_rng(14)
    n, A, d, dc, K = 3, 4, 3, 5, 1
    theta_max = 0.2
    steps = constant_steps(alpha=0.5, beta=3.0)
    state = State.initial(MLP.initial(range(n), 1), dc, K, 0.5)
    hit = 0
    for t in range(40):
        x = Transitions(rng.normal(size=n) * 5, rng.random((n, K)), rng.normal(size=(n, A, dc)),
                        rng.normal(size=(n, dc)), rng.normal(size=(n, A, d)),
                        rng.integers(A, size=n))
        free, _ = local_update(state, x, t, steps, B, math.inf, MLP)
        state, _ = local_update(state, x, t, steps, B, theta_max, MLP)
        assert np.all(np.abs(state.theta) <= theta_max)
        assert np.array_equal(state.theta, np.clip(free.theta, -theta_max, theta_max))
        hit += int(np.sum(np.abs(free.theta) > theta_max))
    assert hit > 0  # the box was hit
    assert np.any(np.abs(state.theta[:, -MLP.hidden:]) == theta_max)  # u too


# --------------------------------------------------------------------------- step 1


def test_lagrangian_cost_step1():
    """l = c + lambda . (g - b), read off L^{t+1} = L^t + alpha (l - L^t) with alpha_0 = 1."""
    # 2 + 0.5 * (0.9 - 0.75) = 2.075
    new, _ = local_in_batch(tiny_state(), tiny_transition(), 0, PAPER_STEPS, B, math.inf)
    assert new.lagrangian_avg[0] == pytest.approx(2.075, abs=1e-15)
    # K = 2: -1 + 2 * (0.1 - 0.5) + 3 * (1.0 - 0.25) = -1 - 0.8 + 2.25 = 0.45
    st = one_state(lam=(2.0, 3.0), G=(0.0, 0.0), L=0.0, y=(0.0, 0.0), y_prev=(0.0, 0.0))
    new, _ = local_in_batch(st, one_transition(cost=-1.0, g=(0.1, 1.0)), 0, PAPER_STEPS,
                            np.array([0.5, 0.25]), math.inf)
    assert new.lagrangian_avg[0] == pytest.approx(0.45, abs=1e-15)
    # lambda = 0: the plain cost
    new, _ = local_in_batch(one_state(lam=(0.0,), L=0.0), one_transition(cost=-3.5, g=(9.0,)),
                            0, PAPER_STEPS, B, math.inf)
    assert new.lagrangian_avg[0] == -3.5


# --------------------------------------------------------------------------- steps 4-7


def test_td_error_step4():
    """delta = l - L + Q(s', a'; w) - Q(s, a; w), read off w~ = w + alpha delta phi(s, a)."""
    # 2.075 - 0.1 + 1 - 2 = 0.975, phi(s, a) = (1, 0.5, 0)
    new, _ = local_in_batch(tiny_state(), tiny_transition(), T, PAPER_STEPS, B, math.inf)
    delta = (new.critic[0, 0] - 1.0) / ALPHA
    assert delta == pytest.approx(0.975, abs=1e-14)
    np.testing.assert_allclose(new.critic, [[1.0 + ALPHA * 0.975, 2.0 + ALPHA * 0.975 * 0.5,
                                             -1.0]], rtol=1e-14)
    # everything zero: delta = 0, w~ = w
    zero = one_state(critic=(0.0, 0.0, 0.0), lam=(0.0,), L=0.0)
    new, _ = local_in_batch(zero, one_transition(cost=0.0), T, PAPER_STEPS, B, math.inf)
    np.testing.assert_array_equal(new.critic, [[0.0, 0.0, 0.0]])
    # l = 1, L = 3, Q' = -2, Q = 0.5: delta = 1 - 3 - 2 - 0.5 = -4.5; alpha = 1, phi = (0.5, 0, 0)
    st = one_state(critic=(1.0, 0.0, 0.0), lam=(0.0,), L=3.0)
    x = one_transition(cost=1.0, alts=((0.5, 0.0, 0.0), (7.0, 7.0, 7.0)),
                       phi_next=(-2.0, 0.0, 0.0))
    new, _ = local_in_batch(st, x, 0, PAPER_STEPS, B, math.inf)
    np.testing.assert_allclose(new.critic, [[1.0 - 4.5 * 0.5, 0.0, 0.0]], atol=1e-15)


def test_running_average_steps5_and_7():
    """L and G move by x + alpha (target - x); alpha = 1 replaces x, alpha = 0 keeps it."""
    # L: 0.1 + 0.25 * (2.075 - 0.1) = 0.59375
    new, _ = local_in_batch(tiny_state(), tiny_transition(), T, constant_steps(alpha=0.25), B,
                            math.inf)
    assert new.lagrangian_avg[0] == pytest.approx(0.59375, abs=1e-15)
    # G (K = 2): (0.2, -1) + 0.5 ((0.9, 1.0) - (0.2, -1)) = (0.55, 0)
    st = one_state(lam=(0.0, 0.0), G=(0.2, -1.0), y=(0.0, 0.0), y_prev=(0.0, 0.0))
    x = one_transition(g=(0.9, 1.0))
    b2 = np.array([0.5, 0.5])
    new, before = local_in_batch(st, x, T, constant_steps(alpha=0.5), b2, math.inf)
    np.testing.assert_allclose(new.constraint_avg, [[0.55, 0.0]], atol=1e-15)
    np.testing.assert_array_equal(before, [[0.2, -1.0]])  # G^t, for step 11
    st = one_state(L=3.0, G=(3.0,), lam=(0.0,))
    x = one_transition(cost=7.0, g=(7.0,))
    new, _ = local_in_batch(st, x, T, constant_steps(alpha=1.0), B, math.inf)
    assert new.lagrangian_avg[0] == 7.0 and new.constraint_avg[0, 0] == 7.0
    new, _ = local_in_batch(st, x, T, constant_steps(alpha=0.0), B, math.inf)
    assert new.lagrangian_avg[0] == 3.0 and new.constraint_avg[0, 0] == 3.0


def test_critic_step6():
    """w~ = w + alpha delta phi(s^t, a^t): (1, 2, -1) + 0.5 * 0.975 * (1, 0.5, 0)."""
    state = tiny_state()
    new, _ = local_in_batch(state, tiny_transition(), T, constant_steps(alpha=0.5), B, math.inf)
    np.testing.assert_allclose(new.critic, [[1.4875, 2.24375, -1.0]], atol=1e-15)
    np.testing.assert_array_equal(state.critic, [[1.0, 2.0, -1.0]])  # input untouched
    # phi(s^t, a^t) is the row of the action taken: with a^t = 1, (0.5, 0, 1) and
    # delta = 2.075 - 0.1 + 1 - (-0.5) = 3.475
    new, _ = local_in_batch(state, one_transition(own=1), T, constant_steps(alpha=0.5), B,
                            math.inf)
    np.testing.assert_allclose(new.critic, [[1.0 + 0.5 * 3.475 * 0.5, 2.0,
                                             -1.0 + 0.5 * 3.475]], atol=1e-15)


# --------------------------------------------------------------------------- steps 8 and 10


def test_advantage_step8():
    """A = Q(s, a; w) - sum_a' pi(a') Q(s, (a', a_-n); w), read off theta' = theta - A score
    (beta = 1)."""
    steps = constant_steps(beta=1.0)
    # Q alternatives (2, -0.5), a^t = 0: A = 2 - (P0 * 2 + P1 * (-0.5)) = 2.5 * P1;
    # score (P1, -P1)
    new, _ = local_in_batch(tiny_state(), tiny_transition(), T, steps, B, math.inf)
    adv = (0.5 - new.theta[0, 0]) / P1
    assert adv == pytest.approx(2.5 * P1, rel=1e-13)
    np.testing.assert_allclose(new.theta, [[0.5 - 2.5 * P1 * P1, -0.25 + 2.5 * P1 * P1]],
                               rtol=1e-14)
    # pi deterministic on the other action (logits -1000, 1000: pi = (0, 1)): A = 2 + 0.5 = 2.5,
    # score psi(0) - psi(1) = (1, -1)
    new, _ = local_in_batch(one_state(theta=(-1e3, 1e3)), tiny_transition(), T, steps, B,
                            math.inf)
    np.testing.assert_array_equal(new.theta, [[-1002.5, 1002.5]])
    # pi deterministic on the action taken: A = 0 (and score 0): theta stays
    new, _ = local_in_batch(one_state(theta=(1e3, -1e3)), tiny_transition(), T, steps, B,
                            math.inf)
    np.testing.assert_array_equal(new.theta, [[1e3, -1e3]])
    # equal Q of both alternatives: A = 0 while the score is not: theta stays
    x = one_transition(alts=((1.0, 0.5, 0.0), (0.0, 1.0, 0.0)))  # Q = 2 and 2
    new, _ = local_in_batch(tiny_state(), x, T, steps, B, math.inf)
    np.testing.assert_array_equal(new.theta, [[0.5, -0.25]])


def test_actor_step10_without_projection():
    """theta - beta A score, no projection when theta_max is inf (huge values pass through)."""
    # theta - beta A score = (0.5 - beta 2.5 P1^2, -0.25 + beta 2.5 P1^2)
    step = BETA * 2.5 * P1 * P1
    new, _ = local_in_batch(tiny_state(), tiny_transition(), T, PAPER_STEPS, B, math.inf)
    np.testing.assert_allclose(new.theta, [[0.5 - step, -0.25 + step]], rtol=1e-14)
    # theta (1e6, -1e6): pi = (1, 0); a^t = 1, Q alternatives (0, 1): A = 1, score (-1, 1)
    st = one_state(theta=(1e6, -1e6), critic=(0.0, 1.0, 0.0))
    x = one_transition(alts=((0.0, 0.0, 0.0), (0.0, 1.0, 0.0)), own=1)
    new, _ = local_in_batch(st, x, T, constant_steps(beta=1.0), B, math.inf)
    np.testing.assert_array_equal(new.theta, [[1e6 + 1.0, -1e6 - 1.0]])


def test_actor_step10_with_projection():
    """P_Theta clips every coordinate to [-theta_max, theta_max], on both sides of the box."""
    step = BETA * 2.5 * P1 * P1  # about 0.091: first coordinate 0.409 > 0.3, second -0.159
    new, _ = local_in_batch(tiny_state(), tiny_transition(), T, PAPER_STEPS, B, 0.3)
    np.testing.assert_allclose(new.theta, [[0.3, -0.25 + step]], rtol=1e-14)
    # theta 0, psi 5 I: pi = (0.5, 0.5), score (2.5, -2.5); Q alternatives (0, 4): A = -2;
    # theta - A score = (5, -5) -> (2, -2)
    st = one_state(theta=(0.0, 0.0), critic=(0.0, 1.0, 0.0))
    x = one_transition(alts=((0.0, 0.0, 0.0), (0.0, 4.0, 0.0)), psi=((5.0, 0.0), (0.0, 5.0)))
    new, _ = local_in_batch(st, x, T, constant_steps(beta=1.0), B, 2.0)
    np.testing.assert_array_equal(new.theta, [[2.0, -2.0]])
    new, _ = local_in_batch(st, x, T, constant_steps(beta=1.0), B, math.inf)
    np.testing.assert_array_equal(new.theta, [[5.0, -5.0]])


# --------------------------------------------------------------------------- mixing (step 11)


def one_at_a_time(weights, vectors):
    """((w0 v0 + w1 v1) + w2 v2) + ...: the order mix must keep."""
    total = weights[0] * vectors[0]
    for i in range(1, len(weights)):
        total = total + weights[i] * vectors[i]
    return total


def test_mix_ascending_order_weighted_sum():
    """Row n is sum_j xi_nj v_j, by hand; accumulated in ascending j one term at a time, so
    that every engine and transport gives the same bits; rows of a batch are independent."""
    vecs = np.array([[1.0, 2.0, 3.0], [5.0, -2.0, 1.0]])
    # 0.25 (1,2,3) + 0.75 (5,-2,1) = (4, -1, 1.5)
    np.testing.assert_allclose(mix(np.array([[0.25, 0.75]]), vecs), [[4.0, -1.0, 1.5]],
                               atol=1e-15)
    # the order is ascending row order, one term at a time: ((w0 v0 + w1 v1) + w2 v2);
    # chosen so that other summation orders give other bits
    v3 = np.array([[1e16], [1.0], [-1e16]])
    assert mix(np.ones((1, 3)), v3)[0, 0] == (1e16 + 1.0) + -1e16 == 0.0
    assert (1e16 + -1e16) + 1.0 == 1.0  # a different order would give a different answer
    rng = np.random.default_rng(3)
    for _ in range(200):
        m, d = int(rng.integers(1, 13)), int(rng.integers(2, 7))
        w = rng.dirichlet(np.ones(m))
        v = rng.normal(size=(m, d)) * 10.0 ** rng.integers(-5, 10, size=(m, 1))
        np.testing.assert_array_equal(mix(w[None], v)[0], one_at_a_time(w, v))
        # three agents mixing the same vectors with their own weights
        W = rng.dirichlet(np.ones(m), size=3)
        out = mix(W, v)
        for n in range(3):
            np.testing.assert_array_equal(out[n], one_at_a_time(W[n], v))
            np.testing.assert_array_equal(out[n], mix(W[n:n + 1], v)[0])
    # a zero weight (a non-neighbour) adds an exact zero
    v = rng.normal(size=(4, 3))
    w = np.array([0.5, 0.0, 0.25, 0.25])
    np.testing.assert_array_equal(mix(w[None], v)[0],
                                  one_at_a_time(w[[0, 2, 3]], v[[0, 2, 3]]))


@pytest.mark.parametrize("layout", ["one_column", "column_major"])
def test_mix_ascending_order_whatever_the_layout(layout):
    """The docstring's promise for any (M, D) array: ascending j, one term at a time (a numpy
    reduction over the agent axis would sum pairwise here once M >= 8)."""
    rng = np.random.default_rng(21)
    m = 9
    d = 1 if layout == "one_column" else 3
    bad = 0
    for _ in range(50):
        w = rng.dirichlet(np.ones(m))
        v = rng.normal(size=(m, d)) * 10.0 ** rng.integers(-5, 10, size=(m, 1))
        if layout == "column_major":
            v = np.asfortranarray(v)
        bad += not np.array_equal(mix(w[None], v)[0], one_at_a_time(w, v))
    assert bad == 0


def test_multiplier_step11_projected():
    """P_Lambda[mixed + gamma (G^t - b)] on [0, lambda_max] (DualRule.integral_step)."""
    # 0.425 + 0.5 (0.2 - 0.75) = 0.15
    np.testing.assert_allclose(PAPER.integral_step(np.array([[0.425]]), 0.5, np.array([[0.2]]),
                                                   B), [[0.15]], atol=1e-15)
    # below 0: projected to 0
    np.testing.assert_array_equal(PAPER.integral_step(np.array([[0.1]]), 1.0, np.array([[0.0]]),
                                                      B), [[0.0]])
    # above lambda_max: projected to lambda_max
    np.testing.assert_array_equal(PAPER.integral_step(np.array([[29.9]]), 1.0,
                                                      np.array([[1.0]]), B), [[30.0]])
    # K = 2, one coordinate each way: 1 + 2 (0 - 1) = -1 -> 0; 2 + 2 * 2 = 6 -> 5
    out = DualRule("paper", 5.0).integral_step(np.array([[1.0, 2.0]]), 2.0,
                                               np.array([[0.0, 3.0]]), np.array([1.0, 1.0]))
    np.testing.assert_array_equal(out, [[0.0, 5.0]])
    # the box alone (gamma 0): [-3, 0.5, 9] -> [0, 0.5, 1]
    out = DualRule("paper", 1.0).integral_step(np.array([[-3.0, 0.5, 9.0]]), 0.0,
                                               np.zeros((1, 3)), np.zeros(3))
    np.testing.assert_array_equal(out, [[0.0, 0.5, 1.0]])
    # three agents: each row its own step
    mixed, G = np.array([[0.425], [0.1], [29.9]]), np.array([[0.2], [0.0], [1.0]])
    out = PAPER.integral_step(mixed, 0.5, G, B)
    for n in range(3):
        assert np.array_equal(out[n:n + 1], PAPER.integral_step(mixed[n:n + 1], 0.5,
                                                                G[n:n + 1], B))


def test_projections_hold_on_random_inputs():
    """theta stays in [-theta_max, theta_max]^P after local_update and lambda in
    [0, lambda_max]^K after integral_step, whatever the scale of the inputs."""
    rng = np.random.default_rng(11)
    for _ in range(300):
        n, d, A = int(rng.integers(1, 5)), int(rng.integers(1, 6)), int(rng.integers(2, 5))
        theta_max = float(rng.uniform(0.01, 5.0))
        scale = 10.0 ** rng.integers(-3, 6)
        st = State(rng.uniform(-theta_max, theta_max, (n, d)), rng.normal(size=(n, 2)) * scale,
                   rng.uniform(0, 3, (n, 1)), rng.random((n, 1)), rng.normal(size=n),
                   rng.random((n, 1)), rng.random((n, 1)), rng.random((n, 1)))
        x = Transitions(rng.normal(size=n) * scale, rng.random((n, 1)),
                        rng.normal(size=(n, A, 2)), rng.normal(size=(n, 2)),
                        rng.normal(size=(n, A, d)) * scale, rng.integers(A, size=n))
        out, _ = local_update(st, x, int(rng.integers(0, 100)), PAPER_STEPS, B, theta_max,
                              LinearSoftmax(d))
        assert np.all(out.theta >= -theta_max) and np.all(out.theta <= theta_max)
    for _ in range(2000):
        n, k = int(rng.integers(1, 4)), int(rng.integers(1, 4))
        lam_max = float(rng.uniform(0.1, 50.0))
        scale = 10.0 ** rng.integers(-3, 6)
        rule = DualRule("paper", lam_max)
        mixed = rng.uniform(0, lam_max, (n, k))
        lam = rule.integral_step(mixed, float(rng.uniform(0, 2)), rng.normal(size=(n, k)) * scale,
                                 rng.normal(size=k))
        assert lam.shape == (n, k)
        assert np.all(lam >= 0.0) and np.all(lam <= lam_max)
        # inside the box the projection is the identity
        inner = rule.integral_step(np.full((n, k), lam_max / 2), 0.0, np.zeros((n, k)),
                                   np.zeros(k))
        np.testing.assert_array_equal(inner, np.full((n, k), lam_max / 2))


# --------------------------------------------------------------------------- one round


def test_local_update_tiny_case_by_hand():
    """Steps 1 and 4-10 of the tiny case, each by hand; lambda waits for step 11; the G^t
    returned is the one before step 7; the input state is not modified."""
    state, x = tiny_state(), tiny_transition()
    new, before = local_in_batch(state, x, T, PAPER_STEPS, B, math.inf)
    l = 2.0 + 0.5 * (0.9 - 0.75)  # (1) 2.075
    delta = l - 0.1 + 1.0 - 2.0  # (4) 0.975
    np.testing.assert_allclose(new.lagrangian_avg, [0.1 + ALPHA * (l - 0.1)], rtol=1e-14)  # (5)
    np.testing.assert_allclose(new.critic, [[1.0 + ALPHA * delta * 1.0, 2.0 + ALPHA * delta * 0.5,
                                             -1.0]], rtol=1e-14)  # (6) w~
    np.testing.assert_allclose(new.constraint_avg, [[0.2 + ALPHA * (0.9 - 0.2)]],
                               rtol=1e-14)  # (7)
    adv = 2.0 - (P0 * 2.0 + P1 * -0.5)  # (8) with w^t and pi(.|s^t)
    score = np.array([1.0 - P0, 0.0 - P1])  # (9)
    np.testing.assert_allclose(new.theta, [np.array([0.5, -0.25]) - BETA * adv * score],
                               rtol=1e-14)  # (10)
    np.testing.assert_array_equal(new.multiplier, [[0.5]])  # lambda^t: mixed in step 11 only
    np.testing.assert_array_equal(before, [[0.2]])  # G^t, before step 7
    np.testing.assert_array_equal(new.tracker, [[0.3]])  # y moves in step 11 only
    np.testing.assert_array_equal(new.tracker_prev, [[0.25]])
    assert_same(state, tiny_state())  # the input state is not modified


def test_local_update_projection_applies():
    """theta_max clips the tiny case's first coordinate."""
    new, _ = local_in_batch(tiny_state(), tiny_transition(), T, PAPER_STEPS, B, 0.3)
    step = BETA * 2.5 * P1 * P1
    np.testing.assert_allclose(new.theta, [[0.3, -0.25 + step]], rtol=1e-14)


def test_local_update_advantage_uses_old_critic():
    """With w^t = 0 the advantage is 0 whatever the TD step does to w~: theta must not move."""
    st = one_state(critic=(0.0, 0.0, 0.0))
    new, _ = local_in_batch(st, tiny_transition(), T, PAPER_STEPS, B, math.inf)
    np.testing.assert_array_equal(new.theta, [[0.5, -0.25]])
    assert np.any(new.critic != 0.0)  # while w~ did move


def test_local_update_rows_are_independent_with_the_mlp_and_a_projection():
    """The batched local_update with the MLP, theta_max and the PID dual: row n is agent n's
    own N = 1 call, bit for bit."""
    rng = np.random.default_rng(15)
    pid = DualRule("pid", lambda_max=30.0, kp=2.0, kd=3.0, margin=0.1, i_margin=0.05)
    st = one_state(theta=rng.normal(size=MLP.n_params))
    x = one_transition(psi=rng.normal(size=(2, 3)))
    for seed in range(5):
        local_in_batch(st, x, T, PAPER_STEPS, B, 0.5, MLP, pid, seed=seed)
        local_in_batch(st, x, T, PAPER_STEPS, B, math.inf, MLP, None, seed=seed)


OTHER_CRITIC = np.array([0.0, 4.0, 2.0])


def test_consensus_update_tiny_case_by_hand():
    """Step 11 of the tiny case: agent 1 (itself) with neighbour 0, weights (0.25, 0.75):
    mixed w~, the multiplier step with G^t (not G^{t+1}), the tracking step, projection at
    lambda_max; the rest of the local state unchanged."""
    local, before = local_update(tiny_state(), tiny_transition(), T, PAPER_STEPS, B, math.inf,
                                 LIN)
    other = np.concatenate((OTHER_CRITIC, [0.2], [0.3]))  # [w~ | lambda | y] of agent 0
    vectors = np.stack([other, shared(local)[0]])
    weights = np.array([[0.25, 0.75]])
    new = consensus_update(local, before, T, weights, PAPER_STEPS, B, PAPER, vectors,
                           np.array([1]))
    np.testing.assert_allclose(new.critic, 0.25 * OTHER_CRITIC + 0.75 * local.critic,
                               rtol=1e-14)
    mixed = 0.25 * 0.2 + 0.75 * 0.5  # 0.425
    # uses G^t = 0.2 (before step 7), not G^{t+1} = 0.2 + 0.7 alpha
    np.testing.assert_allclose(new.multiplier, [[mixed + GAMMA * (0.2 - 0.75)]], rtol=1e-14)
    assert abs(new.multiplier[0, 0] - (mixed + GAMMA * (0.2 + 0.7 * ALPHA - 0.75))) > 1e-3
    # y^{t+1} = mixed y + G^{t+1} - G^t = 0.3 + 0.7 alpha; y^t kept for the derivative
    np.testing.assert_allclose(new.tracker, [[0.3 + ALPHA * 0.7]], rtol=1e-14)
    np.testing.assert_array_equal(new.tracker_prev, [[0.3]])
    # the rest of the local state goes through unchanged
    np.testing.assert_array_equal(new.theta, local.theta)
    np.testing.assert_array_equal(new.constraint_avg, local.constraint_avg)
    np.testing.assert_array_equal(new.lagrangian_avg, local.lagrangian_avg)
    # projection at lambda_max
    high = vectors.copy()
    high[:, 3] = 40.0
    capped = consensus_update(local, before, T, weights, PAPER_STEPS, B, PAPER, high,
                              np.array([1]))
    np.testing.assert_array_equal(capped.multiplier, [[30.0]])


def test_consensus_update_rows_are_independent():
    """Three agents' step 11 at once (the fast path's form: a full weight matrix over their own
    rows) is each agent's N = 1 call with its row of weights over the same vectors."""
    rng = np.random.default_rng(16)
    locals_ = [tiny_state()] + [companion(tiny_state(), tiny_transition(), rng)[0]
                                for _ in range(2)]
    local = stack(locals_)
    before = rng.random((3, 1))
    W = np.array([[0.5, 0.5, 0.0], [0.25, 0.25, 0.5], [0.0, 0.5, 0.5]])
    for dual in (PAPER, DualRule("pid", 30.0, 2.0, 3.0, 0.1, 0.05)):
        many = consensus_update(local, before, T, W, PAPER_STEPS, B, dual)
        vectors = shared(local)
        for n in range(3):
            alone = consensus_update(locals_[n], before[n:n + 1], T, W[n:n + 1], PAPER_STEPS, B,
                                     dual, vectors, np.array([n]))
            assert_same(row_of(many, n), alone)


def test_learner_round_is_the_rule_at_one_agent():
    """Learner.local, shared and mix: the tiny case by hand through the role's interface."""
    learner = Learner(1, Config(), TinyGame([np.eye(2)]), unbatched(tiny_state()))
    x = tiny_transition()
    learner.local(T, 2.0, np.array([0.9]), 0, 0, x.phi_alternatives[0], x.phi_next[0], False)
    expect, _ = local_update(tiny_state(), x, T, PAPER_STEPS, B, math.inf, LIN)
    assert_same(learner.state, unbatched(expect))  # without the agent axis: the same bits
    s = learner.shared()
    np.testing.assert_array_equal(s.critic, expect.critic[0])
    np.testing.assert_array_equal(s.multiplier, [0.5])
    np.testing.assert_array_equal(s.tracker, [0.3])
    learner.mix(T, [0.25, 0.75], [Shared(OTHER_CRITIC, np.array([0.2]), np.array([0.3]))], 1)
    np.testing.assert_allclose(learner.critic, 0.25 * OTHER_CRITIC + 0.75 * expect.critic[0],
                               rtol=1e-14)
    np.testing.assert_allclose(learner.multiplier, [0.425 + GAMMA * (0.2 - 0.75)], rtol=1e-14)
    np.testing.assert_allclose(learner.state.tracker, [0.3 + ALPHA * 0.7], rtol=1e-14)
    assert learner.finite()


def _reference_round(theta, w, lam, G, L, x, t, b, theta_max, steps):
    """Steps 1 and 4-10 of one agent written out straight from SPEC 2 (no rule helpers);
    x is the agent's N = 1 Transitions."""
    cost, g = float(x.cost[0]), list(x.constraint_costs[0])
    alts, phi_next, psi, own = x.phi_alternatives[0], x.phi_next[0], x.psi_now[0], int(x.own[0])
    phi_now = alts[own]
    a = steps.alpha0 * (t + steps.alpha_t0) ** -steps.alpha_exp
    be = steps.beta0 * (t + steps.beta_t0) ** -steps.beta_exp
    l = cost + sum(lam[k] * (g[k] - b[k]) for k in range(len(b)))
    q_now = sum(w[i] * phi_now[i] for i in range(len(w)))
    q_next = sum(w[i] * phi_next[i] for i in range(len(w)))
    delta = l - L + q_next - q_now
    L_new = L + a * (l - L)
    w_tilde = [w[i] + a * delta * phi_now[i] for i in range(len(w))]
    G_new = [G[k] + a * (g[k] - G[k]) for k in range(len(G))]
    logits = [sum(theta[j] * psi[ap][j] for j in range(len(theta))) for ap in range(len(psi))]
    top = max(logits)
    ex = [math.exp(z - top) for z in logits]
    pi = [e / sum(ex) for e in ex]
    q_alt = [sum(w[i] * alts[ap][i] for i in range(len(w))) for ap in range(len(pi))]
    adv = q_now - sum(pi[ap] * q_alt[ap] for ap in range(len(pi)))
    mean_psi = [sum(pi[ap] * psi[ap][j] for ap in range(len(pi))) for j in range(len(theta))]
    score = [psi[own][j] - mean_psi[j] for j in range(len(theta))]
    theta_new = [theta[j] - be * adv * score[j] for j in range(len(theta))]
    theta_new = [min(max(v, -theta_max), theta_max) for v in theta_new]
    return theta_new, w_tilde, G_new, L_new


def test_two_agents_many_rounds_match_straight_line_reimplementation():
    """local_update + consensus_update of two agents over 30 rounds, against SPEC 2 by hand;
    run both as one batch of two (the fast path) and as two N = 1 agents gossiping their
    shared rows (the agent processes), which must agree bit for bit."""
    rng = np.random.default_rng(42)
    n_actions, cdim, adim, K = 2, 3, 2, 1
    b = np.array([0.4])
    steps = replace(PAPER_STEPS, alpha_t0=2.0, beta0=2.0, gamma0=3.0)
    theta_max, lam_max = 0.05, 2.0
    dual = DualRule("paper", lam_max)
    policy = LinearSoftmax(adim)
    batch = State.initial(np.zeros((2, adim)), cdim, K, 0.3)
    agents = [row_of(batch, n) for n in range(2)]
    ref = [dict(theta=[0.0] * adim, w=[0.0] * cdim, lam=[0.3], G=[0.0], L=0.0, y=[0.0])
           for _ in range(2)]
    clipped, lams = 0, []
    for t in range(30):
        xs = [one_transition(float(rng.normal()), rng.random(K), rng.random((n_actions, cdim)),
                             rng.random(cdim), rng.random((n_actions, adim)) * 3,
                             int(rng.integers(n_actions))) for _ in range(2)]
        xi = float(rng.uniform(0.1, 0.9))
        W = np.array([[1 - xi, xi], [xi, 1 - xi]])  # doubly stochastic
        # one batch of two
        local, before = local_update(batch, stack(xs), t, steps, b, theta_max, policy)
        batch = consensus_update(local, before, t, W, steps, b, dual)
        # two agents of one row each
        locs = [local_update(agents[n], xs[n], t, steps, b, theta_max, policy) for n in range(2)]
        vectors = np.concatenate([shared(lc) for lc, _ in locs])
        agents = [consensus_update(locs[n][0], locs[n][1], t, W[n:n + 1], steps, b, dual,
                                   vectors, np.array([n])) for n in range(2)]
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
            y_new = W[n][0] * ref[0]["y"][0] + W[n][1] * ref[1]["y"][0] + G_new[0] - ref[n]["G"][0]
            new_ref.append(dict(theta=theta_new, w=w_mixed, lam=[lam_new], G=G_new, L=L_new,
                                y=[y_new]))
        ref = new_ref
        clipped += int(np.sum(np.abs(batch.theta) == theta_max))
        lams.append(batch.multiplier.copy())
        for n in range(2):
            assert_same(row_of(batch, n), agents[n])
            np.testing.assert_allclose(batch.theta[n], ref[n]["theta"], rtol=1e-11, atol=1e-13)
            np.testing.assert_allclose(batch.critic[n], ref[n]["w"], rtol=1e-11, atol=1e-13)
            np.testing.assert_allclose(batch.multiplier[n], ref[n]["lam"], rtol=1e-11,
                                       atol=1e-13)
            np.testing.assert_allclose(batch.constraint_avg[n], ref[n]["G"], rtol=1e-11)
            np.testing.assert_allclose(batch.tracker[n], ref[n]["y"], rtol=1e-11, atol=1e-13)
            assert batch.lagrangian_avg[n] == pytest.approx(ref[n]["L"], rel=1e-11, abs=1e-13)
    # the run did something: multipliers moved (and stayed in the box), and (theta_max = 0.05)
    # the projection was hit
    lams = np.array(lams)
    assert np.all((0.0 <= lams) & (lams <= lam_max))
    assert lams.min() < 0.2 and lams.max() > 0.4
    assert clipped > 0


def test_initial_state():
    """Round 0: the given theta, w = 0, lambda = lambda_init, G = L = 0, y = y_prev = 0, one
    row per agent."""
    s = State.initial(np.zeros((1, 2)), critic_dim=3, n_constraints=1, lambda_init=0.7)
    np.testing.assert_array_equal(s.theta, [[0.0, 0.0]])
    np.testing.assert_array_equal(s.critic, [[0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(s.multiplier, [[0.7]])
    np.testing.assert_array_equal(s.constraint_avg, [[0.0]])
    np.testing.assert_array_equal(s.lagrangian_avg, [0.0])
    np.testing.assert_array_equal(s.tracker, [[0.0]])
    np.testing.assert_array_equal(s.tracker_prev, [[0.0]])
    theta = np.arange(6.0).reshape(3, 2)
    s = State.initial(theta, 4, 2, 1.5)
    assert (s.theta.shape, s.critic.shape, s.multiplier.shape, s.lagrangian_avg.shape,
            s.tracker.shape) == ((3, 2), (3, 4), (3, 2), (3,), (3, 2))
    np.testing.assert_array_equal(s.theta, theta)
    np.testing.assert_array_equal(s.multiplier, 1.5)
    assert s.theta is not theta  # a copy: the caller's array is not the state's
    learner = Learner(0, Config(), TinyGame([np.eye(2)]))
    assert_same(learner.state, State.initial(np.zeros(2), 3, 1, 0.0))  # one agent, no axis


@pytest.mark.parametrize("name", ["linear_softmax", "mlp_softmax"])
def test_a_masked_policy_never_plays_beyond_an_agents_own_actions(name):
    """Agents of 2 and 4 actions in a game of 4: pi is exactly 0 beyond each one's set, the
    score is finite and equals the finite difference of log pi, and sample stays inside the
    set even at u -> 1, where the rounding of the sums would reach past it."""
    from agent.policy import policy_from_config
    from agent.rule import sample
    from runtime.config import load_config

    cfg = load_config("paper", None, {"policy": name, "mlp_hidden": 4})
    rng = np.random.default_rng(5)
    d, A = 6, 4
    policy = policy_from_config(cfg, d, (2, 4), A)
    theta = rng.normal(size=(2, policy.n_params))
    psi = rng.normal(size=(2, A, d))
    pi, cache = policy.forward(theta, psi)
    assert np.all(pi[0, 2:] == 0.0) and np.all(pi[1] > 0) and np.allclose(pi.sum(axis=1), 1)
    own = np.array([1, 3])
    g = policy.score(theta, psi, pi, cache, own)
    assert np.all(np.isfinite(g))
    eps = 1e-6
    for i in range(2):
        for p in rng.choice(policy.n_params, 5, replace=False):
            up, down = theta.copy(), theta.copy()
            up[i, p] += eps
            down[i, p] -= eps
            fd = (np.log(policy.forward(up, psi)[0][i, own[i]])
                  - np.log(policy.forward(down, psi)[0][i, own[i]])) / (2 * eps)
            assert abs(fd - g[i, p]) < 1e-6
    assert sample(pi, np.array([1 - 1e-16, 1 - 1e-16]), policy.last).tolist()[0] <= 1
    tables = policy.tables(theta, rng.normal(size=(2, 3, A, d)))
    assert np.all(tables[0, :, 2:] == 0.0) and np.allclose(tables.sum(axis=2), 1)
    one = policy_from_config(cfg, d, 2, A)  # an agent process's single agent
    assert one.last == 1 and np.all(one.forward(theta[0], psi[0])[0][2:] == 0.0)
    assert policy_from_config(cfg, d, (4, 4), A).valid is None  # nothing to mask
