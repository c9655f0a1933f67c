"""Tests of the `cmarl` command, run as a subprocess: exit codes, one-line errors, run directory."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from runtime.config import Config, load_config

PNG = b"\x89PNG\r\n\x1a\n"
J_STAR_5 = -2.266373891
LAMBDA_STAR_5 = 12.332183


def cmarl(*args, cwd=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "cmarl.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def assert_usage_error(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("cmarl")
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


# --------------------------------------------------------------------------- bad usage


@pytest.mark.parametrize("args,needles", [
    (["run", "--steps", "0"], ["steps"]),
    (["run", "--set", "beta_exp=0.5"], ["beta_exp"]),
    (["run", "--config", "/nonexistent.toml"], ["/nonexistent.toml"]),
    (["run", "--set", "lambda_max=1"], ["lambda_max"]),
    (["run", "--preset", "nope"], ["nope"]),
    (["run", "--agents", "abc"], ["--agents", "abc"]),
    (["run", "--set", "nosuchkey=3"], ["nosuchkey"]),
    (["run", "--set", "steps"], ["key=value"]),
    (["run", "--eval-every", "15", "--set", "log_every=10"], ["eval_every"]),
    (["run", "--set", "weights_ahead=30000"], ["weights_ahead must be at most 4096"]),
    (["run", "--set", "game.feature_seed=18446744073709551616"], ["feature_seed"]),
    (["run", "--set", "game.cournot.m=[1e308,1e308]"], ["m must hold finite numbers"]),
    (["run", "--set", "game.h=1e308"], ["h must be a finite number"]),
    (["run", "--set", "b=0.8"], ["b is a parameter of the game", "game.cournot.b"]),
    (["run", "--set", "game=bertrand"], ["no game named 'bertrand'", "cournot, wireless"]),
    (["bound", "--set", "game.b=0.01"], ["no LP bound", "raise b"]),
    (["agent", "--connect-timeout", "nan"], ["--connect-timeout", "nan"]),
    (["status", "--connect-timeout", "-1"], ["--connect-timeout"]),
    (["agent", "--id", "-3"], ["--id"]),
    (["agent", "--id", "18446744073709551616"], ["--id"]),
    (["router", "--lease-ms", "-1"], ["--lease-ms"]),
    (["run", "--routers", "0"], ["--routers"]),
    (["run", "--routers", "2", "--secure"], ["--routers", "secure run has one router"]),
    (["run", "--routers", "2", "--transport", "loopback"], ["--routers"]),
    (["run", "--set", "token_grace=601"], ["token_grace must lie in [0, 600]"]),
    (["run", "--set", "token_grace=-1"], ["token_grace"]),
    (["agent", "--connect", ",", "--id", "0"], ["--connect", "must name an endpoint"]),
    (["status", "--run", "abc\n", "--connect", "tcp/127.0.0.1:1"], ["run id"]),
    (["sweep", "--seeds", "0-999999999999", "--out", "sw"], ["more than 10000 seeds"]),
    (["bench", "--json", "/etc/passwd/x", "--no-zenoh"], ["--json", "not a directory"]),
    ([], []),
])
def test_bad_usage_exits_2_with_one_line(tmp_path, args, needles):
    assert_usage_error(cmarl(*args, cwd=tmp_path), *needles)
    if "lambda_max=1" not in args:  # (see test_refused_lambda_max_leaves_no_run_directory)
        assert not (tmp_path / "runs").exists()  # nothing was started


def test_a_sweep_into_a_file_is_refused_before_any_run(tmp_path):
    (tmp_path / "afile").write_text("x")
    assert_usage_error(cmarl("sweep", "--seeds", "0", "--steps", "10", "--out", "afile",
                             cwd=tmp_path), "--out", "not a directory")


def test_a_diverging_run_ends_with_the_reason(tmp_path):
    proc = cmarl("run", "--transport", "loopback", "--steps", "100", "--set", "alpha0=1e300",
                 "--out", tmp_path / "out", "--quiet", cwd=tmp_path)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("cmarl: the loopback run stopped at round 0 of 100") and \
        "the learning diverged at round 1" in last and "alpha0" in last, proc.stderr


def test_refused_lambda_max_leaves_no_run_directory(tmp_path):
    assert_usage_error(cmarl("run", "--set", "lambda_max=1", "--out", tmp_path / "out",
                             cwd=tmp_path), "lambda_max")
    assert not (tmp_path / "out").exists()


def test_garbage_toml_file_exits_2(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("this is = = not toml [[\n")
    assert_usage_error(cmarl("run", "--config", p, cwd=tmp_path), "bad.toml")
    p.write_text('steps = "many"\n')
    assert_usage_error(cmarl("run", "--config", p, cwd=tmp_path), "steps")


def test_binary_garbage_config_exits_2(tmp_path):
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe\x00\x01garbage\x80\n")
    assert_usage_error(cmarl("run", "--config", p, cwd=tmp_path), "bin.toml")


def test_plot_of_missing_dir_exits_2(tmp_path):
    assert_usage_error(cmarl("plot", "/nonexistent", cwd=tmp_path), "/nonexistent")
    assert_usage_error(cmarl("plot", tmp_path, cwd=tmp_path), "metrics.csv")


# --------------------------------------------------------------------------- bound, config


def test_bound_prints_lp_value_and_multiplier(tmp_path):
    proc = cmarl("bound", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    values = {}
    for line in proc.stdout.splitlines():
        key, _, rest = line.rpartition("  ")
        values[key.strip()] = rest.strip()
    assert values["agents"] == "5"
    assert float(values["J* (LP bound)"]) == pytest.approx(J_STAR_5, abs=1e-6)
    lam = [float(x) for x in values["lambda* (dual)"].split(",")]
    assert len(lam) == 1
    assert lam[0] == pytest.approx(LAMBDA_STAR_5, abs=1e-6)
    # another game gives other numbers: a looser bound b lowers the multiplier
    proc = cmarl("bound", "--set", "game.cournot.b=0.9", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("lambda*")][0]
    assert float(line.split()[-1]) < LAMBDA_STAR_5


def test_config_command_prints_reloadable_toml(tmp_path):
    proc = cmarl("config", "--preset", "tuned", "--set", "seed=17", "--agents", "3", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    cfg = load_config(None, None, tomllib.loads(proc.stdout))
    assert cfg == load_config("tuned", None, {"seed": 17, "agents": 3})


# --------------------------------------------------------------------------- a real run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    proc = cmarl("run", "--steps", 300, "--eval-every", 100, "--out", out, "--quiet",
                 "--transport", "loopback", cwd=out)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    return out


def read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def test_run_writes_reloadable_config(run_dir):
    cfg = load_config(None, run_dir / "config.toml")
    assert cfg == load_config("tuned", None, {"steps": 300, "eval_every": 100, "log_every": 10,
                                              "transport": "loopback"})
    assert cfg.steps == 300 and cfg.eval_every == 100
    assert cfg.log_every == 10  # gcd(default log_every, eval_every)
    assert isinstance(cfg, Config)


def test_run_writes_metrics_csv(run_dir):
    header, rows = read_csv(run_dir / "metrics.csv")
    assert header[:2] == ["round", "live"]
    for name in ("lambda_0", "lambda_1", "lambda_2", "lambda_3", "lambda_4", "lambda_spread",
                 "critic_disagreement", "J", "G"):
        assert name in header, name
    col = {name: i for i, name in enumerate(header)}
    assert all(len(r) == len(header) for r in rows)
    rounds = [int(r[col["round"]]) for r in rows]
    assert rounds == list(range(0, 301, 10))
    assert rounds[-1] == 300
    for r in rows:
        rnd = int(r[col["round"]])
        assert int(r[col["live"]]) == 5
        lams = [float(r[col[f"lambda_{n}"]]) for n in range(5)]
        assert all(0.0 <= x <= 30.0 for x in lams)
        assert float(r[col["lambda_spread"]]) == pytest.approx(max(lams) - min(lams), abs=1e-12)
        if rnd % 100 == 0:
            J, G = float(r[col["J"]]), float(r[col["G"]])
            assert math.isfinite(J) and math.isfinite(G)
            assert J >= J_STAR_5 - 1e-9  # no product policy beats the LP bound
        else:
            assert r[col["J"]] == "" and r[col["G"]] == ""


def test_run_writes_summary(run_dir):
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in ("steps", "agents", "seed", "transport", "J", "G", "b", "lambda_mean",
                "lambda_spread", "lp_bound", "steps_per_s", "wall_s", "live_agents", "events"):
        assert key in summary, key
    assert summary["steps"] == 300 and summary["agents"] == 5 and summary["seed"] == 0
    assert summary["transport"] == "loopback"
    assert summary["live_agents"] == [0, 1, 2, 3, 4]
    assert summary["events"] == []
    assert summary["b"] == [0.75]
    assert summary["lp_bound"]["J_star"] == pytest.approx(J_STAR_5, abs=1e-6)
    assert summary["lp_bound"]["lambda_star"][0] == pytest.approx(LAMBDA_STAR_5, abs=1e-6)
    assert summary["wall_s"] > 0 and summary["steps_per_s"] > 0
    header, rows = read_csv(run_dir / "metrics.csv")
    col = {name: i for i, name in enumerate(header)}
    last = rows[-1]
    assert summary["J"] == float(last[col["J"]])
    assert summary["G"] == [float(last[col["G"]])]
    assert summary["lambda_spread"] == pytest.approx(float(last[col["lambda_spread"]]), abs=1e-15)
    lams = [float(last[col[f"lambda_{n}"]]) for n in range(5)]
    assert summary["lambda_mean"][0] == pytest.approx(np.mean(lams), rel=1e-12)


def test_run_writes_policy(run_dir):
    policy = np.load(run_dir / "policy.npy")
    assert policy.shape == (5, 10, 10)
    assert np.all(policy >= 0)
    np.testing.assert_allclose(policy.sum(axis=2), 1.0, atol=1e-12)
    # the policy of the summary's J: re-evaluate it exactly
    from environment import game_from_config

    J, G = game_from_config(load_config(None, run_dir / "config.toml")).exact(policy, tuple(range(5)))
    summary = json.loads((run_dir / "summary.json").read_text())
    assert J == pytest.approx(summary["J"], rel=1e-12)
    assert np.atleast_1d(G)[0] == pytest.approx(summary["G"][0], rel=1e-12)


def test_no_figures_writes_and_names_none(tmp_path):
    out = tmp_path / "run"
    proc = cmarl("run", "--steps", 100, "--out", out, "--transport", "loopback", "--no-figures",
                 cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (out / "summary.json").exists() and (out / "metrics.csv").exists()
    assert not list(out.glob("*.png"))
    wrote = next(line for line in proc.stdout.splitlines() if line.startswith("wrote "))
    assert "policy.npy" in wrote and ".png" not in wrote


def test_run_writes_figures_and_plot_redraws_them(run_dir):
    for name in ("multipliers.png", "objective.png"):
        assert (run_dir / name).read_bytes()[:8] == PNG
    for name in ("multipliers.png", "objective.png"):
        (run_dir / name).unlink()
    proc = cmarl("plot", run_dir, cwd=run_dir)
    assert proc.returncode == 0, proc.stderr
    printed = proc.stdout.split()
    assert len(printed) == 2
    for name in ("multipliers.png", "objective.png"):
        data = (run_dir / name).read_bytes()
        assert data[:8] == PNG and len(data) > 1000
        assert any(p.endswith(name) for p in printed)


def test_an_id_file_is_read_only_when_no_id_is_given(tmp_path):
    bad = tmp_path / "id"
    bad.write_text("not an id\n")
    p = cmarl("agent", "--id-file", bad, "--connect", "tcp/127.0.0.1:1", "--run", "r",
              "--connect-timeout", "1", cwd=tmp_path)
    assert p.returncode == 2 and "must hold an agent id" in p.stderr, p.stderr
    # an explicit --id wins: the file is not read, and the agent goes on (here to find no router)
    p = cmarl("agent", "--id", "3", "--id-file", bad, "--connect", "tcp/127.0.0.1:1",
              "--run", "r", "--connect-timeout", "1", cwd=tmp_path)
    assert p.returncode == 1 and "must hold an agent id" not in p.stderr, p.stderr
    assert "Traceback" not in p.stderr


def test_large_runs_use_clients_of_the_router_unless_told(monkeypatch):
    """cmarl/launcher.zenoh_mode: peers up to PEER_MESH_MAX agents, clients above (a mesh of
    50 peers is not made within the connect timeout here); CMARL_ZENOH_MODE wins either way."""
    from cmarl.launcher import PEER_MESH_MAX, zenoh_mode

    monkeypatch.delenv("CMARL_ZENOH_MODE", raising=False)
    small = load_config("paper", None, {"agents": PEER_MESH_MAX})
    large = load_config("paper", None, {"agents": PEER_MESH_MAX + 1,
                                        "game.cournot.b": 5.0})
    assert (zenoh_mode(small), zenoh_mode(large)) == ("peer", "client")
    monkeypatch.setenv("CMARL_ZENOH_MODE", "peer")
    assert zenoh_mode(large) == "peer"
    monkeypatch.setenv("CMARL_ZENOH_MODE", "client")
    assert zenoh_mode(small) == "client"


def test_scale_bench_refuses_bad_sizes_and_draws_its_figure(tmp_path):
    """lab/scale_bench: bad sizes are one line and exit 2; --figure draws earlier results."""
    from lab import scale_bench

    from zhelpers import REPO

    bad = subprocess.run([sys.executable, "-m", "lab.scale_bench", "--sizes", "5,x"],
                         capture_output=True, text=True, cwd=REPO)
    assert bad.returncode == 2 and "lab.scale_bench:" in bad.stderr
    assert "Traceback" not in bad.stderr
    # a key no config has: refused before any process starts
    assert scale_bench.main(["--sizes", "5", "--set", "no_such_key=1"]) == 2
    one = {"agents": 5, "agent_rounds_per_s": 700.0, "cpu_ms_per_agent_round": 2.0,
           "cpu_ms_per_agent_round_by_role": {"agent": 1.5}}
    src = tmp_path / "r.json"
    src.write_text(json.dumps([one, {**one, "agents": 100, "agent_rounds_per_s": 200.0}]))
    png = tmp_path / "scale.png"
    assert scale_bench.main(["--figure", str(png), "--from", f"client={src}"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert scale_bench.main(["--figure", str(png), "--from", f"x={tmp_path}/none"]) == 2
