"""The game checker (environment/check.py): the built-in games pass it, and each broken game
below, one defect each, fails exactly the check that names its defect."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

import runtime.games
from environment import make_game
from environment.check import CHECKS, Result, check_game, closed_classes, main
from environment.features import OneHotFeatures
from environment.game import JointModel, joint_actions

S, A, N, K = 3, 2, 2, 2
_rng = np.random.default_rng(1234)
TRANSITION = _rng.dirichlet(np.full(S, 2.0), size=(S, A, A))  # (s, a_0, a_1, s')
COST = _rng.random((S, A, A, N))  # c_n(s, a_0, a_1)
CONSTRAINT = _rng.random((S, A, A, N, K))  # g_{n,k}(s, a_0, a_1)


@dataclass(frozen=True)
class TinyParams:
    b: tuple = field(default=(0.8, 0.8), metadata={"doc": "the two constraint bounds"})


class Tiny(OneHotFeatures):
    """A correct game: two places, three states, two actions, K = 2; an absent place plays 0."""

    name = "tiny"
    Params = TinyParams
    n_agents, n_states, n_actions, n_constraints = N, S, A, K
    transition_table = TRANSITION

    def __init__(self, b=(0.8, 0.8)):
        self.b = np.array(b, dtype=np.float64)
        self.init_features()

    @classmethod
    def from_params(cls, n_agents, params):
        if n_agents != N:
            raise ValueError(f"the tiny game has {N} agents, got {n_agents}")
        return cls(b=params.b)

    def initial_state(self, rng):
        return int(rng.integers(S))

    def _profile(self, members, actions):
        x = [0] * N
        for i, a in zip(members, actions):
            x[i] = int(a)
        return tuple(x)

    def draw(self, p, rng):
        return int(min(np.searchsorted(np.cumsum(p), rng.random(), "right"), S - 1))

    def step(self, state, members, actions, rng):
        x = self._profile(members, actions)
        nxt = self.draw(self.transition_table[(state, *x)], rng)
        ids = list(members)
        return nxt, COST[(state, *x)][ids].copy(), CONSTRAINT[(state, *x)][ids].copy()

    def joint_model(self, members):
        members = tuple(members)
        acts = joint_actions(len(members), A)
        ids = list(members)
        cost = np.empty((S, len(acts)))
        constraint = np.empty((S, len(acts), K))
        transition = np.empty((S, len(acts), S))
        for s in range(S):
            for j, a in enumerate(acts):
                x = self._profile(members, a)
                cost[s, j] = COST[(s, *x)][ids].mean()
                constraint[s, j] = CONSTRAINT[(s, *x)][ids].mean(axis=0)
                transition[s, j] = self.transition_table[(s, *x)]
        return JointModel(members, A, cost, constraint, transition=transition)


# -- one defect each ------------------------------------------------------------------------------


class WrongShapeCosts(Tiny):
    def step(self, state, members, actions, rng):
        nxt, c, g = super().step(state, members, actions, rng)
        return nxt, c[:, None], g  # (N, 1), not (N,)


class NaNCost(Tiny):
    def step(self, state, members, actions, rng):
        nxt, c, g = super().step(state, members, actions, rng)
        if state == 1:
            c[0] = np.nan
        return nxt, c, g


class GlobalRNG(Tiny):
    def draw(self, p, rng):  # the global generator, not the one given: runs cannot be replayed
        return int(min(np.searchsorted(np.cumsum(p), np.random.random(), "right"), S - 1))


class RowsSumTo09(Tiny):
    def joint_model(self, members):
        m = super().joint_model(members)
        return JointModel(m.members, A, m.cost, m.constraint, transition=0.9 * m.transition)


_reducible = TRANSITION.copy()
_reducible[0] = np.eye(S)[0]  # state 0 absorbing
_reducible[1:, :, :, 0] = 0.0  # states 1 and 2 never reach it: a second closed class
_reducible /= _reducible.sum(axis=-1, keepdims=True)


class Reducible(Tiny):
    transition_table = _reducible


class NaNActorFeatures(Tiny):
    def actor_features(self, agent_id, state):
        psi = super().actor_features(agent_id, state).copy()
        if state == 2:
            psi[0, 0] = np.nan
        return psi


class UnboundedCriticFeatures(Tiny):
    def _critic_row(self, state, counts, n):  # single calls and alternatives alike
        return 1e7 * super()._critic_row(state, counts, n)


class AlternativesNotBitIdentical(Tiny):
    def critic_features_alternatives(self, state, members, actions, index):
        alts = super().critic_features_alternatives(state, members, actions, index)
        return np.where(alts > 0, np.nextafter(alts, 2.0), alts)  # one ulp off


class LyingTables(Tiny):
    def joint_model(self, members):
        m = super().joint_model(members)
        return JointModel(m.members, A, m.cost + 0.3, m.constraint, transition=m.transition)


class TinyOwnSets(Tiny):
    """Agent 0 has one action of the two: actions_of, a step that refuses its second, and
    tables that say so (their unplayable rows left at zero: never read)."""

    def actions_of(self, agent_id):
        return 1 if agent_id == 0 else A

    def step(self, state, members, actions, rng):
        if 0 in members and actions[list(members).index(0)] != 0:
            raise ValueError("agent 0 has one action")
        return super().step(state, members, actions, rng)

    def joint_model(self, members):
        m = super().joint_model(members)
        counts = tuple(self.actions_of(n) for n in m.members)
        t = m.transition.copy()
        own = JointModel(m.members, A, m.cost, m.constraint, transition=t, action_counts=counts)
        t[:, ~own.playable] = 0.0
        return own


class OwnSetsUntold(TinyOwnSets):
    def joint_model(self, members):
        m = super().joint_model(members)
        return JointModel(m.members, A, m.cost, m.constraint, transition=m.transition)


class NoActions(Tiny):
    def actions_of(self, agent_id):
        return 0


@dataclass(frozen=True)
class UndocumentedParams:
    b: tuple = field(default=(0.8, 0.8), metadata={"doc": "the two constraint bounds"})
    scale: float = 1.0  # no doc


class ParamWithoutDoc(Tiny):
    Params = UndocumentedParams

    @classmethod
    def from_params(cls, n_agents, params):
        return cls(b=params.b)


NAMES = [name for name, _ in CHECKS]


def failures(results: list[Result]) -> dict[str, str]:
    return {r.name: r.detail for r in results if not r.ok}


def test_every_check_reports_once_in_order():
    results = check_game(Tiny(), quick=True)
    assert [r.name for r in results] == NAMES == [
        "attributes", "shapes", "seeding", "finite-costs", "bounded-features", "tables",
        "ergodicity", "exact-vs-mc", "lp-bound", "params"]
    assert failures(results) == {}, failures(results)
    assert all("\n" not in r.detail for r in results)
    assert "lambda*" in results[NAMES.index("lp-bound")].detail
    assert results[0].line().startswith("ok   attributes: tiny: N = 2")


def test_a_game_whose_agents_have_action_sets_of_their_own_sizes_passes():
    results = check_game(TinyOwnSets(), quick=True)
    assert failures(results) == {}, failures(results)
    assert "own actions (1, 2)" in results[0].detail
    assert not any(r.detail.startswith("skipped") for r in results)


def test_cournot_passes():
    results = check_game(make_game("cournot", 3), seed=0)
    assert failures(results) == {}, failures(results)
    assert not any(r.detail.startswith("skipped") for r in results)  # all judged, tables too


@pytest.mark.parametrize("game, check, phrases", [
    (WrongShapeCosts(), "shapes", ["costs has shape (2, 1), expected (2,)"]),
    (NaNCost(), "finite-costs", ["non-finite costs", "state 1", "nan"]),
    (GlobalRNG(), "seeding", ["seeded alike", "different trajectories"]),
    (RowsSumTo09(), "tables", ["transition[", "sums to 0.9, not 1"]),
    (Reducible(), "ergodicity", ["no unique stationary distribution", "2 closed classes",
                                 "{0}", "{1, 2}"]),
    (NaNActorFeatures(), "bounded-features", ["actor_features(", ", 2)", "not finite"]),
    (UnboundedCriticFeatures(), "bounded-features", ["critic features unbounded", "1e+07"]),
    (AlternativesNotBitIdentical(), "shapes", ["critic_features_alternatives(",
                                                "not bit-identical"]),
    (LyingTables(), "exact-vs-mc", ["J of random policy", "exact", "Monte Carlo",
                                   "CI half-widths"]),
    (Tiny(b=(-0.1, -0.1)), "lp-bound", ["infeasible", "G <= b = [-0.1, -0.1]"]),
    (ParamWithoutDoc(), "params", ["scale has no doc"]),
    (OwnSetsUntold(), "tables", ["action_counts are None", "gives (1, 2)"]),
    (NoActions(), "attributes", ["actions_of(0) = 0", "[1, n_actions = 2]"]),
], ids=lambda x: type(x).__name__ if isinstance(x, Tiny) else None)
def test_one_defect_fails_one_check(game, check, phrases):
    failed = failures(check_game(game, quick=True))
    assert list(failed) == [check], failed
    for phrase in phrases:
        assert phrase in failed[check], (phrase, failed[check])


def test_what_depends_on_a_failed_check_says_skipped():
    results = {r.name: r for r in check_game(RowsSumTo09(), quick=True)}
    for name in ("ergodicity", "exact-vs-mc", "lp-bound"):
        assert results[name].ok and results[name].detail.startswith("skipped:"), results[name]
        assert "see tables" in results[name].detail


def test_closed_classes():
    chain = np.array([[1.0, 0, 0, 0], [0, 0.5, 0.5, 0], [0, 1, 0, 0], [0.5, 0, 0, 0.5]])
    assert [c.tolist() for c in closed_classes(chain)] == [[0], [1, 2]]


def test_a_game_that_raises_is_a_failure_not_a_traceback():
    class Raises(Tiny):
        def step(self, state, members, actions, rng):
            raise KeyError("boom")

    class NoSizes:
        name = "bare"

    results = check_game(Raises(), quick=True)
    assert len(results) == len(NAMES)
    failed = failures(results)
    assert "step" in failed["shapes"] and "KeyError" in failed["shapes"]
    assert "tables" not in failed and "params" not in failed  # they do not step
    results = check_game(NoSizes(), quick=True)
    assert len(results) == len(NAMES) and "n_agents must be an integer" in results[0].detail


def test_a_deterministic_game_passes_seeding_with_a_warning():
    class Deterministic(Tiny):
        transition_table = np.broadcast_to(np.eye(S)[[1, 2, 0]][:, None, None, :],
                                           (S, A, A, S))

    seeding = check_game(Deterministic(), quick=True)[NAMES.index("seeding")]
    assert seeding.ok and "warning" in seeding.detail


def test_wireless_at_three_agents():
    from environment.wireless import Wireless, WirelessParams

    feasible = Wireless.from_params(3, WirelessParams(b=(0.5, 0.3)))
    assert failures(check_game(feasible, quick=True)) == {}
    # the default b = (0.5, 0.14) is feasible at 5 users only (docs/wireless.md): at 3 the
    # end users cannot miss under 0.14, and the checker says so, alone
    failed = failures(check_game(Wireless.from_params(3, WirelessParams()), quick=True))
    assert list(failed) == ["lp-bound"] and "infeasible" in failed["lp-bound"]


# -- main ----------------------------------------------------------------------------------------


def test_main_cournot_exits_0(capsys):
    assert main(["cournot", "--agents", "2", "--quick", "--seed", "3"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0].split()[-1] for line in out] == NAMES
    assert all(line.startswith("ok   ") for line in out)


@pytest.mark.parametrize("argv, says", [
    (["no-such-game"], "no game named 'no-such-game'"),
    (["cournot", "--set", "game.cournot.h=oops"], "h must be a number"),
    (["cournot", "--agents", "0"], "agents must be at least 1"),
    ([], "required"),
])
def test_main_bad_config_exits_2_in_one_line(argv, says, capsys):
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("cmarl check-game: ") and says in lines[0]


def test_main_broken_game_exits_1(monkeypatch, capsys):
    monkeypatch.setitem(runtime.games._loaded, "broken", NaNCost)
    assert main(["broken", "--agents", "2", "--quick", "--set", "game.b=[0.9, 0.9]"]) == 1
    out = capsys.readouterr().out.splitlines()
    assert len(out) == len(NAMES)
    assert [line for line in out if line.startswith("FAIL")] == [
        next(line for line in out if line.startswith("FAIL finite-costs: non-finite costs"))]
    assert "b = (0.9, 0.9)" in out[0]
