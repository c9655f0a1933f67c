"""Tests for topology.weights (SPEC section 6, "Weights")."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from topology.weights import (
    GENERATOR_NAMES,
    Complete,
    ErdosRenyiMetropolis,
    Matchings,
    PairwiseGossip,
    Ring,
    WeightError,
    WeightGenerator,
    check_doubly_stochastic,
    check_doubly_stochastic_batch,
    estimate_rho,
    make_generator,
    metropolis_weights,
    neighbours,
)

GENERATORS = {
    "erdos_renyi": ErdosRenyiMetropolis(0.5),
    "erdos_renyi_sparse": ErdosRenyiMetropolis(0.1),
    "erdos_renyi_full": ErdosRenyiMetropolis(1.0),
    "ring": Ring(),
    "complete": Complete(),
    "pairwise": PairwiseGossip(),
    "erdos_renyi_capped": ErdosRenyiMetropolis(0.5, mean_degree=2.0),
    "matchings": Matchings(3),
    "matching": Matchings(1),
}
SEEDS = range(200)
SIZES = range(1, 13)


def _exact_rho(matrices_and_probs, n):
    proj = np.eye(n) - np.full((n, n), 1.0 / n)
    m = sum(p * (x.T @ proj @ x) for x, p in matrices_and_probs)
    return float(np.linalg.norm(m, 2))


# ------------------------------------------------------------------------------ properties


@pytest.mark.parametrize("gen_name", list(GENERATORS))
def test_property_doubly_stochastic_symmetric_deterministic(gen_name):
    gen = GENERATORS[gen_name]
    assert isinstance(gen, WeightGenerator)
    for n in SIZES:
        for seed in SEEDS:
            xi = gen(n, np.random.default_rng(seed))
            assert xi.shape == (n, n)
            assert xi.dtype == np.float64
            check_doubly_stochastic(xi)
            np.testing.assert_array_equal(xi, xi.T)
            xi2 = gen(n, np.random.default_rng(seed))
            np.testing.assert_array_equal(xi, xi2)


@pytest.mark.parametrize("gen_name", list(GENERATORS))
def test_draw_count_depends_only_on_n(gen_name):
    """The generator's state after a call equals the state after a fixed, n-only number of
    uniform draws, whatever graph came out."""
    gen = GENERATORS[gen_name]
    for n in SIZES:
        if gen_name.startswith("erdos_renyi"):
            k = n * (n - 1) // 2
        elif gen_name == "pairwise":
            k = 1 if n >= 2 else 0
        elif gen_name.startswith("matching"):
            k = GENERATORS[gen_name].degree * n
        else:
            k = 0
        for seed in range(30):
            rng = np.random.default_rng(seed)
            gen(n, rng)
            ref = np.random.default_rng(seed)
            if k:
                ref.random(k)
            assert rng.bit_generator.state == ref.bit_generator.state
            # subsequent draws agree as well
            assert rng.random() == ref.random()


@pytest.mark.parametrize("gen_name", list(GENERATORS))
def test_batch_is_bit_identical_to_consecutive_calls(gen_name):
    # the topology service sends weights in batches; the trajectory must not depend on it
    gen = GENERATORS[gen_name]
    for seed, n, count in itertools.product(range(20), SIZES, (1, 3, 16)):
        one, many = np.random.default_rng(seed), np.random.default_rng(seed)
        expected = [gen(n, one) for _ in range(count)]
        got = gen.batch(n, count, many)
        assert got.shape == (count, n, n)
        for k in range(count):
            assert np.array_equal(got[k], expected[k]), (seed, n, count, k)
            assert got[k].tobytes() == expected[k].tobytes()
        assert one.random() == many.random()  # the generator ends in the same state


@pytest.mark.parametrize("count", [0, -1, 1.5, True, "3"])
def test_batch_rejects_bad_count(count):
    with pytest.raises(ValueError, match="count"):
        ErdosRenyiMetropolis(0.5).batch(4, count, np.random.default_rng(0))


def test_batch_check_accepts_valid_and_names_the_bad_matrix():
    xis = ErdosRenyiMetropolis(0.5).batch(6, 8, np.random.default_rng(3))
    check_doubly_stochastic_batch(xis)
    for k, fault, match in [(5, "negative", "negative"), (2, "row", "row stochastic"),
                            (7, "diag", "diagonal"), (0, "nan", "non-finite")]:
        bad = xis.copy()
        if fault == "negative":
            bad[k, 0, 1], bad[k, 0, 0] = -0.1, bad[k, 0, 0] + 0.1 + bad[k, 0, 1]
        elif fault == "row":
            bad[k, 1, 1] += 0.5
        elif fault == "diag":
            bad[k] = np.eye(6)[[1, 0, 2, 3, 4, 5]]
        else:
            bad[k, 3, 3] = np.nan
        with pytest.raises(WeightError, match=rf"matrix {k} of the batch: .*{match}"):
            check_doubly_stochastic_batch(bad)
    with pytest.raises(WeightError, match="count, n, n"):
        check_doubly_stochastic_batch(np.eye(3))


def test_sequence_of_calls_is_reproducible():
    gen = ErdosRenyiMetropolis(0.5)
    rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
    seq_a = [gen(n, rng_a) for n in (5, 3, 8, 1, 5)]
    seq_b = [gen(n, rng_b) for n in (5, 3, 8, 1, 5)]
    for a, b in zip(seq_a, seq_b):
        np.testing.assert_array_equal(a, b)
    # and successive rounds differ (fresh graph each call)
    rng = np.random.default_rng(0)
    mats = [gen(8, rng) for _ in range(10)]
    assert any(not np.array_equal(mats[0], m) for m in mats[1:])


# ------------------------------------------------------------------------------ metropolis


def test_metropolis_path_of_three_exact():
    adj = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]])
    xi = metropolis_weights(adj)
    expected = np.array(
        [
            [2 / 3, 1 / 3, 0.0],
            [1 / 3, 1 / 3, 1 / 3],
            [0.0, 1 / 3, 2 / 3],
        ]
    )
    np.testing.assert_allclose(xi, expected, rtol=0, atol=1e-15)
    check_doubly_stochastic(xi)


def test_metropolis_star_and_isolated_vertex():
    # star centre 0 with leaves 1, 2, 3; vertex 4 isolated
    adj = np.zeros((5, 5), dtype=bool)
    for leaf in (1, 2, 3):
        adj[0, leaf] = adj[leaf, 0] = True
    xi = metropolis_weights(adj)
    for leaf in (1, 2, 3):
        assert xi[0, leaf] == xi[leaf, 0] == pytest.approx(1 / 4, abs=1e-15)
        assert xi[leaf, leaf] == pytest.approx(3 / 4, abs=1e-15)
    assert xi[0, 0] == pytest.approx(1 / 4, abs=1e-15)
    assert xi[4, 4] == 1.0
    assert np.count_nonzero(xi[4]) == 1
    check_doubly_stochastic(xi)


def test_metropolis_single_node_and_pair():
    np.testing.assert_array_equal(metropolis_weights(np.zeros((1, 1))), [[1.0]])
    np.testing.assert_allclose(metropolis_weights(np.array([[0, 1], [1, 0]])), [[0.5, 0.5], [0.5, 0.5]])


@pytest.mark.parametrize(
    "adj",
    [
        np.array([[0, 1], [0, 0]]),  # not symmetric
        np.array([[1, 1], [1, 0]]),  # self loop
        np.array([[0, 2], [2, 0]]),  # not 0/1
        np.zeros((2, 3)),  # not square
        np.zeros((0, 0)),  # empty
    ],
)
def test_metropolis_rejects_bad_adjacency(adj):
    with pytest.raises(ValueError):
        metropolis_weights(adj)


def test_erdos_renyi_matches_metropolis_of_its_graph():
    rng = np.random.default_rng(3)
    for _ in range(50):
        xi = ErdosRenyiMetropolis(0.4)(7, rng)
        adj = (xi > 0) & ~np.eye(7, dtype=bool)
        np.testing.assert_array_equal(xi, metropolis_weights(adj))


def test_erdos_renyi_edge_frequency():
    n, p, reps = 10, 0.3, 2000
    rng = np.random.default_rng(11)
    gen = ErdosRenyiMetropolis(p)
    counts = np.zeros((n, n))
    for _ in range(reps):
        counts += gen(n, rng) > 0
    freq = counts[np.triu_indices(n, 1)] / reps
    assert abs(freq.mean() - p) < 0.01
    assert np.all(np.abs(freq - p) < 0.06)


def test_a_capped_erdos_renyi_is_the_paper_s_up_to_2d_plus_1_agents_then_keeps_degree_d():
    """mean_degree d: bit for bit the uncapped matrices (and draws) while d / (n - 1) >= p;
    above, an expected degree of d whatever n, where the paper's grows as n / 2."""
    paper, capped = ErdosRenyiMetropolis(0.5), ErdosRenyiMetropolis(0.5, mean_degree=5.0)
    for n in range(1, 12):
        a, b = np.random.default_rng(n), np.random.default_rng(n)
        np.testing.assert_array_equal(paper.batch(n, 4, a), capped.batch(n, 4, b))
        assert a.random() == b.random()
    for n in (20, 50, 100):
        degrees = (capped.batch(n, 200, np.random.default_rng(n)) > 0).sum(axis=2) - 1
        assert abs(degrees.mean() - 5.0) < 0.15, (n, degrees.mean())
    with pytest.raises(ValueError, match="mean_degree must be a number >= 0"):
        ErdosRenyiMetropolis(0.5, mean_degree=-1.0)


def test_matchings_bound_every_degree_and_average_the_network():
    rng = np.random.default_rng(2)
    for n in (2, 5, 9, 50):
        for _ in range(20):
            xi = Matchings(3)(n, rng)
            check_doubly_stochastic(xi)
            assert ((xi > 0).sum(axis=1) - 1).max() <= 3
    xi = Matchings(1)(6, rng)  # one perfect matching: every agent exactly one partner, 1/2 each
    assert sorted(((xi > 0).sum(axis=1) - 1).tolist()) == [1] * 6
    np.testing.assert_allclose(xi[xi > 0], 0.5)
    odd = Matchings(1)(5, rng)  # an odd n: one sits out
    assert sorted(((odd > 0).sum(axis=1) - 1).tolist()) == [0, 1, 1, 1, 1]
    # mixing over rounds contracts the disagreement: rho below 1 (SPEC 6)
    assert estimate_rho(Matchings(3), 20, np.random.default_rng(0), 400) < 0.9
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="degree must be an integer >= 1"):
            Matchings(bad)


def test_erdos_renyi_p1_is_complete():
    for n in SIZES:
        np.testing.assert_allclose(
            ErdosRenyiMetropolis(1.0)(n, np.random.default_rng(0)), np.full((n, n), 1.0 / n), atol=1e-15
        )


# ------------------------------------------------------------------------------ ring / complete / pairwise


def test_ring_structure():
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(Ring()(1, rng), [[1.0]])
    np.testing.assert_allclose(Ring()(2, rng), [[0.5, 0.5], [0.5, 0.5]])
    xi = Ring()(6, rng)
    for i in range(6):
        assert neighbours(xi, i) == sorted({(i - 1) % 6, (i + 1) % 6})
        assert xi[i, i] == pytest.approx(1 / 3)
        assert xi[i, (i + 1) % 6] == pytest.approx(1 / 3)


def test_complete_structure():
    xi = Complete()(4, np.random.default_rng(0))
    np.testing.assert_array_equal(xi, np.full((4, 4), 0.25))


def test_pairwise_structure_and_uniformity():
    n, reps = 5, 5000
    rng = np.random.default_rng(5)
    counts = {}
    for _ in range(reps):
        xi = PairwiseGossip()(n, rng)
        changed = [i for i in range(n) if xi[i, i] != 1.0]
        assert len(changed) == 2
        i, j = changed
        assert xi[i, i] == xi[j, j] == xi[i, j] == xi[j, i] == 0.5
        rest = [k for k in range(n) if k not in (i, j)]
        np.testing.assert_array_equal(xi[np.ix_(rest, rest)], np.eye(n - 2))
        counts[(i, j)] = counts.get((i, j), 0) + 1
    assert set(counts) == set(itertools.combinations(range(n), 2))
    expected = reps / 10
    assert all(abs(c - expected) < 0.2 * expected for c in counts.values())
    np.testing.assert_array_equal(PairwiseGossip()(1, rng), [[1.0]])


# ------------------------------------------------------------------------------ check_doubly_stochastic


def test_check_accepts_valid():
    check_doubly_stochastic(np.array([[1.0]]))
    check_doubly_stochastic(np.array([[0.7, 0.3], [0.3, 0.7]]))
    # doubly stochastic but not symmetric is still valid
    check_doubly_stochastic(np.array([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]]))


def test_check_rejects_row_but_not_column_stochastic():
    xi = np.array([[0.5, 0.5], [0.1, 0.9]])
    with pytest.raises(WeightError, match="column"):
        check_doubly_stochastic(xi)


def test_check_rejects_not_row_stochastic():
    with pytest.raises(WeightError, match="row"):
        check_doubly_stochastic(np.array([[0.5, 0.4], [0.5, 0.6]]))


def test_check_rejects_zero_diagonal():
    with pytest.raises(WeightError, match="diagonal"):
        check_doubly_stochastic(np.array([[0.0, 1.0], [1.0, 0.0]]))


def test_check_rejects_negative():
    with pytest.raises(WeightError, match="negative"):
        check_doubly_stochastic(np.array([[1.5, -0.5], [-0.5, 1.5]]))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_check_rejects_non_finite(bad):
    xi = np.array([[0.5, 0.5], [0.5, 0.5]])
    xi[0, 1] = bad
    with pytest.raises(WeightError, match="non-finite"):
        check_doubly_stochastic(xi)


@pytest.mark.parametrize("xi", [np.ones((2, 3)) / 3, np.ones(3) / 3, np.zeros((0, 0))])
def test_check_rejects_non_square(xi):
    with pytest.raises(WeightError, match="square"):
        check_doubly_stochastic(xi)


def test_check_tolerance_and_is_value_error():
    xi = np.array([[0.5, 0.5], [0.5, 0.5]]) + 1e-9
    check_doubly_stochastic(xi, tol=1e-8)
    with pytest.raises(ValueError):
        check_doubly_stochastic(xi)
    assert issubclass(WeightError, ValueError)


# ------------------------------------------------------------------------------ neighbours


def test_neighbours():
    xi = metropolis_weights(np.array([[0, 1, 0, 1], [1, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0]]))
    assert neighbours(xi, 0) == [1, 3]
    assert neighbours(xi, 1) == [0]
    assert neighbours(xi, 2) == []
    assert all(isinstance(j, int) for j in neighbours(xi, 0))
    with pytest.raises(ValueError):
        neighbours(xi, 4)


# ------------------------------------------------------------------------------ rho


def test_rho_complete_is_zero():
    assert estimate_rho(Complete(), 5, np.random.default_rng(0)) == pytest.approx(0.0, abs=1e-12)


def test_rho_n1_is_zero():
    for gen in GENERATORS.values():
        assert estimate_rho(gen, 1, np.random.default_rng(0)) == 0.0


def test_rho_ring_exact():
    n = 5
    rho = estimate_rho(Ring(), n, np.random.default_rng(0), samples=10)
    # direct computation on a hand-built ring matrix
    xi = np.zeros((n, n))
    for i in range(n):
        xi[i, i] = xi[i, (i + 1) % n] = xi[i, (i - 1) % n] = 1 / 3
    direct = _exact_rho([(xi, 1.0)], n)
    # closed form: second largest |eigenvalue| of the circulant, squared
    closed = ((1 + 2 * math.cos(2 * math.pi / n)) / 3) ** 2
    assert direct == pytest.approx(closed, rel=1e-12)
    assert rho == pytest.approx(direct, rel=1e-12)
    assert 0 < rho < 1


def test_rho_erdos_renyi_close_to_exact_enumeration():
    n, p = 5, 0.5
    rho = estimate_rho(ErdosRenyiMetropolis(p), n, np.random.default_rng(1))
    iu = np.triu_indices(n, 1)
    pairs = []
    for bits in itertools.product([False, True], repeat=len(iu[0])):
        adj = np.zeros((n, n), dtype=bool)
        adj[iu] = bits
        adj |= adj.T
        k = sum(bits)
        pairs.append((metropolis_weights(adj), p**k * (1 - p) ** (len(bits) - k)))
    exact = _exact_rho(pairs, n)
    assert 0 < exact < 1
    assert 0 < rho < 1
    assert rho == pytest.approx(exact, abs=0.03)


def test_rho_pairwise():
    n = 5
    rho = estimate_rho(PairwiseGossip(), n, np.random.default_rng(2))
    # E[Xi] = I - (I - 11^T/n)/(n-1) and Xi^2 = Xi, so rho = 1 - 1/(n-1) exactly
    exact = 1 - 1 / (n - 1)
    assert rho < 1
    assert rho == pytest.approx(exact, abs=0.03)
    assert estimate_rho(PairwiseGossip(), 2, np.random.default_rng(0), samples=50) == pytest.approx(0.0, abs=1e-12)


def test_rho_deterministic_for_seed():
    a = estimate_rho(ErdosRenyiMetropolis(0.5), 6, np.random.default_rng(9), samples=300)
    b = estimate_rho(ErdosRenyiMetropolis(0.5), 6, np.random.default_rng(9), samples=300)
    assert a == b


def test_rho_bad_samples():
    with pytest.raises(ValueError):
        estimate_rho(Ring(), 5, np.random.default_rng(0), samples=0)


# ------------------------------------------------------------------------------ factory


def test_make_generator_names():
    assert GENERATOR_NAMES == ("erdos_renyi", "ring", "complete", "pairwise", "matchings")
    assert make_generator("matchings", degree=2).degree == 2
    assert make_generator("erdos_renyi", mean_degree=4.0).p(21) == 0.2
    assert isinstance(make_generator("erdos_renyi"), ErdosRenyiMetropolis)
    assert make_generator("erdos_renyi").edge_prob == 0.5
    assert make_generator("erdos_renyi", edge_prob=0.2).edge_prob == 0.2
    assert isinstance(make_generator("ring"), Ring)
    assert isinstance(make_generator("complete"), Complete)
    assert isinstance(make_generator("pairwise"), PairwiseGossip)
    for name in GENERATOR_NAMES:
        check_doubly_stochastic(make_generator(name)(4, np.random.default_rng(0)))


def test_make_generator_unknown_name_lists_known():
    with pytest.raises(ValueError) as exc:
        make_generator("torus")
    for name in GENERATOR_NAMES:
        assert name in str(exc.value)


@pytest.mark.parametrize("p", [0.0, -0.1, 1.5, float("nan"), float("inf"), "0.5", None, True])
def test_bad_edge_prob(p):
    with pytest.raises(ValueError, match="edge_prob"):
        make_generator("erdos_renyi", edge_prob=p)
    with pytest.raises(ValueError, match="edge_prob"):
        ErdosRenyiMetropolis(p)


def test_unknown_param():
    with pytest.raises(ValueError, match="edge_prob"):
        make_generator("erdos_renyi", p=0.5)
    with pytest.raises(ValueError, match="ring"):
        make_generator("ring", edge_prob=0.5)


@pytest.mark.parametrize("n", [0, -1, 2.5, True, "3"])
def test_bad_n(n):
    for gen in GENERATORS.values():
        with pytest.raises(ValueError):
            gen(n, np.random.default_rng(0))
