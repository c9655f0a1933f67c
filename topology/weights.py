"""Consensus weight generators (SPEC section 6, "Weights").

Every generator is a pure function of ``(n, rng)``: it returns an ``n x n`` doubly stochastic
matrix ``Xi`` over the live agents, where row/column ``i`` is the ``i``-th live agent in
ascending agent-id order. No I/O and no global state; all randomness comes from the ``rng``
argument and is consumed deterministically:

* the same generator state gives the same matrix, and
* the number of values drawn depends on ``n`` only (never on the drawn values), so the
  generator's state after a call is a function of its state before the call and ``n``.

All matrices produced here are symmetric with a strictly positive diagonal, hence doubly
stochastic. :func:`check_doubly_stochastic` verifies that property for any matrix.
"""

from __future__ import annotations

import math
import numbers
import operator
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

__all__ = [
    "GENERATOR_NAMES",
    "Complete",
    "ErdosRenyiMetropolis",
    "Matchings",
    "PairwiseGossip",
    "Ring",
    "WeightError",
    "WeightGenerator",
    "check_doubly_stochastic",
    "check_doubly_stochastic_batch",
    "estimate_rho",
    "make_generator",
    "metropolis_weights",
    "neighbours",
]


class WeightError(ValueError):
    """A weight matrix is not a valid consensus (doubly stochastic) matrix."""


def _check_n(n: object) -> int:
    """Return ``n`` as an ``int`` >= 1, or raise ValueError."""
    if isinstance(n, bool):
        raise ValueError(f"n must be an integer >= 1 (number of live agents), got {n!r}")
    try:
        n_int = operator.index(n)
    except TypeError:
        raise ValueError(
            f"n must be an integer >= 1 (number of live agents), got {n!r}"
        ) from None
    if n_int < 1:
        raise ValueError(f"n must be an integer >= 1 (number of live agents), got {n_int}")
    return n_int


# --------------------------------------------------------------------------------------------
# Metropolis-Hastings weights
# --------------------------------------------------------------------------------------------


def metropolis_weights(adjacency: np.ndarray) -> np.ndarray:
    """Metropolis-Hastings consensus weights for an undirected graph.

    ``adjacency`` is a square, symmetric 0/1 (or boolean) matrix with a zero diagonal.
    Returns ``xi`` with ``xi[i, j] = 1 / (1 + max(deg_i, deg_j))`` on edges, ``0`` off edges,
    and ``xi[i, i] = 1 - sum_{j != i} xi[i, j]``. The result is symmetric, doubly stochastic and
    has a strictly positive diagonal (each off-diagonal row sum is at most deg/(1+deg) < 1).

    Raises ValueError if ``adjacency`` is not such a matrix.
    """
    a = np.asarray(adjacency)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or a.shape[0] < 1:
        raise ValueError(
            f"adjacency must be a non-empty square matrix, got shape {a.shape}"
        )
    if a.dtype == bool:
        adj = a
    else:
        if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
            raise ValueError(f"adjacency must be boolean or 0/1 numeric, got dtype {a.dtype}")
        if not np.all((a == 0) | (a == 1)):
            raise ValueError("adjacency entries must be 0 or 1 (an unweighted graph)")
        adj = a == 1
    if np.any(np.diag(adj)):
        raise ValueError("adjacency must have a zero diagonal (no self-loops)")
    if not np.array_equal(adj, adj.T):
        raise ValueError("adjacency must be symmetric (an undirected graph)")

    return _metropolis(adj)


def _metropolis(adj: np.ndarray) -> np.ndarray:
    """The weights of :func:`metropolis_weights` for a checked boolean adjacency, or for a
    stack ``(..., n, n)`` of them; row sums along the last (contiguous) axis either way."""
    deg = adj.sum(axis=-1)
    pair_max = np.maximum(deg[..., :, None], deg[..., None, :])
    xi = np.where(adj, 1.0 / (1.0 + pair_max), 0.0)
    diag = np.arange(adj.shape[-1])
    xi[..., diag, diag] = 1.0 - xi.sum(axis=-1)
    return xi


# --------------------------------------------------------------------------------------------
# Generators
# --------------------------------------------------------------------------------------------


class WeightGenerator(ABC):
    """Produces the consensus weights for one round.

    ``gen(n, rng)`` returns an ``n x n`` doubly stochastic matrix over the ``n`` live agents
    (row/col ``i`` = ``i``-th live agent in ascending id order). It must consume ``rng``
    deterministically: the same ``rng`` state gives the same matrix, and how many values are
    drawn depends only on ``n``.
    """

    @abstractmethod
    def __call__(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Return the ``n x n`` weight matrix for one round."""

    def batch(self, n: int, count: int, rng: np.random.Generator) -> np.ndarray:
        """``count`` consecutive rounds at once, shape ``(count, n, n)``: bit for bit the
        matrices, and the generator state, of ``count`` calls in a row."""
        return np.stack([self(n, rng) for _ in range(_check_count(count))])


@dataclass(frozen=True)
class ErdosRenyiMetropolis(WeightGenerator):
    """A fresh Erdos-Renyi graph G(n, p) each call, with Metropolis-Hastings weights.

    Draws exactly ``n * (n - 1) // 2`` uniforms with a single ``rng.random`` call; edge
    ``(i, j)``, ``i < j``, is present iff its uniform (upper triangle, row-major order) is
    ``< p``. This is the SPEC's default generator, with p = ``edge_prob``.

    ``mean_degree`` d > 0 caps p at d / (n - 1), an expected degree of d at most: the paper's
    p = 1/2 gives each agent about n/2 neighbours, n^2/4 gossip messages a round, a cost that
    grows as n^2. At n <= 2 d + 1 the cap does not bite (p stays ``edge_prob``, bit for bit);
    above, the expected degree stays d whatever n. d = 0: no cap.
    """

    edge_prob: float = 0.5
    mean_degree: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "edge_prob", _check_edge_prob(self.edge_prob))
        d = self.mean_degree
        if isinstance(d, bool) or not isinstance(d, numbers.Real) or not 0 <= d < math.inf:
            raise ValueError(f"mean_degree must be a number >= 0 (0: no cap), got {d!r}")

    def p(self, n: int) -> float:
        """The edge probability over n agents."""
        if self.mean_degree > 0 and n > 1:
            return min(self.edge_prob, self.mean_degree / (n - 1))
        return self.edge_prob

    def __call__(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.batch(n, 1, rng)[0]

    def batch(self, n: int, count: int, rng: np.random.Generator) -> np.ndarray:
        # One draw for all rounds: a Generator's uniforms come one double at a time, so
        # random(count * m) is the concatenation of count calls of random(m).
        n, count = _check_n(n), _check_count(count)
        iu, ju = np.triu_indices(n, k=1)
        u = rng.random(count * iu.size).reshape(count, iu.size)
        adj = np.zeros((count, n, n), dtype=bool)
        adj[:, iu, ju] = u < self.p(n)
        adj |= adj.transpose(0, 2, 1)
        return _metropolis(adj)


@dataclass(frozen=True)
class Matchings(WeightGenerator):
    """The union of ``degree`` fresh random perfect matchings each call, with Metropolis
    weights: every agent has at most ``degree`` neighbours whatever n (with an odd n, one
    agent sits each matching out), and a round carries at most n ``degree`` gossip messages.
    Random matchings are the communication pattern of randomized gossip (Boyd, Ghosh,
    Prabhakar and Shah, "Randomized gossip algorithms", IEEE Trans. Inf. Theory 2006); their
    union over a few draws is connected with high probability.

    Each matching pairs the agents in the order of ``n`` uniforms (an argsort: ``n`` draws,
    whatever the values), consecutive ones together: ``degree * n`` draws a call.
    """

    degree: int = 3

    def __post_init__(self) -> None:
        d = self.degree
        if isinstance(d, bool) or not isinstance(d, numbers.Integral) or d < 1:
            raise ValueError(f"degree must be an integer >= 1 (matchings a round), got {d!r}")

    def __call__(self, n: int, rng: np.random.Generator) -> np.ndarray:
        n = _check_n(n)
        adj = np.zeros((n, n), dtype=bool)
        m = n - n % 2
        for order in np.argsort(rng.random((self.degree, n)), axis=1, kind="stable"):
            i, j = order[0:m:2], order[1:m:2]
            adj[i, j] = adj[j, i] = True
        return metropolis_weights(adj)


@dataclass(frozen=True)
class Ring(WeightGenerator):
    """Fixed ring 0-1-...-(n-1)-0 with Metropolis weights. Draws nothing from ``rng``.

    ``n = 1`` gives ``[[1]]``; ``n = 2`` is a single edge (weights 1/2); ``n >= 3`` gives
    1/3 to each ring neighbour and 1/3 to itself.
    """

    def __call__(self, n: int, rng: np.random.Generator) -> np.ndarray:
        n = _check_n(n)
        adj = np.zeros((n, n), dtype=bool)
        if n >= 2:
            idx = np.arange(n)
            adj[idx, (idx + 1) % n] = True
            adj |= adj.T
        return metropolis_weights(adj)


@dataclass(frozen=True)
class Complete(WeightGenerator):
    """Complete averaging: every entry ``1/n``. Draws nothing from ``rng``."""

    def __call__(self, n: int, rng: np.random.Generator) -> np.ndarray:
        n = _check_n(n)
        return np.full((n, n), 1.0 / n)


@dataclass(frozen=True)
class PairwiseGossip(WeightGenerator):
    """Random pairwise gossip: one uniformly random pair ``(i, j)`` averages.

    ``xi_ii = xi_jj = xi_ij = xi_ji = 1/2``, every other agent keeps its value (identity rows).
    For ``n >= 2`` exactly one uniform is drawn (``rng.random()``) and mapped to one of the
    ``n (n - 1) / 2`` unordered pairs; ``n = 1`` gives ``[[1]]`` and draws nothing.
    """

    def __call__(self, n: int, rng: np.random.Generator) -> np.ndarray:
        n = _check_n(n)
        xi = np.eye(n)
        if n == 1:
            return xi
        m = n * (n - 1) // 2
        k = min(int(rng.random() * m), m - 1)
        i, j = _pair_from_index(n, k)
        xi[i, i] = xi[j, j] = xi[i, j] = xi[j, i] = 0.5
        return xi


def _check_count(count: object) -> int:
    if isinstance(count, bool) or not isinstance(count, numbers.Integral) or count < 1:
        raise ValueError(f"count must be an integer >= 1 (rounds in a batch), got {count!r}")
    return int(count)


def _pair_from_index(n: int, k: int) -> tuple[int, int]:
    """The ``k``-th pair ``(i, j)``, ``i < j``, of the upper triangle in row-major order."""
    i = 0
    row = n - 1  # number of pairs in row i
    while k >= row:
        k -= row
        i += 1
        row -= 1
    return i, i + 1 + k


# --------------------------------------------------------------------------------------------
# Factory
# --------------------------------------------------------------------------------------------

GENERATOR_NAMES: tuple[str, ...] = ("erdos_renyi", "ring", "complete", "pairwise", "matchings")

_PARAMS: dict[str, tuple[str, ...]] = {
    "erdos_renyi": ("edge_prob", "mean_degree"),
    "matchings": ("degree",),
    "ring": (),
    "complete": (),
    "pairwise": (),
}


def _check_edge_prob(p: object) -> float:
    if isinstance(p, bool) or not isinstance(p, numbers.Real):
        raise ValueError(
            f"edge_prob must be a real number in (0, 1], got {p!r}; "
            "set edge_prob to e.g. 0.5"
        )
    p = float(p)
    if not (math.isfinite(p) and 0.0 < p <= 1.0):
        raise ValueError(
            f"edge_prob must be in (0, 1], got {p!r}; set edge_prob to a value with "
            "0 < edge_prob <= 1 (e.g. 0.5)"
        )
    return p


def make_generator(name: str, **params: object) -> WeightGenerator:
    """Build a weight generator by name.

    Known names (``GENERATOR_NAMES``): ``"erdos_renyi"`` (params ``edge_prob``, default 0.5,
    and ``mean_degree``, default 0: no cap), ``"matchings"`` (param ``degree``, default 3),
    ``"ring"``, ``"complete"``, ``"pairwise"`` (no params).

    Raises ValueError for an unknown name, an unknown parameter, or a bad parameter value.
    """
    known = ", ".join(repr(g) for g in GENERATOR_NAMES)
    if not isinstance(name, str) or name not in _PARAMS:
        raise ValueError(
            f"unknown weight generator {name!r}; set the generator name to one of: {known}"
        )
    allowed = _PARAMS[name]
    extra = sorted(set(params) - set(allowed))
    if extra:
        accepts = ", ".join(allowed) if allowed else "no parameters"
        raise ValueError(
            f"weight generator {name!r} got unknown parameter(s) {', '.join(extra)}; "
            f"it accepts {accepts} (known generators: {known})"
        )
    if name == "erdos_renyi":
        return ErdosRenyiMetropolis(edge_prob=params.get("edge_prob", 0.5),  # type: ignore[arg-type]
                                    mean_degree=params.get("mean_degree", 0.0))  # type: ignore[arg-type]
    if name == "matchings":
        return Matchings(degree=params.get("degree", 3))  # type: ignore[arg-type]
    if name == "ring":
        return Ring()
    if name == "complete":
        return Complete()
    return PairwiseGossip()


# --------------------------------------------------------------------------------------------
# Checks and helpers
# --------------------------------------------------------------------------------------------


def check_doubly_stochastic(xi: np.ndarray, tol: float = 1e-12) -> None:
    """Raise :class:`WeightError` unless ``xi`` is a valid consensus weight matrix.

    Valid means: a non-empty square real matrix, all entries finite and >= 0, every row and
    every column summing to 1 within ``tol``, and a strictly positive diagonal.
    """
    a = np.asarray(xi)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or a.shape[0] < 1:
        raise WeightError(f"weight matrix must be non-empty and square, got shape {a.shape}")
    _check_real(a)
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise WeightError(f"weight matrix has a non-finite entry at {tuple(int(x) for x in bad)}")
    if np.any(a < 0):
        bad = np.argwhere(a < 0)[0]
        r, c = int(bad[0]), int(bad[1])
        raise WeightError(f"weight matrix has a negative entry xi[{r}, {c}] = {a[r, c]!r}")
    rows = a.sum(axis=1)
    r_err = np.abs(rows - 1.0)
    if np.any(r_err > tol):
        r = int(np.argmax(r_err))
        raise WeightError(
            f"weight matrix is not row stochastic: row {r} sums to {rows[r]!r} (tol {tol})"
        )
    cols = a.sum(axis=0)
    c_err = np.abs(cols - 1.0)
    if np.any(c_err > tol):
        c = int(np.argmax(c_err))
        raise WeightError(
            f"weight matrix is not column stochastic: column {c} sums to {cols[c]!r} "
            f"(tol {tol})"
        )
    diag = np.diag(a)
    if np.any(diag <= 0):
        i = int(np.argmax(diag <= 0))
        raise WeightError(
            f"weight matrix diagonal must be strictly positive: xi[{i}, {i}] = {diag[i]!r}"
        )


def check_doubly_stochastic_batch(xis: np.ndarray, tol: float = 1e-12) -> None:
    """:func:`check_doubly_stochastic` for a stack ``(count, n, n)`` of matrices at once; on a
    failure, the per-matrix check names the first bad matrix and its fault."""
    a = np.asarray(xis)
    if a.ndim != 3 or a.shape[1] != a.shape[2] or a.shape[0] < 1 or a.shape[1] < 1:
        raise WeightError(f"a batch of weight matrices must be (count, n, n), got {a.shape}")
    _check_real(a)
    with np.errstate(invalid="ignore"):
        ok = (np.isfinite(a).all() and (a >= 0).all()
              and (np.abs(a.sum(axis=2) - 1.0) <= tol).all()
              and (np.abs(a.sum(axis=1) - 1.0) <= tol).all()
              and (np.diagonal(a, axis1=1, axis2=2) > 0).all())
    if not ok:
        for k, xi in enumerate(a):
            try:
                check_doubly_stochastic(xi, tol)
            except WeightError as exc:
                raise WeightError(f"matrix {k} of the batch: {exc}") from None
        raise WeightError("a batch of weight matrices failed its check")  # not reached


def _check_real(a: np.ndarray) -> None:
    if a.dtype == bool or not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
        raise WeightError(f"weight matrix must be real-valued, got dtype {a.dtype}")


def neighbours(xi: np.ndarray, i: int) -> list[int]:
    """Indices ``j != i`` with ``xi[i, j] > 0``, ascending."""
    a = np.asarray(xi)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"weight matrix must be square, got shape {a.shape}")
    i = operator.index(i)
    if not 0 <= i < a.shape[0]:
        raise ValueError(f"row index {i} out of range for a {a.shape[0]} x {a.shape[0]} matrix")
    return [int(j) for j in np.flatnonzero(a[i] > 0) if j != i]


def estimate_rho(
    generator: WeightGenerator, n: int, rng: np.random.Generator, samples: int = 2000
) -> float:
    """Monte Carlo estimate of the consensus contraction factor ``rho``.

    ``rho = || E[Xi^T (I - 11^T/n) Xi] ||_2`` (largest singular value), estimated by averaging
    ``samples`` independent draws ``Xi = generator(n, rng)``. For a disagreement vector
    ``x`` and a fresh ``Xi``, ``E|| (I - 11^T/n) Xi x ||^2 = x^T E[Xi^T (I - 11^T/n) Xi] x``,
    so ``rho < 1`` means the consensus error contracts in expectation (its mean square shrinks
    by at least a factor ``rho`` per round). For a deterministic generator the estimate is exact.
    Every sampled matrix is checked with :func:`check_doubly_stochastic`. For ``n = 1``
    returns ``0.0`` without drawing.
    """
    n = _check_n(n)
    try:
        samples = operator.index(samples) if not isinstance(samples, bool) else 0
    except TypeError:
        samples = 0
    if samples < 1:
        raise ValueError("samples must be an integer >= 1 (number of Monte Carlo draws)")
    if n == 1:
        return 0.0
    proj = np.eye(n) - np.full((n, n), 1.0 / n)
    acc = np.zeros((n, n))
    for _ in range(samples):
        xi = generator(n, rng)
        check_doubly_stochastic(xi)
        acc += xi.T @ proj @ xi
    acc /= samples
    return float(np.linalg.norm(acc, 2))


def generator_from_config(cfg) -> WeightGenerator:
    """The run's configured generator: the one the topology service, the rho estimate and the
    fast path all use."""
    params = {"edge_prob": cfg.edge_prob, "mean_degree": cfg.mean_degree} \
        if cfg.topology == "erdos_renyi" else {"degree": cfg.degree} \
        if cfg.topology == "matchings" else {}
    return make_generator(cfg.topology, **params)


def rho_of_config(cfg, n: int | None = None, samples: int = 2000) -> float:
    """SPEC 6: rho of the configured generator over ``n`` (default the run's) agents, from a
    fixed generator so that every call gives the same figure."""
    return estimate_rho(generator_from_config(cfg), n or cfg.agents,
                        np.random.default_rng(12345), samples)
