"""A PettingZoo ``ParallelEnv`` hosted as a cmarl game (an optional extra: ``pip install
cmarl[pettingzoo]``; docs/pettingzoo.md).

The adapter ``PettingZooGame`` keeps one env inside and plays it as a continuing constrained
Markov game (SPEC 1): the environment server calls ``initial_state`` once and ``step`` in order,
and the adapter steps the env with the members' actions and hands back (s', c, g).

Rules
-----
1. Agents. Member id n is ``env.possible_agents[n]``; the run's ``agents`` must equal
   ``len(possible_agents)``. Every action space is a ``gymnasium.spaces.Discrete``; action
   index a is the env's action ``space.start + a``. Sizes may differ: n_actions is the largest,
   and ``actions_of(n)`` agent n's own (environment/game.py: its policy never plays beyond it).
2. State. ``state = "observations"`` (default): every observation space is Discrete and
   s = sum_n o_n prod_{m > n} |O_m|, o_n = observation - start (possible_agents[0] most
   significant), n_states = prod_n |O_n|; an agent that is done keeps its last observation in s.
   ``state = "state"``: s = ``env.state()`` - start, an integer of the Discrete
   ``env.state_space``. ``state = "module:callable"``: s = f(env, observations) with
   observations the latest observation of every possible agent (a dict), an int in
   [0, n_states), ``n_states`` given as a parameter.
3. Costs. c_n = -reward_n. g_n (K = len(b) numbers) comes from the agent's info dict of the
   step: ``costs = "auto"`` takes ``info["costs"]`` (K numbers) if present, else
   ``info["cost"]`` (a scalar, Safety-Gymnasium's convention, only for K = 1); ``"costs"`` and
   ``"cost"`` take only that key; ``"module:callable"`` takes f(agent, info) -> K numbers. A live
   agent whose info lacks them is a ValueError naming the agent and the keys it had.
4. Episodes (the episode rule). cmarl's games have no episodes. An agent that is terminated or
   truncated is out of the episode: the env gets no action for it (its member's action is
   ignored), it reports c_n = 0 and g_n = 0, and its last observation stays in s. When no agent
   is left (``env.agents`` empty, or every one of them done), the adapter resets the env at
   once, seeded from the step's generator, and the step's next state is the reset's state; the
   step's costs are those of the episode's last step. Episodes are thus joined end to end, and
   J and G are averages over that endless sequence of episodes, the reset included.
5. Market. A ParallelEnv has a fixed set of agents: by default (``absent_action = -1``) every
   step must have the full market 0 .. n_agents-1, and a step with a member missing (an agent
   left or missed the round deadline) is a ValueError saying so. With ``absent_action = a >= 0``
   an absent agent plays action a in the env and nothing of it is reported. Ids >= n_agents
   (joiners) are always refused.
6. Purity. The env is state the adapter owns: ``step(state, ...)`` checks that ``state`` is the
   one it last returned (a ValueError if not) and moves the env on. ``fork()`` returns an
   independent adapter over a fresh env from the factory, which Monte Carlo evaluation uses
   (environment/evaluation.py), so that judging a run never moves the run's env. Every role
   process builds the env once, to read its spaces; only the environment server steps it.
7. Restarts. The env's internal state cannot be rebuilt from s: a checkpointed environment
   server that restarts in a fresh process has an adapter with no episode under way, and its
   first ``step`` starts a new episode (reset seeded from the step's generator) and plays the
   actions there, whatever ``state`` says. The run goes on, but not as if nothing had happened.
8. Evaluation. No tables, no LP bound: runs are judged by Monte Carlo rollouts of ``fork()``s.

Random draws (from cmarl's generators: a run is reproducible from its seed as far as the env
is deterministic given its reset seed):
  ``initial_state``: one ``rng.integers(2**32)``, the seed of ``env.reset``;
  ``step``: nothing, except at the end of an episode one ``rng.integers(2**32)``, the seed of
  the reset (also at the first step of an adapter with no episode under way, rule 7).

Features: ``OneHotFeatures`` (environment/features.py), tabular in s: the actor table has
(S A)^2 numbers, so S A is at most MAX_STATE_ACTIONS.

numpy only at import: gymnasium and the env's own modules are imported when a game is built.
"""

from __future__ import annotations

import importlib
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .features import OneHotFeatures
from .game import check_joint, is_index

__all__ = ["PettingZooGame", "PettingZooParams", "MAX_STATE_ACTIONS", "load_callable"]

MAX_STATE_ACTIONS = 4096  # S A: the one-hot actor table of (S A)^2 float64 stays at 128 MB
STATE_MODES = ("observations", "state")
COST_MODES = ("auto", "cost", "costs")
_SEED_BOUND = 2**32


def _p(default, doc):
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class PettingZooParams:
    """The keys of the config table [game.pettingzoo]."""

    env: str = _p("", "the env's factory, 'module:callable' returning a pettingzoo ParallelEnv "
                  "(required; the module must be importable by every role process)")
    env_kwargs: str = _p("", "keyword arguments of the factory, as text: a JSON object or a "
                         "TOML inline table ('': none)")
    b: tuple = _p((), "the K constraint bounds (required): K numbers, K the length of each "
                  "agent's cost vector")
    costs: str = _p("auto", "where g_n comes from: auto (info['costs'], else info['cost'] for "
                    "K = 1), costs, cost, or 'module:callable' f(agent, info) -> K numbers; "
                    "c_n is always -reward_n")
    state: str = _p("observations", "the common state s: observations (every agent's Discrete "
                    "observation, mixed radix), state (env.state() in a Discrete state_space) "
                    "or 'module:callable' f(env, observations) -> int in [0, n_states)")
    n_states: int = _p(0, "number of states of a state function (state = 'module:callable'); "
                       "0 otherwise")
    absent_action: int = _p(-1, "-1: every step needs the full market (agents cannot leave); "
                            "a >= 0: the action index played in the env for an absent agent")


def load_callable(spec: str, what: str):
    """The callable that ``spec`` ("module:attr", attr may be dotted) names; ValueError with
    the reason if there is none."""
    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"{what} must be 'module:callable', got {spec!r}")
    try:
        obj = importlib.import_module(module)
    except Exception as exc:  # a missing module or one that fails to import: say which
        raise ValueError(f"{what} {spec!r}: cannot import {module!r} ({type(exc).__name__}: "
                         f"{exc}); is it installed or on PYTHONPATH in every role process?") \
            from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ValueError(f"{what} {spec!r}: module {module!r} has no {attr!r}") from None
    if not callable(obj):
        raise ValueError(f"{what} {spec!r} is not callable")
    return obj


def _parse_kwargs(text: str) -> dict:
    """``env_kwargs``: a JSON object, or a TOML inline table (with or without its braces)."""
    text = text.strip()
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        inline = text if text.startswith("{") else "{" + text + "}"
        try:
            value = tomllib.loads(f"v = {inline}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"env_kwargs must be a JSON object or a TOML inline table, got "
                             f"{text!r} ({exc})") from None
    if not isinstance(value, dict):
        raise ValueError(f"env_kwargs must be a JSON object or a TOML inline table, got {text!r}")
    return value


def _discrete(space, what: str, why: str):
    """(n, start) of a gymnasium Discrete space; ValueError otherwise."""
    try:
        from gymnasium.spaces import Discrete
    except ImportError:
        raise ValueError("the pettingzoo game needs gymnasium: pip install 'cmarl[pettingzoo]'") \
            from None

    if not isinstance(space, Discrete):
        raise ValueError(f"{what} is {space!r}, not a gymnasium.spaces.Discrete: {why}")
    return int(space.n), int(space.start)


def _index(value, n: int, start: int, what: str) -> int:
    """value - start of an integer value of a Discrete(n, start) space."""
    v = value
    if isinstance(v, np.ndarray) and v.size == 1 and np.issubdtype(v.dtype, np.integer):
        v = v.reshape(()).item()
    if not is_index(v) or not 0 <= int(v) - start < n:
        raise ValueError(f"{what} is {value!r}, not an integer of Discrete({n}, start={start})")
    return int(v) - start


class PettingZooGame(OneHotFeatures):
    """A PettingZoo ParallelEnv as a constrained Markov game (module docstring: rules 1-8).

    Build it with ``PettingZooGame.from_params(n_agents, PettingZooParams(env="pkg.mod:make",
    b=(0.5,)))``, or hand it the factory itself: ``PettingZooGame(n_agents, params,
    factory=make)`` (then ``params.env`` may stay empty).
    """

    name = "pettingzoo"
    Params = PettingZooParams

    @classmethod
    def from_params(cls, n_agents: int, params: PettingZooParams) -> "PettingZooGame":
        """The game of a run's config; ValueError, saying what to change, for parameters or an
        env it cannot run with."""
        return cls(n_agents, params)

    def __init__(self, n_agents: int, params: PettingZooParams | None = None, *,
                 factory=None) -> None:
        params = PettingZooParams() if params is None else params
        if not isinstance(params, PettingZooParams):
            raise ValueError(f"params must be a PettingZooParams, got {type(params).__name__}")
        if not is_index(n_agents) or n_agents < 1:
            raise ValueError(f"n_agents must be an integer >= 1, got {n_agents!r}")
        self.params = params
        self.n_agents = int(n_agents)
        self._check_params(params)
        if factory is None:
            if not params.env:
                raise ValueError("set env (game.pettingzoo.env) to the 'module:callable' that "
                                 "returns your pettingzoo ParallelEnv")
            factory = load_callable(params.env, "env")
        self._factory = factory
        self._kwargs = _parse_kwargs(params.env_kwargs)
        self._cost_fn = (load_callable(params.costs, "costs") if params.costs not in COST_MODES
                         else None)
        self._state_fn = (load_callable(params.state, "state") if params.state not in STATE_MODES
                          else None)
        self.env = self._make_env()
        self._read_spaces()
        self.init_features()
        self._state: int | None = None  # the state last returned: None, no episode under way
        self._live: list = []  # the agents in the episode, not yet terminated or truncated
        self._obs: dict = {}  # the latest observation of every possible agent
        self.episodes = 0  # resets done (initial_state's included)

    # -- building ---------------------------------------------------------------------------------

    def _check_params(self, p: PettingZooParams) -> None:
        try:
            b = tuple(float(x) for x in p.b)
        except (TypeError, ValueError):
            raise ValueError(f"b must be a sequence of numbers, got {p.b!r}") from None
        if not b:
            raise ValueError("set b (game.pettingzoo.b) to the K constraint bounds, one per "
                             "entry of each agent's cost vector, e.g. b = [0.2]")
        if not all(math.isfinite(x) for x in b):
            raise ValueError(f"b must hold finite numbers, got {p.b!r}")
        self.b = np.array(b)
        self.b.setflags(write=False)
        self.n_constraints = len(b)
        if p.costs not in COST_MODES and ":" not in p.costs:
            raise ValueError(f"costs must be one of {', '.join(COST_MODES)} or "
                             f"'module:callable', got {p.costs!r}")
        if p.costs == "cost" and self.n_constraints != 1:
            raise ValueError(f"costs = 'cost' reads one scalar per agent (K = 1), but b has "
                             f"{self.n_constraints} bounds: use costs = 'costs' or one bound")
        if p.state not in STATE_MODES and ":" not in p.state:
            raise ValueError(f"state must be one of {', '.join(STATE_MODES)} or "
                             f"'module:callable', got {p.state!r}")
        if not is_index(p.n_states) or p.n_states < 0:
            raise ValueError(f"n_states must be an integer >= 0, got {p.n_states!r}")
        if p.state in STATE_MODES and p.n_states:
            raise ValueError(f"n_states is for a state function only; with state = "
                             f"{p.state!r} the env's spaces give it: leave it 0")
        if p.state not in STATE_MODES and p.n_states < 1:
            raise ValueError(f"state = {p.state!r} is a state function: set n_states to the "
                             "number of values it returns")
        if not is_index(p.absent_action) or p.absent_action < -1:
            raise ValueError(f"absent_action must be -1 (refuse) or an action index >= 0, got "
                             f"{p.absent_action!r}")

    def _make_env(self):
        try:
            env = self._factory(**self._kwargs)
        except Exception as exc:
            raise ValueError(f"the env factory failed: {type(exc).__name__}: {exc}") from None
        if callable(getattr(env, "agent_iter", None)) and callable(getattr(env, "last", None)):
            raise ValueError("the factory returned an AEC env; cmarl hosts a ParallelEnv: wrap "
                             "it with pettingzoo.utils.conversions.aec_to_parallel")
        missing = [a for a in ("possible_agents", "reset", "step", "action_space",
                               "observation_space") if not hasattr(env, a)]
        if missing:
            raise ValueError(f"the factory returned {type(env).__name__}, not a pettingzoo "
                             f"ParallelEnv (it has no {', '.join(missing)})")
        return env

    def _read_spaces(self) -> None:
        env = self.env
        agents = list(env.possible_agents)
        if len(agents) != self.n_agents or len(set(agents)) != len(agents):
            raise ValueError(f"the env has {len(agents)} agents (possible_agents = {agents!r}) "
                             f"but the run has {self.n_agents}: set agents = {len(agents)}")
        self.possible_agents = tuple(agents)
        self._id = {a: n for n, a in enumerate(agents)}
        acts = [_discrete(env.action_space(a), f"the action space of agent {a!r}",
                          "cmarl's actions are indices") for a in agents]
        self._act_sizes = [int(n) for n, _ in acts]
        self.n_actions = max(self._act_sizes)
        self._act_start = [s for _, s in acts]
        if self.params.absent_action >= min(self._act_sizes):
            raise ValueError(f"absent_action must be -1 or an action index every agent has, "
                             f"below {min(self._act_sizes)}, got {self.params.absent_action}")
        mode = self.params.state
        if mode == "observations":
            obs = [_discrete(env.observation_space(a), f"the observation space of agent {a!r}",
                             "state = 'observations' encodes the observations as one integer "
                             "(use state = 'state' or a state function)") for a in agents]
            self._obs_sizes = [n for n, _ in obs]
            self._obs_start = [s for _, s in obs]
            n_states = 1
            for n in self._obs_sizes:
                n_states *= n
                if n_states * self.n_actions > MAX_STATE_ACTIONS:
                    break
        elif mode == "state":
            space = getattr(env, "state_space", None)
            if space is None or not callable(getattr(env, "state", None)):
                raise ValueError("state = 'state' needs the env's state() and a Discrete "
                                 "state_space; this env has none")
            n_states, self._state_start = _discrete(space, "the env's state_space",
                                                    "state = 'state' needs an integer state")
        else:
            n_states = self.params.n_states
        if n_states * self.n_actions > MAX_STATE_ACTIONS:
            raise ValueError(f"n_states x n_actions is at least {n_states * self.n_actions} "
                             f"(n_actions = {self.n_actions}), above {MAX_STATE_ACTIONS}: the "
                             "tabular features would not fit; give a state function that "
                             "aggregates (state = 'module:callable', n_states)")
        self.n_states = int(n_states)

    def actions_of(self, agent_id: int) -> int:
        """The size of agent ``agent_id``'s Discrete action space."""
        if not 0 <= agent_id < self.n_agents:
            return self.n_actions  # not an agent of the env: refused by the step
        return self._act_sizes[agent_id]

    def fork(self) -> "PettingZooGame":
        """An independent adapter over a fresh env from the same factory (for Monte Carlo)."""
        return type(self)(self.n_agents, self.params, factory=self._factory)

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if callable(close):
            close()

    def __repr__(self) -> str:
        return (f"PettingZooGame(n_agents={self.n_agents}, env={self.params.env!r}, "
                f"b={tuple(self.b.tolist())}, state={self.params.state!r})")

    # -- the state --------------------------------------------------------------------------------

    def _encode(self) -> int:
        mode = self.params.state
        if mode == "observations":
            s = 0
            for n, agent in enumerate(self.possible_agents):
                if agent not in self._obs:
                    raise ValueError(f"the env gave no observation of agent {agent!r} at its "
                                     "reset: state = 'observations' needs every agent's")
                s = s * self._obs_sizes[n] + _index(
                    self._obs[agent], self._obs_sizes[n], self._obs_start[n],
                    f"the observation of agent {agent!r}")
            return s
        if mode == "state":
            return _index(self.env.state(), self.n_states, self._state_start, "env.state()")
        s = self._state_fn(self.env, dict(self._obs))
        if not is_index(s) or not 0 <= s < self.n_states:
            raise ValueError(f"the state function {mode!r} returned {s!r}, not an integer in "
                             f"[0, n_states = {self.n_states})")
        return int(s)

    def _reset(self, rng: np.random.Generator) -> int:
        seed = int(rng.integers(_SEED_BOUND))
        obs, _infos = self.env.reset(seed=seed)
        self.episodes += 1
        self._obs = {a: o for a, o in obs.items() if a in self._id}
        self._live = [a for a in self.env.agents if a in self._id]
        if not self._live:
            raise ValueError("the env has no agents after its reset")
        self._state = self._encode()
        return self._state

    def initial_state(self, rng: np.random.Generator) -> int:
        """s^0: the state of a reset seeded with one ``rng.integers(2**32)`` draw."""
        return self._reset(rng)

    # -- the step ---------------------------------------------------------------------------------

    def _check_step(self, state, members, actions) -> tuple[list[int], list[int]]:
        _, ids, acts = check_joint(state, members, actions, self.n_states, self.n_actions,
                                   actions_of=self.actions_of)
        if ids[-1] >= self.n_agents:
            raise ValueError(f"member id {ids[-1]} is not an agent of the env (ids 0.."
                             f"{self.n_agents - 1}): a hosted PettingZoo env has a fixed set of "
                             "agents, so none can join")
        if len(ids) < self.n_agents and self.params.absent_action < 0:
            absent = sorted(set(range(self.n_agents)) - set(ids))
            raise ValueError(f"agents {absent} are missing from the market: a hosted PettingZoo "
                             "env has a fixed set of agents, so agents cannot leave; set "
                             "absent_action to an action the env plays for an absent agent")
        return ids, acts

    def _cost_source(self, agent, info):
        """(the raw g_n of ``agent`` from its info dict of the step, where it was) (rule 3)."""
        mode = self.params.costs
        if self._cost_fn is not None:
            return self._cost_fn(agent, info), f"the costs function {mode!r}"
        if not isinstance(info, Mapping):
            raise ValueError(f"the env gave no info dict for agent {agent!r}: its costs come "
                             "from infos[agent]")
        if mode != "cost" and "costs" in info:
            return info["costs"], f"infos[{agent!r}]['costs']"
        if mode != "costs" and "cost" in info:
            if self.n_constraints != 1:
                raise ValueError(f"infos[{agent!r}]['cost'] is a scalar (K = 1) but b has "
                                 f"{self.n_constraints} bounds: report infos['costs'] with "
                                 f"{self.n_constraints} numbers, or give b one bound")
            return info["cost"], f"infos[{agent!r}]['cost']"
        want = {"auto": "'costs' (K numbers) or 'cost' (a scalar, K = 1)",
                "costs": "'costs'", "cost": "'cost'"}[mode]
        raise ValueError(f"infos[{agent!r}] has no {want} (costs = {mode!r}); its keys: "
                         f"{sorted(map(str, info))}")

    def step(
        self,
        state: int,
        members: tuple[int, ...],
        actions: tuple[int, ...],
        rng: np.random.Generator,
    ) -> tuple[int, np.ndarray, np.ndarray]:
        """One env step of the market ``members`` playing ``actions`` from ``state`` (rules
        3-7): ``(next_state, c, g)``, c of shape (N,), g of shape (N, K), row i members[i]."""
        ids, acts = self._check_step(state, members, actions)
        if self._state is None:  # no episode under way: a restarted server (rule 7)
            self._reset(rng)
        elif int(state) != self._state:
            raise ValueError(f"step from state {state}, but the env is at state {self._state}: "
                             "a hosted env moves only from the state it last returned (step "
                             "it in order; fork() gives an independent copy)")
        chosen = dict(zip(ids, acts))
        live = self._live
        joint = {}
        for agent in live:
            n = self._id[agent]
            joint[agent] = self._act_start[n] + chosen.get(n, self.params.absent_action)
        obs, rewards, terms, truncs, infos = self.env.step(joint)
        live_set = set(live)
        c = np.zeros(len(ids))
        g = np.zeros((len(ids), self.n_constraints))
        for i, n in enumerate(ids):
            agent = self.possible_agents[n]
            if agent not in live_set:
                continue  # done earlier in the episode: 0, 0 (rule 4)
            if agent not in rewards:
                raise ValueError(f"the env's step gave no reward for live agent {agent!r}")
            c[i] = -float(rewards[agent])
            raw, where = self._cost_source(agent, infos.get(agent))
            try:
                ok = np.size(raw) == self.n_constraints
                g[i] = raw
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"{where} must be {self.n_constraints} numbers (K = len(b)), "
                                 f"got {raw!r}")
        if not (np.isfinite(g).all() and np.isfinite(c).all()):
            i = int(np.argmin(np.isfinite(g).all(axis=1) & np.isfinite(c)))
            raise ValueError(f"the env's step gave agent {self.possible_agents[ids[i]]!r} a "
                             f"reward or costs that are not finite: c = {c[i]}, g = {g[i]}")
        self._obs.update((a, o) for a, o in obs.items() if a in self._id)
        self._live = [a for a in self.env.agents
                      if a in self._id and not (terms.get(a, False) or truncs.get(a, False))]
        if self._live:
            self._state = self._encode()
        else:
            self._reset(rng)  # the episode is over: the next state is the reset's (rule 4)
        return self._state, c, g
