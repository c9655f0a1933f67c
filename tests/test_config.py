"""Tests of runtime/config.py: presets, TOML files, overrides, validation, as_toml round trip."""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib

import numpy as np
import pytest

from runtime.config import (PRESETS, Config, ConfigError, check_lambda_max, load_config,
    parse_override, validate)


def write(tmp_path, text, name="cfg.toml", mode="w"):
    p = tmp_path / name
    if mode == "wb":
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


# --------------------------------------------------------------------------- presets


def test_paper_preset_is_the_spec():
    cfg = load_config("paper")
    assert cfg == Config()
    assert cfg.agents == 5 and cfg.game == "cournot" and cfg.param("features") == "paper"
    assert (cfg.alpha0, cfg.beta0, cfg.gamma0) == (1.0, 1.0, 1.0)
    assert (cfg.alpha_exp, cfg.beta_exp, cfg.gamma_exp) == (0.6, 0.75, 0.9)
    assert (cfg.alpha_t0, cfg.beta_t0, cfg.gamma_t0) == (1.0, 1.0, 1.0)
    assert cfg.param("m") == (0.1, 0.3, 0.5, 0.1, 0.0) and cfg.param("b") == (0.75,)
    assert cfg.param("h") == 1.0
    assert math.isinf(cfg.theta_max) and cfg.lambda_init == 0.0


def test_tuned_preset_loads():
    cfg = load_config("tuned")
    assert cfg.param("features") == "structured"
    assert cfg.alpha_exp < cfg.beta_exp < cfg.gamma_exp  # three timescales, critic fastest
    for key, value in PRESETS["tuned"].items():  # exactly the preset's values, nothing else
        got = cfg.param(key.split(".")[-1]) if key.startswith("game.") else getattr(cfg, key)
        assert got == (tuple(value) if isinstance(value, list) else value)
    check_lambda_max(cfg, [12.332183])  # well above the LP multiplier of the seed game
    assert cfg.agents == 5  # untouched keys keep their defaults
    for name in PRESETS:
        validate(load_config(name))


def test_no_preset_is_the_defaults():
    assert load_config(None) == Config()


def test_overrides_apply_over_preset_and_file(tmp_path):
    p = write(tmp_path, 'steps = 123\nseed = 9\ntopology = "ring"\nbeta0 = 3\n')
    cfg = load_config("tuned", p, {"seed": 4, "agents": 7})
    assert cfg.steps == 123  # from the file
    assert cfg.seed == 4  # the override beats the file
    assert cfg.agents == 7
    assert cfg.topology == "ring"
    assert cfg.beta0 == 3.0 and isinstance(cfg.beta0, float)  # file beats preset; int -> float
    assert cfg.param("features") == "structured"  # the preset is still there


def test_toml_file_loads_every_type(tmp_path):
    p = write(tmp_path, "\n".join([
        "# a comment",
        "agents = 3",
        "steps = 50",
        "theta_max = inf",
        "lambda_max = 40.5",
        "[game]",
        'name = "cournot"',
        "[game.cournot]",
        'features = "structured"',
        "m = [0.2, 1, 0.0]",
        "b = 1",
        "",
    ]))
    cfg = load_config(None, str(p))
    assert cfg.agents == 3 and cfg.steps == 50 and cfg.param("features") == "structured"
    m = cfg.param("m")
    assert m == (0.2, 1.0, 0.0) and all(isinstance(x, float) for x in m)
    assert math.isinf(cfg.theta_max) and cfg.lambda_max == 40.5
    assert cfg.param("b") == (1.0,)  # a lone number is the one bound of K = 1


def test_parse_override():
    assert parse_override("steps=10") == ("steps", 10)
    assert parse_override(" beta_exp = 0.8 ") == ("beta_exp", 0.8)
    assert parse_override("topology=ring") == ("topology", "ring")  # unquoted string
    assert parse_override('topology="ring"') == ("topology", "ring")
    assert parse_override("m=[0.1, 0.2]") == ("m", [0.1, 0.2])
    assert parse_override("theta_max=inf") == ("theta_max", math.inf)
    assert parse_override("a=b=c") == ("a", "b=c")
    with pytest.raises(ConfigError, match="key=value"):
        parse_override("steps")


# --------------------------------------------------------------------------- refusals


def refused(match, **overrides):
    with pytest.raises(ConfigError, match=match):
        load_config("paper", None, overrides)


def test_unknown_key_refused(tmp_path):
    refused("unknown config key 'stepz'", stepz=3)
    p = write(tmp_path, "lamda_max = 40\n")
    with pytest.raises(ConfigError, match="lamda_max"):
        load_config("paper", p)


@pytest.mark.parametrize("key,value", [
    ("agents", "5"), ("agents", 2.5), ("agents", True), ("steps", 1.0), ("seed", [1]),
    ("beta_exp", "0.8"), ("lambda_max", True), ("theta_max", None), ("topology", 3),
    ("game.cournot.features", ["paper"]), ("game.cournot.m", ["a"]),
    ("game.cournot.m", [True]), ("game.cournot.b", "0.75"), ("game.cournot.h", "1"),
])
def test_wrong_type_refused_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)} must be"):
        load_config("paper", None, {key: value})


@pytest.mark.parametrize("key", ["m", "b", "h", "features", "feature_seed", "m_default",
                                 "noise"])
def test_flat_game_keys_are_refused_with_a_hint(key, tmp_path):
    with pytest.raises(ConfigError, match=rf"^{key} is a parameter of the game: set "
                                          rf"game.{key} \(the chosen game's\) or "
                                          rf"game.cournot.{key}"):
        load_config("paper", None, {key: 1.0})
    with pytest.raises(ConfigError, match=rf"under \[game.cournot\]"):
        load_config("paper", write(tmp_path, f"{key} = 1.0\n"))


def test_game_keys_in_every_spelling(tmp_path):
    """[game] name and [game.<name>] in a file; game=, game.name=, game.<name>.<key>= and
    game.<key>= (the chosen game's) on the command line; later sources win."""
    p = write(tmp_path, '[game]\nname = "cournot"\n[game.cournot]\nh = 2.0\nnoise = 0.5\n')
    cfg = load_config("paper", p, dict([parse_override("game.cournot.noise=0.25")]))
    assert (cfg.param("h"), cfg.param("noise")) == (2.0, 0.25)
    assert load_config(None, None, {"game.h": 3}).param("h") == 3.0
    assert load_config(None, None, {"game.name": "cournot"}).game == "cournot"
    assert load_config(None, None, dict([parse_override("game=cournot")])).game == "cournot"
    with pytest.raises(ConfigError, match="game 'cournot' has no parameter 'hh'"):
        load_config(None, None, {"game.cournot.hh": 1.0})
    with pytest.raises(ConfigError, match=r"\[game.cournt\]: no game named 'cournt'"):
        load_config(None, None, {"game.cournt.h": 1.0})
    with pytest.raises(ConfigError, match="game keys are"):
        load_config(None, None, {"game.a.b.c": 1.0})
    # another game's parameter on the command line is a mistake (a file may hold several
    # games' tables, and a preset its own game's: those are not used)
    with pytest.raises(ConfigError, match="game.wireless.p is a parameter of wireless, but the "
                                          "game is cournot: choose it with game=wireless"):
        load_config(None, None, {"game.wireless.p": 0.5})
    assert load_config(None, None, {"game.wireless.p": 0.5, "game": "wireless"}).param("p") == 0.5
    two = write(tmp_path, '[game.wireless]\np = 0.5\n[game.cournot]\nh = 2.0\n')
    assert load_config(None, two).param("h") == 2.0
    assert load_config("tuned", two, {"game": "wireless"}).param("p") == 0.5


def test_wrong_type_in_file_refused(tmp_path):
    p = write(tmp_path, 'agents = "five"\n')
    with pytest.raises(ConfigError, match="agents must be an integer"):
        load_config("paper", p)


def test_tables_in_file_refused(tmp_path):
    p = write(tmp_path, "[run]\nsteps = 3\n")
    with pytest.raises(ConfigError, match=r"\[run\]"):
        load_config("paper", p)


def test_timescale_order_enforced():
    refused("beta_exp", beta_exp=0.6)  # beta_exp == alpha_exp
    refused("beta_exp", beta_exp=0.55)  # below
    refused("gamma_exp", gamma_exp=0.75)  # gamma_exp == beta_exp
    refused("gamma_exp", gamma_exp=0.7)
    refused("beta_exp", alpha_exp=0.8)  # alpha_exp raised above beta_exp
    # the order is strict but any strictly increasing exponents are fine
    cfg = load_config("paper", None, {"alpha_exp": 0.55, "beta_exp": 0.56, "gamma_exp": 0.57})
    assert (cfg.alpha_exp, cfg.beta_exp, cfg.gamma_exp) == (0.55, 0.56, 0.57)


@pytest.mark.parametrize("key,value", [
    ("alpha_exp", 0.5), ("beta_exp", 1.01), ("gamma_exp", 2.0), ("alpha0", 0.0),
    ("beta0", -1.0), ("gamma0", math.inf), ("alpha_t0", 0.5), ("gamma_t0", math.nan),
])
def test_step_size_parameters_validated(key, value):
    refused(key, **{key: value})


@pytest.mark.parametrize("key,value", [
    ("agents", 0), ("agents", -3), ("steps", 0), ("steps", -1), ("log_every", 0),
    ("eval_every", 0), ("eval_every", -10), ("weights_ahead", 1), ("lease_ms", 0),
    ("checkpoint_every", -1), ("seed", -1), ("round_deadline", 0.0), ("theta_max", 0.0),
    ("lambda_max", 0.0), ("lambda_max", -5.0), ("lambda_max", math.inf), ("edge_prob", 0.0),
    ("edge_prob", 1.5), ("agents", 1001), ("faulty_agent", -2),
    ("faulty_agent", 10),  # max_agents of 5 agents: ids 0..9
])
def test_nonpositive_and_out_of_range_sizes_refused(key, value):
    refused(key, **{key: value})


def test_other_validation():
    refused("eval_every", eval_every=15)  # not a multiple of log_every = 10
    refused("topology", topology="star")
    refused("features must be one of", **{"game.cournot.features": "deep"})
    refused("transport", transport="carrier-pigeon")
    refused("no game named 'bertrand'", game="bertrand")
    refused("lambda_init", lambda_init=31.0)  # above lambda_max = 30
    refused("lambda_init", lambda_init=-0.5)
    refused("m must hold finite", **{"game.cournot.m": [0.1, math.nan]})
    refused("b must hold finite numbers", **{"game.b": math.inf})
    refused("b must hold finite numbers of magnitude at most 1e100", **{"game.b": 1e101})
    refused("weights_ahead must be at most", weights_ahead=4097)
    refused("feature_seed must be an integer in", **{"game.cournot.feature_seed": 2**64})
    for topo in ("erdos_renyi", "ring", "complete", "pairwise"):
        assert load_config("paper", None, {"topology": topo}).topology == topo


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("paper", tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config("paper", write(tmp_path, "steps = = 3 [[\n"))
    with pytest.raises(ConfigError, match="cannot read"):
        load_config("paper", tmp_path)  # a directory
    with pytest.raises(ConfigError, match="unknown preset 'nope'"):
        load_config("nope")


def test_a_config_text_reads_as_its_file_does(tmp_path):
    """An agent that joins by hand loads the run's config from the topology's document."""
    cfg = load_config("paper", None, {"steps": 77, "seed": 3})
    text = cfg.as_toml()
    assert load_config(None, text=text) == load_config(None, write(tmp_path, text)) == cfg
    with pytest.raises(ConfigError, match="^the config is not valid TOML"):
        load_config(None, text="steps = = 3 [[\n")
    with pytest.raises(ConfigError, match=r"^the config: \[run\] is not a table"):
        load_config(None, text="[run]\nsteps = 3\n")


def test_binary_garbage_file_is_a_config_error(tmp_path):
    p = write(tmp_path, b"\xff\xfe\x00garbage = 1\n", mode="wb")
    with pytest.raises(ConfigError, match="TOML"):
        load_config("paper", p)


def test_check_lambda_max():
    cfg = load_config("paper")  # lambda_max = 30
    check_lambda_max(cfg, np.array([12.33218]))  # 30 >= 18.5
    check_lambda_max(cfg, np.array([20.0]))  # exactly 1.5 x: allowed
    check_lambda_max(cfg, np.array([]))
    with pytest.raises(ConfigError, match="lambda_max") as info:
        check_lambda_max(cfg, np.array([20.01]))
    assert "30" in str(info.value)
    with pytest.raises(ConfigError, match="lambda_max"):
        check_lambda_max(load_config("paper", None, {"lambda_max": 18.0}), np.array([12.33218]))
    with pytest.raises(ConfigError, match="lambda_max"):
        check_lambda_max(cfg, [1.0, 25.0])  # the largest multiplier counts


# --------------------------------------------------------------------------- as_toml


def reload(cfg: Config) -> Config:
    return load_config(None, None, tomllib.loads(cfg.as_toml()))


def test_as_toml_reloads_to_an_equal_config(tmp_path):
    for cfg in (Config(), load_config("tuned"),
                load_config("paper", None, {"game.cournot.m": [0.25], "theta_max": 7.5,
                                            "seed": 2**40, "alpha0": 1e-5, "game.b": 1e16,
                                            "topology": "ring", "lambda_init": 1 / 3})):
        out = reload(cfg)
        assert out == cfg
        assert out.param("m") == cfg.param("m")
        p = write(tmp_path, cfg.as_toml())
        assert load_config(None, p) == cfg
    text = Config().as_toml()
    assert "theta_max = inf" in text
    assert "m = [0.1, 0.3, 0.5, 0.1, 0.0]" in text
    assert 'transport = "zenoh"' in text
    # one documented line per field, then the game's table, a documented line per parameter
    names = [f.name for f in dataclasses.fields(Config) if not f.name.startswith("game")]
    names += ["[game]", "name", "[game.cournot]", *(k for k, _ in Config().game_params)]
    keys = [ln.split(" = ")[0] for ln in text.splitlines() if ln and not ln.startswith("#")]
    assert keys == names
    assert text.count("\n# ") + 1 == len(names) - 2


def test_as_toml_round_trip_random_configs():
    rng = np.random.default_rng(0)
    for _ in range(60):
        a = float(rng.uniform(0.51, 0.8))
        b = float(rng.uniform(a + 1e-3, 0.95))
        g = float(rng.uniform(b + 1e-4, 1.0))
        log_every = int(rng.integers(1, 20))
        over = {
            "agents": int(rng.integers(1, 50)), "steps": int(rng.integers(1, 10**6)),
            "seed": int(rng.integers(0, 2**62)), "log_every": log_every,
            "eval_every": log_every * int(rng.integers(1, 10)),
            "alpha_exp": a, "beta_exp": b, "gamma_exp": g,
            "alpha0": float(rng.lognormal()), "beta_t0": float(rng.uniform(1, 1e4)),
            "theta_max": float(rng.choice([math.inf, rng.uniform(0.1, 100)])),
            "lambda_max": float(rng.uniform(1, 1e3)),
            "game.cournot.m": list(rng.random(int(rng.integers(6)))),
            "game.b": float(rng.normal()), "game.noise": float(rng.random() / 7),
            "topology": str(rng.choice(["erdos_renyi", "ring", "complete", "pairwise"])),
            "edge_prob": float(rng.uniform(1e-3, 1.0)),
        }
        cfg = load_config("paper", None, over)
        assert reload(cfg) == cfg


def test_to_dict():
    d = Config().to_dict()
    assert d["game.cournot.m"] == [0.1, 0.3, 0.5, 0.1, 0.0] and d["agents"] == 5
    assert set(d) == {f.name for f in dataclasses.fields(Config)} - {"game_params"} | {
        f"game.cournot.{k}" for k, _ in Config().game_params}
    assert load_config(None, None, d) == Config()
