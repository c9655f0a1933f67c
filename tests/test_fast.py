"""The fast path (lab/fast.py) against the agent's learner and the per-agent runtime.

Pieces first (batched game, weights, sampling, the rule's steps one agent at a time against all
at once), then whole runs: the fast path's metrics.csv equal to run_loopback's, byte for byte,
and the two baselines behave as they must.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from dataclasses import replace

from agent.dual import DualRule
from agent.learner import Learner
from agent.policy import policy_from_config
from agent.rule import State, StepSizes, Transitions, consensus_update, local_update, sample
from runtime.config import ConfigError, load_config
from lab.fast import Uniforms, WeightStream, run_fast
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


def test_the_fast_path_draws_as_the_agents_do():
    """One uniform per agent and action, from each agent's stream: the fast path's sample of
    all agents at once equals each agent's Learner.act."""
    game = game_of("structured")
    cfg = load_config("tuned", None, {"policy": "mlp_softmax"})
    policy = policy_from_config(cfg, game.actor_dim)
    rng = np.random.default_rng(2)
    bg = BatchedCournot(game, range(N))
    learners = [Learner(n, cfg, game) for n in range(N)]
    for _ in range(100):
        theta = rng.normal(0, 3, size=(N, policy.n_params))
        s = int(rng.integers(10))
        u = rng.random(N)
        got = sample(policy.forward(theta, bg.actor_table[:, s])[0], u)
        for n, lr in enumerate(learners):
            lr.state = replace(lr.state, theta=theta[n])

            class One:
                def random(self, _u=u[n]):
                    return _u

            assert got[n] == lr.act(s, One())


# -- the rule: one agent at a time (the role's) against all at once (the fast path's) -------------


PID = {"dual": "pid", "pid_kp": 40.0, "pid_kd": 300.0, "pid_margin": 0.01,
       "pid_i_margin": 0.02, "pid_smooth": 0.9}
RULES = {
    "linear, paper dual": {},
    "linear, pid dual": PID,
    "mlp, paper dual": {"policy": "mlp_softmax", "mlp_hidden": 8},
    "mlp, pid dual": {"policy": "mlp_softmax", "mlp_hidden": 8, **PID},
    "linear, pid, trimmed": {"consensus": "trimmed", **PID},
    "mlp, pid, trimmed": {"policy": "mlp_softmax", "mlp_hidden": 8, "consensus": "trimmed",
                          **PID},
}


@pytest.mark.parametrize("features", FEATURES)
@pytest.mark.parametrize("rule", list(RULES))
def test_the_roles_learners_and_the_fast_path_take_the_same_steps(features, rule):
    """N Learners (the agent role's, N = 1 each) and the fast path's one batched State, fed the
    same transitions and Erdos-Renyi weights for 60 rounds from lambda_init = 5 with projections
    on: every number they hold agrees to 1e-12 (in fact to the bit: one rule)."""
    cfg = load_config("tuned", None, {"game.features": features, "lambda_init": 5.0,
                                      **RULES[rule]})
    game = game_of(features)
    bg = BatchedCournot(game, range(N))
    steps, dual = StepSizes.from_config(cfg), DualRule.from_config(cfg)
    policy = policy_from_config(cfg, game.actor_dim)
    trim = cfg.trim_f if cfg.consensus == "trimmed" else 0
    b = np.asarray(game.b)
    learners = [Learner(n, cfg, game) for n in range(N)]
    batch = State.initial(policy.initial(range(N), cfg.seed), game.critic_dim, 1,
                          cfg.lambda_init)
    weights = WeightStream(cfg, N, role_rng(9, ROLE_TOPOLOGY))
    rng = np.random.default_rng(5)
    for t in range(60):
        s, s_next = int(rng.integers(10)), int(rng.integers(10))
        a, a_next = rng.integers(10, size=N), rng.integers(10, size=N)
        cost, g = rng.normal(size=N), rng.random((N, 1))
        alts, alts_next = bg.critic_alternatives(s, a), bg.critic_alternatives(s_next, a_next)
        x = Transitions(cost, g, alts, alts_next[np.arange(N), a_next], bg.actor_table[:, s], a)
        local, before = local_update(batch, x, t, steps, b, cfg.theta_max, policy, dual)
        xi = weights.next()
        batch = consensus_update(local, before, t, xi, steps, b, dual, trim_f=trim)
        for n, lr in enumerate(learners):
            lr.local(t, float(cost[n]), g[n], s, int(a[n]), alts[n], alts_next[n, a_next[n]],
                     restart=False)
        shared = [lr.shared() for lr in learners]
        for n, lr in enumerate(learners):
            nz = [j for j in range(N) if xi[n, j] > 0 or j == n]
            lr.mix(t, xi[n, nz], [shared[j] for j in nz if j != n], nz.index(n))
    for n, lr in enumerate(learners):
        for name in State.__slots__:
            np.testing.assert_allclose(getattr(lr.state, name), getattr(batch, name)[n],
                                       rtol=1e-12, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(lr.policy_table(),
                                   policy.tables(batch.theta, bg.actor_table)[n], rtol=0,
                                   atol=1e-12)
    assert np.all(batch.multiplier != cfg.lambda_init) and np.ptp(batch.critic) > 0  # work done


# -- whole runs -----------------------------------------------------------------------------------


def read_rows(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def assert_same_metrics(dir_a, dir_b, tol=0.0):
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
               "pid_kd": 500.0, "pid_i_margin": 0.002, "pid_smooth": 0.95}),
    ("oracle", {}),  # the paper's dual on structured features
    # the wireless game (K = 2) through the view derived from its per-agent calls
    ("wireless-tuned", {"agents": 3, "game.q": [0.4, 0.9], "game.b": [0.5, 0.12],
                        "dual": "paper", "eval_every": 500}),
    ("wireless-tuned", {"agents": 3, "game.q": [0.4, 0.9], "game.b": [0.5, 0.12],
                        "dual": "pid", "pid_kp": 20.0, "eval_every": 500}),
    ("tuned", {"policy": "mlp_softmax"}),  # the neural policy
    ("tuned", {"policy": "mlp_softmax", "consensus": "trimmed", "mlp_hidden": 4}),
    ("tuned", {"consensus": "trimmed", "trim_f": 2}),  # W-MSR mixing
])
def test_fast_path_equals_the_per_agent_runtime(tmp_path, preset, overrides):
    """The same rule at N = 1 in every agent and at N at once: metrics.csv byte for byte."""
    cfg = load_config(preset, None, {"steps": 2000, "seed": 11, **overrides})
    loop = run_loopback(cfg, str(tmp_path / "loopback"), quiet=True, figures=False)
    fast = run_fast(cfg, str(tmp_path / "fast"), figures=False)
    rows, evaluated = assert_same_metrics(tmp_path / "loopback", tmp_path / "fast")
    assert rows == 2000 // cfg.log_every + 1 and evaluated == 2000 // cfg.eval_every + 1
    assert (tmp_path / "fast" / "metrics.csv").read_bytes() == \
        (tmp_path / "loopback" / "metrics.csv").read_bytes()
    for key in ("J", "lambda_spread"):
        assert fast[key] == loop[key]
    assert fast["engine"] == "fast" and fast["mode"] == "distributed"
    assert (tmp_path / "fast" / "summary.json").exists()
    assert (tmp_path / "fast" / "policy.npy").exists()


@pytest.mark.parametrize("preset,overrides,mode", [
    ("tuned", {}, "distributed"),  # the PID dual, structured features
    ("paper", {"policy": "mlp_softmax", "mlp_hidden": 4}, "distributed"),
    ("tuned", {"consensus": "trimmed", "trim_f": 1}, "distributed"),  # seed by seed
    ("wireless-tuned", {"agents": 3, "game.q": [0.4, 0.9], "game.b": [0.5, 0.12],
                        "eval_every": 200}, "distributed"),
    ("tuned", {}, "centralized"),
    ("tuned", {}, "independent"),
])
def test_seeds_batched_write_what_each_seed_writes_alone(tmp_path, preset, overrides, mode):
    """run_fast_seeds steps S seeds' agents as one axis of S N: every run directory's
    metrics.csv and policy.npy byte for byte run_fast's for that seed alone."""
    from lab.fast import run_fast_seeds

    cfgs = [load_config(preset, None, {"steps": 600, "seed": s, **overrides}) for s in (4, 0, 9)]
    for c in cfgs:
        run_fast(c, str(tmp_path / f"alone{c.seed}"), mode=mode, figures=False)
    done = []
    batch = run_fast_seeds(cfgs, [str(tmp_path / f"batch{c.seed}") for c in cfgs], mode=mode,
                           figures=False, progress=done.append)
    assert done[-1] == 600 and [s["seed"] for s in batch] == [4, 0, 9]
    assert batch[0]["batch_seeds"] == [4, 0, 9]
    for c in cfgs:
        for name in ("metrics.csv", "policy.npy"):
            assert (tmp_path / f"batch{c.seed}" / name).read_bytes() == \
                (tmp_path / f"alone{c.seed}" / name).read_bytes(), (c.seed, name)


def test_a_batch_differs_in_the_seed_only(tmp_path):
    from lab.fast import run_fast_seeds

    a, b = (load_config("tuned", None, {"steps": 10, "seed": 0, "beta0": x}) for x in (1.0, 2.0))
    with pytest.raises(ValueError, match="differs in the seed only"):
        run_fast_seeds([a, b], [str(tmp_path / "a"), str(tmp_path / "b")])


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


def test_what_the_fast_path_cannot_run_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="honest agents only"):
        run_fast(load_config("tuned", None, {"steps": 10, "faulty_agent": 1}), str(tmp_path))
    with pytest.raises(ConfigError, match="nothing to trim"):
        run_fast(load_config("tuned", None, {"steps": 10, "consensus": "trimmed"}),
                 str(tmp_path), mode="independent")


def test_unknown_mode_is_refused(tmp_path):
    with pytest.raises(ValueError, match="mode must be one of"):
        run_fast(load_config("paper", None, {"steps": 10}), str(tmp_path), mode="solo")


def test_a_pid_run_writes_what_its_step_1_uses(tmp_path):
    """With dual = "pid", metrics.csv holds each agent's effective multiplier beside the
    gossiped one (both engines alike: the byte-equality cases above include pid runs), inside
    [0, lambda_max] and not the gossiped one; a paper-dual run has no such columns."""
    cfg = load_config("tuned", None, {"steps": 600, "seed": 2})
    s = run_fast(cfg, str(tmp_path / "pid"), figures=False)
    head, body = read_rows(tmp_path / "pid" / "metrics.csv")
    eff = [head.index(f"eff_lambda_{n}") for n in range(N)]
    lam = [head.index(f"lambda_{n}") for n in range(N)]
    assert head[-1] == "eff_lambda_spread"
    values = np.array([[float(r[i]) for i in eff] for r in body])
    gossiped = np.array([[float(r[i]) for i in lam] for r in body])
    assert np.all((values >= 0) & (values <= cfg.lambda_max))
    assert np.any(values != gossiped)
    assert s["eff_lambda_spread"] == pytest.approx(float(body[-1][-1]), abs=0)
    assert len(s["eff_lambda_mean"]) == 1
    paper = run_fast(load_config("paper", None, {"steps": 100}), str(tmp_path / "paper"),
                     figures=False)
    assert not any(c.startswith("eff_") for c in read_rows(tmp_path / "paper" / "metrics.csv")[0])
    assert "eff_lambda_spread" not in paper
