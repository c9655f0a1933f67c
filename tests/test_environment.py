"""Tests of the environment package: the Cournot game, its features, exact evaluator and LP."""

from __future__ import annotations

import itertools
from fractions import Fraction

import numpy as np
import pytest
from scipy.stats import binom, chisquare

from environment import ConstrainedMarkovGame, make_game
from environment.cournot import Cournot
from environment.evaluation import EvaluationError, exact_joint, lp_joint, stationary


def random_policy(rng, n, concentration=1.0):
    return rng.dirichlet(np.full(10, concentration), size=(n, 10))


def deterministic_policy(rng, n):
    pt = np.zeros((n, 10, 10))
    idx = rng.integers(10, size=(n, 10))
    for k in range(n):
        pt[k, np.arange(10), idx[k]] = 1.0
    return pt


# --------------------------------------------------------------------------- interface


def test_protocol_and_factory():
    g = make_game("cournot", n_agents=3, features="structured")
    assert isinstance(g, Cournot)
    assert isinstance(g, ConstrainedMarkovGame)
    assert (g.n_states, g.n_actions, g.n_constraints) == (10, 10, 1)
    assert (g.critic_dim, g.actor_dim) == (30, 100)
    p = Cournot()
    assert (p.critic_dim, p.actor_dim) == (20, 10)
    np.testing.assert_array_equal(p.b, [0.75])
    with pytest.raises(ValueError, match="cournot"):
        make_game("bertrand")


def test_m_values():
    g = Cournot()
    assert [g.m_of(i) for i in range(7)] == [0.1, 0.3, 0.5, 0.1, 0.0, 0.1, 0.1]
    g = Cournot(n_agents=8, m=[0.2, 0.4], m_default=0.7)
    assert [g.m_of(i) for i in range(7)] == [0.2, 0.4, 0.5, 0.1, 0.0, 0.7, 0.7]
    g = Cournot(m=[1, 2, 3, 4, 5, 6])
    assert [g.m_of(i) for i in range(8)] == [1, 2, 3, 4, 5, 6, 0.1, 0.1]


# ------------------------------------------------------------------------------ step


def test_step_costs_hand_computed():
    g = Cournot(n_agents=2)
    # state 3: s = 0.1 + 0.8 * 3/9 = 11/30; actions 9, 3: a = 1, 1/3; Q = 4/3;
    # x = 2 - (11/30)(4/3) = 68/45.  c = -(x a - a), g = m x with m = (0.1, 0.3).
    s, a0, a1 = Fraction(11, 30), Fraction(1), Fraction(1, 3)
    x = 2 - s * (a0 + a1)
    assert x == Fraction(68, 45)
    ns, c, gc = g.step(3, (0, 1), (9, 3), np.random.default_rng(0))
    assert 0 <= ns <= 9 and isinstance(ns, int)
    assert c.shape == (2,) and gc.shape == (2, 1)
    np.testing.assert_allclose(c, [-23 / 45, -23 / 135], rtol=0, atol=1e-14)
    np.testing.assert_allclose(c, [float(-(x * a0 - a0)), float(-(x * a1 - a1))], atol=1e-14)
    np.testing.assert_allclose(gc[:, 0], [0.1 * 68 / 45, 0.3 * 68 / 45], atol=1e-14)

    # other members: ids 2 and 6 -> m = 0.5 and m_default; N = 2 still
    _, c2, g2 = g.step(3, (2, 6), (9, 3), np.random.default_rng(0))
    np.testing.assert_allclose(c2, c, atol=1e-15)
    np.testing.assert_allclose(g2[:, 0], [0.5 * 68 / 45, 0.1 * 68 / 45], atol=1e-14)

    # a single agent in the market: N = 1, x = 1 - s a
    _, c1, g1 = g.step(0, (4,), (9,), np.random.default_rng(0))
    np.testing.assert_allclose(c1, [-((1 - 0.1) * 1 - 1)], atol=1e-15)
    np.testing.assert_allclose(g1, [[0.0]], atol=1e-15)


def test_transition_matches_binomial():
    g = Cournot(n_agents=2)
    rng = np.random.default_rng(123)
    draws = 40000
    counts = np.zeros(10)
    for _ in range(draws):
        ns, _, _ = g.step(3, (0, 1), (9, 3), rng)
        counts[ns] += 1
    p = 0.1 + 0.8 * (1 - (4 / 3) / 2)
    expected = binom.pmf(np.arange(10), 9, p) * draws
    # merge sparse tail cells so every expected count is >= 5
    keep = expected >= 5
    obs = np.append(counts[keep], counts[~keep].sum())
    exp = np.append(expected[keep], expected[~keep].sum())
    assert chisquare(obs, exp).pvalue > 1e-3
    # and the mean index is 9p
    assert abs(counts @ np.arange(10) / draws - 9 * p) < 5 * np.sqrt(9 * p * (1 - p) / draws)


def test_transition_does_not_depend_on_state():
    g = Cournot(n_agents=2)
    a = [g.step(s, (0, 1), (4, 5), np.random.default_rng(9))[0] for s in range(10)]
    assert len(set(a)) == 1


def test_noise_draw_order_and_moments():
    clean = Cournot(n_agents=3)
    noisy = Cournot(n_agents=3, noise=0.5)
    members, actions = (0, 1, 2), (2, 5, 7)
    ns0, c0, g0 = clean.step(4, members, actions, np.random.default_rng(11))
    ns1, c1, g1 = noisy.step(4, members, actions, np.random.default_rng(11))
    ref = np.random.default_rng(11)
    p = 0.1 + 0.8 * (1 - (14 / 9) / 3)
    assert ns0 == ns1 == ref.binomial(9, p)
    np.testing.assert_array_equal(c1, c0 + ref.normal(0, 0.5, size=3))
    np.testing.assert_array_equal(g1, g0 + ref.normal(0, 0.5, size=(3, 1)))

    rng = np.random.default_rng(5)
    cs = np.array([noisy.step(4, members, actions, rng)[1] for _ in range(20000)])
    assert np.all(np.abs(cs.mean(axis=0) - c0) < 5 * 0.5 / np.sqrt(20000))
    assert np.all(np.abs(cs.std(axis=0) - 0.5) < 0.02)


def test_initial_state_uniform():
    g = Cournot()
    rng = np.random.default_rng(1)
    counts = np.bincount([g.initial_state(rng) for _ in range(20000)], minlength=10)
    assert chisquare(counts).pvalue > 1e-3


# -------------------------------------------------------------------------- features


@pytest.mark.filterwarnings("error")
def test_paper_features_properties():
    g1, g2 = Cournot(feature_seed=3), Cournot(feature_seed=3)
    other = Cournot(feature_seed=4)
    members, actions = (0, 1, 2, 3, 4), (1, 2, 3, 4, 5)
    f1 = g1.critic_features(2, members, actions)
    assert f1.shape == (20,) and f1.dtype == np.float64
    np.testing.assert_array_equal(f1, g2.critic_features(2, members, actions))
    assert np.all(f1 >= 0) and np.all(f1 < 1)
    assert not np.any(f1 == other.critic_features(2, members, actions))
    # different joint actions, states, and who holds which action -> different features
    variants = [
        (2, members, (1, 2, 3, 4, 6)),
        (2, members, (2, 1, 3, 4, 5)),  # same multiset of actions, swapped holders
        (3, members, actions),
        (2, (0, 1, 2, 3, 5), actions),
        (2, (0, 1, 2, 3), (1, 2, 3, 4)),
    ]
    for v in variants:
        assert not np.any(g1.critic_features(*v) == f1), v

    # actor features: deterministic, in [0, 1), different per agent and per state
    psi = g1.actor_features(0, 2)
    assert psi.shape == (10, 10)
    np.testing.assert_array_equal(psi, g2.actor_features(0, 2))
    assert np.all(psi >= 0) and np.all(psi < 1)
    assert not np.any(psi == g1.actor_features(1, 2))
    assert not np.any(psi == g1.actor_features(0, 3))
    assert not np.any(psi == other.actor_features(0, 2))
    assert len(np.unique(psi)) == 100

    # roughly uniform marginals over many feature values
    rng = np.random.default_rng(0)
    vals = np.concatenate(
        [
            g1.critic_features(int(rng.integers(10)), members, tuple(rng.integers(10, size=5)))
            for _ in range(500)
        ]
    )
    assert abs(vals.mean() - 0.5) < 0.02 and abs(vals.var() - 1 / 12) < 0.01


@pytest.mark.filterwarnings("error")
def test_paper_features_independent_of_cache_state():
    fresh = Cournot(feature_seed=11)
    used = Cournot(feature_seed=11)
    used.critic_features(0, (0, 5000), (1, 1))  # fills the per-id term cache
    used.critic_features(0, (0, 100_000), (1, 1))  # beyond the cache limit
    for members in [(0, 1), (3, 70_000), (2**40,)]:
        actions = tuple(range(len(members)))
        a = fresh.critic_features(5, members, actions)
        assert np.array_equal(a, used.critic_features(5, members, actions))
        alt = used.critic_features_alternatives(5, members, actions, len(members) - 1)
        assert np.array_equal(alt[len(members) - 1], a)


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("features", ["paper", "structured"])
def test_alternatives_bit_identical(features):
    g = Cournot(n_agents=50, features=features, feature_seed=7)
    rng = np.random.default_rng(2)
    for n in (1, 2, 5, 50):
        members = tuple(sorted(rng.choice(60, size=n, replace=False).tolist()))
        actions = tuple(rng.integers(10, size=n).tolist())
        state = int(rng.integers(10))
        for index in {0, n - 1, n // 2}:
            alt = g.critic_features_alternatives(state, members, actions, index)
            assert alt.shape == (10, g.critic_dim)
            for a in range(10):
                acts = list(actions)
                acts[index] = a
                row = g.critic_features(state, members, tuple(acts))
                assert np.array_equal(alt[a], row)
                assert alt[a].tobytes() == row.tobytes()


def test_structured_features_exact():
    g = Cournot(n_agents=2, features="structured")
    phi = g.critic_features(4, (0, 1), (3, 6))  # Q = 1, q = 1/2
    expected = np.zeros(30)
    expected[12:15] = [1.0, 0.5, 0.25]
    np.testing.assert_array_equal(phi, expected)
    phi = g.critic_features(0, (0, 3, 5), (9, 9, 0))  # q = 18 / 27
    np.testing.assert_allclose(phi[:3], [1, 2 / 3, 4 / 9], rtol=0, atol=1e-15)
    assert np.count_nonzero(phi[3:]) == 0
    psi = g.actor_features(1, 7)
    assert psi.shape == (10, 100)
    expected = np.zeros((10, 100))
    expected[np.arange(10), 70 + np.arange(10)] = 1.0
    np.testing.assert_array_equal(psi, expected)
    np.testing.assert_array_equal(psi, g.actor_features(4, 7))


# -------------------------------------------------------------------- exact evaluation


def brute_force(game, pt, ids):
    """Enumerate joint actions: chain, stationary distribution, averages."""
    n = len(ids)
    P = np.zeros((10, 10))
    ec, eg = np.zeros(10), np.zeros(10)
    m = np.array([game.m_of(i) for i in ids])
    for s in range(10):
        sv = 0.1 + 0.8 * s / 9
        for joint in itertools.product(range(10), repeat=n):
            prob = np.prod([pt[k, s, joint[k]] for k in range(n)])
            a = np.array(joint) / 9
            x = n - sv * a.sum()
            ec[s] += prob * np.mean(-(x * a - game.h * a))
            eg[s] += prob * np.mean(m * x)
            p = 0.1 + 0.8 * (1 - a.sum() / n)
            P[s] += prob * binom.pmf(np.arange(10), 9, p)
    w, v = np.linalg.eig(P.T)
    d = np.real(v[:, np.argmin(np.abs(w - 1))])
    d /= d.sum()
    return d @ ec, d @ eg


@pytest.mark.parametrize("ids", [(0, 1), (2, 4)])
def test_exact_matches_brute_force(ids):
    g = Cournot(n_agents=2)
    rng = np.random.default_rng(42)
    for pt in (random_policy(rng, 2), random_policy(rng, 2, 0.2), deterministic_policy(rng, 2)):
        J, G = g.exact(pt, agent_ids=ids)
        Jb, Gb = brute_force(g, pt, ids)
        assert G.shape == (1,)
        assert abs(J - Jb) < 1e-10
        assert abs(G[0] - Gb) < 1e-10


def test_exact_matches_simulation():
    g = Cournot(n_agents=3)
    rng = np.random.default_rng(2024)
    pt = random_policy(rng, 3)
    J, G = g.exact(pt)
    cum = np.cumsum(pt, axis=2)
    steps, batches = 200_000, 100
    c_bar, g_bar = np.empty(steps), np.empty(steps)
    s = g.initial_state(rng)
    members = (0, 1, 2)
    u_all = rng.random((steps, 3))
    # inverse-CDF samples of every agent's action for every (t, state), looked up by s^t
    acts_by_state = [
        np.minimum((u_all[:, :, None] >= cum[None, :, s, :]).sum(axis=2), 9).tolist()
        for s in range(10)
    ]
    for t in range(steps):
        s, c, gc = g.step(s, members, acts_by_state[s][t], rng)
        c_bar[t], g_bar[t] = c.mean(), gc[:, 0].mean()
    for series, exact_value in ((c_bar, J), (g_bar, G[0])):
        means = series.reshape(batches, -1).mean(axis=1)
        se = means.std(ddof=1) / np.sqrt(batches)
        assert abs(series.mean() - exact_value) < 4 * se, (series.mean(), exact_value, se)


def test_exact_uniform_n5_analytic():
    g = Cournot(n_agents=5)
    J, G = g.exact(np.full((5, 10, 10), 0.1))
    assert np.isfinite(J) and np.all(np.isfinite(G))
    # Q is independent of s under the uniform policy: E[Q] = 2.5, Var(Q) = 5 * var(j/9),
    # E[p] = 1/2 so E[s] = 0.5;  J = -(4 E[Q] - E[s] E[Q^2]) / 5,  G = mean(m)(5 - E[s] E[Q]).
    var_a = np.var(np.arange(10) / 9)
    eq2 = 2.5**2 + 5 * var_a
    assert abs(J - (-(4 * 2.5 - 0.5 * eq2) / 5)) < 1e-12
    assert abs(G[0] - 0.2 * (5 - 0.5 * 2.5)) < 1e-12


def test_exact_large_n_runs_and_is_consistent():
    g = Cournot(n_agents=50)
    rng = np.random.default_rng(3)
    pt = random_policy(rng, 50)
    J, G = g.exact(pt)
    assert np.isfinite(J) and np.all(np.isfinite(G))
    # all agents identical and uniform: G = mean(m) E[x] with E[s] = 0.5, E[Q] = N/2
    J, G = g.exact(np.full((50, 10, 10), 0.1))
    m_mean = np.mean([g.m_of(i) for i in range(50)])
    assert abs(G[0] - m_mean * (50 - 0.5 * 25)) < 1e-9


# ----------------------------------------------------------------------------- LP bound


def test_lp_bound_lower_bound_and_duality():
    g = Cournot(n_agents=5)
    J_star, lam = g.lp_bound()
    assert lam.shape == (1,) and lam[0] >= 0
    rng = np.random.default_rng(7)
    policies = [np.full((5, 10, 10), 0.1)]
    policies += [random_policy(rng, 5, c) for c in (1.0, 0.3, 0.1) for _ in range(15)]
    policies += [deterministic_policy(rng, 5) for _ in range(30)]
    # constant production levels, including full production
    for j in range(10):
        pt = np.zeros((5, 10, 10))
        pt[:, :, j] = 1.0
        policies.append(pt)
    n_feasible = 0
    for pt in policies:
        J, G = g.exact(pt)
        # Lagrangian bound holds for every policy; J >= J* for every feasible one
        assert J + lam[0] * (G[0] - g.b[0]) >= J_star - 1e-9
        if G[0] <= g.b[0] + 1e-12:
            n_feasible += 1
            assert J >= J_star - 1e-9
    assert n_feasible >= 10


def test_lp_bound_constraint_active_seed_game():
    g = Cournot(n_agents=5)
    J_star, lam = g.lp_bound()
    J_free, lam_free = Cournot(n_agents=5, b=1e6).lp_bound()
    assert lam[0] > 1.0 and lam_free[0] == 0.0
    assert J_free < J_star - 0.1
    # lambda* is the sensitivity -dJ*/db
    eps = 1e-4
    Jp, _ = Cournot(n_agents=5, b=0.75 + eps).lp_bound()
    Jm, _ = Cournot(n_agents=5, b=0.75 - eps).lp_bound()
    assert abs(-(Jp - Jm) / (2 * eps) - lam[0]) < 1e-3 * max(1.0, lam[0])


@pytest.mark.parametrize("b", [0.75, 0.3, 0.25])
def test_lp_bound_equals_the_generic_lp_over_joint_actions_n2(b):
    """Cournot's LP on its aggregate (s, Q) grid is the generic occupancy-measure LP of
    environment/evaluation.py over (s, a_1, a_2)."""
    g = Cournot(n_agents=2, b=b)
    J1, l1 = g.lp_bound()
    res = lp_joint(g.joint_model(), g.b)
    assert abs(J1 - res.j_star) < 1e-7
    assert abs(l1[0] - res.lambda_star[0]) < 1e-6
    assert l1[0] >= 0
    assert res.G[0] <= b + 1e-9


@pytest.mark.parametrize("n,features", [(1, "paper"), (2, "structured"), (3, "paper")])
def test_exact_equals_the_generic_evaluator_to_1e9(n, features):
    """The specialised evaluator (a convolution over Q) and the generic one (every joint
    action, the dense transition tables) give the same J and G."""
    g = Cournot(n_agents=n, features=features)
    model = g.joint_model()
    rng = np.random.default_rng(n)
    for pt in (random_policy(rng, n), random_policy(rng, n, 0.2), np.full((n, 10, 10), 0.1)):
        J1, G1 = g.exact(pt)
        J2, G2 = exact_joint(model, pt)
        assert abs(J1 - J2) < 1e-9 and np.max(np.abs(G1 - G2)) < 1e-9
    assert model.transition.shape == (10, 10**n, 10)


def test_lp_bound_infeasible_and_joint_limit():
    with pytest.raises(RuntimeError, match="infeasible"):
        Cournot(n_agents=5, b=0.0).lp_bound()
    with pytest.raises(RuntimeError, match="infeasible"):
        lp_joint(Cournot(n_agents=2).joint_model(), [0.0])
    with pytest.raises(ValueError):
        Cournot(n_agents=4).joint_model()


def test_a_reducible_chain_is_an_error_not_a_number():
    """Two closed classes: no unique stationary distribution, so no long-run average."""
    chain = np.array([[1.0, 0.0, 0.0], [0.0, 0.5, 0.5], [0.0, 0.5, 0.5]])
    with pytest.raises(EvaluationError, match="reducible"):
        stationary(chain)
    d = stationary(np.array([[0.9, 0.1], [0.5, 0.5]]))
    np.testing.assert_allclose(d, [5 / 6, 1 / 6], atol=1e-12)


# --------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_agents": 0},
        {"n_agents": 2.5},
        {"n_agents": True},
        {"features": "fancy"},
        {"noise": -0.1},
        {"noise": float("nan")},
        {"b": [0.5, 0.5]},
        {"b": "x"},
        {"m": [0.1, float("inf")]},
        {"m": "abc"},
        {"feature_seed": -1},
        {"feature_seed": 1.5},
        {"h": None},
    ],
)
def test_bad_constructor_args(kwargs):
    with pytest.raises(ValueError):
        Cournot(**kwargs)


def test_bad_step_and_feature_inputs():
    g = Cournot(n_agents=3)
    rng = np.random.default_rng(0)
    bad = [
        (10, (0, 1), (1, 2)),  # state out of range
        (0, (1, 0), (1, 2)),  # not ascending
        (0, (0, 0), (1, 2)),  # duplicate
        (0, (0, 1), (1,)),  # length mismatch
        (0, (0, 1), (1, 10)),  # action out of range
        (0, (), ()),  # empty market
        (0, (-1, 1), (1, 2)),  # negative id
    ]
    for args in bad:
        with pytest.raises(ValueError):
            g.step(*args, rng)
        with pytest.raises(ValueError):
            g.critic_features(*args)
    with pytest.raises(ValueError):
        g.critic_features_alternatives(0, (0, 1), (1, 2), 2)
    with pytest.raises(ValueError):
        g.actor_features(-1, 0)
    with pytest.raises(ValueError):
        g.actor_features(0, 10)


def test_bad_exact_inputs():
    g = Cournot(n_agents=3)
    good = np.full((3, 10, 10), 0.1)
    g.exact(good)
    bad = good.copy()
    bad[1, 2, 3] += 0.01
    neg = good.copy()
    neg[0, 0, 0], neg[0, 0, 1] = -0.1, 0.3
    for pt in (np.full((3, 10, 9), 1 / 9), np.full((10, 10), 0.1), bad, neg, good * np.nan):
        with pytest.raises(ValueError):
            g.exact(pt)
    with pytest.raises(ValueError):
        g.exact(good, agent_ids=(0, 1))
    with pytest.raises(ValueError):
        g.exact(good, agent_ids=(2, 1, 0))


def test_a_step_held_for_the_recorder_survives_a_change_of_market():
    """The environment holds a complete step while the recorder is away; if the market
    changes meanwhile (all leave, one comes back), the recorder's return advances nothing
    until the new market has acted."""
    from environment import game_from_config
    from environment.server import EnvironmentServer
    from runtime.config import load_config
    from runtime.keys import Keys
    from runtime.loopback import LoopbackBus, LoopbackTransport
    from runtime.messages import Action

    cfg = load_config("paper", None, {"agents": 2, "steps": 10})
    keys = Keys("u")
    env = EnvironmentServer.from_config(cfg, game_from_config(cfg),
                                        LoopbackTransport(LoopbackBus()), keys)
    recorder, topology = keys.alive_role("recorder"), keys.alive_role("topology")

    def act(n):
        env.on_action(keys.action(n), Action(env.k, n, 1).encode())

    env.on_role(topology, True)
    env.on_liveliness(keys.alive_agent(0), True)
    env.on_liveliness(keys.alive_agent(1), True)
    env.on_role(recorder, True)
    act(0), act(1)
    assert env.k == 1
    env.on_role(recorder, False)
    act(0), act(1)
    assert env.k == 1 and env.held  # complete, but not played while the recorder is away
    env.on_liveliness(keys.alive_agent(0), False)
    env.on_liveliness(keys.alive_agent(1), False)
    env.on_liveliness(keys.alive_agent(1), True)  # back: admitted anew at step 1
    assert env.market == [1] and env.actions == {}
    env.on_role(recorder, True)
    assert env.k == 1 and not env.held
    act(1)
    assert env.k == 2


def test_the_environment_refuses_an_action_beyond_its_players_own_set():
    """A game whose agent 0 has 2 of the 10 actions: its action 2 is dropped as out of range,
    agent 1's is taken, and agent 0's action 1 completes the step."""
    from environment import game_from_config
    from environment.server import EnvironmentServer
    from runtime.config import load_config
    from runtime.keys import Keys
    from runtime.loopback import LoopbackBus, LoopbackTransport
    from runtime.messages import Action

    cfg = load_config("paper", None, {"agents": 2, "steps": 10})
    game = game_from_config(cfg)
    game.actions_of = lambda n: 2 if n == 0 else game.n_actions
    keys = Keys("u")
    env = EnvironmentServer.from_config(cfg, game, LoopbackTransport(LoopbackBus()), keys,
                                        log=lambda text: None)
    env.on_role(keys.alive_role("topology"), True)
    env.on_liveliness(keys.alive_agent(0), True)
    env.on_liveliness(keys.alive_agent(1), True)
    env.on_role(keys.alive_role("recorder"), True)
    env.on_action(keys.action(0), Action(0, 0, 2).encode())
    env.on_action(keys.action(1), Action(0, 1, 7).encode())
    assert env.dropped["action out of range"] == 1 and env.actions == {1: 7} and env.k == 0
    env.on_action(keys.action(0), Action(0, 0, 1).encode())
    assert env.k == 1


def test_a_generic_lp_bound_is_kept_in_the_cache_by_game_and_parameters(tmp_path, monkeypatch):
    """The second run of the same game and parameters reads its bound; another parameter, or
    no key, solves again; "off" keeps nothing."""
    import environment.evaluation as ev
    from environment.features import OneHotFeatures
    from environment.game import JointModel

    class Two(OneHotFeatures):  # one agent, two states: stay or move; cost 1 in state 1
        name, n_agents, n_states, n_actions, n_constraints = "two", 1, 2, 2, 1

        def __init__(self, b):
            self.b = np.array([b])
            self.init_features()

        def joint_model(self, members):
            p = np.array([[[0.9, 0.1], [0.1, 0.9]], [[0.1, 0.9], [0.9, 0.1]]])  # (s, a, s')
            cost = np.array([[0.0, 0.0], [1.0, 1.0]])
            g = np.array([[[0.0], [1.0]], [[0.0], [1.0]]])  # moving costs 1
            return JointModel(tuple(members), 2, cost, g, transition=p)

    monkeypatch.setenv("CMARL_CACHE_DIR", str(tmp_path))
    solved = []
    real = ev.lp_joint
    monkeypatch.setattr(ev, "lp_joint", lambda *a: solved.append(1) or real(*a))
    first = ev.lp_bound(Two(0.05), key=("two", (("b", (0.05,)),), 1))
    again = ev.lp_bound(Two(0.05), key=("two", (("b", (0.05,)),), 1))
    assert len(solved) == 1 and again.j_star == first.j_star
    np.testing.assert_array_equal(again.lambda_star, first.lambda_star)
    assert first.lambda_star[0] > 0  # the budget binds
    ev.lp_bound(Two(0.06), key=("two", (("b", (0.06,)),), 1))
    ev.lp_bound(Two(0.05))
    assert len(solved) == 3 and len(list((tmp_path / "bounds").iterdir())) == 2
    monkeypatch.setenv("CMARL_CACHE_DIR", "off")
    ev.lp_bound(Two(0.05), key=("two", (("b", (0.05,)),), 1))
    assert len(solved) == 4
