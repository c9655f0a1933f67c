"""The fast path (lab/fast.py) against the per-agent learning rule and the per-agent runtime.

Pieces first (batched game, weights, sampling, local and consensus updates against
agent/learner.py), then whole runs: fast-path metrics.csv equal to run_loopback's on every logged
value, and the two baselines behave as they must.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from agent.dual import DualRule
from agent.learner import (AgentState, LocalResult, StepSizes, Transition, consensus_update,
                           local_update, sample_action, softmax_policy)
from runtime.config import load_config
from lab.fast import (BatchState, Uniforms, WeightStream, batched_consensus, batched_local_update,
    batched_sample, batched_softmax, policy_tables, run_fast)
from runtime.seeds import ROLE_TOPOLOGY, role_rng
from environment import game_from_config
from cmarl.loopback_run import run_loopback
from environment.batched import BatchedCournot

N = 5
FEATURES = ("paper", "structured")


def game_of(features: str, n: int = N):
    return game_from_config(load_config("paper", None, {"game.features": features, "agents": n}))


# -- the batched game -----------------------------------------------------------------------------


@pytest.mark.parametrize("features", FEATURES)
def test_batched_game_equals_game(features):
    game = game_of(features)
    bg = BatchedCournot(game, range(N))
    rng = np.random.default_rng(1)
    for _ in range(200):
        s = int(rng.integers(10))
        acts = rng.integers(10, size=N)
        ids, a = tuple(range(N)), tuple(int(x) for x in acts)
        alts = bg.critic_alternatives(s, acts)
        for n in range(N):
            assert np.array_equal(alts[n], game.critic_features_alternatives(s, ids, a, n))
        r1, r2 = np.random.default_rng(7), np.random.default_rng(7)
        s1, c1, g1 = game.step(s, ids, a, r1)
        s2, c2, g2 = bg.step(s, acts, r2)
        assert s1 == s2 and np.array_equal(c1, c2) and np.array_equal(g1, g2)
        assert r1.random() == r2.random()  # the same number of draws
    for n in range(N):
        for s in range(10):
            assert np.array_equal(bg.actor_table[n, s], game.actor_features(n, s))


@pytest.mark.parametrize("topology", ["erdos_renyi", "ring", "complete", "pairwise"])
@pytest.mark.parametrize("n", [1, 2, 5, 9])
def test_weight_stream_is_the_generator_in_round_order(topology, n):
    from topology import make_generator

    cfg = load_config("paper", None, {"topology": topology, "edge_prob": 0.4})
    gen = make_generator(topology, **({"edge_prob": 0.4} if topology == "erdos_renyi" else {}))
    stream = WeightStream(cfg, n, role_rng(3, ROLE_TOPOLOGY))
    ref = role_rng(3, ROLE_TOPOLOGY)
    for _ in range(600):  # more than one block
        assert np.array_equal(stream.next(), gen(n, ref))


def test_uniforms_are_the_agents_streams_one_by_one():
    rngs = [role_rng(4, 3, n) for n in range(3)]
    refs = [role_rng(4, 3, n) for n in range(3)]
    u = Uniforms(rngs)
    for _ in range(5000):
        assert np.array_equal(u.next(), [r.random() for r in refs])


def test_batched_sample_equals_sample_action():
    rng = np.random.default_rng(2)
    for _ in range(300):
        theta = rng.normal(0, 3, size=(N, 4))
        psi = rng.random((N, 10, 4))
        pi = batched_softmax(theta, psi)
        u = rng.random(N)
        got = batched_sample(pi, u)
        for n in range(N):
            ref = softmax_policy(theta[n], psi[n])
            np.testing.assert_allclose(pi[n], ref, rtol=0, atol=1e-15)

            class One:
                def random(self, _u=u[n]):
                    return _u

            assert got[n] == sample_action(pi[n], One())


# -- the learning rule, batched -------------------------------------------------------------------


def random_states(rng, dc, da):
    return [AgentState(rng.normal(size=da), rng.normal(size=dc), rng.random(1) * 5,
                       rng.random(1), float(rng.normal()), rng.random(1), rng.random(1))
            for _ in range(N)]


def stack(states) -> BatchState:
    return BatchState(np.stack([s.theta for s in states]), np.stack([s.critic for s in states]),
                      np.stack([s.multiplier for s in states]),
                      np.stack([s.constraint_avg for s in states]),
                      np.array([s.lagrangian_avg for s in states]),
                      np.stack([s.tracker for s in states]),
                      np.stack([s.tracker_prev for s in states]))


PID = {"dual": "pid", "pid_kp": 40.0, "pid_kd": 300.0, "pid_margin": 0.01,
       "pid_i_margin": 0.02}


@pytest.mark.parametrize("features", FEATURES)
@pytest.mark.parametrize("theta_max", [np.inf, 0.7])
@pytest.mark.parametrize("dual", ["paper", "pid"])
def test_batched_local_and_consensus_updates_equal_the_learner(features, theta_max, dual):
    over = PID if dual == "pid" else {}
    cfg = load_config("tuned", None, {"theta_max": float(theta_max), **over}) \
        if theta_max != np.inf else load_config("paper", None, over)
    steps = StepSizes.from_config(cfg)
    rule = DualRule.from_config(cfg)
    game = game_of(features)
    bg = BatchedCournot(game, range(N))
    b = np.asarray(game.b)
    rng = np.random.default_rng(5)
    for t in (0, 3, 1000):
        states = random_states(rng, game.critic_dim, game.actor_dim)
        s, s_next = int(rng.integers(10)), int(rng.integers(10))
        a, a_next = rng.integers(10, size=N), rng.integers(10, size=N)
        cost, g = rng.normal(size=N), rng.random((N, 1))
        alts, alts_next = bg.critic_alternatives(s, a), bg.critic_alternatives(s_next, a_next)
        alpha, beta, gamma = steps.at(t)
        local, g_before = batched_local_update(
            stack(states), cost, g, alts, alts_next[np.arange(N), a_next], bg.actor_table[:, s],
            a, alpha, beta, b, cfg.theta_max, dual=rule)
        refs = []
        for n in range(N):
            x = Transition(float(cost[n]), g[n], alts[n, a[n]], alts_next[n, a_next[n]], alts[n],
                           game.actor_features(n, s), int(a[n]))
            ref = local_update(states[n], x, t, steps, b, cfg.theta_max, rule)
            refs.append(ref)
            for name in ("theta", "critic", "multiplier", "constraint_avg", "tracker",
                         "tracker_prev"):
                np.testing.assert_allclose(getattr(local, name)[n], getattr(ref.state, name),
                                           rtol=1e-13, atol=1e-13, err_msg=name)
            assert local.lagrangian_avg[n] == pytest.approx(ref.state.lagrangian_avg, abs=1e-13)
            assert np.array_equal(g_before[n], ref.constraint_avg_before)
        # consensus with a fresh Erdos-Renyi matrix: the agents' rows hold the nonzero entries
        xi = WeightStream(cfg, N, role_rng(t, ROLE_TOPOLOGY)).next()
        mixed = batched_consensus(local, g_before, xi, gamma, b, cfg.lambda_max, dual=rule)
        for n in range(N):
            nz = np.flatnonzero(xi[n] > 0)
            own = AgentState(local.theta[n], local.critic[n], local.multiplier[n],
                             local.constraint_avg[n], float(local.lagrangian_avg[n]),
                             local.tracker[n], local.tracker_prev[n])
            ref = consensus_update(LocalResult(own, g_before[n]), t, xi[n, nz],
                                   [local.critic[j] for j in nz],
                                   [local.multiplier[j] for j in nz], steps, b, cfg.lambda_max,
                                   [local.tracker[j] for j in nz], rule)
            assert np.array_equal(mixed.critic[n], ref.critic)  # same order: the same bits
            assert np.array_equal(mixed.multiplier[n], ref.multiplier)
            assert np.array_equal(mixed.tracker[n], ref.tracker)
            assert np.array_equal(mixed.tracker_prev[n], ref.tracker_prev)


def test_policy_tables_equal_the_learner():
    game = game_of("paper")
    bg = BatchedCournot(game, range(N))
    theta = np.random.default_rng(0).normal(0, 2, size=(N, game.actor_dim))
    tables = policy_tables(theta, bg.actor_table)
    for n in range(N):
        for s in range(10):
            np.testing.assert_allclose(tables[n, s], softmax_policy(theta[n],
                                       game.actor_features(n, s)), rtol=0, atol=1e-15)


# -- whole runs -----------------------------------------------------------------------------------


def read_rows(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def assert_same_metrics(dir_a, dir_b, tol=1e-9):
    head_a, rows_a = read_rows(dir_a / "metrics.csv")
    head_b, rows_b = read_rows(dir_b / "metrics.csv")
    assert head_a == head_b
    assert len(rows_a) == len(rows_b)
    evaluated = 0
    for ra, rb in zip(rows_a, rows_b):
        assert ra[:2] == rb[:2]  # round, live
        for name, x, y in zip(head_a, ra, rb):
            assert (x == "") == (y == ""), (ra[0], name)
            if x != "":
                assert abs(float(x) - float(y)) <= tol, (ra[0], name, x, y)
        evaluated += ra[head_a.index("J")] != ""
    return len(rows_a), evaluated


@pytest.mark.parametrize("preset,overrides", [
    ("paper", {}),  # random features
    ("tuned", {}),  # structured features, projections, offsets, the PID dual
    ("tuned", {"topology": "pairwise", "lambda_init": 5.0, "game.noise": 0.1, "agents": 3,
               "pid_kd": 500.0, "pid_i_margin": 0.002}),
    ("oracle", {}),  # the paper's dual on structured features
    # the wireless game (K = 2) through the view derived from its per-agent calls
    ("wireless-tuned", {"agents": 3, "game.q": [0.4, 0.9], "game.b": [0.5, 0.12],
                        "dual": "paper", "eval_every": 500}),
    ("wireless-tuned", {"agents": 3, "game.q": [0.4, 0.9], "game.b": [0.5, 0.12],
                        "dual": "pid", "pid_kp": 20.0, "eval_every": 500}),
])
def test_fast_path_equals_the_per_agent_runtime(tmp_path, preset, overrides):
    cfg = load_config(preset, None, {"steps": 2000, "seed": 11, **overrides})
    loop = run_loopback(cfg, str(tmp_path / "loopback"), quiet=True, figures=False)
    fast = run_fast(cfg, str(tmp_path / "fast"), figures=False)
    rows, evaluated = assert_same_metrics(tmp_path / "loopback", tmp_path / "fast")
    assert rows == 2000 // cfg.log_every + 1 and evaluated == 2000 // cfg.eval_every + 1
    for key in ("J", "lambda_spread"):
        assert fast[key] == pytest.approx(loop[key], abs=1e-9)
    assert fast["engine"] == "fast" and fast["mode"] == "distributed"
    assert (tmp_path / "fast" / "summary.json").exists()
    assert (tmp_path / "fast" / "policy.npy").exists()


def test_fast_path_writes_figures(tmp_path):
    cfg = load_config("tuned", None, {"steps": 300, "seed": 0})
    run_fast(cfg, str(tmp_path))
    assert (tmp_path / "multipliers.png").stat().st_size > 0
    assert (tmp_path / "objective.png").stat().st_size > 0


@pytest.fixture(scope="module")
def baselines(tmp_path_factory):
    out = {}
    for mode in ("distributed", "centralized", "independent"):
        d = tmp_path_factory.mktemp(mode)
        cfg = load_config("oracle", None, {"steps": 4000, "seed": 2})  # the paper's dual
        run_fast(cfg, str(d), mode=mode, figures=False)
        head, body = read_rows(d / "metrics.csv")
        rows = [dict(zip(head, r)) for r in body]
        with open(d / "summary.json") as fh:
            out[mode] = (rows, json.load(fh))
    return out


def lam_of(row):
    return np.array([float(row[f"lambda_{n}"]) for n in range(N)])


def test_centralized_baseline_shares_one_multiplier(baselines):
    rows, summary = baselines["centralized"]
    assert summary["mode"] == "centralized"
    for r in rows:
        lam = lam_of(r)
        assert np.all(lam == lam[0])
        assert float(r["critic_disagreement"]) == 0.0  # critic disagreement: critics averaged exactly
    assert lam_of(rows[-1])[0] > 0


def test_independent_learners_do_not_reach_consensus(baselines):
    ind, _ = baselines["independent"]
    dist, _ = baselines["distributed"]
    spread_ind = float(ind[-1]["lambda_spread"])
    lam = lam_of(ind[-1])
    lam_init = load_config("oracle").lambda_init
    # agent 4 has m = 0: its own constraint cost is always below b, so its multiplier only
    # falls; agent 2 (m = 0.5) sees the largest constraint costs and the largest multiplier
    assert lam[4] == lam.min() < lam_init < lam[2] == lam.max()
    spread_dist = float(dist[-1]["lambda_spread"])
    assert spread_ind > 100 * spread_dist
    assert spread_ind > 0.5


def test_unknown_mode_is_refused(tmp_path):
    with pytest.raises(ValueError, match="mode must be one of"):
        run_fast(load_config("paper", None, {"steps": 10}), str(tmp_path), mode="solo")
