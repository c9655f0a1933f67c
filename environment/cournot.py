"""The constrained cooperative Cournot game (SPEC section 3), its exact evaluator (section 4) and
its LP lower bound (section 5).

Conventions
-----------
* States are indices i = 0..9 of ``state_values = linspace(0.1, 0.9, 10)``.
* Actions are indices j = 0..9 of ``action_values = j / 9``.
* Agent ids are 0-based; ``members`` are the ids in the market in ascending order.
* The total production is computed from the integer action indices: ``Q = (sum_n j_n) / 9``.
  The same formula is used by ``step``, the exact evaluator and the LP, so all of them see the
  same (s, Q) grid.

Random draws in ``step`` (all from the generator passed in, in this order):
  1. ``rng.binomial(9, p)``                       -- the next state index;
  2. only if ``noise > 0``: ``rng.normal(0, noise, size=N)``      -- noise on c (one per member);
  3. only if ``noise > 0``: ``rng.normal(0, noise, size=(N, K))`` -- noise on g.
With ``noise == 0`` exactly one draw per step is consumed.

"paper" features are produced on demand by a counter-based hash (splitmix64 finaliser over
numpy uint64 arrays, wraparound arithmetic). The critic key of a joint action is
    key(s, a) = mix(mix(C_state + s) ^ sum_i term(id_i, a_i))       (sum mod 2^64)
with term(id, a) = mix(mix(C_member + id) + (a + 1) * GOLDEN); feature k of the key is
mix(key + (k + 1) * GOLDEN) with its 53 high bits turned into a float in [0, 1). Because the member
terms combine by modular addition, replacing one member's action is ``sum - term_old + term_new``,
which is exact in modular arithmetic, so the vectorised alternatives are bit-identical to single
calls. Nothing is stored per joint action; only the 10 terms of each agent id seen are cached
(linear in the number of ids).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .game import JointModel, check_joint, is_index, joint_actions

# scipy (the LP) is imported where it is used: agents and the environment server never need it,
# and importing it takes most of a role's start-up.

__all__ = ["Cournot", "CournotParams", "SEED_M"]

N_STATES = 10
N_ACTIONS = 10
N_LEVELS = N_ACTIONS - 1  # actions are j / 9 and the next state is Binomial(9, p)
SEED_M: tuple[float, ...] = (0.1, 0.3, 0.5, 0.1, 0.0)
FEATURE_NAMES = ("paper", "structured")
PAPER_CRITIC_DIM = 20
PAPER_ACTOR_DIM = 10

_U64 = np.uint64
_GOLDEN = _U64(0x9E3779B97F4A7C15)
_M1 = _U64(0xBF58476D1CE4E5B9)
_M2 = _U64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = _U64(30), _U64(27), _U64(31), _U64(11)
_TWO_M53 = 2.0**-53
_ACTION_OFFSETS = np.arange(1, N_ACTIONS + 1, dtype=np.uint64) * _GOLDEN
_MASK64 = (1 << 64) - 1
_TERM_CACHE_LIMIT = 1 << 16  # ids below this get their 10 hash terms cached
# Domain tags that separate the hash streams of the different feature families.
_TAG_CRITIC_STATE = 0x5EED0001
_TAG_CRITIC_MEMBER = 0x5EED0002
_TAG_ACTOR = 0x5EED0003


def transition_p(q, n: int):
    """SPEC 3: the next state's index is Binomial(9, p) with p = 0.1 + 0.8 (1 - Q / N), Q the
    market's production in units (a float, or an array of them); clipped to [0, 1] against
    rounding only (for 0 <= Q <= N it lies in [0.1, 0.9])."""
    p = 0.1 + 0.8 * (1.0 - q / n)
    return np.clip(p, 0.0, 1.0) if isinstance(p, np.ndarray) else min(max(p, 0.0), 1.0)


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on a uint64 *array* (wraparound multiplication; numpy wraps array
    uint64 arithmetic silently, so callers never pass numpy scalars here)."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def _mix_int(z: int) -> int:
    """``_mix`` on one Python int in [0, 2^64) (bit-identical to the array version)."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def _member_terms(c_member: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """term(id, a) = mix(mix(C_member + id) + (a + 1) * GOLDEN), shape (len(ids), n_actions)."""
    base = _mix(c_member + ids)
    return _mix(base[:, None] + _ACTION_OFFSETS[None, :])


def _to_unit(z: np.ndarray) -> np.ndarray:
    """53 high bits of uint64 values -> float64 in [0, 1)."""
    return (z >> _S11).astype(np.float64) * _TWO_M53


def _finite_float(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def _p(default, doc):
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class CournotParams:
    """The keys of the config table [game.cournot]."""

    features: str = _p("paper", "paper (random features of SPEC 3) or structured")
    feature_seed: int = _p(0, "seed of the paper features (same for every agent)")
    m: tuple = _p(SEED_M, "constraint coefficients m_n of agents 0, 1, ...")
    m_default: float = _p(0.1, "m of agents beyond the list m")
    b: tuple = _p((0.75,), "constraint bound (K = 1): average m_n x must stay <= b")
    h: float = _p(1.0, "unit production cost h")
    noise: float = _p(0.0, "std of zero-mean Gaussian noise added to observed costs (0: off)")


# the game's costs multiply these: beyond it they overflow before any learning starts
_MAGNITUDE = 1e100


class Cournot:
    """Constrained cooperative Cournot game (SPEC section 3).

    Parameters
    ----------
    n_agents:
        Size of the full market (ids 0..n_agents-1); used by ``lp_bound``. ``step`` and ``exact``
        work with any market given to them.
    m:
        Constraint coefficients m_n. ``None``: the seed values (0.1, 0.3, 0.5, 0.1, 0.0) for ids
        0..4 and ``m_default`` for further ids. A sequence overrides the first ``len(m)`` ids; ids
        beyond it keep the seed value (ids < 5) or ``m_default``.
    m_default:
        m of ids not covered by the seed values or by ``m``.
    b:
        Constraint bound (K = 1): a number or a length-1 sequence.
    h:
        Unit production cost.
    features:
        "paper" (random features from a counter-based hash) or "structured".
    feature_seed:
        Seed of the "paper" features, integer in [0, 2^64).
    noise:
        Standard deviation of the zero-mean Normal noise added to every observed c_n and g_n
        (0 = off).
    """

    name = "cournot"
    Params = CournotParams
    n_states: int = N_STATES
    n_actions: int = N_ACTIONS
    n_constraints: int = 1

    @classmethod
    def from_params(cls, n_agents: int, params: CournotParams) -> "Cournot":
        """The game of a run's config: ValueError, saying what to change, for parameters it
        cannot run with."""
        for name in ("m_default", "h", "noise"):
            v = getattr(params, name)
            if not (math.isfinite(v) and abs(v) <= _MAGNITUDE):
                raise ValueError(f"{name} must be a finite number of magnitude at most 1e100")
        for name in ("m", "b"):
            if not all(math.isfinite(x) and abs(x) <= _MAGNITUDE for x in getattr(params, name)):
                raise ValueError(f"{name} must hold finite numbers of magnitude at most 1e100")
        return cls(n_agents, m=list(params.m), m_default=params.m_default, b=params.b,
                   h=params.h, features=params.features, feature_seed=params.feature_seed,
                   noise=params.noise)

    def __init__(
        self,
        n_agents: int = 5,
        *,
        m: Sequence[float] | None = None,
        m_default: float = 0.1,
        b: float | Sequence[float] = 0.75,
        h: float = 1.0,
        features: str = "paper",
        feature_seed: int = 0,
        noise: float = 0.0,
    ) -> None:
        if not is_index(n_agents) or n_agents < 1:
            raise ValueError(f"n_agents must be an integer >= 1, got {n_agents!r}")
        self.n_agents = int(n_agents)

        self.m_default = _finite_float("m_default", m_default)
        base = list(SEED_M)
        if m is not None:
            if isinstance(m, (str, bytes)) or not isinstance(m, (Sequence, np.ndarray)):
                raise ValueError(f"m must be a sequence of numbers or None, got {m!r}")
            given = [_finite_float(f"m[{i}]", v) for i, v in enumerate(m)]
            if len(given) < len(base):
                base[: len(given)] = given
            else:
                base = given
        self._m_table = tuple(base)

        b_arr = np.atleast_1d(np.asarray(b, dtype=np.float64)) if _num_like(b) else None
        if b_arr is None or b_arr.shape != (1,):
            raise ValueError(f"b must be a number or a length-1 sequence (K = 1), got {b!r}")
        if not np.all(np.isfinite(b_arr)):
            raise ValueError(f"b must be finite, got {b!r}")
        self.b = b_arr
        self.b.setflags(write=False)

        self.h = _finite_float("h", h)

        if features not in FEATURE_NAMES:
            raise ValueError(f"features must be one of {FEATURE_NAMES}, got {features!r}")
        self.features = features
        if features == "paper":
            self.critic_dim = PAPER_CRITIC_DIM
            self.actor_dim = PAPER_ACTOR_DIM
        else:
            self.critic_dim = 3 * N_STATES
            self.actor_dim = N_STATES * N_ACTIONS

        if not is_index(feature_seed) or not 0 <= int(feature_seed) < 2**64:
            raise ValueError(f"feature_seed must be an integer in [0, 2**64), got {feature_seed!r}")
        self.feature_seed = int(feature_seed)

        self.noise = _finite_float("noise", noise)
        if self.noise < 0:
            raise ValueError(f"noise must be >= 0 (a standard deviation), got {noise!r}")

        self.state_values = np.linspace(0.1, 0.9, N_STATES)
        self.action_values = np.arange(N_ACTIONS, dtype=np.float64) / N_LEVELS
        for arr in (self.state_values, self.action_values):
            arr.setflags(write=False)

        # Hash constants derived from the seed (uint64 arrays of shape (1,): array arithmetic
        # wraps mod 2^64 silently; numpy only warns on *scalar* uint64 overflow).
        seed = np.array([self.feature_seed], dtype=np.uint64)
        self._c_state = _mix(seed * _GOLDEN + _U64(_TAG_CRITIC_STATE))
        self._c_member = _mix(seed * _GOLDEN + _U64(_TAG_CRITIC_MEMBER))
        self._c_actor = _mix(seed * _GOLDEN + _U64(_TAG_ACTOR))
        self._state_keys = _mix(self._c_state + np.arange(N_STATES, dtype=np.uint64))
        self._feat_offsets = np.arange(1, PAPER_CRITIC_DIM + 1, dtype=np.uint64) * _GOLDEN
        self._state_keys_int = [int(k) for k in self._state_keys]
        self._term_cache: dict[int, tuple[np.ndarray, list[int]]] = {}
        self._actor_cache: dict[int, np.ndarray] = {}
        self._structured_actor: np.ndarray | None = None

    # ------------------------------------------------------------------ basics

    def __repr__(self) -> str:
        return (
            f"Cournot(n_agents={self.n_agents}, m={self._m_table}, m_default={self.m_default}, "
            f"b={float(self.b[0])}, h={self.h}, features={self.features!r}, "
            f"feature_seed={self.feature_seed}, noise={self.noise})"
        )

    def m_of(self, agent_id: int) -> float:
        """Constraint coefficient m_n of agent ``agent_id`` (0-based)."""
        if not is_index(agent_id) or agent_id < 0:
            raise ValueError(f"agent_id must be an integer >= 0, got {agent_id!r}")
        if agent_id < len(self._m_table):
            return self._m_table[agent_id]
        return self.m_default

    def initial_state(self, rng: np.random.Generator) -> int:
        """s^0, uniform over the 10 states (one ``rng.integers`` draw)."""
        return int(rng.integers(N_STATES))

    def _check_joint(self, state, members, actions) -> tuple[list[int], list[int]]:
        """Validate (state, members, actions); return the ids and action indices as int lists."""
        return check_joint(state, members, actions, N_STATES, N_ACTIONS)[1:]

    # ---------------------------------------------------------------- dynamics

    def step(
        self,
        state: int,
        members: tuple[int, ...],
        actions: tuple[int, ...],
        rng: np.random.Generator,
    ) -> tuple[int, np.ndarray, np.ndarray]:
        """One step of the market ``members`` playing ``actions`` in ``state``.

        Returns ``(next_state, c, g)``: c has shape (N,), g shape (N, 1); row i is members[i].
        Draw order: binomial next state, then (only if noise > 0) noise on c, then noise on g.
        """
        ids, acts = self._check_joint(state, members, actions)
        n = len(ids)
        s = float(self.state_values[state])
        q = sum(acts) / N_LEVELS
        x = n - s * q
        h = self.h
        c = np.array([-(x * a - h * a) for a in (j / N_LEVELS for j in acts)])
        g = np.array([[self.m_of(i) * x] for i in ids])
        next_state = int(rng.binomial(N_LEVELS, transition_p(q, n)))
        if self.noise > 0:
            c = c + rng.normal(0.0, self.noise, size=n)
            g = g + rng.normal(0.0, self.noise, size=(n, 1))
        return next_state, c, g

    # ---------------------------------------------------------------- features

    def _paper_critic_from_keys(self, keys: np.ndarray) -> np.ndarray:
        """keys (R,) uint64 -> features (R, 20) float64."""
        return _to_unit(_mix(keys[:, None] + self._feat_offsets[None, :]))

    def _terms_row(self, agent_id: int) -> tuple[np.ndarray, list[int]]:
        """term(id, a) for every a, as a uint64 array and as Python ints.

        Cached per agent id (10 numbers per id: memory grows linearly in the number of ids seen,
        never with the joint action space); ids >= 2^16 are computed without caching."""
        row = self._term_cache.get(agent_id)
        if row is None:
            arr = _member_terms(self._c_member, np.array([agent_id], dtype=np.uint64))[0]
            row = (arr, arr.tolist())
            if agent_id < _TERM_CACHE_LIMIT:
                self._term_cache[agent_id] = row
        return row

    def _term_sum(self, ids: list[int], acts: list[int]) -> int:
        return sum(self._terms_row(i)[1][a] for i, a in zip(ids, acts)) & _MASK64

    def critic_features(
        self, state: int, members: tuple[int, ...], actions: tuple[int, ...]
    ) -> np.ndarray:
        """phi(s, a), shape (critic_dim,), a fresh float64 array."""
        ids, acts = self._check_joint(state, members, actions)
        if self.features == "structured":
            q = np.array([sum(acts)], dtype=np.float64) / (N_LEVELS * len(ids))
            return self._structured_critic(state, q)[0]
        key = _mix_int(self._state_keys_int[state] ^ self._term_sum(ids, acts))
        return self._paper_critic_from_keys(np.array([key], dtype=np.uint64))[0]

    def critic_features_alternatives(
        self, state: int, members: tuple[int, ...], actions: tuple[int, ...], index: int
    ) -> np.ndarray:
        """Shape (n_actions, critic_dim): row a' = phi(s, (a', a_{-i})), i = ``index``."""
        ids, acts = self._check_joint(state, members, actions)
        if not is_index(index) or not 0 <= index < len(ids):
            raise ValueError(f"index must be a member position in [0, {len(ids)}), got {index!r}")
        if self.features == "structured":
            rest = sum(acts) - acts[index]
            q = (rest + np.arange(N_ACTIONS)).astype(np.float64) / (N_LEVELS * len(ids))
            return self._structured_critic(state, q)
        arr, row = self._terms_row(ids[index])
        # (sum of all terms - own term) mod 2^64 + each alternative term == the full sum of the
        # modified joint action mod 2^64, so the keys are bit-identical to single calls
        rest = (self._term_sum(ids, acts) - row[acts[index]]) & _MASK64
        sums = np.array([rest], dtype=np.uint64) + arr
        keys = _mix(self._state_keys[state : state + 1] ^ sums)
        return self._paper_critic_from_keys(keys)

    def _structured_critic(self, state: int, q: np.ndarray) -> np.ndarray:
        out = np.zeros((q.size, 3 * N_STATES))
        out[:, 3 * state] = 1.0
        out[:, 3 * state + 1] = q
        out[:, 3 * state + 2] = q * q
        return out

    def actor_features(self, agent_id: int, state: int) -> np.ndarray:
        """psi_n(s, a) for all a, shape (n_actions, actor_dim). Read-only (cached) array."""
        if not is_index(agent_id) or agent_id < 0:
            raise ValueError(f"agent_id must be an integer >= 0, got {agent_id!r}")
        if not is_index(state) or not 0 <= state < N_STATES:
            raise ValueError(f"state must be an integer index in [0, {N_STATES}), got {state!r}")
        if self.features == "structured":
            if self._structured_actor is None:
                table = np.zeros((N_STATES, N_ACTIONS, N_STATES * N_ACTIONS))
                for s in range(N_STATES):
                    table[s, np.arange(N_ACTIONS), s * N_ACTIONS + np.arange(N_ACTIONS)] = 1.0
                table.setflags(write=False)
                self._structured_actor = table
            return self._structured_actor[state]
        table = self._actor_cache.get(int(agent_id))
        if table is None:
            # counter = ((id-stream, state), action, component), all hashed, no stored joint table
            s_idx = np.arange(N_STATES, dtype=np.uint64)[:, None, None]
            a_idx = np.arange(N_ACTIONS, dtype=np.uint64)[None, :, None]
            k_idx = np.arange(PAPER_ACTOR_DIM, dtype=np.uint64)[None, None, :]
            z = _mix(self._c_actor + np.array([agent_id], dtype=np.uint64))
            z = _mix(z + (s_idx + _U64(1)) * _GOLDEN)
            z = _mix(z + (a_idx + _U64(1)) * _GOLDEN)
            z = _mix(z + (k_idx + _U64(1)) * _GOLDEN)
            table = _to_unit(z)
            table.setflags(write=False)
            self._actor_cache[int(agent_id)] = table
        return table[state]

    # ------------------------------------------------------- (s, Q) quantities

    def _sq_model(self, ids: Sequence[int]):
        """Tables on the (state, integer action-sum) grid for the market ``ids``.

        Returns (q_int (nQ,), cbar (S, nQ), gbar (S, nQ, K), p_next (nQ, S)).
        """
        n = len(ids)
        q_int = np.arange(N_LEVELS * n + 1)
        q = q_int / N_LEVELS
        s = self.state_values[:, None]
        x = n - s * q[None, :]
        cbar = -(x - self.h) * q[None, :] / n
        m_mean = float(np.mean([self.m_of(int(i)) for i in ids]))
        gbar = (m_mean * x)[:, :, None]
        p_next = _binom_pmf(N_LEVELS, transition_p(q, n))
        return q_int, cbar, gbar, p_next

    def _check_ids(self, agent_ids, n: int | None) -> tuple[int, ...]:
        if agent_ids is None:
            return tuple(range(n if n is not None else self.n_agents))
        try:
            ids = tuple(agent_ids)
        except TypeError:
            raise ValueError(f"agent_ids must be a sequence of ids, got {agent_ids!r}") from None
        if not ids or not all(is_index(i) and i >= 0 for i in ids):
            raise ValueError(f"agent_ids must be non-empty integer ids >= 0, got {agent_ids!r}")
        if any(b <= a for a, b in zip(ids, ids[1:])):
            raise ValueError(f"agent_ids must be distinct and ascending, got {agent_ids!r}")
        if n is not None and len(ids) != n:
            raise ValueError(f"agent_ids has {len(ids)} ids but policy_tables has {n} agents")
        return tuple(int(i) for i in ids)

    # ------------------------------------------------------- exact evaluation

    def exact(self, policy_tables, agent_ids=None) -> tuple[float, np.ndarray]:
        """Exact long-run average (J, G) of a product policy (SPEC section 4).

        ``policy_tables`` has shape (N, n_states, n_actions); row [n, s] is agent n's action
        distribution in state s. ``agent_ids`` (default 0..N-1) are the market's ascending ids.
        """
        pt = np.asarray(policy_tables, dtype=np.float64)
        if pt.ndim != 3 or pt.shape[0] < 1 or pt.shape[1:] != (N_STATES, N_ACTIONS):
            raise ValueError(
                f"policy_tables must have shape (N, {N_STATES}, {N_ACTIONS}) with N >= 1, "
                f"got {pt.shape}"
            )
        if not np.all(np.isfinite(pt)) or np.any(pt < -1e-12):
            raise ValueError("policy_tables must be finite and nonnegative")
        sums = pt.sum(axis=2)
        if np.max(np.abs(sums - 1.0)) > 1e-8:
            raise ValueError(
                "every policy_tables[n, s, :] must sum to 1 "
                f"(worst row sums to {sums.flat[np.argmax(np.abs(sums - 1.0))]!r})"
            )
        pt = np.clip(pt, 0.0, None)
        n = pt.shape[0]
        ids = self._check_ids(agent_ids, n)
        _, cbar, gbar, p_next = self._sq_model(ids)

        # p(Q | s): convolution of the agents' action distributions.
        pq = np.empty((N_STATES, N_LEVELS * n + 1))
        for s in range(N_STATES):
            dist = pt[0, s]
            for k in range(1, n):
                dist = np.convolve(dist, pt[k, s])
            pq[s] = dist
        pq /= pq.sum(axis=1, keepdims=True)

        from .evaluation import stationary  # only the evaluating process needs it

        chain = pq @ p_next  # P(s' | s)
        d = stationary(chain)
        exp_c = np.sum(pq * cbar, axis=1)
        exp_g = np.einsum("sq,sqk->sk", pq, gbar)
        return float(d @ exp_c), d @ exp_g

    # -------------------------------------------------------------- LP bound

    def _solve_lp(self, cost, gcost, flow_out, flow_next):
        """min cost.mu s.t. flow balance, sum mu = 1, gcost.mu <= b, mu >= 0.

        ``flow_out`` (S, V): indicator of the state of each variable; ``flow_next`` (S, V):
        P(s' | variable). Returns (J_star, lambda_star).
        """
        a_eq = np.vstack([flow_out - flow_next, np.ones((1, cost.size))])
        b_eq = np.concatenate([np.zeros(N_STATES), [1.0]])
        from scipy.optimize import linprog

        if not (np.isfinite(cost).all() and np.isfinite(gcost).all()):
            raise RuntimeError("the game's costs overflow (m, h or b too large to be numbers)")
        try:
            res = linprog(
                cost,
                A_ub=gcost,
                b_ub=self.b,
                A_eq=a_eq,
                b_eq=b_eq,
                bounds=(0, None),
                method="highs",
            )
        except ValueError as exc:  # scipy's own check of the LP's data
            raise RuntimeError(f"the LP of this game cannot be set up: {exc}") from None
        if res.status == 2:
            raise RuntimeError(
                f"the LP is infeasible: no policy meets the constraint G <= b = {self.b.tolist()} "
                "(raise b or lower m)"
            )
        if res.status != 0:
            raise RuntimeError(f"LP solver failed (status {res.status}): {res.message}")
        lam = np.maximum(-np.asarray(res.ineqlin.marginals, dtype=np.float64), 0.0)
        return float(res.fun), lam

    def lp_bound(self, agent_ids=None) -> tuple[float, np.ndarray]:
        """(J_star, lambda_star) of the LP over occupancy measures mu(s, Q) (SPEC section 5).

        Market: ``agent_ids`` (default the full market 0..n_agents-1). lambda_star >= 0 is the
        dual value of the constraint. Raises RuntimeError if no policy is feasible.
        """
        ids = self._check_ids(agent_ids, None)
        _, cbar, gbar, p_next = self._sq_model(ids)
        n_q = cbar.shape[1]
        flow_out = np.kron(np.eye(N_STATES), np.ones((1, n_q)))  # var index = s * nQ + Q
        flow_next = np.tile(p_next.T, (1, N_STATES))
        gcost = gbar.reshape(N_STATES * n_q, 1).T
        return self._solve_lp(cbar.ravel(), gcost, flow_out, flow_next)

    def batched(self, ids):
        """The whole market ``ids`` at once, for the fast path (environment/batched.py)."""
        from .batched import BatchedCournot

        return BatchedCournot(self, ids)

    def joint_model(self, agent_ids=None) -> JointModel:
        """The game's tables over (state, joint action) for markets of at most 3 agents, for
        environment/evaluation.py's generic evaluator and LP: a check of ``exact`` and
        ``lp_bound``, which work on the aggregate (s, Q) grid and agree with it to 1e-9."""
        ids = self._check_ids(agent_ids, None)
        n = len(ids)
        if n > 3:
            raise ValueError(f"joint_model enumerates 10^N joint actions; use N <= 3, got {n}")
        joint = joint_actions(n, N_ACTIONS)  # (A^N, n)
        a = self.action_values[joint]  # (A^N, n)
        q = joint.sum(axis=1) / N_LEVELS
        s = self.state_values[:, None]
        x = n - s * q[None, :]  # (S, A^N)
        cost = (-(x[:, :, None] * a[None] - self.h * a[None])).mean(axis=2)
        m = np.array([self.m_of(i) for i in ids])
        constraint = (x[:, :, None] * m[None, None, :]).mean(axis=2)[:, :, None]
        p_next = _binom_pmf(N_LEVELS, transition_p(q, n))  # (A^N, S), whatever the state
        transition = np.broadcast_to(p_next[None], (N_STATES, *p_next.shape))
        return JointModel(ids, N_ACTIONS, cost, constraint, transition=transition)


def _num_like(b) -> bool:
    try:
        np.asarray(b, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return True


def _binom_pmf(n: int, p: np.ndarray) -> np.ndarray:
    """P(Binomial(n, p_i) = s) for s = 0..n: rows i of an (len(p), n + 1) array. The product
    form, exact to rounding for n = 9 (scipy.stats would cost every evaluating process 0.4 s of
    import for it)."""
    s = np.arange(n + 1)
    coef = np.array([math.comb(n, k) for k in s], dtype=float)
    p = np.asarray(p, dtype=float)[:, None]
    return coef * p ** s * (1.0 - p) ** (n - s)


