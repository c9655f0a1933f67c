"""Run configuration: one typed dataclass, one TOML format, validated once at start-up.

Every field has a docstring (``doc`` metadata) that the README's config reference is made from.
``load_config`` merges, in order: the preset, a TOML file, command-line overrides; then
``validate`` refuses anything that cannot run, with a message that says what to change.

The keys are flat but for the game's: ``[game]`` holds ``name``, and ``[game.<name>]`` the
game's own parameters, checked against the game's ``Params`` dataclass (runtime/games.py). On
the command line they are ``game=NAME`` (or ``game.name=NAME``), ``game.<name>.<key>=V``, and
``game.<key>=V`` for a parameter of whichever game is chosen.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from typing import TYPE_CHECKING

from runtime.messages import MAX_LIST

if TYPE_CHECKING:  # only a type here: a role process need not import pathlib
    from pathlib import Path

GENERATORS = ("erdos_renyi", "ring", "complete", "pairwise", "matchings")
TRANSPORTS = ("loopback", "zenoh")
DUALS = ("paper", "pid")  # agent/dual.py
CONSENSUS = ("mean", "trimmed")  # agent/learner.py
FAULTY_GOSSIP = ("lambda_max", "bias")  # agent/learner.py
POLICIES = ("linear_softmax", "mlp_softmax")  # agent/policy.py


class ConfigError(ValueError):
    """A configuration value that cannot run; the message says what to change."""


def _f(default, doc, **kw):
    return field(default=default, metadata={"doc": doc, **kw})


@dataclass(frozen=True)
class Config:
    # -- the run
    agents: int = _f(5, "number of agents at the start of the run")
    steps: int = _f(20000, "learning rounds T (each agent does T actor-critic updates)")
    seed: int = _f(0, "root seed; every generator derives from it by role and agent id")
    transport: str = _f("zenoh", "zenoh (one process per role) or loopback (all in one process)")
    log_every: int = _f(10, "rounds between metric rows (lambda of every agent, spreads)")
    eval_every: int = _f(500, "rounds between exact evaluations of the joint policy (J, G)")
    # -- the game: its name here, its own parameters in the table [game.<name>] (runtime/games.py)
    game: str = _f("cournot", "the constrained Markov game: cournot, wireless, pettingzoo (a "
                   "hosted ParallelEnv) or a plug-in's name (table [game], key name)")
    game_params: tuple = _f((), "the game's parameters, (key, value) pairs in its Params' "
                            "order (table [game.<name>])")
    # -- step sizes: alpha_t = alpha0 (t + alpha_t0)^-alpha_exp, and so on (SPEC 2)
    alpha0: float = _f(1.0, "critic and running-average step-size scale")
    alpha_exp: float = _f(0.6, "critic step-size exponent")
    alpha_t0: float = _f(1.0, "critic step-size offset t0")
    beta0: float = _f(1.0, "actor step-size scale")
    beta_exp: float = _f(0.75, "actor step-size exponent (must exceed alpha_exp)")
    beta_t0: float = _f(1.0, "actor step-size offset t0")
    gamma0: float = _f(1.0, "multiplier step-size scale")
    gamma_exp: float = _f(0.9, "multiplier step-size exponent (must exceed beta_exp)")
    gamma_t0: float = _f(1.0, "multiplier step-size offset t0")
    # -- projections and initial values
    theta_max: float = _f(math.inf, "actor box [-theta_max, theta_max]^d; inf turns it off")
    lambda_max: float = _f(30.0, "multiplier box [0, lambda_max]; must exceed the LP multiplier")
    lambda_init: float = _f(0.0, "initial multiplier estimate of every agent")
    # -- the policy parameterization (agent/policy.py)
    policy: str = _f("linear_softmax", "policy parameterization over the actor features: "
                     "linear_softmax (the paper's) or mlp_softmax (one hidden layer of "
                     "mlp_hidden tanh units); theta_max bounds every parameter")
    mlp_hidden: int = _f(32, "mlp_softmax: hidden tanh units")
    mlp_init: float = _f(1.0, "mlp_softmax: the hidden layer starts at normal weights of std "
                         "mlp_init / sqrt(actor_dim) (LeCun), the rest at 0 (a uniform policy)")
    # -- the dual rule (agent/dual.py)
    dual: str = _f("paper", "multiplier rule: paper (the projected gossiped step) or pid (that "
                   "step as the I term, plus P and D terms on a gossiped tracking estimate)")
    pid_kp: float = _f(0.0, "pid: proportional gain Kp on y_n - (b - pid_margin)")
    pid_kd: float = _f(0.0, "pid: derivative gain Kd on y_n^t - y_n^(t-1)")
    pid_margin: float = _f(0.0, "pid: the P and D terms aim at b - pid_margin")
    pid_i_margin: float = _f(0.0, "pid: the I term steps on G_n - (b - pid_i_margin)")
    pid_smooth: float = _f(0.0, "pid: the P term acts on z_n <- s z_n + (1 - s) y_n, s = "
                           "pid_smooth in [0, 1) (0: on y_n itself)")
    # -- consensus (agent/learner.py)
    consensus: str = _f("mean", "mixing rule: mean (the paper's weighted average) or trimmed "
                        "(W-MSR: per coordinate, drop up to trim_f neighbour values above and "
                        "trim_f below one's own first)")
    trim_f: int = _f(1, "trimmed: how many neighbour values to drop on each side")
    faulty_agent: int = _f(-1, "a robustness experiment: this agent gossips wrong values "
                           "(-1: none)")
    faulty_gossip: str = _f("lambda_max", "what the faulty agent gossips as its multiplier: "
                            "lambda_max, or bias (its own plus faulty_bias)")
    faulty_bias: float = _f(1.0, "bias: added to the faulty agent's gossiped multiplier")
    # -- consensus weights
    topology: str = _f("erdos_renyi", "weight generator: erdos_renyi, ring, complete, "
                       "pairwise, matchings")
    edge_prob: float = _f(0.5, "edge probability of the fresh Erdos-Renyi graph of each round")
    mean_degree: float = _f(5.0, "erdos_renyi: the edge probability is at most mean_degree / "
                            "(N - 1), so the expected degree stays at most this whatever N "
                            "(no cap up to N = 2 mean_degree + 1; 0: never, the paper's rule)")
    degree: int = _f(3, "matchings: random perfect matchings a round (neighbours at most)")
    weights_ahead: int = _f(32, "rounds of weights the topology service keeps sent ahead")
    # -- distributed runtime
    round_deadline: float = _f(10.0, "seconds a role waits for a live agent before dropping it "
                               "(an agent waits half of it for a neighbour's gossip)")
    lease_ms: int = _f(2000, "Zenoh transport lease on every process (failure detection)")
    token_grace: float = _f(5.0, "client mode: seconds a lost liveliness token has to come back "
                            "(a router restarted or failed over) before its role counts as gone")
    checkpoint_every: int = _f(1000, "rounds between agent checkpoints (0: only on clean exit)")

    def __post_init__(self):
        if not self.game_params:  # the game's defaults, as load_config would resolve them
            object.__setattr__(self, "game_params", resolve_game_params(self.game, {}))

    def as_toml(self) -> str:
        lines = []
        for f in fields(self):
            if f.name in ("game", "game_params"):
                continue
            lines.append(f"# {f.metadata['doc']}")
            lines.append(f"{f.name} = {_toml_value(getattr(self, f.name))}")
        lines += ["", "[game]", f"# {_FIELDS['game'].metadata['doc']}",
                  f"name = {_toml_value(self.game)}", "", f"[game.{self.game}]"]
        docs = _param_docs(self.game)
        for key, value in self.game_params:
            lines.append(f"# {docs.get(key, '')}")
            lines.append(f"{key} = {_toml_value(value)}")
        return "\n".join(lines) + "\n"

    def param(self, key: str):
        """The game parameter ``key`` (KeyError if the game has none of that name)."""
        for k, v in self.game_params:
            if k == key:
                return v
        raise KeyError(key)

    def to_dict(self) -> dict:
        """Every key as load_config takes it (game parameters as game.<name>.<key>)."""
        d = asdict(self)
        del d["game_params"]
        for k, v in self.game_params:
            d[f"game.{self.game}.{k}"] = list(v) if isinstance(v, tuple) else v
        return d


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


_STRUCTURED = {  # structured features and step sizes chosen for the Cournot game
    "game.cournot.features": "structured",
    "alpha0": 1.0,
    "alpha_exp": 0.55,
    "alpha_t0": 100.0,
    "beta0": 4.0,
    "beta_exp": 0.65,
    "beta_t0": 1000.0,
    "gamma0": 1.0,
    "gamma_exp": 0.75,
    "gamma_t0": 1000.0,
    "theta_max": 2.5,
    "lambda_max": 25.0,
}

_PID = {
    **_STRUCTURED,
    "steps": 30000,
    "beta0": 16.0,
    "gamma0": 200.0,
    "lambda_init": 0.0,
    "dual": "pid",
    "pid_kp": 6000.0,
    "pid_margin": 0.003,
}
_TUNED = {
    **_PID,
    "steps": 20000,
    "beta0": 48.0,
    "pid_kp": 1000.0,
    "pid_margin": 0.0005,
    "pid_i_margin": 0.0005,
    "pid_smooth": 0.99,
}

PRESETS: dict[str, dict] = {
    # The seed's experiment as the paper specifies it: random features, paper step sizes, the
    # paper's projected dual step.
    "paper": {},
    # What `cmarl run` does by default: the paper's method with structured features and the
    # distributed PID dual (agent/dual.py), from lambda = 0; nothing taken from the LP. Its P
    # term acts on the filtered tracker and aims where the I term does, so that it vanishes at
    # the steady state and the gossiped multiplier carries it (docs/results.md section 8).
    "tuned": _TUNED,
    # The PID dual with the P term as a switch: Kp = 6000 on y_n aimed at b - 0.003, the I term
    # at b, so that the P term carries the multiplier and the gossiped one stays near 3
    # (docs/results.md section 1).
    "pid": _PID,
    # A reference that is told the answer: the paper's dual started at lambda_init = 13.4, just
    # above the LP multiplier lambda* = 12.33. Kept to compare against; no learner knows it.
    "oracle": {**_STRUCTURED, "lambda_init": 13.4},
    # The wireless game (K = 2) with the seed's step sizes and the paper's dual.
    "wireless-paper": {"game": "wireless"},
    # What `cmarl run --set game=wireless` does: step sizes chosen for that game and the PID
    # dual with its P term on the filtered tracker, from lambda = 0, nothing taken from the LP
    # (docs/results.md section 6: 5 of 5 seeds within 5 % of J* with both constraints met at
    # 2 x 10^5 rounds).
    "wireless-tuned": {
        "game": "wireless",
        "steps": 200000,
        "eval_every": 5000,
        "alpha0": 1.0,
        "alpha_exp": 0.55,
        "alpha_t0": 100.0,
        "beta0": 256.0,
        "beta_exp": 0.65,
        "beta_t0": 1000.0,
        "gamma0": 5.0,
        "gamma_exp": 0.75,
        "gamma_t0": 1000.0,
        "theta_max": 5.0,
        "lambda_max": 10.0,
        "dual": "pid",
        "pid_kp": 20.0,
        "pid_smooth": 0.99,
    },
    # The `pid` preset with the neural policy of agent/policy.py: a smaller actor step (its
    # score has 32 x 102 coordinates against the linear policy's 100; docs/results.md section 7).
    "mlp-tuned": {**_PID, "policy": "mlp_softmax", "beta0": 4.0},
}
_GAME_PRESETS = {"cournot": "tuned", "wireless": "wireless-tuned"}


def default_preset(game: str) -> str | None:
    """The preset `cmarl run` takes for ``game`` when none is named: the game's tuned one; a
    plug-in's game runs on the defaults (the paper's step sizes)."""
    return _GAME_PRESETS.get(game)


_FIELDS = {f.name: f for f in fields(Config)}


# Cournot's parameters, which live in its table [game.cournot]: given flat, they get a one-line
# hint
_GAME_KEYS_MOVED = ("features", "feature_seed", "m", "m_default", "b", "h", "noise")


def _coerce(name: str, value):
    """Check one raw value against the field's type; return it in the field's type."""
    f = _FIELDS.get(name)
    if f is None or name == "game_params":
        if name in _GAME_KEYS_MOVED:
            raise ConfigError(f"{name} is a parameter of the game: set game.{name} (the chosen "
                              f"game's) or game.cournot.{name} (in a file, {name} under "
                              "[game.cournot])")
        known = ", ".join(sorted(k for k in _FIELDS if k != "game_params"))
        raise ConfigError(f"unknown config key {name!r}; known keys: {known}, and the "
                          "game's as game.<name>.<key>")
    return _coerce_value(name, f.default, value)


def _coerce_value(name: str, default, value):
    """``value`` in the type of ``default`` (bool, int, float, str, tuple of numbers; a lone
    number for a tuple), or a ConfigError naming ``name``."""
    what = None
    if isinstance(default, bool):
        ok = isinstance(value, bool)
        what = "true or false"
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
        what = "an integer"
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        what = "a number"
        if ok:
            value = float(value)
    elif isinstance(default, str):
        ok = isinstance(value, str)
        what = "a string"
    elif isinstance(default, tuple):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = (value,)
        ok = isinstance(value, (list, tuple)) and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in value
        )
        what = "a list of numbers"
        if ok:
            value = tuple(float(x) for x in value)
    else:  # pragma: no cover - every field has one of the types above
        ok = True
    if not ok:
        raise ConfigError(f"{name} must be {what}, got {value!r}")
    return value


def parse_override(text: str) -> tuple[str, object]:
    """``key=value`` with a TOML value (strings may go unquoted)."""
    if "=" not in text:
        raise ConfigError(f"--set takes key=value, got {text!r}")
    key, raw = (s.strip() for s in text.split("=", 1))
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


_ANY_GAME = "*"  # game.<key>: a parameter of whichever game the config ends up choosing


def _put(values: dict, params: dict, key: str, value, where: str) -> None:
    """One key of a source into ``values`` (flat keys, ``game``: the name) or ``params``
    ((game, key) -> value); the game's keys in every spelling a source may use."""
    if isinstance(value, dict):
        if key == "game":
            for k, v in value.items():
                if isinstance(v, dict):
                    for pk, pv in v.items():
                        if isinstance(pv, dict):
                            raise ConfigError(f"{where}: [game.{k}.{pk}] is not a table of "
                                              "the config")
                        params[(k, pk)] = pv
                else:
                    _put(values, params, f"game.{k}", v, where)
            return
        raise ConfigError(f"{where}: [{key}] is not a table of the config; only [game] and "
                          "[game.<name>] are")
    if key == "game" or key == "game.name":
        values["game"] = value
    elif key.startswith("game."):
        parts = key.split(".")
        if len(parts) == 2:
            params[(_ANY_GAME, parts[1])] = value
        elif len(parts) == 3 and all(parts):
            params[(parts[1], parts[2])] = value
        else:
            raise ConfigError(f"{key!r}: game keys are game.<name>.<key> or game.<key>")
    else:
        values[key] = value


def resolve_game_params(name, raw: dict, n_agents: int | None = None) -> tuple:
    """The (key, value) pairs of game ``name``'s parameters: every field of its Params, each
    given value coerced to the field's type; ConfigError for an unknown game or key, a value of
    the wrong type, or one its Params refuses. With ``n_agents``, the game is built once for
    that market, so that a value it refuses is said now (``from_params`` is cheap: a game
    builds its tables when they are asked for)."""
    from runtime.games import GameLookupError, game_class

    try:
        cls = game_class(name)
    except GameLookupError as exc:
        raise ConfigError(str(exc)) from None
    known = {f.name: f for f in fields(cls.Params)}
    out = {}
    for key, value in raw.items():
        if key not in known:
            raise ConfigError(f"game {name!r} has no parameter {key!r}; its parameters: "
                              f"{', '.join(known)}")
        out[key] = _coerce_value(f"game.{name}.{key}", known[key].default, value)
    try:
        params = cls.Params(**out)
        if n_agents is not None:
            cls.from_params(n_agents, params)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"game {name!r}: {exc}") from None
    return tuple((f.name, getattr(params, f.name)) for f in fields(params))


def _param_docs(name: str) -> dict:
    from runtime.games import GameLookupError, game_class

    try:
        return {f.name: f.metadata.get("doc", "") for f in fields(game_class(name).Params)}
    except GameLookupError:
        return {}


def load_config(
    preset: str | None = "paper", path: str | Path | None = None, overrides: dict | None = None,
    text: str | None = None,
) -> Config:
    """Preset, then TOML file (or ``text``, a config file's contents), then overrides;
    validated. Raises ConfigError."""
    values: dict = {}
    params: dict = {}
    if preset is not None:
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r}; presets: {', '.join(PRESETS)}")
        for key, value in PRESETS[preset].items():
            _put(values, params, key, value, f"preset {preset}")
    if path is not None or text is not None:
        where = f"config file {path}" if path is not None else "the config"
        try:
            if text is not None:
                data = tomllib.loads(text)
            else:
                with open(path, "rb") as fh:
                    data = tomllib.load(fh)
        except FileNotFoundError:
            raise ConfigError(f"{where} does not exist") from None
        except OSError as exc:
            raise ConfigError(f"cannot read {where}: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{where} is not valid TOML: {exc}") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{where} is not valid TOML (not UTF-8: {exc.reason})") from None
        for key, value in data.items():
            _put(values, params, key, value, where)
    given: dict = {}  # the overrides' own game keys: another game's is a mistake, not a table
    for key, value in (overrides or {}).items():
        _put(values, given, key, value, "--set")
    params.update(given)
    typed = {k: _coerce(k, v) for k, v in values.items()}
    cfg = replace(Config(), **typed)
    from runtime.games import GameLookupError, game_class

    for g in sorted({g for g, _ in params} - {_ANY_GAME, cfg.game}):
        try:  # another game's table is not used, but a misspelt name is said
            game_class(g)
        except GameLookupError as exc:
            raise ConfigError(f"[game.{g}]: {exc}") from None
    for g, k in given:
        if g not in (_ANY_GAME, cfg.game):
            raise ConfigError(f"game.{g}.{k} is a parameter of {g}, but the game is "
                              f"{cfg.game}: choose it with game={g}, or set game.{k} for "
                              f"{cfg.game}'s")
    raw = {k: v for (g, k), v in params.items() if g == cfg.game}
    raw.update({k: v for (g, k), v in params.items() if g == _ANY_GAME})
    validate(cfg)  # agents first: the game is built for that market
    cfg = replace(cfg, game_params=resolve_game_params(cfg.game, raw, cfg.agents))
    return cfg


def validate(cfg: Config) -> Config:
    def need(ok: bool, message: str):
        if not ok:
            raise ConfigError(message)

    need(cfg.agents >= 1, f"agents must be at least 1, got {cfg.agents}")
    need(cfg.agents <= 1000, f"agents must be at most 1000, got {cfg.agents}")
    need(cfg.steps >= 1, f"steps must be at least 1, got {cfg.steps}")
    need(cfg.seed >= 0, f"seed must be nonnegative, got {cfg.seed}")
    need(cfg.log_every >= 1, f"log_every must be at least 1, got {cfg.log_every}")
    need(cfg.eval_every >= 1, f"eval_every must be at least 1, got {cfg.eval_every}")
    need(
        cfg.eval_every % cfg.log_every == 0,
        f"eval_every ({cfg.eval_every}) must be a multiple of log_every ({cfg.log_every})",
    )
    need(cfg.transport in TRANSPORTS, f"transport must be one of {', '.join(TRANSPORTS)}")
    for s in ("alpha", "beta", "gamma"):
        scale, exp, t0 = getattr(cfg, s + "0"), getattr(cfg, s + "_exp"), getattr(cfg, s + "_t0")
        need(math.isfinite(scale) and scale > 0, f"{s}0 must be a positive number, got {scale}")
        need(
            0.5 < exp <= 1.0,
            f"{s}_exp must lie in (0.5, 1] (sum of steps infinite, of squares finite), got {exp}",
        )
        need(math.isfinite(t0) and t0 >= 1, f"{s}_t0 must be >= 1, got {t0}")
    need(
        cfg.beta_exp > cfg.alpha_exp,
        f"timescales: the actor must be slower than the critic (beta_t/alpha_t -> 0): set "
        f"beta_exp above alpha_exp (now {cfg.beta_exp} <= {cfg.alpha_exp})",
    )
    need(
        cfg.gamma_exp > cfg.beta_exp,
        f"timescales: the multiplier must be slower than the actor (gamma_t/beta_t -> 0): set "
        f"gamma_exp above beta_exp (now {cfg.gamma_exp} <= {cfg.beta_exp})",
    )
    need(cfg.theta_max > 0, f"theta_max must be positive (inf: no projection), got {cfg.theta_max}")
    need(
        math.isfinite(cfg.lambda_max) and cfg.lambda_max > 0,
        f"lambda_max must be a positive finite number, got {cfg.lambda_max}",
    )
    need(
        0 <= cfg.lambda_init <= cfg.lambda_max,
        f"lambda_init must lie in [0, lambda_max={cfg.lambda_max}], got {cfg.lambda_init}",
    )
    need(cfg.policy in POLICIES,
         f"policy must be one of {', '.join(POLICIES)}, got {cfg.policy!r}")
    need(1 <= cfg.mlp_hidden <= 4096, f"mlp_hidden must lie in [1, 4096], got {cfg.mlp_hidden}")
    need(math.isfinite(cfg.mlp_init) and 0 < cfg.mlp_init <= 100,
         f"mlp_init must be a number in (0, 100], got {cfg.mlp_init}")
    need(cfg.dual in DUALS, f"dual must be one of {', '.join(DUALS)}, got {cfg.dual!r}")
    for name in ("pid_kp", "pid_kd", "pid_margin", "pid_i_margin"):
        value = getattr(cfg, name)
        need(math.isfinite(value) and 0 <= value <= 1e6,
             f"{name} must be a finite number in [0, 1e6], got {value}")
    need(math.isfinite(cfg.pid_smooth) and 0 <= cfg.pid_smooth < 1,
         f"pid_smooth must be a number in [0, 1), got {cfg.pid_smooth}")
    need(cfg.consensus in CONSENSUS,
         f"consensus must be one of {', '.join(CONSENSUS)}, got {cfg.consensus!r}")
    need(1 <= cfg.trim_f <= 64, f"trim_f must lie in [1, 64], got {cfg.trim_f}")
    need(-1 <= cfg.faulty_agent < max_agents(cfg),
         f"faulty_agent must be -1 or an id below max_agents={max_agents(cfg)}, got "
         f"{cfg.faulty_agent}")
    need(cfg.faulty_gossip in FAULTY_GOSSIP,
         f"faulty_gossip must be one of {', '.join(FAULTY_GOSSIP)}, got {cfg.faulty_gossip!r}")
    need(math.isfinite(cfg.faulty_bias), f"faulty_bias must be finite, got {cfg.faulty_bias}")
    need(cfg.topology in GENERATORS, f"topology must be one of {', '.join(GENERATORS)}")
    need(0 < cfg.edge_prob <= 1, f"edge_prob must lie in (0, 1], got {cfg.edge_prob}")
    need(0 <= cfg.mean_degree < math.inf, f"mean_degree must be a number >= 0 (0: no cap), "
                                           f"got {cfg.mean_degree}")
    need(cfg.degree >= 1, f"degree must be an integer >= 1, got {cfg.degree}")
    # the environment ticks every 8 steps and an agent needs the row of round k-3 at step k
    need(cfg.weights_ahead >= 16, f"weights_ahead must be at least 16, got {cfg.weights_ahead}")
    # a batch (weights_ahead / 2 rows of up to max_agents ids) must fit in one Weights message
    top = MAX_LIST // max_agents(cfg) * 2
    need(cfg.weights_ahead <= min(4096, top),
         f"weights_ahead must be at most {min(4096, top)} for {cfg.agents} agents, "
         f"got {cfg.weights_ahead}")
    need(
        math.isfinite(cfg.round_deadline) and cfg.round_deadline > 0,
        f"round_deadline must be a positive number of seconds, got {cfg.round_deadline}",
    )
    # a grace as long as the round deadline is allowed: the deadline then acts first
    need(math.isfinite(cfg.token_grace) and 0 <= cfg.token_grace <= 600,
         f"token_grace must lie in [0, 600] seconds, got {cfg.token_grace}")
    need(100 <= cfg.lease_ms <= 600_000,
         f"lease_ms must lie in [100, 600000] milliseconds, got {cfg.lease_ms}")
    need(cfg.checkpoint_every >= 0, f"checkpoint_every must be >= 0, got {cfg.checkpoint_every}")
    return cfg


def max_agents(cfg: Config) -> int:
    """The ids a run can hand out (its initial agents and room for joiners)."""
    return max(2 * cfg.agents, cfg.agents + 4)


def check_lambda_max(cfg: Config, lambda_star) -> None:
    """SPEC 2: lambda_max must sit well above the optimal multiplier, or the constraint cannot
    be enforced. 'Well above' is taken as 1.5 times."""
    top = float(max(lambda_star)) if len(lambda_star) else 0.0
    if cfg.lambda_max < 1.5 * top:
        raise ConfigError(
            f"lambda_max={cfg.lambda_max} is not well above the optimal multiplier "
            f"{top:.4g} of this game (LP bound); set lambda_max to at least {1.5 * top:.3g}"
        )


def align_log_every(preset: str | None, overrides: dict) -> dict:
    """A user who asks for evaluations every E rounds should not have to align log_every: unless
    log_every is set too, it becomes gcd(the preset's log_every, E). Edits and returns
    ``overrides``."""
    if overrides.get("eval_every") is not None and "log_every" not in overrides:
        log_every = PRESETS.get(preset, {}).get("log_every", Config.log_every)
        overrides["log_every"] = math.gcd(log_every, overrides["eval_every"])
    return overrides
