"""Judging a run (SPEC 4 and 5): exact evaluation of a product policy, the LP bound J* and the
optimal multipliers lambda*, for any game; Monte Carlo where a game is too large to enumerate.

They judge runs and never feed them. ``lp_bound`` is solved once per run, by whoever starts it,
and handed to what needs it (the recorder's summary, the run's header line).

A game with tables (``joint_model``, environment/game.py) is evaluated here by one generic
evaluator and one occupancy-measure LP; a game with a faster evaluator of its own (``exact``,
``lp_bound`` methods: Cournot's aggregate grid) uses that, and tests hold the two equal to 1e-9.
numpy only at import: scipy (the LP) is imported where it is solved, never in a role process.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.config import Config, ConfigError, check_lambda_max

from .game import JointModel, action_counts, joint_actions

__all__ = ["Bound", "EvaluationError", "exact_joint", "lp_joint", "stationary", "evaluator",
           "lp_bound", "bound_key", "run_bound", "monte_carlo"]

STATIONARY_TOL = 1e-9  # max |d P - d| accepted of a stationary distribution


class EvaluationError(ValueError):
    """A policy or model that has no well-defined long-run average (a reducible chain, tables
    that are not distributions); the message says which."""


@dataclass(frozen=True)
class Bound:
    j_star: float  # J*, the value of the LP over occupancy measures
    lambda_star: np.ndarray  # the LP's dual value of each constraint (K,)

    def as_tuple(self) -> tuple[float, np.ndarray]:
        return self.j_star, self.lambda_star


@dataclass(frozen=True)
class LPResult:
    j_star: float
    lambda_star: np.ndarray  # (K,), >= 0
    G: np.ndarray  # (K,), the constraint values of the optimal occupancy measure
    columns: int  # distinct (state, joint action) columns the LP had


# -- the stationary distribution ------------------------------------------------------------------


def stationary(chain: np.ndarray) -> np.ndarray:
    """The stationary distribution d = d P of the row-stochastic ``chain``, checked: a chain
    with more than one closed class (reducible: no unique d) or a solution that does not solve
    d = d P to STATIONARY_TOL is an EvaluationError, never a number.

    One LU solve of d (P - I) = 0 with its last equation (implied by the others) replaced by
    sum d = 1; where that system is singular or its answer fails the checks, a least-squares
    solve with the rank says why."""
    k = chain.shape[0]
    rows = chain.sum(axis=1)
    worst = int(np.argmax(np.abs(rows - 1.0)))
    if not (np.all(np.isfinite(chain)) and np.all(chain >= -1e-12)
            and abs(rows[worst] - 1.0) <= 1e-9):
        raise EvaluationError(f"the transition tables are not distributions: row {worst} of "
                              f"the chain sums to {rows[worst]!r} (or holds a negative or "
                              "non-finite number)")
    a = chain.T - np.eye(k)
    a[-1, :] = 1.0
    rhs = np.zeros(k)
    rhs[-1] = 1.0
    try:
        d = np.linalg.solve(a, rhs)
    except np.linalg.LinAlgError:
        d = None
    if d is not None and np.all(np.isfinite(d)) and d.min() >= -1e-9:
        d = np.clip(d, 0.0, None)
        d = d / d.sum()
        if float(np.max(np.abs(d @ chain - d))) <= STATIONARY_TOL:
            return d
    full = np.vstack([chain.T - np.eye(k), np.ones((1, k))])
    rhs = np.zeros(k + 1)
    rhs[-1] = 1.0
    d, _res, rank, _sv = np.linalg.lstsq(full, rhs, rcond=None)
    if rank < k:
        raise EvaluationError(
            f"the chain of this policy is reducible ({k - rank + 1} closed classes or more): "
            "its long-run average depends on the initial state")
    d = np.clip(d, 0.0, None)
    d = d / d.sum()
    residual = float(np.max(np.abs(d @ chain - d)))
    if not residual <= STATIONARY_TOL:
        raise EvaluationError(f"no stationary distribution found: |d P - d| = {residual:.3g}")
    return d


def check_tables(tables, n_states: int, n_actions: int) -> np.ndarray:
    """Policy tables (N, S, A) as float64, each row a distribution; EvaluationError if not."""
    pt = np.asarray(tables, dtype=np.float64)
    if pt.ndim != 3 or pt.shape[0] < 1 or pt.shape[1:] != (n_states, n_actions):
        raise EvaluationError(f"policy tables must have shape (N, {n_states}, {n_actions}) "
                              f"with N >= 1, got {pt.shape}")
    if not np.all(np.isfinite(pt)) or np.any(pt < -1e-12):
        raise EvaluationError("policy tables must be finite and nonnegative")
    sums = pt.sum(axis=2)
    if np.max(np.abs(sums - 1.0)) > 1e-8:
        raise EvaluationError("every policy_tables[n, s, :] must sum to 1 (worst row sums to "
                              f"{sums.flat[np.argmax(np.abs(sums - 1.0))]!r})")
    return np.clip(pt, 0.0, None)


# -- the generic exact evaluator ------------------------------------------------------------------


def joint_policy(tables: np.ndarray, n_actions: int) -> np.ndarray:
    """pi(a | s) = prod_n pi_n(a_n | s) over joint actions, shape (S, A^N)."""
    n = tables.shape[0]
    acts = joint_actions(n, n_actions)
    out = tables[0][:, acts[:, 0]]
    for i in range(1, n):
        out = out * tables[i][:, acts[:, i]]
    return out


class CompiledChain:
    """A model's transition, compiled once for many evaluations: the joint actions of a state
    that move the state alike (the same factors, or the same dense row) share one group, and
    each group's next-state distribution is kept as its nonzeros. P_pi is then one weighted
    bincount over those nonzeros: for wireless at N = 5, 0.1 s instead of 6 s a policy."""

    def __init__(self, model: JointModel):
        S, nj = model.n_states, model.n_joint
        self.S = S
        group = np.empty(S * nj, dtype=np.int64)
        targets, groups, values = [], [], []
        offset = 0
        for s in range(S):
            if model.transition is not None:
                keys = model.transition[s]
            else:
                keys = model.factors[s].reshape(nj, -1)
            uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
            group[s * nj:(s + 1) * nj] = offset + inverse.reshape(-1)
            if model.transition is not None:
                rows = uniq
            else:
                f = uniq.reshape(len(uniq), *model.factors.shape[2:])
                rows = f[:, 0, :]
                for i in range(1, f.shape[1]):
                    rows = (rows[:, :, None] * f[:, i, None, :]).reshape(len(uniq), -1)
            nz_g, nz_t = np.nonzero(rows)
            groups.append(offset + nz_g)
            targets.append(s * S + nz_t)
            values.append(rows[nz_g, nz_t])
            offset += len(uniq)
        self.group, self.n_groups = group, offset
        self.nz_group = np.concatenate(groups)
        self.nz_target = np.concatenate(targets)
        self.nz_value = np.concatenate(values)

    def chain(self, pi: np.ndarray) -> np.ndarray:
        """P_pi(s' | s) = sum_a pi(a | s) P(s' | s, a), shape (S, S), for pi (S, A^N)."""
        weight = np.bincount(self.group, weights=pi.reshape(-1), minlength=self.n_groups)
        flat = np.bincount(self.nz_target, weights=weight[self.nz_group] * self.nz_value,
                           minlength=self.S * self.S)
        return flat.reshape(self.S, self.S)


def chain_of(model: JointModel, pi: np.ndarray) -> np.ndarray:
    """P_pi(s' | s) = sum_a pi(a | s) P(s' | s, a), shape (S, S); for one policy (many:
    ``CompiledChain``)."""
    return compiled(model).chain(pi)


_compiled: dict = {}


def compiled(model: JointModel) -> CompiledChain:
    """The model's CompiledChain, built on first use and kept while the model is (the last
    few models only)."""
    key = id(model)
    hit = _compiled.get(key)
    if hit is None or hit[0] is not model:
        if len(_compiled) >= 4:
            _compiled.pop(next(iter(_compiled)))
        hit = _compiled[key] = (model, CompiledChain(model))
    return hit[1]


def exact_joint(model: JointModel, tables) -> tuple[float, np.ndarray]:
    """Exact long-run average (J, G) of the product policy ``tables`` (N, S, A) in the game
    of ``model`` (SPEC 4, for any game with tables)."""
    pt = check_tables(tables, model.n_states, model.n_actions)
    if pt.shape[0] != len(model.members):
        raise EvaluationError(f"policy tables hold {pt.shape[0]} agents, the model "
                              f"{len(model.members)}")
    pi = joint_policy(pt, model.n_actions)
    d = stationary(chain_of(model, pi))
    exp_c = np.sum(pi * model.cost, axis=1)
    exp_g = np.einsum("sa,sak->sk", pi, model.constraint)
    return float(d @ exp_c), d @ exp_g


# -- the generic LP -------------------------------------------------------------------------------


def _columns(model: JointModel):
    """The LP's columns, state by state: (state, P(. | s, a) rows, cost, constraint) with
    the joint actions of a state that are the same column merged (actions that change
    nothing, such as a send from an empty buffer): the optimum is unchanged. A factored model
    is compared on its factors, and only the distinct columns are expanded."""
    f, S, nj = model.factors, model.n_states, model.n_joint
    keep = model.playable  # joint actions no market can play are no columns
    for s in range(S):
        moves = model.transition[s] if f is None else f[s].reshape(nj, -1)
        block = np.concatenate([moves, model.cost[s][:, None], model.constraint[s]], axis=1)
        block = np.unique(block if keep is None else block[keep], axis=0)
        if f is None:
            p = block[:, :S]
        else:
            u = block[:, :moves.shape[1]].reshape(len(block), *f.shape[2:])
            p = u[:, 0, :]
            for i in range(1, u.shape[1]):
                p = (p[:, :, None] * u[:, i, None, :]).reshape(len(block), -1)
        yield s, p, block[:, moves.shape[1]], block[:, moves.shape[1] + 1:]


def lp_joint(model: JointModel, b) -> LPResult:
    """min sum mu c s.t. flow balance, sum mu = 1, sum mu g_k <= b_k, mu >= 0 over occupancy
    measures mu(s, a) of correlated policies (SPEC 5). RuntimeError with a reason if the LP is
    infeasible or cannot be solved."""
    from scipy.optimize import linprog
    from scipy.sparse import coo_matrix, csc_matrix, vstack

    b = np.atleast_1d(np.asarray(b, dtype=float))
    K = b.size
    rows, cols, vals, costs, gs = [], [], [], [], []
    j = 0
    S = model.n_states
    for s, p, c, g in _columns(model):
        sums = p.sum(axis=1)
        if not (np.all(p >= -1e-12) and np.all(np.abs(sums - 1.0) <= 1e-9)):
            raise RuntimeError(f"the transition tables are not distributions: a row of state "
                               f"{s} sums to {sums[np.argmax(np.abs(sums - 1.0))]!r}")
        nz_r, nz_c = np.nonzero(p.T)  # (next state, column within block)
        rows.append(nz_r)
        cols.append(nz_c + j)
        vals.append(p.T[nz_r, nz_c])
        # minus the column's own state: outflow
        rows.append(np.full(len(c), s))
        cols.append(np.arange(j, j + len(c)))
        vals.append(np.full(len(c), -1.0))
        costs.append(c)
        gs.append(g)
        j += len(c)
    cost, g = np.concatenate(costs), np.concatenate(gs)
    if not (np.isfinite(cost).all() and np.isfinite(g).all()):
        raise RuntimeError("the game's costs overflow (parameters too large to be numbers)")
    flow = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(S, j))
    a_eq = vstack([csc_matrix(flow), csc_matrix(np.ones((1, j)))], format="csc")
    b_eq = np.concatenate([np.zeros(S), [1.0]])
    try:
        # interior point: 1.2-2.7 times faster than HiGHS's default on wireless (52,055
        # columns at N = 5: 67-185 s against 179-258 s, docs/wireless.md), the same optimum
        res = linprog(cost, A_ub=csc_matrix(g.T), b_ub=b, A_eq=a_eq, b_eq=b_eq,
                      bounds=(0, None), method="highs-ipm")
        if res.status == 4:
            # HiGHS's interior point can stop with a solve error on a small, well-posed LP
            # (scipy 1.17.1 on Cournot at N = 2): its simplex then decides
            res = linprog(cost, A_ub=csc_matrix(g.T), b_ub=b, A_eq=a_eq, b_eq=b_eq,
                          bounds=(0, None), method="highs")
    except ValueError as exc:  # scipy's own check of the LP's data
        raise RuntimeError(f"the LP of this game cannot be set up: {exc}") from None
    if res.status == 2:
        raise RuntimeError(f"the LP is infeasible: no policy meets G <= b = {b.tolist()}")
    if res.status != 0:
        raise RuntimeError(f"LP solver failed (status {res.status}): {res.message}")
    lam = np.maximum(-np.asarray(res.ineqlin.marginals, dtype=np.float64), 0.0).reshape(K)
    return LPResult(float(res.fun), lam, g.T @ res.x, j)


# -- Monte Carlo ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class MonteCarlo:
    J: float
    G: np.ndarray  # (K,)
    J_half_width: float  # of a 95 % confidence interval, over independent rollouts
    G_half_width: np.ndarray  # (K,)
    rollouts: int
    rounds: int  # per rollout, after the burn-in


def monte_carlo(game, tables, members=None, rollouts: int = 16, rounds: int = 2000,
                burn_in: int = 200, seed: int = 0) -> MonteCarlo:
    """(J, G) of the frozen product policy ``tables`` (N, S, A) estimated from ``rollouts``
    independent seeded rollouts of ``game.step``, each ``burn_in`` + ``rounds`` steps long, with
    95 % confidence half-widths from the spread of the rollouts' averages (Student t). Actions
    are drawn as agents draw them (one uniform each, learner.sample_action's rule)."""
    pt = check_tables(tables, game.n_states, game.n_actions)
    members = tuple(range(pt.shape[0])) if members is None else tuple(members)
    counts = action_counts(game, members) or (game.n_actions,) * len(members)
    # a game that keeps a simulator inside (a hosted PettingZoo env) hands out an independent
    # copy, so that judging a run never moves the run's own game
    game = game.fork() if callable(getattr(game, "fork", None)) else game
    cum = np.cumsum(pt, axis=2)
    root = np.random.SeedSequence([int(seed), 0x4D43])
    js, gs = [], []
    for child in root.spawn(rollouts):
        rng = np.random.default_rng(child)
        s = game.initial_state(rng)
        tot_c, tot_g = 0.0, np.zeros(game.n_constraints)
        for t in range(burn_in + rounds):
            u = rng.random(len(members))
            acts = tuple(int(min(np.searchsorted(cum[i, s], u[i] * cum[i, s, -1], "right"),
                                 counts[i] - 1)) for i in range(len(members)))
            s, c, g = game.step(s, members, acts, rng)
            if t >= burn_in:
                tot_c += float(np.mean(c))
                tot_g += np.asarray(g, dtype=float).mean(axis=0)
        js.append(tot_c / rounds)
        gs.append(tot_g / rounds)
    js, gs = np.array(js), np.array(gs)
    t95 = _t95(rollouts - 1)
    se = lambda x: x.std(axis=0, ddof=1) / np.sqrt(rollouts) if rollouts > 1 else np.inf * x[0]
    return MonteCarlo(float(js.mean()), gs.mean(axis=0), float(t95 * se(js)), t95 * se(gs),
                      rollouts, rounds)


def _t95(dof: int) -> float:
    """The 97.5 % quantile of Student's t with ``dof`` degrees of freedom, from a table: between
    its entries the one of fewer degrees (a wider interval, never a narrower one)."""
    table = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
             9: 2.262, 10: 2.228, 11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131,
             19: 2.093, 24: 2.064, 29: 2.045, 39: 2.023, 59: 2.001, 119: 1.980}
    if dof < 1:
        return float("inf")
    if dof > 119:
        return 1.96
    return table[max(k for k in table if k <= dof)]


# -- what a run uses ------------------------------------------------------------------------------


def evaluation_kind(game) -> str:
    """"exact" for a game with an evaluator of its own or tables, else "monte carlo"."""
    if getattr(game, "exact", None) is not None or getattr(game, "joint_model", None) is not None:
        return "exact"
    return "monte carlo"


def evaluator(game):
    """``evaluate(tables, members) -> (J, G)`` for ``game``: its own exact evaluator, the
    generic one over its joint model (built once per market), or, for a game with neither,
    the means of ``monte_carlo`` (seeded alike every time: every engine writes the same
    numbers)."""
    own = getattr(game, "exact", None)
    if own is not None:
        return own
    if getattr(game, "joint_model", None) is None:
        def estimate(tables, members):
            mc = monte_carlo(game, np.asarray(tables), members)
            return mc.J, mc.G

        return estimate
    models: dict = {}

    def evaluate(tables, members):
        members = tuple(members)
        if members not in models:
            models.clear()  # one market at a time: a model can be large
            try:
                models[members] = game.joint_model(members)
            except ValueError:  # a market too large for its tables: judged by simulation
                models[members] = None
        if models[members] is None:
            mc = monte_carlo(game, np.asarray(tables), members)
            return mc.J, mc.G
        return exact_joint(models[members], tables)

    return evaluate


def lp_bound(game, members=None, key=None) -> Bound | None:
    """The LP bound of ``game``'s market (default its full market), or None for a game
    without tables; a ConfigError that says what to change when the game has none (infeasible,
    or data that overflow). ``key``, what names the game whole (its name and every parameter),
    keeps a generic LP's solution in the bound cache (``bound_cache_path``)."""
    members = tuple(range(game.n_agents)) if members is None else tuple(members)
    own = getattr(game, "lp_bound", None)
    cache = None if own is not None or key is None else bound_cache_path(game, members, key)
    if cache is not None:
        cached = _read_bound(cache)
        if cached is not None:
            return cached
    try:
        if own is not None:
            j_star, lam_star = own(members)
        elif getattr(game, "joint_model", None) is not None:
            res = lp_joint(game.joint_model(members), game.b)
            j_star, lam_star = res.j_star, res.lambda_star
        else:
            return None
    except (RuntimeError, ValueError) as exc:  # infeasible, or a market with no tables
        raise ConfigError(f"this game has no LP bound: {exc}") from None
    bound = Bound(float(j_star), np.atleast_1d(np.asarray(lam_star, dtype=float)))
    if cache is not None:
        from runtime.files import write_json

        try:
            write_json(cache, {"key": repr(key), "members": list(members),
                               "J_star": bound.j_star, "lambda_star": bound.lambda_star})
        except OSError:  # a cache that cannot be written costs the next run the solve, no more
            pass
    return bound


def bound_cache_path(game, members, key) -> str | None:
    """Where the LP bound of this game's market is kept: ``$CMARL_CACHE_DIR`` (default
    ~/.cache/cmarl; "off": nowhere)/bounds/<digest>.json, the digest over ``key``, the market,
    and the source of the game's module and of this one, so that a change of rules or of the
    LP is never served an old answer. A generic LP can take minutes (wireless: 1-4)."""
    import hashlib
    import inspect
    import os

    root = os.environ.get("CMARL_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache",
                                                             "cmarl")
    if root == "off":
        return None
    h = hashlib.sha256(repr((key, tuple(members))).encode())
    try:
        for source in (inspect.getsourcefile(type(game)), __file__):
            with open(source, "rb") as fh:
                h.update(fh.read())
    except (OSError, TypeError):  # no source to vouch for the rules: no cache
        return None
    return os.path.join(root, "bounds", h.hexdigest()[:32] + ".json")


def _read_bound(path: str) -> Bound | None:
    import json

    try:
        with open(path) as fh:
            d = json.load(fh)
        return Bound(float(d["J_star"]), np.asarray(d["lambda_star"], dtype=float).reshape(-1))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def bound_key(cfg: Config) -> tuple:
    """What a run's LP bound depends on: the game, every one of its parameters, the market."""
    return cfg.game, cfg.game_params, cfg.agents


def slow_bound(cfg: Config, game, members=None) -> bool:
    """Whether ``lp_bound`` of the market ``members`` (default the whole, as ``run_bound``
    solves it) will solve a generic LP of a game with many states (wireless at N = 5:
    minutes), rather than read it from the cache or solve a small one."""
    if getattr(game, "lp_bound", None) is not None or getattr(game, "joint_model", None) is None:
        return False
    members = tuple(range(game.n_agents)) if members is None else tuple(members)
    path = bound_cache_path(game, members, bound_key(cfg))
    return game.n_states >= 256 and (path is None or _read_bound(path) is None)


def run_bound(cfg: Config, game) -> Bound | None:
    """The bound of a run about to start, refusing a lambda_max below what the game needs."""
    bound = lp_bound(game, key=bound_key(cfg))
    if bound is not None:
        check_lambda_max(cfg, bound.lambda_star)
    return bound
