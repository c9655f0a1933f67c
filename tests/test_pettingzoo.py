"""The PettingZoo adapter (environment/pettingzoo.py) over the small constrained ParallelEnv of
tests/pz_env.py: the env passes PettingZoo's own checkers, the adapter's steps are the env's
tables, seeded alike they run alike, episodes join end to end, every refusal says what is wrong,
and its Monte Carlo (J, G) agrees with the exact evaluation of the tabular game the env is."""

from __future__ import annotations

import functools
import json
import os

import numpy as np
import pytest

pytest.importorskip("pettingzoo", reason="the pettingzoo extra is not installed")

import pz_env  # noqa: E402  (tests/ is on sys.path: conftest.py's folder)
from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

import runtime.games  # noqa: E402
from environment import evaluation  # noqa: E402
from environment.pettingzoo import PettingZooGame, PettingZooParams  # noqa: E402

TESTS = os.path.dirname(os.path.abspath(__file__))
B2 = (0.5, 0.5)
L = pz_env.L


def game(n_agents=2, factory="pz_env:make", **params):
    """The adapter over pz_env's env; ``params`` of the adapter, ``kw_`` of the env."""
    kwargs = {k[3:]: v for k, v in params.items() if k.startswith("kw_")}
    rest = {k: v for k, v in params.items() if not k.startswith("kw_")}
    rest.setdefault("b", B2)
    if kwargs:
        rest["env_kwargs"] = json.dumps(kwargs)
    return PettingZooGame(n_agents, PettingZooParams(env=factory, **rest))


def local(s: int) -> tuple[int, int]:
    return divmod(s, L)  # (x_0, x_1): a_0 most significant


# -- the test env itself ---------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs", [
    {"max_cycles": 10},
    {"max_cycles": 10, "cost_key": "cost"},
    {"max_cycles": 10, "early": 3},
    {"max_cycles": 7, "start": 2},
    {"max_cycles": 10, "n_actions": (2, 3)},
], ids=["K2", "K1", "early", "start", "sizes"])
def test_the_test_env_passes_pettingzoos_checkers(kwargs):
    parallel_api_test(pz_env.make(**kwargs), num_cycles=40)
    parallel_seed_test(functools.partial(pz_env.make, **kwargs), num_cycles=20)


# -- steps -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("params,K,cost_of", [
    ({}, 2, lambda g: g),
    ({"costs": "costs"}, 2, lambda g: g),
    ({"kw_cost_key": "cost", "b": (0.5,)}, 1, lambda g: g[:1]),
    ({"kw_cost_key": "cost", "costs": "cost", "b": (0.5,)}, 1, lambda g: g[:1]),
    ({"costs": "pz_env:first_cost", "b": (0.5,)}, 1, lambda g: g[:1]),
], ids=["auto-costs", "costs", "auto-cost", "cost", "function"])
def test_a_step_is_the_envs_tables(params, K, cost_of):
    g = game(**params)
    assert (g.n_states, g.n_actions, g.n_constraints) == (L * L, pz_env.A, K)
    assert g.b.tolist() == list(params.get("b", B2))
    rng = np.random.default_rng(3)
    s = g.initial_state(rng)
    steps = 0
    for t in range(50):
        acts = tuple(int(a) for a in rng.integers(pz_env.A, size=2))
        x0, x1 = local(s)
        s_next, c, gg = g.step(s, (0, 1), acts, rng)
        assert isinstance(s_next, int) and 0 <= s_next < g.n_states
        assert c.shape == (2,) and gg.shape == (2, K)
        assert c.dtype == gg.dtype == np.float64
        # c_n = -reward_n = COST[x_n, a_n, a_other]; g_n from infos
        assert c.tolist() == [pz_env.COST[x0, acts[0], acts[1]], pz_env.COST[x1, acts[1], acts[0]]]
        assert gg.tolist() == [cost_of(pz_env.CONSTRAINT[x0, acts[0]]).tolist(),
                               cost_of(pz_env.CONSTRAINT[x1, acts[1]]).tolist()]
        assert local(s_next) == tuple(g.env.x)
        s = s_next
        steps += 1
    assert steps == 50 and g.episodes == 1  # max_cycles = 0: one endless episode


def trajectory(g, seed, steps=200):
    rng = np.random.default_rng(seed)
    s = g.initial_state(rng)
    out = [s]
    for _ in range(steps):
        acts = tuple(int(a) for a in rng.integers(pz_env.A, size=2))
        s, c, gg = g.step(s, (0, 1), acts, rng)
        out.append((s, c.tolist(), gg.tolist()))
    return out


@pytest.mark.parametrize("kwargs", [{}, {"kw_max_cycles": 7}, {"kw_max_cycles": 9, "kw_early": 4}])
def test_the_same_seed_gives_the_same_trajectory(kwargs):
    one, two = trajectory(game(**kwargs), 11), trajectory(game(**kwargs), 11)
    assert len(one) == len(two) == 201
    assert one == two
    assert trajectory(game(**kwargs), 12) != one


def test_the_env_is_seeded_from_cmarls_generator_as_documented():
    g = game(kw_max_cycles=3)
    rng = np.random.default_rng(5)
    ref = np.random.default_rng(5)
    s = g.initial_state(rng)
    assert g.env.resets == [int(ref.integers(2**32))]  # one draw: the reset's seed
    for t in range(3):
        s, _, _ = g.step(s, (0, 1), (0, 1), rng)
    # no draws during the episode, one for the reset at its end
    assert g.env.resets[1:] == [int(ref.integers(2**32))]
    assert rng.bit_generator.state == ref.bit_generator.state


def test_an_episode_that_ends_is_followed_at_once_by_the_next():
    g = game(kw_max_cycles=5)
    rng = np.random.default_rng(0)
    s = g.initial_state(rng)
    for t in range(1, 16):
        s, c, gg = g.step(s, (0, 1), (1, 0), rng)
        assert np.all(c > 0) and np.all(gg > 0)  # the last step of an episode reports too
        assert g.env.t == t % 5  # truncated after 5 steps, reset at once
        assert g.episodes == 1 + t // 5
        assert local(s) == tuple(g.env.x)  # at a reset: the reset's state
    assert len(g.env.resets) == 4


def test_an_agent_done_early_reports_nothing_until_the_reset():
    g = game(kw_max_cycles=5, kw_early=2)
    rng = np.random.default_rng(1)
    s = g.initial_state(rng)
    seen = []
    for t in range(1, 11):
        before = local(s)
        s, c, gg = g.step(s, (0, 1), (1, 1), rng)
        k = (t - 1) % 5 + 1  # the step within its episode
        seen.append(k)
        assert c[0] > 0 and np.all(gg[0] > 0)
        if k <= 2:
            assert c[1] > 0 and np.all(gg[1] > 0)
        else:  # a_1 terminated after step 2: no action sent (the env would refuse it), 0 costs
            assert c[1] == 0 and np.all(gg[1] == 0)
        if 2 <= k < 5:
            assert g.env.agents == ["a_0"]
        if 3 <= k < 5:
            assert local(s)[1] == before[1]  # its last observation stays in s
    assert seen == [1, 2, 3, 4, 5] * 2 and g.episodes == 3


def test_spaces_that_start_elsewhere_are_mapped_to_indices():
    g = game(kw_start=2, kw_max_cycles=4)
    rng = np.random.default_rng(2)
    s = g.initial_state(rng)
    for _ in range(20):  # the env refuses an action outside its space
        x0, x1 = local(s)
        s, c, _ = g.step(s, (0, 1), (1, 0), rng)
        assert c[0] == pz_env.COST[x0, 1, 0]
        assert local(s) == tuple(g.env.x)


def test_the_three_state_rules():
    by_obs = trajectory(game(kw_max_cycles=6), 4)
    assert trajectory(game(kw_max_cycles=6, state="state"), 4) == by_obs
    g = game(kw_max_cycles=6, state="pz_env:total", n_states=5)
    assert g.n_states == 5 and g.actor_dim == 5 * pz_env.A
    summed = trajectory(g, 4)
    assert summed[0] == sum(local(by_obs[0]))
    assert [r[0] for r in summed[1:]] == [sum(local(r[0])) for r in by_obs[1:]]
    assert [r[1:] for r in summed[1:]] == [r[1:] for r in by_obs[1:]]
    # the state rules need a Discrete space only where they read one
    assert game(kw_box_obs=True, state="state").n_states == L * L


def test_an_absent_agent_can_play_a_fixed_action():
    g = game(absent_action=1)
    rng = np.random.default_rng(6)
    s = g.initial_state(rng)
    x0, _ = local(s)
    s, c, gg = g.step(s, (0,), (0,), rng)
    assert c.shape == (1,) and gg.shape == (1, 2)
    assert c[0] == pz_env.COST[x0, 0, 1]  # the env saw a_1 play action 1


def test_features_are_tabular():
    g = game()
    assert g.actor_dim == 9 * 2 and g.critic_dim == 9 * 3
    psi = g.actor_features(0, 4)
    assert psi.shape == (2, 18) and psi[1, 4 * 2 + 1] == 1 and psi.sum() == 2
    phi = g.critic_features(4, (0, 1), (1, 1))
    assert phi.shape == (27,) and phi[4 * 3] == 1 and phi[4 * 3 + 2] == 1
    alts = g.critic_features_alternatives(4, (0, 1), (1, 1), 0)
    assert np.array_equal(alts[0], g.critic_features(4, (0, 1), (0, 1)))


# -- refusals --------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_agents,params,says", [
    (2, {"factory": ""}, "set env"),
    (2, {"factory": "pz_env"}, "'module:callable'"),
    (2, {"factory": "no_such_module_here:make"}, "cannot import 'no_such_module_here'"),
    (2, {"factory": "pz_env:nope"}, "has no 'nope'"),
    (2, {"factory": "pz_env:not_an_env"}, "not a pettingzoo ParallelEnv"),
    (2, {"factory": "pz_env:make_aec"}, "aec_to_parallel"),
    (2, {"kw_bogus": 1}, "the env factory failed"),
    (2, {"env_kwargs": "{not json"}, "env_kwargs must be a JSON object or a TOML inline table"),
    (2, {"env_kwargs": "[1, 2]"}, "env_kwargs must be"),
    (2, {"b": ()}, "set b"),
    (2, {"b": (float("inf"),)}, "finite"),
    (2, {"costs": "bogus"}, "costs must be one of"),
    (2, {"costs": "cost"}, "K = 1"),
    (2, {"costs": "pz_env:nope"}, "has no 'nope'"),
    (2, {"state": "bogus"}, "state must be one of"),
    (2, {"state": "pz_env:total"}, "set n_states"),
    (2, {"n_states": 3}, "state function only"),
    (2, {"absent_action": -2}, "absent_action"),
    (2, {"absent_action": 2}, "below 2"),
    (3, {}, "set agents = 2"),
    (1, {}, "set agents = 2"),
    (2, {"kw_box_obs": True}, "not a gymnasium.spaces.Discrete"),
    (2, {"kw_n_actions": [3, 2], "absent_action": 2}, "every agent has, below 2"),
    (2, {"state": "pz_env:total", "n_states": 5000}, "tabular features would not fit"),
], ids=lambda x: str(x)[:40])
def test_what_cannot_run_is_refused_with_a_reason(n_agents, params, says):
    with pytest.raises(ValueError) as err:
        game(n_agents, **params)
    assert says in str(err.value), str(err.value)


@pytest.fixture
def started():
    g = game()
    rng = np.random.default_rng(8)
    return g, g.initial_state(rng), rng


def test_agents_cannot_leave_or_join(started):
    g, s, rng = started
    with pytest.raises(ValueError, match=r"agents \[1\] are missing .* cannot leave"):
        g.step(s, (0,), (0,), rng)
    with pytest.raises(ValueError, match="none can join"):
        g.step(s, (0, 1, 2), (0, 0, 0), rng)
    with pytest.raises(ValueError, match="ascending"):
        g.step(s, (1, 0), (0, 0), rng)
    with pytest.raises(ValueError, match=r"actions must be in \[0, 2\)"):
        g.step(s, (0, 1), (0, 2), rng)
    assert g.step(s, (0, 1), (0, 1), rng)[1].shape == (2,)  # nothing moved before


def test_a_step_from_another_state_is_refused(started):
    g, s, rng = started
    with pytest.raises(ValueError, match=f"the env is at state {s}"):
        g.step((s + 1) % g.n_states, (0, 1), (0, 0), rng)
    with pytest.raises(ValueError, match=r"state must be an integer index in \[0, 9\)"):
        g.step(9, (0, 1), (0, 0), rng)


@pytest.mark.parametrize("params,says", [
    ({"kw_cost_key": "none"}, "infos['a_0'] has no 'costs' (K numbers) or 'cost'"),
    ({"kw_cost_key": "cost"}, "is a scalar (K = 1) but b has 2 bounds"),
    ({"kw_cost_key": "cost", "costs": "costs"}, "infos['a_0'] has no 'costs' (costs = 'costs')"),
    ({"b": (0.5, 0.5, 0.5)}, "infos['a_0']['costs'] must be 3 numbers"),
])
def test_costs_missing_from_infos_are_refused(params, says):
    g = game(**params)
    rng = np.random.default_rng(0)
    s = g.initial_state(rng)
    with pytest.raises(ValueError) as err:
        g.step(s, (0, 1), (0, 0), rng)
    assert says in str(err.value), str(err.value)


def test_a_restarted_server_starts_a_new_episode():
    g = game()  # no initial_state: an environment server resumed in a fresh process
    rng = np.random.default_rng(9)
    s, c, _ = g.step(4, (0, 1), (0, 0), rng)
    assert g.episodes == 1 and c.shape == (2,)
    assert local(s) == tuple(g.env.x)


# -- evaluation ------------------------------------------------------------------------------------


def test_a_fork_is_independent(started):
    g, s, rng = started
    f = g.fork()
    assert f.env is not g.env and f.n_states == g.n_states
    trajectory(f, 1, steps=30)
    assert g.env.t == 0 and g._state == s
    g.step(s, (0, 1), (0, 0), rng)  # the run's game goes on where it was
    # a factory handed over as a callable, not named
    h = PettingZooGame(2, PettingZooParams(b=B2), factory=functools.partial(pz_env.make,
                                                                            max_cycles=3))
    assert h.fork().env.max_cycles == 3 and trajectory(h.fork(), 2, 10) == trajectory(h, 2, 10)


@pytest.mark.parametrize("policy", ["uniform", "random"])
def test_monte_carlo_agrees_with_the_exact_evaluation_of_the_same_game(policy, started):
    g, s, _ = started
    model = pz_env.joint_model()
    np.testing.assert_allclose(model.transition.sum(axis=2), 1.0)
    if policy == "uniform":
        tables = np.full((2, 9, 2), 0.5)
    else:
        tables = np.random.default_rng(0).dirichlet(np.full(2, 0.5), size=(2, 9))
    J, G = evaluation.exact_joint(model, tables)
    mc = evaluation.monte_carlo(g, tables, rollouts=16, rounds=1000, burn_in=50)
    assert mc.rollouts == 16 and mc.rounds == 1000
    assert 0 < mc.J_half_width < 0.01 and np.all(mc.G_half_width < 0.01)
    assert abs(mc.J - J) <= mc.J_half_width, (mc.J, J, mc.J_half_width)
    assert np.all(np.abs(mc.G - G) <= mc.G_half_width), (mc.G, G, mc.G_half_width)
    assert g._state == s and g.env.t == 0  # judged on a fork: the run's env did not move


# -- action sets of their own sizes ----------------------------------------------------------------


def test_agents_with_action_spaces_of_their_own_sizes():
    """Discrete(2) and Discrete(3): n_actions is the larger, each agent's own size is its
    actions_of, and an action beyond an agent's own set is refused by name."""
    g = game(kw_n_actions=[2, 3])
    assert (g.n_actions, g.actions_of(0), g.actions_of(1)) == (3, 2, 3)
    s = g.initial_state(np.random.default_rng(3))
    rng = np.random.default_rng(4)
    with pytest.raises(ValueError, match=r"agent 0 has 2 actions: its action must be in \[0, 2\)"):
        g.step(s, (0, 1), (2, 0), rng)
    nxt, c, gc = g.step(s, (0, 1), (1, 2), rng)  # agent 1's third action is its own
    assert c.shape == (2,) and gc.shape == (2, 2)


def masked_policy(seed, counts=(2, 3)):
    """Random tables (2, 9, 3) of agents whose action sets are ``counts``."""
    p = np.random.default_rng(seed).dirichlet(np.full(3, 0.5), size=(2, 9))
    p[0, :, counts[0]:] = 0.0
    return p / p.sum(axis=2, keepdims=True)


def test_monte_carlo_agrees_with_the_exact_evaluation_where_action_sets_differ():
    g = game(kw_n_actions=[2, 3])
    model = pz_env.joint_model(n_actions=(2, 3))
    assert model.playable.sum() == 6 and model.playable.size == 9
    tables = masked_policy(1)
    J, G = evaluation.exact_joint(model, tables)
    mc = evaluation.monte_carlo(g, tables, rollouts=16, rounds=1000, burn_in=50)
    assert abs(mc.J - J) <= mc.J_half_width, (mc.J, J, mc.J_half_width)
    assert np.all(np.abs(mc.G - G) <= mc.G_half_width), (mc.G, G, mc.G_half_width)


def test_the_lp_leaves_out_the_joint_actions_no_agent_can_play():
    """The LP over the playable joint actions equals the LP over all of them where the others
    cost too much to be wanted, and lies above the LP of a market where both have 3 actions."""
    b = np.array([0.55, 0.55])
    own = evaluation.lp_joint(pz_env.joint_model(n_actions=(2, 3)), b)
    priced = evaluation.lp_joint(pz_env.joint_model(n_actions=(2, 3), playable_only=False), b)
    wide = evaluation.lp_joint(pz_env.joint_model(n_actions=(3, 3)), b)
    assert abs(own.j_star - priced.j_star) < 1e-7, (own.j_star, priced.j_star)
    np.testing.assert_allclose(own.lambda_star, priced.lambda_star, atol=1e-6)
    assert own.j_star > wide.j_star + 1e-4  # agent 0's third action would have helped
    for seed in range(4):  # a bound: no product policy of the market does better
        assert evaluation.exact_joint(pz_env.joint_model(n_actions=(2, 3)),
                                      masked_policy(seed))[0] >= own.j_star - 1e-9


def test_it_is_judged_by_monte_carlo_without_a_bound():
    g = game()
    assert evaluation.evaluation_kind(g) == "monte carlo"
    assert evaluation.lp_bound(g) is None


# -- as a registered game --------------------------------------------------------------------------


@pytest.fixture
def registered(monkeypatch):
    """The game under its name, as the BUILTIN line proposed in docs/pettingzoo.md makes it."""
    monkeypatch.setitem(runtime.games._loaded, "pettingzoo", PettingZooGame)


def test_a_config_names_the_env_and_its_kwargs(registered):
    from environment import game_from_config, make_game
    from runtime.config import ConfigError, load_config, parse_override

    sets = dict(parse_override(x) for x in [
        "game=pettingzoo", "game.pettingzoo.env=pz_env:make",
        'game.pettingzoo.env_kwargs={"max_cycles": 5}', "game.b=[0.5, 0.4]", "agents=2"])
    assert sets["game.pettingzoo.env_kwargs"] == '{"max_cycles": 5}'  # JSON is no TOML: a str
    cfg = load_config("paper", None, sets)
    assert cfg.param("b") == (0.5, 0.4) and cfg.param("env") == "pz_env:make"
    g = game_from_config(cfg)
    assert isinstance(g, PettingZooGame) and g.env.max_cycles == 5
    again = load_config(None, None, None, text=cfg.as_toml())
    assert again.game_params == cfg.game_params
    toml_kwargs = load_config("paper", None, {**sets, "game.pettingzoo.env_kwargs":
                                              "max_cycles = 7, cost_key = 'costs'"})
    assert game_from_config(toml_kwargs).env.max_cycles == 7
    assert make_game("pettingzoo", 2, env="pz_env:make", b=(0.5,), costs="pz_env:first_cost")
    with pytest.raises(ConfigError, match="set agents = 2"):
        load_config("paper", None, {**sets, "agents": 3})
    with pytest.raises(ConfigError, match="set env"):
        load_config("paper", None, {"game": "pettingzoo", "agents": 2, "game.b": 0.5})


def test_a_loopback_run(registered, tmp_path, monkeypatch, capsys):
    from cmarl.loopback_run import run_loopback
    from runtime.config import load_config

    # the recorder's Monte Carlo, smaller: this test checks the run, not the estimate
    monkeypatch.setattr(evaluation, "monte_carlo", functools.partial(
        evaluation.monte_carlo, rollouts=4, rounds=200, burn_in=20))
    cfg = load_config("paper", None, {
        "agents": 2, "steps": 300, "eval_every": 100, "log_every": 10, "transport": "loopback",
        "game": "pettingzoo", "game.pettingzoo.env": "pz_env:make",
        "game.pettingzoo.env_kwargs": '{"max_cycles": 40}', "game.pettingzoo.b": [0.5, 0.5]})
    summary = run_loopback(cfg, str(tmp_path), quiet=True, figures=False)
    assert summary["game"] == "pettingzoo" and summary["evaluation"] == "monte carlo"
    assert summary["steps"] == 300 and summary["live_agents"] == [0, 1]
    assert summary["lp_bound"] is None and len(summary["G"]) == 2
    assert 0 < summary["J"] < 1 and all(0 < x < 1 for x in summary["G"])
    # estimated, so the summary gives the estimate's 95 % intervals, and the table prints them
    mc = summary["monte_carlo"]
    assert (mc["rollouts"], mc["rounds"]) == (4, 200) and len(mc["G_ci95"]) == 2
    assert 0 < mc["J_ci95"] < 1 and all(0 <= x < 1 for x in mc["G_ci95"])
    from recorder.summary import print_summary

    print_summary({**summary, "steps_per_s": 1.0}, str(tmp_path), figures=False)
    out = capsys.readouterr().out
    assert "Monte Carlo J (final joint policy)" in out and "+- " in out
    assert "LP bound J*" in out and "none" in out


def test_agents_with_their_own_action_sets_learn_on_both_engines_alike(registered, tmp_path,
                                                                      monkeypatch):
    """Discrete(2) beside Discrete(3): agent 0's policy gives its missing third action exactly
    0 in every state, agent 1 plays its own, and the fast path writes loopback's bytes."""
    from cmarl.loopback_run import run_loopback
    from lab.fast import run_fast
    from runtime.config import load_config

    monkeypatch.setattr(evaluation, "monte_carlo", functools.partial(
        evaluation.monte_carlo, rollouts=4, rounds=200, burn_in=20))
    cfg = load_config("paper", None, {
        "agents": 2, "steps": 300, "eval_every": 100, "log_every": 10, "transport": "loopback",
        "beta0": 50.0, "game": "pettingzoo", "game.pettingzoo.env": "pz_env:make",
        "game.pettingzoo.env_kwargs": '{"n_actions": [2, 3]}', "game.pettingzoo.b": [0.5, 0.5]})
    run_loopback(cfg, str(tmp_path / "loopback"), quiet=True, figures=False)
    run_fast(cfg, str(tmp_path / "fast"), figures=False)
    assert (tmp_path / "loopback" / "metrics.csv").read_bytes() == \
        (tmp_path / "fast" / "metrics.csv").read_bytes()
    policy = np.load(tmp_path / "loopback" / "policy.npy")
    assert policy.shape == (2, 9, 3)
    assert np.all(policy[0, :, 2] == 0.0) and np.all(policy[1, :, 2] > 0.0)
    np.testing.assert_allclose(policy.sum(axis=2), 1.0)
    assert not np.allclose(policy[1], 1 / 3)  # it learned


# -- a whole run over Zenoh ------------------------------------------------------------------------


@pytest.mark.zenoh
@pytest.mark.run
@pytest.mark.skipif("pettingzoo" not in runtime.games.BUILTIN,
                    reason='"pettingzoo" is not in runtime.games.BUILTIN: the role processes of '
                           "a run cannot find the game (docs/pettingzoo.md)")
def test_a_zenoh_run_hosts_the_env(tmp_path):
    from zhelpers import Launched

    steps = 400
    # the role processes import the env's module by name: tests/ on their PYTHONPATH
    path = os.pathsep.join(p for p in (TESTS, os.environ.get("PYTHONPATH", "")) if p)
    run = Launched(str(tmp_path / "run"), "--steps", str(steps), "--agents", "2",
                   "--set", "eval_every=400", "--set", "game=pettingzoo",
                   "--set", "game.pettingzoo.env=pz_env:make",
                   "--set", 'game.pettingzoo.env_kwargs={"max_cycles": 40, "n_actions": [2, 3]}',
                   "--set", "game.pettingzoo.b=[0.5, 0.5]", env={"PYTHONPATH": path})
    assert run.wait() == 0, run.stderr_text[-2000:]
    s = run.summary()
    assert s["game"] == "pettingzoo" and s["evaluation"] == "monte carlo"
    assert s["steps"] == steps and s["live_agents"] == [0, 1] and s["events"] == []
    assert 0 < s["J"] < 1 and len(s["G"]) == 2
    policy = np.load(os.path.join(run.out_dir, "policy.npy"))  # its own action set: Discrete(2)
    assert policy.shape == (2, 9, 3) and np.all(policy[0, :, 2] == 0.0)
