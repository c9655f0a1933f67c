"""Trimmed (W-MSR) consensus and a faulty agent that gossips plausible wrong multipliers.
The loopback runs use the oracle preset (the paper's dual near lambda* = 12.3, so that the
multipliers' drag is easy to state) on the complete graph, which for 5 agents is 3-robust:
the (2F+1)-robustness W-MSR needs against F = 1 faulty neighbour."""

from __future__ import annotations

import csv
import os

import numpy as np
import pytest

from agent.dual import DualRule
from agent.rule import State, consensus_update, mix, shared, trimmed_mix
from cmarl.loopback_run import run_loopback
from runtime.config import ConfigError, load_config

from test_learner import PAPER_STEPS, T


def trimmed_one(w, v, own, f):
    """trimmed_mix of one agent (N = 1): weights (M,) over v (M, D), its own row ``own``."""
    out = trimmed_mix(np.asarray(w, dtype=float)[None], np.asarray(v, dtype=float),
                      np.array([own]), f)
    assert out.shape == (1, v.shape[1])
    return out[0]


def test_trimming_drops_the_extremes_and_keeps_the_weights_summing_to_one():
    """f = 1, by hand: the largest value above one's own and the smallest below are dropped
    coordinate by coordinate, their weight going to one's own value."""
    w = np.full(5, 0.2)
    v = np.array([[0.1, 5.0], [0.5, 4.0], [0.3, 3.0], [0.2, 2.0], [25.0, -9.0]])
    out = trimmed_one(w, v, 0, 1)
    # coordinate 0: 25 (the largest above 0.1) dropped, nothing below 0.1
    assert out[0] == pytest.approx(0.2 * (0.1 + 0.5 + 0.3 + 0.2) + 0.2 * 0.1)
    # coordinate 1: nothing above 5, the smallest below (-9) dropped
    assert out[1] == pytest.approx(0.2 * (5 + 4 + 3 + 2) + 0.2 * 5)
    # a constant vector is a fixed point: the weights of every coordinate still sum to one
    assert np.allclose(trimmed_one(w, np.ones((5, 3)), 2, 1), 1.0)


def _trimmed_by_definition(w, v, own, f):
    """W-MSR one coordinate at a time, as its definition reads: rank the others' values above
    (largest first) and below (smallest first) the own one, ties in id order, drop f of each."""
    out = np.zeros(v.shape[1])
    for c in range(v.shape[1]):
        others = [i for i in range(len(w)) if i != own]
        above = sorted((i for i in others if v[i, c] > v[own, c]), key=lambda i: (-v[i, c], i))
        below = sorted((i for i in others if v[i, c] < v[own, c]), key=lambda i: (v[i, c], i))
        dropped = set(above[:f] + below[:f])
        out[c] = sum(w[i] * v[i, c] for i in range(len(w)) if i not in dropped) \
            + sum(w[i] for i in dropped) * v[own, c]
    return out


def test_trimming_is_its_definition_coordinate_by_coordinate_ties_included():
    """Random cases, many of them with ties, against the definition written out."""
    rng = np.random.default_rng(3)
    for trial in range(2000):
        m, d, f = int(rng.integers(1, 8)), int(rng.integers(1, 6)), int(rng.integers(0, 4))
        # small integers: many ties, between the others and with the own value
        v = rng.integers(-3, 4, size=(m, d)).astype(float) if trial % 2 else \
            rng.normal(size=(m, d))
        w = rng.dirichlet(np.ones(m))
        own = int(rng.integers(0, m))
        np.testing.assert_allclose(trimmed_one(w, v, own, f),
                                   _trimmed_by_definition(w, v, own, f), rtol=0, atol=1e-12)


def test_trimming_rows_are_independent():
    """Three agents trimming the same vectors with their own weights and own rows: row n is
    agent n's N = 1 call, bit for bit."""
    rng = np.random.default_rng(4)
    for _ in range(200):
        m, d, f = int(rng.integers(1, 8)), int(rng.integers(1, 6)), int(rng.integers(0, 4))
        v = rng.integers(-3, 4, size=(m, d)).astype(float)
        W = rng.dirichlet(np.ones(m), size=3)
        own = rng.integers(0, m, size=3)
        out = trimmed_mix(W, v, own, f)
        for n in range(3):
            assert np.array_equal(out[n], trimmed_one(W[n], v, own[n], f))


def test_a_non_neighbour_is_not_trimmed_and_takes_no_trimming_slot():
    """A zero weight (a non-neighbour in the full matrix the fast path passes) takes no part:
    by hand, own value 0, f = 1, agent 1 (weight 0) at 10: of the neighbours' 5 and 1 above 0,
    5 is the one dropped; counting agent 1 would drop 10 instead and keep 5."""
    v = np.array([[0.0], [10.0], [5.0], [1.0]])
    out = trimmed_one([0.25, 0.0, 0.25, 0.5], v, 0, 1)
    assert out[0] == pytest.approx((0.25 + 0.25) * 0.0 + 0.5 * 1.0, abs=1e-15)
    assert abs(out[0] - (0.25 * 5.0 + 0.5 * 1.0)) > 1.0


def test_trimming_with_a_full_matrix_is_over_each_rows_neighbours_and_itself():
    """Row n of a full (N, N) matrix with zeros: W-MSR over its positive-weight neighbours plus
    itself, as if only they had been passed."""
    rng = np.random.default_rng(5)
    for trial in range(300):
        n, d, f = int(rng.integers(2, 8)), int(rng.integers(1, 5)), int(rng.integers(1, 3))
        v = rng.integers(-3, 4, size=(n, d)).astype(float) if trial % 2 else \
            rng.normal(size=(n, d))
        W = rng.dirichlet(np.ones(n), size=n) * (rng.random((n, n)) < 0.5)
        W[np.arange(n), np.arange(n)] += rng.uniform(0.01, 0.5, n)  # a self-weight
        W /= W.sum(axis=1, keepdims=True)
        if trial % 3 == 0:
            W[0, 0] = 0.0  # even an agent that gives itself no weight trims around its value
        own = np.arange(n)
        out = trimmed_mix(W, v, own, f)
        for r in range(n):
            idx = np.flatnonzero((W[r] > 0) | (own == r))
            pos = int(np.flatnonzero(idx == r)[0])
            np.testing.assert_allclose(out[r], _trimmed_by_definition(W[r, idx], v[idx], pos, f),
                                       rtol=0, atol=1e-12)
            assert np.array_equal(out[r], trimmed_one(W[r, idx], v[idx], pos, f))


@pytest.mark.parametrize("own", range(5))
def test_an_honest_value_stays_within_the_honest_values_whatever_one_liar_says(own):
    """With one liar among 5 and f = 1, the result is inside the honest values' range."""
    rng = np.random.default_rng(own)
    w = rng.dirichlet(np.ones(5))
    for lie in (-1e6, -3.0, 0.0, 7.0, 1e6):
        v = rng.normal(size=(5, 4))
        liar = (own + 1) % 5
        v[liar] = lie
        honest = np.delete(v, liar, axis=0)
        out = trimmed_one(w, v, own, 1)
        assert np.all(out >= honest.min(axis=0) - 1e-12)
        assert np.all(out <= honest.max(axis=0) + 1e-12)
    # without a liar and with nothing to trim, it is the paper's weighted average
    same = np.tile(np.arange(4.0), (5, 1))
    assert np.array_equal(trimmed_one(w, same, own, 1), mix(w[None], same)[0])


def test_consensus_update_trims_when_asked():
    """consensus_update with trim_f mixes [w~ | lambda | y] by trimmed_mix (its own row at its
    own index when it is given no vectors) and then takes the multiplier and tracking steps;
    a liar's lambda_max does not reach an honest multiplier."""
    rng = np.random.default_rng(6)
    n, dc = 4, 3
    lam = np.array([[1.0], [1.1], [0.9], [30.0]])  # agent 3 lies
    local = State(rng.normal(size=(n, 2)), rng.normal(size=(n, dc)), lam, rng.random((n, 1)),
                  rng.normal(size=n), rng.random((n, 1)), rng.random((n, 1)), rng.random((n, 1)))
    before = rng.random((n, 1))
    W = np.full((n, n), 0.25)
    b, rule = np.array([0.75]), DualRule("paper", 30.0)
    new = consensus_update(local, before, T, W, PAPER_STEPS, b, rule, trim_f=1)
    mixed = trimmed_mix(W, shared(local), np.arange(n), 1)
    np.testing.assert_array_equal(new.critic, mixed[:, :dc])
    np.testing.assert_array_equal(new.multiplier,
                                  rule.integral_step(mixed[:, dc:dc + 1], PAPER_STEPS.at(T)[2],
                                                     before, b))
    np.testing.assert_array_equal(new.tracker, mixed[:, -1:] + (local.constraint_avg - before))
    assert np.all(mixed[:3, dc] <= 1.1)  # the honest agents dropped 30
    plain = consensus_update(local, before, T, W, PAPER_STEPS, b, rule)
    assert np.all(plain.multiplier[:3] > 7.0)  # the mean lets it through


def _final(tmp_path, name, **over):
    cfg = load_config("oracle", None, {"transport": "loopback", "steps": 2000,
                                       "topology": "complete", "eval_every": 1000, **over})
    out = str(tmp_path / name)
    s = run_loopback(cfg, out, quiet=True, figures=False)
    with open(os.path.join(out, "metrics.csv"), newline="") as fh:
        last = list(csv.DictReader(fh))[-1]
    lam = {n: float(last[f"lambda_{n}"]) for n in range(5)}
    return s, lam


def test_trimming_bounds_how_far_a_lying_agent_drags_the_honest_multipliers(tmp_path):
    _, clean = _final(tmp_path, "clean")
    _, mean = _final(tmp_path, "mean", faulty_agent=4)
    _, trimmed = _final(tmp_path, "trimmed", faulty_agent=4, consensus="trimmed")
    honest = range(4)
    ref = np.mean([clean[n] for n in honest])
    # the mean lets the liar's lambda_max through: the honest multipliers go to the box's top
    assert min(mean[n] for n in honest) > 24.0
    # trimmed: each honest agent drops the liar's value; what drag remains comes from the
    # honest values on the liar's side passing untrimmed (docs/robustness.md)
    assert all(abs(trimmed[n] - ref) < 4.0 for n in honest), (trimmed, ref)
    assert max(trimmed[n] for n in honest) - min(trimmed[n] for n in honest) < 0.05


def test_the_fast_path_refuses_what_it_does_not_model(tmp_path):
    """The fast path runs honest agents only, and trims only where it mixes (distributed)."""
    from lab.fast import run_fast

    cfg = load_config("paper", None, {"faulty_agent": 1, "steps": 100})
    with pytest.raises(ConfigError, match="honest agents only"):
        run_fast(cfg, str(tmp_path / "x"))
    cfg = load_config("paper", None, {"consensus": "trimmed", "steps": 100})
    with pytest.raises(ConfigError, match="nothing to trim"):
        run_fast(cfg, str(tmp_path / "y"), mode="centralized")
    with pytest.raises(ConfigError, match="consensus must be one of"):
        load_config("paper", None, {"consensus": "median"})
