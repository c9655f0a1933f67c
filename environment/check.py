"""A conformance checker for constrained Markov games: ``cmarl check-game NAME``.

In the spirit of PettingZoo's ``parallel_api_test`` and ``parallel_seed_test``, with one line per
check that says what is wrong. ``check_game(game)`` runs every check on a built game and returns
one ``Result`` per check, in this order:

 1. attributes         the declared sizes, K and b, the feature lengths
 2. shapes             shapes and dtypes of every return, over random steps and sub-markets;
                       the critic alternatives bit-identical to single calls
 3. seeding            two generators seeded alike give the same trajectory
 4. finite-costs       c and g finite over random steps
 5. bounded-features   features finite and of magnitude at most FEATURE_BOUND
 6. tables             the joint model: transition (or factor) rows distributions, cost and
                       constraint tables finite and of the right shapes
 7. ergodicity         random product policies have a unique stationary distribution
 8. exact-vs-mc        the exact evaluator inside the Monte Carlo confidence interval
 9. lp-bound           the LP feasible, J* and lambda* >= 0, weak duality on random policies
10. params             every Params field has a default and a doc

The checks are independent: each runs whatever the others found, and an exception inside one is
that check's failure, never a traceback out of the checker. A check that cannot judge because an
earlier one found the cause (an evaluator over tables that are not distributions) says so in an
ok line beginning "skipped:", so that one defect is one FAIL line.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from dataclasses import MISSING, dataclass, fields, is_dataclass

import numpy as np

from .game import action_counts, action_mask, is_index

__all__ = ["Result", "check_game", "main", "CHECKS", "FEATURE_BOUND"]

FEATURE_BOUND = 1e6  # |feature| above this is a failure: a linear learner's steps blow up
ROW_TOL = 1e-9  # |sum of a transition row - 1|
STEPS, QUICK_STEPS = 300, 100  # random steps of the step-level checks
CI_UNITS = 2.0  # exact-vs-mc fails beyond this many 95 % half-widths (about 4 standard errors)


@dataclass(frozen=True)
class Result:
    name: str  # the check's name, as printed
    ok: bool
    detail: str  # one line: what was seen (ok) or what is wrong (a failure)

    def line(self) -> str:
        return f"{'ok  ' if self.ok else 'FAIL'} {self.name}: {self.detail}"


class _Fail(Exception):
    """A check's finding: its message is the FAIL line's detail."""


class _Skip(Exception):
    """A check that has nothing to judge: an ok line "skipped: <message>"."""


def _one_line(text) -> str:
    return " ".join(str(text).split())


def _describe(exc: BaseException) -> str:
    return _one_line(f"{type(exc).__name__}: {exc}")


def _fmt(x) -> str:
    return f"{x:.6g}" if isinstance(x, (float, np.floating)) else repr(x)


def _arr(x) -> str:
    return _one_line(np.array2string(np.asarray(x), precision=4, separator=", "))


def _vec(v) -> str:
    return "(" + ", ".join(f"{float(x):.6g}" for x in np.atleast_1d(v)) + ")"


# -- the context the checks share -----------------------------------------------------------------


class _Context:
    """The game under check, the seed, and what more than one check needs (the joint model of
    the full market, built once; the results so far)."""

    def __init__(self, game, seed: int, quick: bool, bound_key=None):
        self.game, self.seed, self.quick = game, int(seed), bool(quick)
        self.bound_key = bound_key  # names the game whole: its LP bound may come from the cache
        self.steps = QUICK_STEPS if quick else STEPS
        self.results: dict[str, Result] = {}
        self._model = None
        self._model_error: str | None = None
        self._model_built = False

    def failed(self, name: str) -> bool:
        r = self.results.get(name)
        return r is not None and not r.ok

    @property
    def members(self) -> tuple[int, ...]:
        return tuple(range(int(self.game.n_agents)))

    def has_tables(self) -> bool:
        return callable(getattr(self.game, "joint_model", None))

    def model(self):
        """The joint model of the full market; _Skip when the game refuses that market (a
        ValueError: the documented way to say "too large, judge by Monte Carlo")."""
        if not self._model_built:
            self._model_built = True
            try:
                self._model = self.game.joint_model(self.members)
            except ValueError as exc:
                self._model_error = _describe(exc)
        if self._model_error is not None:
            raise _Skip(f"joint_model refuses the market of {len(self.members)} agents "
                        f"({self._model_error})")
        return self._model

    def rng(self, *tag: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, *tag])

    def policies(self, count: int, n: int, tag: int) -> list[np.ndarray]:
        """The uniform product policy and ``count - 1`` random ones (Dirichlet(1) rows), as
        tables (n, S, A)."""
        g = self.game
        S, A = int(g.n_states), int(g.n_actions)
        rng = self.rng(0xD1, tag)
        out = [np.full((n, S, A), 1.0 / A)]
        out += [rng.dirichlet(np.ones(A), size=(n, S)) for _ in range(count - 1)]
        counts = _counts(g, tuple(range(n)))
        if counts is not None:  # each agent's own actions only
            mask = action_mask(counts, A)[:, None, :]
            out = [np.where(mask, p, 0.0) / np.where(mask, p, 0.0).sum(axis=2, keepdims=True)
                   for p in out]
        return out


# -- random steps ---------------------------------------------------------------------------------


def _fork(game):
    return game.fork() if callable(getattr(game, "fork", None)) else game


def _random_steps(game, steps: int, game_rng, action_rng, submarkets: bool = True):
    """Yield (t, state, members, actions, step's return) over ``steps`` random steps: random
    actions, and a quarter of the steps with one member absent (when there are two or more).
    A next state that is not a state of the game starts over from ``initial_state``."""
    n, S, A = int(game.n_agents), int(game.n_states), int(game.n_actions)
    full = tuple(range(n))
    state = _call("initial_state(rng)", game.initial_state, game_rng)
    for t in range(steps):
        members = full
        if submarkets and n > 1 and action_rng.random() < 0.25:
            gone = int(action_rng.integers(n))
            members = tuple(i for i in full if i != gone)
        counts = _counts(game, members) or (A,) * len(members)
        actions = tuple(int(a) for a in action_rng.integers(counts))
        out = _call(f"step {t}: step({state}, {members}, {actions}, rng)", game.step, state,
                    members, actions, game_rng)
        yield t, state, members, actions, out
        nxt = out[0] if isinstance(out, tuple) and len(out) == 3 else None
        state = int(nxt) if is_index(nxt) and 0 <= nxt < S else game.initial_state(game_rng)


def _counts(game, members, what=_Skip) -> tuple | None:
    """The members' own numbers of actions (``actions_of``), or None. A count outside
    [1, n_actions] is the attributes check's failure, and makes the others skip."""
    counts = _call("actions_of", action_counts, game, members)
    if counts is not None:
        bad = [(n, c) for n, c in zip(members, counts) if not 1 <= c <= int(game.n_actions)]
        if bad:
            n, c = bad[0]
            if what is _Skip:
                raise _Skip("actions_of gives a count outside [1, n_actions] (see attributes)")
            raise _Fail(f"actions_of({n}) = {c}, expected an int in [1, n_actions = "
                        f"{game.n_actions}]")
    return counts


def _call(what: str, fn, *args):
    """``fn(*args)``, an exception from it a failure that names the call."""
    try:
        return fn(*args)
    except Exception as exc:
        raise _Fail(f"{what} raised {_describe(exc)}") from None


def _float_array(what: str, x, shape: tuple) -> np.ndarray:
    if not isinstance(x, np.ndarray):
        raise _Fail(f"{what} is a {type(x).__name__}, expected a float numpy array of shape "
                    f"{shape}")
    if x.shape != shape:
        raise _Fail(f"{what} has shape {x.shape}, expected {shape}")
    if not np.issubdtype(x.dtype, np.floating):
        raise _Fail(f"{what} has dtype {x.dtype}, expected float (float64)")
    return x


# -- 1. attributes --------------------------------------------------------------------------------


def check_attributes(ctx: _Context) -> str:
    g = ctx.game
    problems = []
    name = getattr(g, "name", None)
    if not isinstance(name, str) or not name:
        problems.append(f"name must be a non-empty string, got {name!r}")
    for attr in ("n_agents", "n_states", "n_actions", "n_constraints", "critic_dim",
                 "actor_dim"):
        v = getattr(g, attr, None)
        if not is_index(v) or v < 1:
            problems.append(f"{attr} must be an integer >= 1, got {v!r}")
    b = getattr(g, "b", None)
    K = getattr(g, "n_constraints", None)
    if not isinstance(b, np.ndarray):
        problems.append(f"b must be a float numpy array of shape (K,), got {type(b).__name__}")
    else:
        if is_index(K) and b.shape != (K,):
            problems.append(f"b has shape {b.shape}, expected (n_constraints,) = ({K},)")
        if not np.issubdtype(b.dtype, np.floating):
            problems.append(f"b has dtype {b.dtype}, expected float")
        elif not np.all(np.isfinite(b)):
            problems.append(f"b must be finite, got {b.tolist()}")
    own = None
    if not problems and callable(getattr(g, "actions_of", None)):
        try:
            own = _counts(g, tuple(range(g.n_agents)), _Fail)
        except _Fail as exc:
            problems.append(str(exc))
    if problems:
        raise _Fail("; ".join(problems))
    return (f"{name}: N = {g.n_agents}, S = {g.n_states}, A = {g.n_actions}, "
            f"K = {g.n_constraints}, b = {_vec(b)}, critic_dim = {g.critic_dim}, "
            f"actor_dim = {g.actor_dim}" + ("" if own is None else f", own actions {own}"))


# -- 2. shapes ------------------------------------------------------------------------------------


def check_shapes(ctx: _Context) -> str:
    g = _fork(ctx.game)
    S, A, K = int(g.n_states), int(g.n_actions), int(g.n_constraints)
    cd, ad = int(g.critic_dim), int(g.actor_dim)
    rng = ctx.rng(2, 0)
    for _ in range(20):
        s0 = _call("initial_state(rng)", g.initial_state, rng)
        if not is_index(s0) or not 0 <= s0 < S:
            raise _Fail(f"initial_state returned {s0!r}, expected an int in [0, {S})")
    pick = ctx.rng(2, 1)
    calls = 0
    subs = 0
    for t, s, members, actions, out in _random_steps(g, ctx.steps, ctx.rng(2, 2), ctx.rng(2, 3)):
        n = len(members)
        subs += n < g.n_agents
        at = f"step {t} (state {s}, members {members}, actions {actions})"
        if not isinstance(out, tuple) or len(out) != 3:
            raise _Fail(f"{at}: step returned {type(out).__name__}"
                        f"{' of length ' + str(len(out)) if isinstance(out, (tuple, list)) else ''}"
                        ", expected a tuple (next_state, costs, constraint_costs)")
        nxt, c, gc = out
        if not is_index(nxt) or not 0 <= nxt < S:
            raise _Fail(f"{at}: next state {nxt!r}, expected an int in [0, {S})")
        _float_array(f"{at}: costs", c, (n,))
        _float_array(f"{at}: constraint costs", gc, (n, K))
        call = f"critic_features({s}, {members}, {actions})"
        _float_array(call, _call(call, g.critic_features, s, members, actions), (cd,))
        i = int(pick.integers(n))
        call_alt = f"critic_features_alternatives({s}, {members}, {actions}, index={i})"
        alts = _float_array(call_alt, _call(call_alt, g.critic_features_alternatives, s,
                                            members, actions, i), (A, cd))
        for a in range(A):
            swapped = actions[:i] + (a,) + actions[i + 1:]
            single_call = f"critic_features({s}, {members}, {swapped})"
            single = _float_array(single_call, _call(single_call, g.critic_features, s, members,
                                                     swapped), (cd,))
            if not np.array_equal(alts[a], single, equal_nan=True):
                with np.errstate(all="ignore"):
                    gap = float(np.nanmax(np.abs(alts[a] - single)))
                raise _Fail(f"{call_alt} row {a} is not bit-identical to {single_call} "
                            f"(largest difference {gap:.3g})")
        for agent in members:
            call = f"actor_features({agent}, {s})"
            _float_array(call, _call(call, g.actor_features, agent, s), (A, ad))
        calls += 1
    return (f"{calls} random steps ({subs} with a member absent): step, critic_features, "
            "critic_features_alternatives (bit-identical rows), actor_features as declared")


# -- 3. seeding -----------------------------------------------------------------------------------


def _trajectory(ctx: _Context, game_seed: int):
    g = _fork(ctx.game)
    rows = []
    game_rng = np.random.default_rng(game_seed)
    for _t, s, members, actions, out in _random_steps(g, ctx.steps, game_rng, ctx.rng(3, 1)):
        nxt, c, gc = out
        rows.append((s, members, actions, nxt, np.asarray(c, dtype=float),
                     np.asarray(gc, dtype=float)))
    return rows


def _first_difference(a, b) -> str | None:
    for t, (ra, rb) in enumerate(zip(a, b)):
        if ra[0] != rb[0]:
            return f"state at step {t}: {ra[0]} vs {rb[0]}"
        if ra[3] != rb[3]:
            return (f"next state at step {t} (state {ra[0]}, members {ra[1]}, actions {ra[2]}): "
                    f"{ra[3]} vs {rb[3]}")
        for what, i in (("costs", 4), ("constraint costs", 5)):
            if ra[i].shape != rb[i].shape or not np.array_equal(ra[i], rb[i], equal_nan=True):
                return (f"{what} at step {t} (state {ra[0]}, members {ra[1]}, actions {ra[2]}): "
                        f"{_arr(ra[i])} vs {_arr(rb[i])}")
    return None


def check_seeding(ctx: _Context) -> str:
    seed = (ctx.seed * 1_000_003 + 17) % 2**63
    a, b = _trajectory(ctx, seed), _trajectory(ctx, seed)
    diff = _first_difference(a, b)
    if diff is not None:
        raise _Fail(f"two generators seeded alike ({seed}) gave different trajectories: {diff} "
                    "(does step draw from something other than the rng it is given?)")
    other = _trajectory(ctx, seed + 1)
    detail = f"{len(a)} steps identical from two generators seeded alike"
    if _first_difference(a, other) is None:
        detail += ("; warning: another seed gave the same trajectory too (a deterministic game, "
                   "or one that ignores its rng)")
    return detail


# -- 4. finite costs ------------------------------------------------------------------------------


def check_finite_costs(ctx: _Context) -> str:
    g = _fork(ctx.game)
    bad, first, steps = 0, None, 0
    lo, hi = math.inf, -math.inf
    for t, s, members, actions, out in _random_steps(g, ctx.steps, ctx.rng(4, 0), ctx.rng(4, 1)):
        steps += 1
        _nxt, c, gc = out
        c, gc = np.asarray(c, dtype=float), np.asarray(gc, dtype=float)
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(gc))):
            bad += 1
            if first is None:
                first = (f"step {t} (state {s}, members {members}, actions {actions}) returned "
                         f"costs {_arr(c)} and constraint costs {_arr(gc)}")
            continue
        both = np.concatenate([c.ravel(), gc.ravel()])
        if both.size:
            lo, hi = min(lo, float(both.min())), max(hi, float(both.max()))
    if first is not None:
        raise _Fail(f"non-finite costs in {bad} of {steps} random steps; the first: {first}")
    return f"{steps} random steps, every c and g finite (in [{lo:.4g}, {hi:.4g}])"


# -- 5. bounded features --------------------------------------------------------------------------


def check_bounded_features(ctx: _Context) -> str:
    g = _fork(ctx.game)
    big = {"critic": 0.0, "actor": 0.0}
    where = {"critic": "", "actor": ""}
    pick = ctx.rng(5, 2)
    calls = 0
    for _t, s, members, actions, _out in _random_steps(g, ctx.steps, ctx.rng(5, 0),
                                                       ctx.rng(5, 1)):
        i = int(pick.integers(len(members)))
        arrays = [("critic", f"critic_features({s}, {members}, {actions})",
                   lambda: g.critic_features(s, members, actions)),
                  ("critic", f"critic_features_alternatives({s}, {members}, {actions}, {i})",
                   lambda: g.critic_features_alternatives(s, members, actions, i))]
        arrays += [("actor", f"actor_features({agent}, {s})",
                    lambda agent=agent: g.actor_features(agent, s)) for agent in members]
        for kind, call, fn in arrays:
            x = np.asarray(_call(call, fn), dtype=float)
            calls += 1
            if not np.all(np.isfinite(x)):
                raise _Fail(f"{call} is not finite ({int(np.sum(~np.isfinite(x)))} of "
                            f"{x.size} entries nan or inf)")
            m = float(np.max(np.abs(x))) if x.size else 0.0
            if m > big[kind]:
                big[kind], where[kind] = m, call
    for kind in ("critic", "actor"):
        if big[kind] > FEATURE_BOUND:
            raise _Fail(f"{kind} features unbounded: |x| = {big[kind]:.3g} > {FEATURE_BOUND:.0e} "
                        f"at {where[kind]}")
    return (f"{calls} feature calls finite; largest |x| seen: critic {big['critic']:.4g}, "
            f"actor {big['actor']:.4g} (bound {FEATURE_BOUND:.0e})")


# -- 6. tables ------------------------------------------------------------------------------------


def model_problem(game, model, members) -> str | None:
    """What is wrong with ``model`` as ``game``'s JointModel of ``members`` (None: nothing)."""
    from .game import JointModel

    if not isinstance(model, JointModel):
        return f"joint_model returned a {type(model).__name__}, expected a JointModel"
    S, A, K, N = int(game.n_states), int(game.n_actions), int(game.n_constraints), len(members)
    nj = A**N
    if tuple(model.members) != tuple(members):
        return f"joint_model({members}) has members {model.members}"
    if model.n_actions != A:
        return f"the joint model has n_actions = {model.n_actions}, the game {A}"
    counts = _counts(game, members)
    if (None if model.action_counts is None else tuple(model.action_counts)) != counts:
        return (f"the joint model's action_counts are {model.action_counts}, the game's "
                f"actions_of gives {counts} for members {tuple(members)}")
    for what, x, shape in (("cost", model.cost, (S, nj)),
                           ("constraint", model.constraint, (S, nj, K))):
        x = np.asarray(x)
        if x.shape != shape:
            axes = "(S, A^N, K)" if what == "constraint" else "(S, A^N)"
            return f"the {what} table has shape {x.shape}, expected {axes} = {shape}"
        if not np.all(np.isfinite(x)):
            return f"the {what} table is not finite ({int(np.sum(~np.isfinite(x)))} entries)"
    if model.transition is not None:
        p, what = np.asarray(model.transition), "transition"
        if p.shape != (S, nj, S):
            return f"the transition has shape {p.shape}, expected (S, A^N, S) = {(S, nj, S)}"
    else:
        p, what = np.asarray(model.factors), "factors"
        if p.ndim != 4 or p.shape[:2] != (S, nj) or p.shape[3] ** p.shape[2] != S:
            return (f"the factors have shape {p.shape}, expected (S, A^N, M, S_local) = "
                    f"({S}, {nj}, M, L) with L^M = {S}")
    if not np.all(np.isfinite(p)):
        return f"the {what} table is not finite"
    if model.action_counts is not None:  # rows of joint actions never played are not read
        keep = model.playable.reshape((1, -1) + (1,) * (p.ndim - 2))
        p = np.where(keep, p, 1.0 / p.shape[-1])
    neg = np.unravel_index(np.argmin(p), p.shape)
    if p[neg] < 0:
        return f"{what}[{', '.join(map(str, neg))}] = {p[neg]:.3g} is negative"
    sums = p.sum(axis=-1)
    err = np.abs(sums - 1.0)
    worst = np.unravel_index(np.argmax(err), err.shape)
    if err[worst] > ROW_TOL:
        rows = int(np.sum(err > ROW_TOL))
        idx = ", ".join(map(str, worst))
        return (f"{what}[{idx}, :] sums to {sums[worst]:.12g}, not 1 (|error| {err[worst]:.3g} "
                f"> {ROW_TOL:g}; {rows} of {err.size} rows off)")
    return None


def check_tables(ctx: _Context) -> str:
    if not ctx.has_tables():
        raise _Skip("no tables (no joint_model)")
    model = ctx.model()
    problem = model_problem(ctx.game, model, ctx.members)
    if problem is not None:
        raise _Fail(problem)
    form = "dense transition" if model.transition is not None else \
        f"{model.factors.shape[2]} factors of {model.factors.shape[3]} local states"
    return (f"joint model of {len(ctx.members)} agents: {model.n_states} states x "
            f"{model.n_joint} joint actions, {form}; rows sum to 1 within {ROW_TOL:g}, "
            "cost and constraint tables finite")


# -- 7. ergodicity --------------------------------------------------------------------------------


def closed_classes(chain: np.ndarray) -> list[np.ndarray]:
    """The closed communicating classes of the chain's graph (P > 0)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    graph = csr_matrix(chain > 0)
    n, labels = connected_components(graph, directed=True, connection="strong")
    rows, cols = graph.nonzero()
    leaves = np.zeros(n, dtype=bool)
    leaves[labels[rows][labels[rows] != labels[cols]]] = True
    return [np.flatnonzero(labels == k) for k in range(n) if not leaves[k]]


def _states(c: np.ndarray) -> str:
    shown = ", ".join(map(str, c[:5].tolist()))
    return "{" + shown + (f", ... ({c.size} states)" if c.size > 5 else "") + "}"


def check_ergodicity(ctx: _Context) -> str:
    from .evaluation import EvaluationError, chain_of, evaluator, joint_policy, stationary

    g = ctx.game
    count = 3 if ctx.quick else 5
    pols = ctx.policies(count, len(ctx.members), tag=7)
    model = None
    if ctx.has_tables():
        try:
            model = ctx.model()
        except _Skip:
            if getattr(g, "exact", None) is None:
                raise
    if model is not None:
        if ctx.failed("tables"):
            raise _Skip("the joint model's tables are not distributions (see tables)")
        for k, pt in enumerate(pols):
            chain = chain_of(model, joint_policy(pt, int(g.n_actions)))
            try:
                stationary(chain)
            except EvaluationError as exc:
                classes = closed_classes(chain)
                what = (f"{len(classes)} closed classes: " + ", ".join(map(_states, classes[:4]))
                        if len(classes) > 1 else _one_line(exc))
                raise _Fail(f"{'the uniform' if k == 0 else f'random policy {k}, a'} product "
                            f"policy has no unique stationary distribution: {what}") from None
        return (f"{len(pols)} product policies (uniform and Dirichlet) each have a unique "
                f"stationary distribution over the {model.n_states} states")
    if getattr(g, "exact", None) is not None:  # no tables here: the game's own evaluator
        exact = evaluator(g)
        for k, pt in enumerate(pols):
            try:
                exact(pt, ctx.members)
            except EvaluationError as exc:
                raise _Fail(f"{'the uniform' if k == 0 else f'random policy {k}, a'} product "
                            f"policy has no long-run average: {_describe(exc)}") from None
        return (f"{len(pols)} product policies (uniform and Dirichlet): the game's own exact "
                "evaluator finds a unique stationary distribution for each")
    raise _Skip("no tables")


# -- 8. the exact evaluator against Monte Carlo ---------------------------------------------------


def check_exact_vs_mc(ctx: _Context) -> str:
    from .evaluation import EvaluationError, evaluation_kind, evaluator, monte_carlo

    g = ctx.game
    if evaluation_kind(g) != "exact":
        raise _Skip("no exact evaluator (judged by Monte Carlo)")
    own = getattr(g, "exact", None) is not None
    if not own:
        ctx.model()  # a market the tables refuse: skipped
        if ctx.failed("tables"):
            raise _Skip("the exact evaluator's tables are not distributions (see tables)")
    rollouts, rounds, burn_in = (8, 500, 100) if ctx.quick else (16, 1500, 200)
    n = len(ctx.members)
    # random (Dirichlet) policies of the full market, and one of a market with a member gone
    cases = [(ctx.members, pt) for pt in ctx.policies(2 if ctx.quick else 3, n, tag=8)[1:]]
    if n > 1 and not ctx.quick:
        cases.append((ctx.members[:-1], ctx.policies(2, n - 1, tag=81)[1]))
    evaluate = evaluator(g)
    K = int(g.n_constraints)
    worst = (0.0, "")
    for k, (members, pt) in enumerate(cases):
        label = f"random policy {k} of members {members}"
        try:
            J, G = evaluate(pt, members)
        except EvaluationError as exc:
            if ctx.failed("ergodicity"):
                raise _Skip("random policies have no long-run average (see ergodicity)") \
                    from None
            raise _Fail(f"the exact evaluator refuses {label}: {_describe(exc)}") from None
        except Exception as exc:
            raise _Fail(f"the exact evaluator of {label} raised {_describe(exc)}") from None
        G = np.atleast_1d(np.asarray(G, dtype=float))
        if G.shape != (K,):
            raise _Fail(f"the exact evaluator returned G of shape {G.shape}, expected ({K},)")
        mc = _call(f"monte_carlo of {label}", monte_carlo, _fork(g), pt, members, rollouts,
                   rounds, burn_in, ctx.seed + 1 + k)
        quantities = [("J", float(J), mc.J, mc.J_half_width)]
        quantities += [(f"G[{j}]", float(G[j]), float(mc.G[j]), float(mc.G_half_width[j]))
                       for j in range(K)]
        for what, ex, est, hw in quantities:
            if not (math.isfinite(est) and math.isfinite(hw)):
                if ctx.failed("finite-costs"):
                    raise _Skip("simulated costs are not finite (see finite-costs)")
                raise _Fail(f"{what} of {label}: Monte Carlo gave {est} ± {hw}")
            if not math.isfinite(ex):
                raise _Fail(f"{what} of {label}: the exact evaluator gave {ex}")
            gap = abs(ex - est)
            allowed = max(CI_UNITS * hw, 1e-9 * (1.0 + abs(ex)))
            units = gap / hw if hw > 0 else (math.inf if gap > allowed else 0.0)
            if gap > allowed:
                raise _Fail(f"{what} of {label}: exact {ex:.6g}, Monte Carlo {est:.6g} ± "
                            f"{hw:.2g} (95 % CI, {rollouts} rollouts x {rounds} rounds): off by "
                            f"{gap:.3g} = {units:.1f} CI half-widths (allowed {CI_UNITS:g})")
            if units >= worst[0]:
                worst = (units, what)
    return (f"{len(cases)} random policies, J and the {K} G_k within {CI_UNITS:g} CI "
            f"half-widths of Monte Carlo ({rollouts} rollouts x {rounds} rounds; the largest "
            f"gap {worst[0]:.2f} half-widths, {worst[1]})")


# -- 9. the LP ------------------------------------------------------------------------------------


def check_lp_bound(ctx: _Context) -> str:
    from runtime.config import ConfigError

    from .evaluation import EvaluationError, evaluation_kind, evaluator, lp_bound

    g = ctx.game
    own = getattr(g, "lp_bound", None) is not None
    if not own:
        if not ctx.has_tables():
            raise _Skip("no tables, judged by Monte Carlo")
        ctx.model()
        if ctx.failed("tables"):
            raise _Skip("the LP's tables are not distributions (see tables)")
    try:
        bound = lp_bound(g, key=ctx.bound_key)
    except ConfigError as exc:
        raise _Fail(_one_line(exc)) from None
    if bound is None:
        raise _Skip("no tables, judged by Monte Carlo")
    K = int(g.n_constraints)
    j_star, lam = float(bound.j_star), np.asarray(bound.lambda_star, dtype=float)
    head = f"J* = {j_star:.6g}, lambda* = {_vec(lam)}"
    if not math.isfinite(j_star):
        raise _Fail(f"J* = {j_star} is not finite")
    if lam.shape != (K,) or not np.all(np.isfinite(lam)):
        raise _Fail(f"{head}: lambda* must be {K} finite numbers")
    if np.any(lam < 0):
        j = int(np.argmin(lam))
        raise _Fail(f"{head}: lambda*[{j}] = {lam[j]:.6g} < 0 (a multiplier of G <= b is >= 0)")
    if evaluation_kind(g) != "exact":
        return f"{head}; weak duality not checked (no exact evaluator)"
    b = np.asarray(g.b, dtype=float)
    evaluate = evaluator(g)
    pols = ctx.policies(4 if ctx.quick else 8, len(ctx.members), tag=9)
    feasible = 0
    tol_l = 1e-6 * (1.0 + abs(j_star) + float(lam.sum()))
    for k, pt in enumerate(pols):
        try:
            J, G = evaluate(pt, ctx.members)
        except EvaluationError as exc:
            if ctx.failed("ergodicity") or ctx.failed("exact-vs-mc"):
                return (f"{head}; weak duality not checked: random policies have no long-run "
                        "average (see ergodicity)")
            raise _Fail(f"{head}; the exact evaluator refuses random policy {k}: "
                        f"{_describe(exc)}") from None
        J, G = float(J), np.atleast_1d(np.asarray(G, dtype=float))
        if np.all(G <= b + 1e-9):
            feasible += 1
            if J < j_star - 1e-9:
                raise _Fail(f"{head}: random policy {k} is feasible (G = {_vec(G)} <= b) with "
                            f"J = {J:.9g} < J* (the LP bound is not a lower bound)")
        lagrangian = J + float(lam @ (G - b))
        if lagrangian < j_star - tol_l:
            raise _Fail(f"{head}: random policy {k} has J + lambda*.(G - b) = {lagrangian:.9g} "
                        f"< J* (J = {J:.6g}, G = {_vec(G)}): lambda* is not the LP's multiplier")
    return (f"{head}; {feasible} of {len(pols)} random policies feasible, each J >= J*; "
            f"J + lambda*.(G - b) >= J* for all {len(pols)}")


# -- 10. params -----------------------------------------------------------------------------------


def check_params(ctx: _Context) -> str:
    cls = type(ctx.game)
    params = getattr(cls, "Params", None)
    if params is None:
        raise _Skip(f"{cls.__name__} has no Params (not a registered game class)")
    if not (isinstance(params, type) and is_dataclass(params)):
        raise _Fail(f"{cls.__name__}.Params must be a dataclass, got {params!r}")
    problems = []
    fs = fields(params)
    for f in fs:
        if f.default is MISSING and f.default_factory is MISSING:
            problems.append(f"{f.name} has no default")
        doc = f.metadata.get("doc")
        if not isinstance(doc, str) or not doc.strip():
            problems.append(f"{f.name} has no doc in its field metadata (the config "
                            "reference needs one: field(default=..., metadata={'doc': ...}))")
    if problems:
        raise _Fail(f"{cls.__name__}.Params: " + "; ".join(problems))
    if not callable(getattr(cls, "from_params", None)):
        raise _Fail(f"{cls.__name__} has Params but no from_params(n_agents, params)")
    _call(f"{cls.__name__}.from_params({ctx.game.n_agents}, Params())", cls.from_params,
          int(ctx.game.n_agents), params())
    return (f"every field has a default and a doc ({', '.join(f.name for f in fs)}); "
            "the defaults build the game")


# -- running them ---------------------------------------------------------------------------------

CHECKS = (
    ("attributes", check_attributes),
    ("shapes", check_shapes),
    ("seeding", check_seeding),
    ("finite-costs", check_finite_costs),
    ("bounded-features", check_bounded_features),
    ("tables", check_tables),
    ("ergodicity", check_ergodicity),
    ("exact-vs-mc", check_exact_vs_mc),
    ("lp-bound", check_lp_bound),
    ("params", check_params),
)


def check_game(game, seed: int = 0, quick: bool = False, bound_key=None) -> list[Result]:
    """Every check on ``game`` (a built ConstrainedMarkovGame), one Result each, in CHECKS'
    order. Never raises for what the game does: an exception inside a check is its failure.
    ``bound_key`` (evaluation.bound_key of the config the game was built from) lets a generic
    LP's bound come from, and go to, the bound cache: minutes saved on the largest games."""
    ctx = _Context(game, seed, quick, bound_key)
    out = []
    for name, check in CHECKS:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            try:
                result = Result(name, True, _one_line(check(ctx)))
            except _Skip as exc:
                result = Result(name, True, f"skipped: {_one_line(exc)}")
            except _Fail as exc:
                result = Result(name, False, _one_line(exc))
            except Exception as exc:  # a game that breaks the check: say where, no traceback
                result = Result(name, False, f"raised {_describe(exc)}")
        ctx.results[name] = result
        out.append(result)
    return out


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, as a ConfigError
        raise _UsageError(message)


def main(argv: list[str] | None = None) -> int:
    """``cmarl check-game NAME [--agents N] [--set KEY=VALUE ...] [--seed S] [--quick]``: one
    line per check; 0 when every check passes, 1 on any failure, 2 for a config that cannot
    build the game."""
    from runtime.config import ConfigError, load_config, parse_override

    from . import game_from_config

    p = _Parser(prog="cmarl check-game",
                description="check that a game meets cmarl's game interface")
    p.add_argument("name", metavar="NAME")
    p.add_argument("--agents", type=int, metavar="N")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--seed", type=int, default=0, metavar="S")
    p.add_argument("--quick", action="store_true")
    try:
        args = p.parse_args(argv)
        if args.seed < 0:
            raise ConfigError(f"--seed must be >= 0, got {args.seed}")
        overrides: dict = {"game": args.name}
        if args.agents is not None:
            overrides["agents"] = args.agents
        for text in args.set:
            key, value = parse_override(text)
            overrides[key] = value
        cfg = load_config(None, None, overrides)
        game = game_from_config(cfg)
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except (_UsageError, ConfigError) as exc:
        print(f"cmarl check-game: {_one_line(exc)}", file=sys.stderr)
        return 2
    from .evaluation import bound_key

    results = check_game(game, seed=args.seed, quick=args.quick, bound_key=bound_key(cfg))
    for r in results:
        print(r.line(), flush=True)
    return 0 if all(r.ok for r in results) else 1
