"""Whole runs on the in-process loopback bus (cmarl.loopback_run.run_loopback)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from runtime.config import load_config
from cmarl.loopback_run import run_loopback

N = 5
MAX_AGENTS = 10  # max(2 N, N + 4): the width of the lambda columns


def run(tmp_path_factory, name, preset="paper", **overrides):
    out = tmp_path_factory.mktemp(name)
    cfg = load_config(preset, None, overrides)
    summary = run_loopback(cfg, str(out), quiet=True, figures=False)
    with open(out / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return cfg, out, summary, rows


def lambdas(row, n=N):
    return [float(row[f"lambda_{i}"]) for i in range(n)]


@pytest.fixture(scope="module")
def long_run(tmp_path_factory):
    return run(tmp_path_factory, "long", steps=3000)


def test_long_run_multipliers_reach_consensus(long_run):
    cfg, _out, _summary, rows = long_run
    early = max(float(r["lambda_spread"]) for r in rows if int(r["round"]) <= 100)
    final = float(rows[-1]["lambda_spread"])
    assert early > 0.05  # the local constraint costs differ, so the estimates do spread at first
    assert final * 100 <= early, (final, early)
    # the recorded spread is max - min of the recorded multipliers
    for r in rows:
        lam = lambdas(r)
        assert float(r["lambda_spread"]) == pytest.approx(max(lam) - min(lam), abs=1e-12)
        assert all(0.0 <= x <= cfg.lambda_max for x in lam)


def test_long_run_rows_and_reporters(long_run):
    cfg, _out, summary, rows = long_run
    assert len(rows) == cfg.steps // cfg.log_every + 1 == 301
    assert [int(r["round"]) for r in rows] == list(range(0, 3001, cfg.log_every))
    for r in rows:
        assert int(r["live"]) == N
        assert all(r[f"lambda_{i}"] != "" for i in range(N))
        assert all(r[f"lambda_{i}"] == "" for i in range(N, MAX_AGENTS))
        assert math.isfinite(float(r["critic_disagreement"]))
        if int(r["round"]) % cfg.eval_every == 0:
            assert math.isfinite(float(r["J"])) and math.isfinite(float(r["G"]))
        else:
            assert r["J"] == "" and r["G"] == ""
    assert summary["metrics_rows"] == len(rows)
    assert summary["live_agents"] == list(range(N))
    assert summary["J"] == float(rows[-1]["J"])
    assert summary["J"] >= summary["lp_bound"]["J_star"] - 1e-9
    # the critics agree far better at the end than early on
    early = max(float(r["critic_disagreement"]) for r in rows if 0 < int(r["round"]) <= 100)
    assert float(rows[-1]["critic_disagreement"]) < early


@pytest.fixture(scope="module")
def seeded_runs(tmp_path_factory):
    a = run(tmp_path_factory, "seed3a", steps=500, seed=3)
    b = run(tmp_path_factory, "seed3b", steps=500, seed=3)
    c = run(tmp_path_factory, "seed4", steps=500, seed=4)
    return a, b, c


def test_same_seed_gives_byte_identical_metrics(seeded_runs):
    (_, out_a, sa, _), (_, out_b, sb, _), _ = seeded_runs
    data = (out_a / "metrics.csv").read_bytes()
    assert data == (out_b / "metrics.csv").read_bytes()
    assert data.count(b"\n") == 500 // 10 + 2
    assert (out_a / "policy.npy").read_bytes() == (out_b / "policy.npy").read_bytes()
    assert (out_a / "config.toml").read_bytes() == (out_b / "config.toml").read_bytes()
    for key in ("J", "G", "lambda_mean", "lambda_spread"):
        assert sa[key] == sb[key], key


def test_other_seed_gives_other_metrics(seeded_runs):
    (_, out_a, sa, rows_a), _, (_, out_c, sc, rows_c) = seeded_runs
    assert (out_a / "metrics.csv").read_bytes() != (out_c / "metrics.csv").read_bytes()
    assert sa["J"] != sc["J"]
    # the two runs differ from the first learning rows on, not only in the last bits
    assert lambdas(rows_a[1]) != lambdas(rows_c[1])
    assert json.loads((out_c / "summary.json").read_text())["seed"] == 4


def test_tuned_preset_runs(tmp_path_factory):
    cfg, out, summary, rows = run(tmp_path_factory, "tuned", preset="tuned", steps=500)
    assert cfg.param("features") == "structured"
    assert len(rows) == 51 and int(rows[-1]["round"]) == 500
    assert math.isfinite(summary["J"]) and summary["J"] == float(rows[-1]["J"])
    assert summary["J"] >= summary["lp_bound"]["J_star"] - 1e-9
    assert all(math.isfinite(g) for g in summary["G"])
    policy = np.load(out / "policy.npy")
    assert policy.shape == (N, 10, 10)
    np.testing.assert_allclose(policy.sum(axis=2), 1.0, atol=1e-12)
    assert 0.0 <= summary["lambda_mean"][0] <= cfg.lambda_max


@pytest.fixture(scope="module")
def topology_runs(tmp_path_factory):
    return {topo: run(tmp_path_factory, topo, steps=200, topology=topo)
            for topo in ("ring", "complete", "pairwise")}


@pytest.mark.parametrize("topo", ["ring", "complete", "pairwise"])
def test_topologies_run(topology_runs, topo):
    cfg, out, summary, rows = topology_runs[topo]
    assert cfg.topology == topo
    assert [int(r["round"]) for r in rows] == list(range(0, 201, 10))
    for r in rows:
        assert int(r["live"]) == N
        lam = lambdas(r)
        assert all(0.0 <= x <= cfg.lambda_max for x in lam)
    assert math.isfinite(summary["J"])
    assert summary["live_agents"] == list(range(N))


def test_topologies_shape_the_consensus(topology_runs):
    # complete graph: Xi = 11^T / N, so every critic is the same mean after each round
    _, _, _, rows = topology_runs["complete"]
    for r in rows[1:]:
        assert float(r["critic_disagreement"]) < 1e-12, r["round"]
    for topo in ("ring", "pairwise"):
        _, _, _, rows = topology_runs[topo]
        assert max(float(r["critic_disagreement"]) for r in rows[1:]) > 1e-6, topo
    # the three generators give three different trajectories
    finals = {topo: tuple(lambdas(v[3][-1])) for topo, v in topology_runs.items()}
    assert len(set(finals.values())) == 3


def test_a_restarted_environment_topology_or_recorder_resumes_where_it_stood(tmp_path):
    """Each is replaced mid-run by one resumed from its checkpoint, messages in flight lost
    (the environment twice in a row, the recorder once away for 500 deliveries):
    metrics.csv is the undisturbed run's."""
    from cmarl.loopback_run import LoopbackRun

    cfg = load_config("paper", None, {"steps": 1500, "seed": 9})
    plain = run_loopback(cfg, str(tmp_path / "plain"), quiet=True, figures=False)
    run = LoopbackRun(cfg, str(tmp_path / "restarted"), quiet=True,
                      checkpoints=str(tmp_path / "checkpoints"))
    run.start()
    for at, role, away in ((300, "env", 0), (301, "env", 0), (500, "recorder", 500),
                           (700, "topology", 0), (900, "recorder", 0), (1100, "topology", 0),
                           (1101, "env", 0)):
        run.advance(at)
        run.restart(role, away)
    run.advance()
    summary = run.finish(figures=False)
    assert (tmp_path / "restarted" / "metrics.csv").read_bytes() == \
        (tmp_path / "plain" / "metrics.csv").read_bytes()
    assert summary["events"] == plain["events"] == []
    assert [(r["role"], r["round"]) for r in run.recorder.restarts] == \
        [("env", 300), ("env", 301), ("recorder", 490), ("topology", 696), ("recorder", 890),
         ("topology", 1096), ("env", 1101)]
    # while the recorder was away the environment held its step; the agents sent their
    # reports again to the one that came back, which kept those of rows it had not written
    assert run.recorder.dropped["report of a row already written"] > 0
    # the agents answered the steps sent again, and their first answers were lost or late
    assert run.env.dropped["action of another step"] > 0
    assert {"duplicate action", "invalid message"}.isdisjoint(run.env.dropped)


def test_a_checkpoint_of_another_run_is_refused_with_a_reason(tmp_path):
    from environment.server import EnvironmentServer
    from environment import game_from_config
    from runtime.files import StateFileError, StateLog
    from runtime.keys import Keys
    from runtime.loopback import LoopbackBus, LoopbackTransport
    from topology.service import TopologyService

    cfg = load_config("paper", None, {"steps": 100})
    game, t = game_from_config(cfg), LoopbackTransport(LoopbackBus())
    path = str(tmp_path / "environment.jsonl")
    StateLog(path, EnvironmentServer.KIND).save({"run": "other"})
    with pytest.raises(StateFileError, match="belongs to run 'other'"):
        EnvironmentServer.from_config(cfg, game, t, Keys("mine"), checkpoint=path)
    with open(path, "a") as fh:  # a later record, and a torn one after it: the later one counts
        fh.write('{"kind": "cmarl-environment", "version": 1, "run": "mine", "seed": %d, '
                 '"steps": 100, "k": 7, "s": 99, "rng": {}, "market": [0], "last": null, '
                 '"finished": false}\n{"kind": "cmarl-env' % cfg.seed)
    with pytest.raises(StateFileError, match="impossible step"):
        EnvironmentServer.from_config(cfg, game, t, Keys("mine"), checkpoint=path)
    with open(path, "a") as fh:  # hostile numbers: a reason, not a traceback
        fh.write('\n{"kind": "cmarl-environment", "version": 1, "run": "mine", "seed": %d, '
                 '"steps": 100, "k": 1e999, "s": 1, "rng": {}, "market": [0], "last": null, '
                 '"fresh": [], "finished": false}\n' % cfg.seed)
    with pytest.raises(StateFileError, match="bad fields"):
        EnvironmentServer.from_config(cfg, game, t, Keys("mine"), checkpoint=path)
    (tmp_path / "topology.jsonl").write_text("{not json")
    with pytest.raises(StateFileError, match="not a readable checkpoint"):
        TopologyService.from_config(cfg, t, Keys("mine"), checkpoint=str(tmp_path / "topology.jsonl"))
    with pytest.raises(StateFileError, match="is not a cmarl-topology checkpoint"):
        TopologyService.from_config(cfg, t, Keys("mine"), checkpoint=path)


def test_a_leave_while_the_recorder_is_away_reaches_the_summary(tmp_path):
    """An agent dies while the recorder is down: the environment announces the leave to
    nobody, and again when the recorder's token comes back; the resumed recorder keeps it,
    once, and the events it had already are not taken twice."""
    from cmarl.loopback_run import LoopbackRun

    cfg = load_config("paper", None, {"steps": 800, "seed": 9})
    run = LoopbackRun(cfg, str(tmp_path / "run"), quiet=True,
                      checkpoints=str(tmp_path / "checkpoints"))
    run.start()
    run.advance(300)
    first = next(a for a in run.agents if a.id == 1)
    first.transport.close()  # a leave the recorder hears, in the step it then dies
    first.finished = True
    while not run.recorder.events:
        run.bus.run(max_deliveries=1)
    old = run.recorder
    old.close()
    old.transport.close()  # the recorder dies
    victim = next(a for a in run.agents if a.id == 3)
    victim.transport.close()  # and agent 3 too, while it is away
    victim.finished = True
    run.bus.run(max_deliveries=200)
    assert any(e[1] == 3 and e[2] == "leave" for e in run.env.events)
    run.recorder = run._recorder()
    run.recorder.start()
    run.advance()
    s = run.finish(figures=False)
    assert [(e["agent"], e["event"]) for e in s["events"]] == [(1, "leave"), (3, "leave")]
    assert s["live_agents"] == [0, 2, 4]
