"""Tests of the wireless random-access game (environment/wireless.py, SPEC 9): its rules by
hand-worked slots, its draws, its tables against its own step, the generic evaluators and LP
on it, its features and its refusals. N = 3 mostly; docs/wireless.md has the N = 5 numbers."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from environment.evaluation import chain_of, exact_joint, joint_policy, lp_joint, monte_carlo
from environment.game import ConstrainedMarkovGame, joint_index
from environment.wireless import Wireless, WirelessParams

IDLE, LEFT, RIGHT = 0, 1, 2
NO = 0.99  # a coin or arrival draw that does nothing (above every q and p used here)


class Draws:
    """A stand-in generator handing ``step`` the draws it asks for, checking their sizes:
    the AP coins first, then the arrivals (the documented order)."""

    def __init__(self, coins, arrivals):
        self.queue = [np.asarray(coins, dtype=float), np.asarray(arrivals, dtype=float)]

    def random(self, size):
        out = self.queue.pop(0)
        assert out.shape == (size,)
        return out


def game3(**kw):
    kw.setdefault("q", (0.4, 0.9))
    kw.setdefault("b", (0.5, 0.12))
    return Wireless(3, **kw)


def s3(x0, x1, x2):
    return 16 * x0 + 4 * x1 + x2


def slot(game, xs, actions, coins, arrivals=(NO, NO, NO), members=(0, 1, 2)):
    nxt, c, g = game.step(game.state_index(xs), members, actions, Draws(coins, arrivals))
    return game.local_states(nxt), c.tolist(), g.tolist()


# ------------------------------------------------------------------------ interface


def test_interface_and_defaults():
    g = Wireless.from_params(5, WirelessParams())
    assert isinstance(g, ConstrainedMarkovGame)
    assert (g.name, g.n_agents, g.n_states, g.n_actions, g.n_constraints) == \
        ("wireless", 5, 1024, 3, 2)
    assert g.q.tolist() == [0.4, 0.9, 0.9, 0.4]
    assert g.b.tolist() == [0.5, 0.14] and not g.b.flags.writeable
    assert (g.critic_dim, g.actor_dim, g.features) == (120, 192, "local")
    assert Wireless.from_params(3, WirelessParams()).q.tolist() == [0.4, 0.4]
    assert Wireless.from_params(4, WirelessParams(q_inner=0.7)).q.tolist() == [0.4, 0.7, 0.4]
    assert Wireless(3, q=(0.5, 1)).q.tolist() == [0.5, 1.0]
    for f in dataclasses.fields(WirelessParams):
        assert f.metadata["doc"] and f.default is not dataclasses.MISSING
    assert isinstance(WirelessParams().b, tuple) and isinstance(WirelessParams().q, tuple)


def test_registry_and_no_scipy_at_import():
    from runtime.games import game_class

    assert game_class("wireless") is Wireless
    code = ("import sys, environment.wireless; "
            "sys.exit(1 if 'scipy' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


# ------------------------------------------------------------------ hand-worked slots


@pytest.mark.parametrize("coin, delivered", [(0.85, True), (0.95, False)])
def test_lone_sender_to_inner_ap(coin, delivered):
    # user 1 holds an expiring packet and sends right, to AP 1 (q = 0.9), alone
    xs, c, g = slot(game3(), (0, 1, 0), (IDLE, RIGHT, IDLE), coins=(NO, coin))
    assert xs == [0, 0, 0]
    assert c == [0.0, 0.0 if delivered else 1.0, 0.0]
    assert g == [[0, 0], [1, 0], [0, 0]]  # energy; user 1 is no end user


def test_collision_fails_both():
    # users 0 and 1 both send to AP 0 with coins that would deliver a lone packet
    xs, c, g = slot(game3(), (1, 1, 0), (RIGHT, LEFT, IDLE), coins=(0.0, 0.0))
    assert c == [1.0, 1.0, 0.0]
    assert g == [[1, 1], [1, 0], [0, 0]]
    # their 2-slot packets survive a collision as expiring ones
    xs, c, g = slot(game3(), (2, 2, 0), (RIGHT, LEFT, IDLE), coins=(0.0, 0.0))
    assert xs == [1, 1, 0] and c == [0.0, 0.0, 0.0]
    # senders to different APs do not collide
    xs, c, g = slot(game3(), (1, 1, 1), (RIGHT, RIGHT, IDLE), coins=(0.0, 0.0))
    assert c == [0.0, 0.0, 1.0]


@pytest.mark.parametrize("xs0, actions, user", [
    ((1, 0, 0), (LEFT, IDLE, IDLE), 0),  # user 0 has no left AP
    ((0, 0, 1), (IDLE, IDLE, RIGHT), 2),  # user 2 has no right AP
])
def test_send_toward_missing_ap_fails_and_costs_energy(xs0, actions, user):
    xs, c, g = slot(game3(), xs0, actions, coins=(0.0, 0.0))
    assert c[user] == 1.0 and g[user] == [1.0, 1.0]
    assert sum(c) == 1.0


def test_idle_drops_expiring_packet_and_only_end_users_count_g2():
    xs, c, g = slot(game3(), (1, 1, 1), (IDLE, IDLE, IDLE), coins=(0.0, 0.0))
    assert xs == [0, 0, 0]
    assert c == [1.0, 1.0, 1.0]
    assert g == [[0, 1], [0, 0], [0, 1]]


def test_empty_buffer_sends_nothing():
    xs, c, g = slot(game3(), (0, 0, 0), (RIGHT, LEFT, LEFT), coins=(0.0, 0.0))
    assert xs == [0, 0, 0] and c == [0, 0, 0] and g == [[0, 0]] * 3
    # an empty neighbour aiming at the same AP causes no collision
    xs, c, g = slot(game3(), (1, 0, 0), (RIGHT, LEFT, IDLE), coins=(0.0, NO))
    assert c == [0.0, 0.0, 0.0] and g[1] == [0.0, 0.0]


@pytest.mark.parametrize("x, coin, x_next, drop", [
    (2, 0.5, 0, 0.0),  # the 2-slot packet is delivered: it does not survive
    (2, 0.95, 1, 0.0),  # not delivered: it is the expiring packet of the next slot
    (3, 0.5, 1, 0.0),  # the expiring packet goes first; the 2-slot one survives
    (3, 0.95, 1, 1.0),  # the expiring packet fails and is dropped
    (1, 0.5, 0, 0.0),
])
def test_which_packet_is_sent(x, coin, x_next, drop):
    xs, c, g = slot(game3(), (0, x, 0), (IDLE, RIGHT, IDLE), coins=(NO, coin))
    assert xs[1] == x_next and c[1] == drop and g[1][0] == 1.0


def test_arrivals():
    # p = 0.6: places 0 and 2 draw below it, place 1 above
    xs, c, g = slot(game3(), (3, 2, 0), (IDLE, IDLE, IDLE), coins=(NO, NO),
                    arrivals=(0.5, 0.7, 0.59))
    assert xs == [1 + 2, 1, 2]
    xs, _, _ = slot(game3(p=0.0), (0, 0, 0), (IDLE,) * 3, coins=(0, 0), arrivals=(0, 0, 0))
    assert xs == [0, 0, 0]


def test_draws_per_step_are_fixed():
    g = game3()
    for actions in [(0, 0, 0), (2, 1, 2)]:
        rng, ref = np.random.default_rng(7), np.random.default_rng(7)
        g.step(s3(3, 3, 3), (0, 1, 2), actions, rng)
        ref.random(2), ref.random(3)
        assert rng.random() == ref.random()
    rng, ref = np.random.default_rng(7), np.random.default_rng(7)
    g.step(s3(3, 3, 3), (1,), (2,), rng)
    ref.random(2), ref.random(3)
    assert rng.random() == ref.random()
    assert Wireless(3).initial_state(np.random.default_rng(1)) == \
        int(np.random.default_rng(1).integers(64))


def test_same_seed_same_trajectory():
    g = Wireless(4)

    def run(seed):
        rng, act_rng = np.random.default_rng(seed), np.random.default_rng(99)
        s, out = g.initial_state(rng), []
        for _ in range(200):
            acts = tuple(int(a) for a in act_rng.integers(3, size=4))
            s, c, gg = g.step(s, (0, 1, 2, 3), acts, rng)
            out.append((s, c.tolist(), gg.tolist()))
        return out

    first = run(5)
    assert first == run(5)
    assert first != run(6)
    assert len({s for s, _, _ in first}) > 20


# ------------------------------------------------------------- tables against step


@pytest.mark.parametrize("members, xs, actions", [
    ((0, 1, 2), (3, 3, 3), (RIGHT, RIGHT, LEFT)),  # lone at AP 0, collision at AP 1
    ((0, 1, 2), (2, 3, 1), (RIGHT, RIGHT, IDLE)),
    ((0, 1, 2), (1, 2, 2), (LEFT, LEFT, LEFT)),  # a send toward a missing AP, a collision
    ((0, 2), (2, 3, 2), (RIGHT, LEFT)),  # place 1 absent: its packets vanish
])
def test_step_frequencies_match_joint_model(members, xs, actions):
    g, n = game3(), 20_000
    model = g.joint_model(members)
    s, a = g.state_index(xs), joint_index(actions, 3)
    f = model.factors[s, a]  # (3 places, 4)
    rng = np.random.default_rng(11)
    nexts, cs, gs = [], [], []
    for _ in range(n):
        nxt, c, gg = g.step(s, members, actions, rng)
        nexts.append(nxt)
        cs.append(c)
        gs.append(gg)
    local = np.array([g.local_states(x) for x in nexts])  # (n, 3 places)
    counts = np.stack([np.bincount(local[:, m], minlength=4) for m in range(3)])
    tot_c, tot_g = np.mean(cs, axis=1).sum(), np.mean(gs, axis=1).sum(axis=0)
    se = np.sqrt(f * (1 - f) / n) + 1e-12
    assert np.all(np.abs(counts / n - f) <= 4.5 * se)
    # the places move independently given (s, a): the joint frequencies are the products
    joint = (f[0][:, None, None] * f[1][None, :, None] * f[2][None, None, :]).ravel()
    freq = np.bincount(nexts, minlength=64) / n
    assert np.all(np.abs(freq - joint) <= 4.5 * np.sqrt(joint * (1 - joint) / n) + 1e-12)
    for got, want in [(tot_c / n, model.cost[s, a])] + list(zip(tot_g / n, model.constraint[s, a])):
        assert abs(got - want) <= 4.5 * np.sqrt(max(want * (1 - want), 1e-12) / n) + 1e-12


def test_factored_chain_is_row_stochastic():
    g = game3()
    for members in [(0, 1, 2), (1, 2), (1,)]:
        model = g.joint_model(members)
        assert model.factors.shape == (64, 3 ** len(members), 3, 4)
        assert model.cost.shape == (64, 3 ** len(members))
        assert model.constraint.shape == (64, 3 ** len(members), 2)
        assert np.all(model.factors >= 0)
        np.testing.assert_allclose(model.factors.sum(axis=3), 1.0, atol=1e-14)
        tables = np.random.default_rng(2).dirichlet(np.ones(3), size=(len(members), 64))
        chain = chain_of(model, joint_policy(tables, 3))
        np.testing.assert_allclose(chain.sum(axis=1), 1.0, atol=1e-12)
        absent = [n for n in range(3) if n not in members]
        for n in absent:  # every next state has the absent places empty
            nxt = [s for s in range(64) if g.local_states(s)[n] != 0]
            assert np.all(chain[:, nxt] == 0)


@pytest.mark.parametrize("members", [(0, 1, 2), (0, 2)])
def test_exact_agrees_with_monte_carlo(members):
    g = game3()
    tables = np.random.default_rng(3).dirichlet(np.ones(3), size=(len(members), 64))
    J, G = exact_joint(g.joint_model(members), tables)
    mc = monte_carlo(g, tables, members, rollouts=16, rounds=1500, burn_in=50, seed=4)
    # two 95 % half-widths: about four standard errors of the rollouts' mean
    assert abs(mc.J - J) <= 2 * mc.J_half_width
    assert np.all(np.abs(mc.G - G) <= 2 * mc.G_half_width)
    assert 0.0 < J < 1.0 and np.all((0.0 <= G) & (G <= 1.0))


# ------------------------------------------------------------------------------ LP


def test_lp_at_three_users_both_constraints_bind():
    g = game3()  # q = (0.4, 0.9), b = (0.5, 0.12)
    model = g.joint_model()
    free = lp_joint(model, (10.0, 10.0))
    energy = lp_joint(model, (0.5, 10.0))
    both = lp_joint(model, g.b)
    assert free.j_star < energy.j_star < both.j_star
    assert np.all(free.lambda_star == 0) and free.G[0] > 0.5
    assert energy.G[0] == pytest.approx(0.5, abs=1e-7) and energy.lambda_star[1] == 0
    # with both: both bind, both prices positive (0.9 = q of the better AP, and 1.25)
    np.testing.assert_allclose(both.G, g.b, atol=1e-7)
    assert np.all(both.lambda_star > 0.1)
    np.testing.assert_allclose(both.lambda_star, [0.9, 1.25], atol=1e-6)
    assert both.j_star == pytest.approx(0.2554347826, abs=1e-8)
    with pytest.raises(RuntimeError, match="infeasible"):
        lp_joint(model, (0.5, 0.08))

    # J* bounds every product policy: J + lambda* (G - b) >= J*, and J >= J* when feasible.
    # Policies near "end users send inward, the middle one idles" (J = 0.299, G = (0.48,
    # 0.099): feasible), mixed with random ones; about half of them are feasible
    rng = np.random.default_rng(8)
    base = np.zeros((3, 64, 3))
    base[0, :, RIGHT] = base[1, :, IDLE] = base[2, :, LEFT] = 1.0
    feasible = 0
    for k in range(30):
        eps = rng.uniform(0.0, 0.3) if k % 3 else 1.0
        tables = (1 - eps) * base + eps * rng.dirichlet(np.ones(3), size=(3, 64))
        J, G = exact_joint(model, tables)
        assert J + both.lambda_star @ (G - g.b) >= both.j_star - 1e-9
        assert J >= free.j_star - 1e-12
        if np.all(G <= g.b):
            feasible += 1
            assert J >= both.j_star
    assert feasible >= 5


# ------------------------------------------------------------------------ features


def test_critic_alternatives_bit_identical():
    g = Wireless(4)
    rng = np.random.default_rng(5)
    for _ in range(200):
        k = int(rng.integers(1, 5))
        members = tuple(sorted(rng.choice(4, size=k, replace=False).tolist()))
        actions = tuple(int(a) for a in rng.integers(3, size=k))
        state = int(rng.integers(g.n_states))
        index = int(rng.integers(k))
        alt = g.critic_features_alternatives(state, members, actions, index)
        assert alt.shape == (3, g.critic_dim)
        for a in range(3):
            acts = list(actions)
            acts[index] = a
            single = g.critic_features(state, members, tuple(acts))
            assert np.array_equal(alt[a], single)
        assert np.all(np.isfinite(alt)) and set(np.unique(alt)) <= {0.0, 1.0}
        assert np.all(alt.sum(axis=1) == k)  # one one per member
        absent = [n for n in range(4) if n not in members]
        blocks = alt.reshape(3, 4, 24)
        assert np.all(blocks[:, absent] == 0)


def test_critic_sees_collisions():
    g = game3()
    x = s3(1, 1, 0)
    alone = g.critic_features(x, (0, 1, 2), (RIGHT, RIGHT, IDLE))
    crash = g.critic_features(x, (0, 1, 2), (RIGHT, LEFT, IDLE))
    # user 0: x = 1, a = right, o = 0 / 1
    assert alone[2 * (3 * 1 + RIGHT) + 0] == 1 and crash[2 * (3 * 1 + RIGHT) + 1] == 1
    # an empty neighbour aiming at the same AP is no transmitter
    quiet = g.critic_features(s3(1, 0, 0), (0, 1, 2), (RIGHT, LEFT, IDLE))
    assert quiet[2 * (3 * 1 + RIGHT) + 0] == 1


def test_actor_features():
    g = Wireless(5)
    for n in range(5):
        for state in [0, 1, 777, g.n_states - 1]:
            psi = g.actor_features(n, state)
            assert psi.shape == (3, 192) and not psi.flags.writeable
            assert np.all(psi.sum(axis=1) == 1) and set(np.unique(psi)) <= {0.0, 1.0}
            xs = [0] + g.local_states(state) + [0]
            j = 16 * xs[n] + 4 * xs[n + 1] + xs[n + 2]
            assert [int(np.argmax(psi[a])) for a in range(3)] == [3 * j, 3 * j + 1, 3 * j + 2]
    np.testing.assert_array_equal(g.actor_features(0, 0), g.actor_features(4, 0))


# ------------------------------------------------------------------------- refusals


@pytest.mark.parametrize("n_agents, params, match", [
    (5, WirelessParams(q=(0.4, 0.9, 0.4)), r"q must hold n_agents - 1 = 4"),
    (5, WirelessParams(p=1.2), r"p must be a probability in \[0, 1\]"),
    (5, WirelessParams(p=float("nan")), r"p must be a probability"),
    (3, WirelessParams(q=(0.4, -0.1)), r"q\[1\] must be a probability"),
    (3, WirelessParams(q_edge=2.0), r"q_edge must be a probability"),
    (3, WirelessParams(b=(0.5,)), r"b must hold 2 bounds"),
    (3, WirelessParams(b=(0.5, float("inf"))), r"b must be finite"),
    (3, WirelessParams(b=("a", 1)), r"b must hold 2 real numbers"),
    (3, WirelessParams(features="paper"), r"features must be one of"),
    (1, WirelessParams(), r"n_agents must be an integer in \[2, 8\]"),
    (9, WirelessParams(), r"n_agents must be an integer in \[2, 8\]"),
])
def test_bad_parameters(n_agents, params, match):
    with pytest.raises(ValueError, match=match):
        Wireless.from_params(n_agents, params)


def test_from_params_wants_params():
    with pytest.raises(ValueError, match="WirelessParams"):
        Wireless.from_params(3, {"p": 0.5})


@pytest.mark.parametrize("state, members, actions, match", [
    (0, (0, 3), (0, 0), r"member id 3 .* below n_agents = 3"),
    (0, (0, 1), (0, 3), r"actions must be in \[0, 3\)"),
    (0, (0, 1), (0, -1), r"actions must be in"),
    (0, (0, 1), (0,), r"one per member"),
    (0, (1, 0), (0, 0), r"ascending"),
    (0, (), (), r"non-empty"),
    (64, (0,), (0,), r"state must be an integer index in \[0, 64\)"),
    (1.0, (0,), (0,), r"state must be an integer"),
])
def test_bad_inputs(state, members, actions, match):
    g = game3()
    with pytest.raises(ValueError, match=match):
        g.step(state, members, actions, np.random.default_rng(0))
    with pytest.raises(ValueError, match=match):
        g.critic_features(state, members, actions)


def test_bad_feature_and_model_inputs():
    g = game3()
    with pytest.raises(ValueError, match=r"index must be a member position"):
        g.critic_features_alternatives(0, (0, 1), (0, 0), 2)
    with pytest.raises(ValueError, match=r"agent_id must be an integer in \[0, 3\)"):
        g.actor_features(3, 0)
    with pytest.raises(ValueError, match=r"below n_agents"):
        g.joint_model((0, 5))
    with pytest.raises(ValueError, match="Monte Carlo"):
        Wireless(8).joint_model()


# ------------------------------------------------------------------------ membership


def test_absent_place_empties_and_stays_empty():
    g = game3()
    rng = np.random.default_rng(12)
    s = s3(3, 3, 3)
    for t in range(100):
        s, c, gg = g.step(s, (0, 2), (RIGHT, LEFT), rng)
        assert g.local_states(s)[1] == 0
        assert c.shape == (2,) and gg.shape == (2, 2)
    # the absent place neither collides nor reports: user 0 alone at AP 0, user 2 at AP 1
    nxt, c, gg = g.step(s3(1, 3, 1), (0, 2), (RIGHT, LEFT), Draws((0.0, 0.0), (NO,) * 3))
    assert g.local_states(nxt) == [0, 0, 0]
    assert c.tolist() == [0.0, 0.0] and gg.tolist() == [[1, 0], [1, 0]]
    # averages over the members: one drop of an end user among two members
    model = g.joint_model((0, 2))
    a = joint_index((IDLE, IDLE), 3)
    assert model.cost[s3(1, 1, 0), a] == 0.5 and model.constraint[s3(1, 1, 0), a, 1] == 0.5
    assert model.cost[s3(0, 1, 0), a] == 0.0  # the absent place's packet is nobody's cost
