"""Trimmed (W-MSR) consensus and a faulty agent that gossips plausible wrong multipliers.
The loopback runs use the oracle preset (the paper's dual near lambda* = 12.3, so that the
multipliers' drag is easy to state) on the complete graph, which for 5 agents is 3-robust:
the (2F+1)-robustness W-MSR needs against F = 1 faulty neighbour."""

from __future__ import annotations

import csv
import os

import numpy as np
import pytest

from agent.learner import consensus, trimmed_consensus
from cmarl.loopback_run import run_loopback
from runtime.config import ConfigError, load_config


def test_trimming_drops_the_extremes_and_keeps_the_weights_summing_to_one():
    w = np.full(5, 0.2)
    v = np.array([[0.1, 5.0], [0.5, 4.0], [0.3, 3.0], [0.2, 2.0], [25.0, -9.0]])
    out = trimmed_consensus(w, v, 0, 1)
    # coordinate 0: 25 (the largest above 0.1) dropped, nothing below 0.1
    assert out[0] == pytest.approx(0.2 * (0.1 + 0.5 + 0.3 + 0.2) + 0.2 * 0.1)
    # coordinate 1: nothing above 5, the smallest below (-9) dropped
    assert out[1] == pytest.approx(0.2 * (5 + 4 + 3 + 2) + 0.2 * 5)
    # a constant vector is a fixed point: the weights of every coordinate still sum to one
    assert np.allclose(trimmed_consensus(w, np.ones((5, 3)), 2, 1), 1.0)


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
    rng = np.random.default_rng(3)
    for trial in range(2000):
        m, d, f = int(rng.integers(1, 8)), int(rng.integers(1, 6)), int(rng.integers(0, 4))
        # small integers: many ties, between the others and with the own value
        v = rng.integers(-3, 4, size=(m, d)).astype(float) if trial % 2 else \
            rng.normal(size=(m, d))
        w = rng.dirichlet(np.ones(m))
        own = int(rng.integers(0, m))
        np.testing.assert_allclose(trimmed_consensus(w, v, own, f),
                                   _trimmed_by_definition(w, v, own, f), rtol=0, atol=1e-12)


@pytest.mark.parametrize("own", range(5))
def test_an_honest_value_stays_within_the_honest_values_whatever_one_liar_says(own):
    rng = np.random.default_rng(own)
    w = rng.dirichlet(np.ones(5))
    for lie in (-1e6, -3.0, 0.0, 7.0, 1e6):
        v = rng.normal(size=(5, 4))
        liar = (own + 1) % 5
        v[liar] = lie
        honest = np.delete(v, liar, axis=0)
        out = trimmed_consensus(w, v, own, 1)
        assert np.all(out >= honest.min(axis=0) - 1e-12)
        assert np.all(out <= honest.max(axis=0) + 1e-12)
    # without a liar and with nothing to trim, it is the paper's weighted average
    same = np.tile(np.arange(4.0), (5, 1))
    assert np.array_equal(trimmed_consensus(w, same, own, 1), consensus(w, same))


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
    from lab.fast import run_fast

    cfg = load_config("paper", None, {"consensus": "trimmed", "steps": 100})
    with pytest.raises(ConfigError, match="fast path"):
        run_fast(cfg, str(tmp_path / "x"))
    with pytest.raises(ConfigError, match="consensus must be one of"):
        load_config("paper", None, {"consensus": "median"})
