"""Multi-process runs over Zenoh: a SIGKILL, a join, a restart from checkpoint, hostile messages,
killed routers, environments and topologies, each checked against the loopback run where no
membership changed (a fault-free Zenoh run against the golden files: tests/test_golden.py).
Every test waits on ready lines, ticks, events and liveliness, never on sleeps, and ends every
process it started by pid."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest

from runtime.config import load_config
from runtime.keys import Keys
from runtime.messages import VERSION, Action, Event, Gossip, Observation, Report, Tick, Weights
from zhelpers import (FAULT, FAULT_RUN, REPO, Launched, Watcher, kill_until_restarted, lambdas,
                      loopback_metrics, metrics, rows)

pytestmark = [pytest.mark.zenoh, pytest.mark.run]


def test_sigkill_of_an_agent_mid_run(tmp_path):
    steps = 2000
    run = Launched(str(tmp_path / "run"), "--steps", str(steps))
    w = Watcher(run)
    try:
        w.until_round(500)
        delay = w.signal_until_leave(run.pid_of_agent(2), 2, signal.SIGKILL, timeout=10.0)
        assert delay < 2.0, f"dropped after {delay:.2f} s"
    finally:
        w.close()
    assert run.wait() == 0
    s = run.summary()
    assert s["live_agents"] == [0, 1, 3, 4]
    assert [(e["event"], e["agent"]) for e in s["events"]] == [("leave", 2)]
    body = rows(run.out_dir)
    assert int(body[-1]["round"]) == steps and body[-1]["live"] == "4"
    kill_round = s["events"][0]["round"]
    assert 500 <= kill_round < steps
    # the survivors reach consensus again, without agent 2
    final = lambdas(body[-1])
    assert sorted(final) == [0, 1, 3, 4]
    assert max(final.values()) - min(final.values()) < 5e-3
    assert all(r["live"] == "4" for r in body if int(r["round"]) > kill_round + 30)


def test_a_new_agent_joins_a_running_experiment(tmp_path):
    steps = 2000
    run = Launched(str(tmp_path / "run"), "--steps", str(steps), "--agents", "4")
    w = Watcher(run)
    joiner = None
    try:
        w.until_round(300)
        joiner = subprocess.Popen(
            [sys.executable, "-m", "cmarl.cli", "agent", "--connect", run.endpoint,
             "--run", run.run_id], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO)
        w.until_event("join", 4, alive=(joiner, run.proc))
        w.until_round(700)
        status = subprocess.run(
            [sys.executable, "-m", "cmarl.cli", "status", "--connect", run.endpoint,
             "--run", run.run_id], capture_output=True, text=True, timeout=60, cwd=REPO)
        assert status.returncode == 0, status.stderr
        assert "5 agents live: [0, 1, 2, 3, 4]" in status.stdout
        assert status.stdout.count("lambda =") == 5
        assert "join" in status.stdout
    finally:
        w.close()
    assert run.wait() == 0
    out = joiner.communicate(timeout=60)[0].decode()
    assert joiner.returncode == 0, out
    assert "joined with id 4" in out
    s = run.summary()
    assert s["live_agents"] == [0, 1, 2, 3, 4]
    assert [(e["event"], e["agent"]) for e in s["events"]] == [("join", 4)]
    body = rows(run.out_dir)
    assert body[0]["live"] == "4" and body[-1]["live"] == "5"
    final = lambdas(body[-1])
    others = [v for n, v in final.items() if n != 4]
    spread = max(others) - min(others)
    # the joiner started from lambda = 0 and converged to the others' multiplier
    assert min(others) - spread - 1e-3 <= final[4] <= max(others) + spread + 1e-3
    first = next(r for r in body if lambdas(r).get(4) is not None)
    assert abs(lambdas(first)[4] - np.mean(others)) > abs(final[4] - np.mean(others))


@pytest.mark.parametrize("policy", ["linear_softmax", "mlp_softmax"])
def test_an_agent_restarted_with_its_id_resumes_from_its_checkpoint(tmp_path, policy):
    """Killed, its leave seen, restarted with its id: back from its checkpoint (a neural
    policy's parameters as well as the paper's), it rejoins and the multipliers agree again."""
    # the run must outlast two agent start-ups after the kill (the refused one and the one that
    # rejoins): a few seconds each idle, over 20 s each under load (seen), at 100 rounds/s
    steps = 5000
    out = str(tmp_path / "run")
    run = Launched(out, "--steps", str(steps), "--set", "checkpoint_every=200", "--set",
                   f"policy={policy}")
    w = Watcher(run)
    restarted = None
    try:
        w.until_round(600)
        os.kill(run.pid_of_agent(3), signal.SIGKILL)
        w.until_event("leave", 3)
        ckpt = os.path.join(out, "checkpoints", "agent-3.npz")
        with np.load(ckpt) as z:
            saved_round, saved_lam = int(z["round"]), float(z["multiplier"][0])
            assert str(z["policy"]) == policy and np.any(z["theta"] != 0)
        assert 400 <= saved_round <= 800
        if policy == "linear_softmax":  # pointed at its checkpoint under another config: refused
            with open(os.path.join(out, "config.toml")) as fh:
                other = re.sub(r"(?m)^beta0 = .*$", "beta0 = 0.5", fh.read())
            with open(tmp_path / "other.toml", "w") as fh:
                fh.write(other)
            r = subprocess.run(
                [sys.executable, "-m", "cmarl.cli", "agent", "--connect", run.endpoint, "--run",
                 run.run_id, "--id", "3", "--config", str(tmp_path / "other.toml"),
                 "--checkpoint-dir", os.path.join(out, "checkpoints")],
                capture_output=True, text=True, cwd=REPO, timeout=120)
            assert r.returncode == 2, r.stderr
            assert "another learner config (beta0 differ); pass --warm-start" in r.stderr
            assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
        restarted = subprocess.Popen(
            [sys.executable, "-m", "cmarl.cli", "agent", "--connect", run.endpoint, "--run",
             run.run_id, "--id", "3", "--config", os.path.join(out, "config.toml"),
             "--checkpoint-dir", os.path.join(out, "checkpoints")],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO)
        w.until_event("join", 3, alive=(restarted, run.proc))
    finally:
        w.close()
    assert run.wait() == 0
    log = restarted.communicate(timeout=60)[0].decode()
    # it came back with the state it had saved, not lambda_init = 0
    assert f"resumes from its checkpoint of round {saved_round} (lambda = {saved_lam!r})" in log
    assert saved_lam > 0.1
    s = run.summary()
    assert s["live_agents"] == [0, 1, 2, 3, 4]
    assert [(e["event"], e["agent"]) for e in s["events"]] == [("leave", 3), ("join", 3)]
    body = rows(out)
    assert body[-1]["live"] == "5"
    final = lambdas(body[-1])
    assert max(final.values()) - min(final.values()) < 5e-3


def _hostile_burst(t, keys: Keys, r: int, rng) -> int:
    """Bad messages on every key the run uses. Returns how many were sent."""
    vec = np.arange(4, dtype=float)
    nan = np.array([np.nan, 1.0])
    good = {
        "obs": Observation(r + 500, 0, (0, 1), (0, 0), 1, 0.0, np.zeros(1)).encode(),
        # 7: not a neighbour
        "gossip": Gossip(r + 1, 7, 0, np.zeros(20), np.zeros(1), np.zeros(1)).encode(),
        "old_gossip": Gossip(1, 1, 0, np.zeros(20), np.zeros(1), np.zeros(1)).encode(),  # past round
        "shape_gossip": Gossip(r + 1, 1, 0, vec, vec, vec).encode(),  # wrong shapes
        "weights_other": Weights(1, r + 100, ((1,),), (np.ones(1),)).encode(),
        "old_action": Action(1, 0, 3).encode(),
        "action_bad_value": Action(r, 0, 99).encode(),
        "old_tick": Tick(1, (0,)).encode(),
        # well-formed but implausible: far past the run's last step, or than ticks can skip
        "far_tick": Tick(2**53 - 1, ()).encode(),
        "skipping_tick": Tick(r + 100, (0, 1, 2, 3, 4)).encode(),
        "ghost_tick": Tick(r + 1, (0, 1, 2, 3, 4, 1000)).encode(),
        "far_first_obs": Observation(2**53 - 2, 0, None, None, 0, None, None).encode(),
        "replayed_first_obs": Observation(1, 0, None, None, 0, None, None).encode(),
        "event_stranger": Event(r, 1000, "join", "x" * 4000).encode(),
        "far_event": Event(2**53 - 1, 0, "leave", "forged").encode(),
        "report_stranger": Report(r, 9, np.zeros(1), np.zeros(20), None, 10, 10).encode(),
    }
    nan_gossip = msgpack.packb([VERSION, "gossip", r + 1, 1, 0, np.zeros(20).tobytes(),
                                nan.tobytes(), nan.tobytes()])
    wrong_version = msgpack.packb([99, "action", r, 0, 1])
    junk = [rng.bytes(int(n)) for n in rng.integers(0, 300, 20)] + [b"", wrong_version, nan_gossip,
                                                                     msgpack.packb({"a": 1})]
    targets = {
        keys.obs(0): [good["obs"], good["gossip"], good["far_first_obs"],
                      good["replayed_first_obs"]],
        keys.gossip(0, 1): [good["old_gossip"], good["shape_gossip"], nan_gossip],
        keys.gossip(0, 7): [good["gossip"]],
        keys.weights(0): [good["weights_other"]],
        keys.action(0): [good["old_action"], good["action_bad_value"]],
        keys.tick: [good["old_tick"], good["far_tick"], good["skipping_tick"],
                    good["ghost_tick"]],
        keys.report(9): [good["report_stranger"]],
        keys.event: [good["event_stranger"], good["far_event"]],
        keys.stop: [],
    }
    sent = 0
    for key, specific in targets.items():
        for payload in specific + junk:
            t.put(key, payload)
            sent += 1
    for payload in junk:
        try:
            t.query(keys.join, payload, timeout=2.0)  # answered with a refusal, not a crash
        except Exception:
            pass
    return sent


@pytest.mark.twin("paper", steps=1200, seed=5)
def test_hostile_messages_leave_the_run_unharmed(tmp_path):
    steps, seed = 1200, 5
    run = Launched(str(tmp_path / "run"), "--steps", str(steps), "--seed", str(seed))
    w = Watcher(run)
    try:
        rng = np.random.default_rng(0)
        for r in (200, 500, 800):
            w.until_round(r)
            assert _hostile_burst(w.t, w.keys, w.round, rng) > 100
    finally:
        w.close()
    assert run.wait() == 0
    s = run.summary()
    assert s["live_agents"] == [0, 1, 2, 3, 4] and s["events"] == []
    # nothing of it reached the learning: the trajectory is the fault-free one, bit for bit
    cfg = load_config(None, tmp_path / "run" / "config.toml", {})
    assert (cfg.steps, cfg.seed) == (steps, seed)
    assert metrics(run.out_dir) == loopback_metrics(run.out_dir, tmp_path / "loop")
    logs = "".join(open(os.path.join(run.out_dir, "logs", f)).read()
                   for f in os.listdir(os.path.join(run.out_dir, "logs")))
    assert "Traceback" not in logs
    assert "dropped a message" in logs


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_launcher_stops_every_child_on_a_signal(tmp_path, sig):
    run = Launched(str(tmp_path / "run"), "--steps", "1000000")
    w = Watcher(run)
    try:
        w.until_round(100)
    finally:
        w.close()
    pids = [p["pid"] for p in run.processes()]
    assert len(pids) == 8
    for pid in pids:  # whom they must not outlive
        with open(f"/proc/{pid}/environ", "rb") as fh:
            assert f"CMARL_PARENT_PID={run.proc.pid}".encode() in fh.read().split(b"\0")
    run.proc.send_signal(sig)
    code = run.proc.wait(timeout=60)
    assert code == 130, code
    err = run.proc.stderr.read().decode(errors="replace")
    # no orphans: every child of the run is gone (reaped by the launcher, so no zombie either)
    alive = [pid for pid in pids if run.owns(pid)]
    assert alive == []
    run.stop()
    # what the rows so far say, marked as not the run's end
    s = run.summary()
    body = rows(run.out_dir)
    assert s["completed"] is False and s["interrupted"] == sig.name
    assert s["round_reached"] == int(body[-1]["round"]) >= 100
    assert s["metrics_rows"] == len(body) == s["round_reached"] // 10 + 1
    evaluated = [int(r["round"]) for r in body if r["J"] != ""]
    assert s["evaluated_at"] == evaluated[-1] and s["J"] == float(
        next(r["J"] for r in body if int(r["round"]) == evaluated[-1]))
    assert s["steps"] == 1000000 and s["live_agents"] == [0, 1, 2, 3, 4]
    assert f"stopped by {sig.name} at round {s['round_reached']}" in err, err


def test_a_frozen_agent_is_dropped_after_its_lease_and_ends_when_resumed(tmp_path):
    """SIGSTOP: the process lives but its session falls silent; the 2 s lease ends it. Resumed,
    its token comes back and the environment admits it anew: it ends itself (its round is
    stale) rather than linger out of the market."""
    steps = 2000
    run = Launched(str(tmp_path / "run"), "--steps", str(steps))
    w = Watcher(run)
    pid = run.pid_of_agent(1)
    try:
        w.until_round(500)
        delay = w.signal_until_leave(pid, 1, signal.SIGSTOP, timeout=20.0)
        # the lease (2 s) plus the time its expiry takes to spread
        assert delay < 5.0, f"dropped after {delay:.2f} s"
        os.kill(pid, signal.SIGCONT)
        deadline = time.monotonic() + 60
        while _running(pid):
            assert time.monotonic() < deadline, "the resumed agent did not end"
            w.t.pump(0.05)
    finally:
        w.close()
        if _running(pid) and run.owns(pid):
            os.kill(pid, signal.SIGKILL)
    assert run.wait() == 0, run.stderr_text
    s = run.summary()
    assert s["live_agents"] == [0, 2, 3, 4]
    assert int(rows(run.out_dir)[-1]["round"]) == steps
    log = open(os.path.join(run.out_dir, "logs", "agent-1.log")).read()
    assert "readmitted at step" in log and "resumes from its checkpoint" in log


def test_a_diverging_zenoh_run_fails_fast_with_the_agents_reason(tmp_path):
    r = subprocess.run([sys.executable, "-m", "cmarl.cli", "run", "--preset", "paper", "--steps",
                        "300", "--set", "alpha0=1e300", "--quiet", "--out", str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    assert "every agent process failed" in r.stderr and "the learning diverged" in r.stderr


def test_a_quiet_run_prints_nothing_and_print_ready_prints_only_the_ready_line(tmp_path):
    base = [sys.executable, "-m", "cmarl.cli", "run", "--preset", "paper", "--steps", "200",
            "--quiet", "--no-figures"]
    quiet = subprocess.run([*base, "--out", str(tmp_path / "a")], capture_output=True,
                           text=True, timeout=120, cwd=REPO)
    assert quiet.returncode == 0 and quiet.stdout == "", quiet.stdout + quiet.stderr
    ready = subprocess.run([*base, "--print-ready", "--out", str(tmp_path / "b")],
                           capture_output=True, text=True, timeout=120, cwd=REPO)
    assert ready.returncode == 0, ready.stderr
    (line,) = ready.stdout.splitlines()
    assert re.fullmatch(r"cmarl: ready endpoint=tcp/127\.0\.0\.1:\d+ run=\S+ dir=\S+", line), line


def test_a_first_agent_failure_before_ready_waits_for_the_others_to_follow(tmp_path):
    """Agents that share a bad config fail within moments of each other; before the run is
    ready the launcher took the first exit for the news and named one agent. It now waits a
    bounded time for the others, and names a lone failure as such."""
    from cmarl.launcher import _all_failed, _every_agent_failed
    os.makedirs(tmp_path / "logs")
    (tmp_path / "logs" / "agent-0.log").write_text("cmarl agent: the learning diverged\n")

    def start() -> dict:  # an agent that fails (exit 1) when its stdin is closed
        code = "import sys; sys.stdin.read(); sys.exit(1)"
        return {"agent": len(procs), "proc": subprocess.Popen([sys.executable, "-c", code],
                                                              stdin=subprocess.PIPE)}

    def fail(p: dict) -> None:
        p["proc"].stdin.close()

    procs: list[dict] = []
    procs.append(start())
    procs.append(start())
    fail(procs[0])
    procs[0]["proc"].wait()
    assert not _all_failed(procs)  # the second is still running
    fail(procs[1])  # it follows: the bounded wait sees it
    assert _all_failed(procs, within=30)
    assert _every_agent_failed(procs, str(tmp_path)).startswith(
        "every agent process failed; agent-0 exited with code 1: cmarl agent: the learning")
    procs.append(start())  # one that goes on: the wait is bounded, and says no
    try:
        t0 = time.monotonic()
        assert not _all_failed(procs, within=0.3)
        assert time.monotonic() - t0 < 10
    finally:
        procs[-1]["proc"].kill()
        procs[-1]["proc"].wait()
        procs[-1]["proc"].stdin.close()
    procs[-1]["proc"] = subprocess.Popen([sys.executable, "-c", "pass"])  # exit 0: not failed
    procs[-1]["proc"].wait()
    assert not _all_failed(procs, within=30)


def test_a_launcher_paused_near_the_end_still_completes_the_run(tmp_path):
    """The environment may finish and exit while the launcher still has reports to read: that
    exit is not a failure (it was taken for one: exit 1, no summary). The launcher is paused,
    then resumed just before the last step with a backlog of rows to evaluate. (The original
    race needs the backlog to run dry at the wrong moment; this does not force it every time.)"""
    steps, lease_s = 1200, 30
    # the pause below cuts no link: it ends before half the lease, at the latest (560 rounds
    # took 2 s here on a fast day and 9 s on a slow one); nothing is lost, only late
    run = Launched(str(tmp_path / "run"), "--steps", str(steps), "--eval-every", "10",
                   "--set", f"lease_ms={lease_s * 1000}")
    w = Watcher(run)
    try:
        w.until_round(steps - 600)
        os.kill(run.proc.pid, signal.SIGSTOP)  # the launcher: it reads nothing meanwhile
        try:
            resume_by = time.monotonic() + lease_s / 2
            while w.round < steps - 40 and time.monotonic() < resume_by:
                w.t.pump(0.05)
        finally:
            os.kill(run.proc.pid, signal.SIGCONT)
    finally:
        w.close()
    assert run.wait() == 0, run.stderr_text
    assert run.summary()["live_agents"] == [0, 1, 2, 3, 4]
    assert int(rows(run.out_dir)[-1]["round"]) == steps


def _running(pid: int) -> bool:
    """Alive and not a zombie (our children are reaped by init once their parent is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.twin("paper", **FAULT)
def test_a_killed_router_is_restarted_and_the_run_does_not_notice(tmp_path):
    """The roles are peers: they go on without their router, byte-identically, and the
    launcher starts it again on its endpoint, where a joiner then finds the run."""
    steps = FAULT["steps"]
    out = str(tmp_path / "run")
    run = Launched(out, *FAULT_RUN)
    w = Watcher(run)
    joiner = None
    try:
        w.until_round(500)
        kill_until_restarted(run, w, "router")
        w.until_round(1100)
        joiner = subprocess.Popen(
            [sys.executable, "-m", "cmarl.cli", "agent", "--connect", run.endpoint,
             "--run", run.run_id], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO)
        w.until_event("join", 5, alive=(joiner, run.proc))
        status = subprocess.run(
            [sys.executable, "-m", "cmarl.cli", "status", "--connect", run.endpoint,
             "--run", run.run_id], capture_output=True, text=True, timeout=60, cwd=REPO)
        assert "restart: round" in status.stdout and "the router" in status.stdout, status
    finally:
        w.close()
    assert run.wait() == 0, run.stderr_text
    joiner.communicate(timeout=60)
    s = run.summary()
    (restart,) = s["restarts"]
    assert restart["role"] == "router" and 400 <= restart["round"] < 1100  # rows lag ticks
    assert restart["reason"] == "exited with code -9"
    assert [(e["event"], e["agent"]) for e in s["events"]] == [("join", 5)]
    # the joiner changes the rows from its admission by the environment, or from the first
    # round of weights that list it (sent ahead, at its grant), whichever comes first: until
    # then, every row is the loopback run's: the router's loss changed nothing
    log = (tmp_path / "run" / "logs" / "topology.log").read_text()
    join_round = min(s["events"][0]["round"], int(
        re.search(r"agent 5 joins: in the weights from round (\d+)", log)[1]))
    ours = metrics(out).decode().splitlines()
    theirs = loopback_metrics(out, tmp_path / "loop").decode().splitlines()
    before = [i for i, line in enumerate(theirs[1:], 1)
              if int(line.split(",", 1)[0]) < join_round]
    assert len(before) > 100 and [ours[i] for i in before] == [theirs[i] for i in before]
    assert len(ours) == len(theirs) == steps // 10 + 2


@pytest.mark.twin("paper", **FAULT)
def test_a_killed_environment_and_topology_resume_and_the_run_is_unchanged(tmp_path):
    """Each resumes from its checkpoint: the environment sends its step again, the agents
    answer with the actions they had drawn, the topology draws the same matrices; with no
    change of membership metrics.csv is byte for byte the loopback run's."""
    out = str(tmp_path / "run")
    run = Launched(out, *FAULT_RUN)
    w = Watcher(run)
    try:
        for role, at in (("env", 500), ("topology", 1200)):
            w.until_round(at)
            kill_until_restarted(run, w, role)
    finally:
        w.close()
    assert run.wait() == 0, run.stderr_text
    s = run.summary()
    assert [(r["role"], r["reason"]) for r in s["restarts"]] == \
        [("env", "exited with code -9"), ("topology", "exited with code -9")]
    assert s["events"] == []  # nobody left: the agents waited for the environment
    logs = tmp_path / "run" / "logs"
    assert "resumes at step" in (logs / "env.log").read_text()
    assert "resumes from" in (logs / "topology.log").read_text()
    assert metrics(out) == loopback_metrics(out, tmp_path / "loop")


@pytest.mark.twin("paper", **FAULT)
@pytest.mark.parametrize("routers", [1, 2], ids=["one-router", "two-meshed"])
def test_a_client_mode_run_loses_its_router_and_the_run_is_unchanged(tmp_path, routers):
    """In client mode every message and every liveliness token goes through a router. Killed,
    one router is restarted on its endpoint and the roles reconnect; of two meshed ones, the
    roles of the dead one fail over to the other. Within token_grace nobody counts as gone,
    whatever was lost on the way is sent again, and metrics.csv is the loopback run's."""
    out = str(tmp_path / "run")
    run = Launched(out, *FAULT_RUN, "--routers", str(routers),
                   env={"CMARL_ZENOH_MODE": "client"})
    name = "router" if routers == 1 else "router-0"  # router-0: the environment's and ours
    w = Watcher(run)
    try:
        w.until_round(600)
        kill_until_restarted(run, w, name)
    finally:
        w.close()
    assert run.wait() == 0, run.stderr_text
    s = run.summary()
    assert [(r["role"], r["reason"]) for r in s["restarts"]] == [(name, "exited with code -9")]
    assert s["events"] == []  # the tokens came back within the grace: nobody left
    assert metrics(out) == loopback_metrics(out, tmp_path / "loop")


@pytest.mark.twin("paper", steps=800, seed=3, policy="mlp_softmax")
def test_a_neural_policy_run_is_the_same_on_every_engine(tmp_path):
    """`--set policy=mlp_softmax` over Zenoh, every role its own process: the loopback run's
    bytes, and the fast path's."""
    from lab.fast import run_fast

    run = Launched(str(tmp_path / "run"), "--steps", "800", "--seed", "3", "--set",
                   "policy=mlp_softmax")
    assert run.wait() == 0, run.stderr_text[-2000:]
    assert run.summary()["dropped_messages"] == 0
    assert metrics(run.out_dir) == loopback_metrics(run.out_dir, tmp_path / "loop")
    cfg = load_config(None, os.path.join(run.out_dir, "config.toml"), {})
    assert cfg.policy == "mlp_softmax"
    run_fast(cfg, str(tmp_path / "fast"), figures=False)
    assert metrics(str(tmp_path / "fast")) == metrics(run.out_dir)


# a wireless market small enough for a quick LP: 3 users, the inner AP strong, both bounds bind
WIRELESS_3 = {"agents": 3, "steps": 800, "seed": 4, "game.q": [0.4, 0.9], "game.b": [0.5, 0.12]}


@pytest.mark.twin("wireless-tuned", **WIRELESS_3)
def test_a_wireless_run_with_two_constraints_is_the_same_on_every_engine(tmp_path):
    """`--set game=wireless` over Zenoh, every role its own process: the loopback run's bytes,
    a multiplier per agent and constraint, both constraints' G, the LP's two multipliers; and
    the fast path the same numbers to 1e-9."""
    from lab.fast import run_fast

    run = Launched(str(tmp_path / "run"), "--set", "game=wireless", "--agents", "3", "--steps",
                   "800", "--seed", "4", "--set", "game.q=[0.4, 0.9]", "--set",
                   "game.b=[0.5, 0.12]", "--preset", "wireless-tuned")
    assert run.wait() == 0, run.stderr_text[-2000:]
    s = run.summary()
    assert s["game"] == "wireless" and s["evaluation"] == "exact"
    assert s["live_agents"] == [0, 1, 2] and s["dropped_messages"] == 0
    assert len(s["G"]) == len(s["b"]) == len(s["lambda_mean"]) == 2
    np.testing.assert_allclose(s["lp_bound"]["lambda_star"], [0.9, 1.25], atol=1e-6)
    header = set(rows(run.out_dir)[0])
    assert {"lambda_0_0", "lambda_0_1", "lambda_2_1", "G_0", "G_1"} <= header
    assert metrics(run.out_dir) == loopback_metrics(run.out_dir, tmp_path / "loop")
    cfg = load_config(None, os.path.join(run.out_dir, "config.toml"), {})
    run_fast(cfg, str(tmp_path / "fast"), figures=False)
    fast, loop = rows(str(tmp_path / "fast")), rows(run.out_dir)
    assert len(fast) == len(loop) == 800 // cfg.log_every + 1
    for f, z in zip(fast, loop):
        assert f.keys() == z.keys()
        assert all(f[k] == z[k] == "" or abs(float(f[k]) - float(z[k])) <= 1e-9 for k in f)


RESUMED = {"steps": 6000, "seed": 5}


def _children_gone(run: Launched, pids, timeout: float = 60.0) -> None:
    """Children whose launcher was SIGKILLed end themselves when they see another parent: wait
    for each one's exit (a pidfd becomes readable when its process ends), bounded."""
    import select

    deadline = time.monotonic() + timeout
    for pid in pids:
        if not run.owns(pid):
            continue
        try:
            fd = os.pidfd_open(pid)
        except ProcessLookupError:
            continue
        try:
            ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        finally:
            os.close(fd)
        assert ready or not run.owns(pid), f"child {pid} outlived its launcher"


@pytest.mark.twin("paper", **RESUMED)
def test_a_run_resumed_after_sigkill_sigint_and_the_loss_of_every_process_is_unchanged(tmp_path):
    """`cmarl run --resume DIR`, three times in one 6000-round run: after a SIGKILL of the
    launcher near round 1500, a SIGINT near 3000, and a SIGKILL of the launcher and every child
    at once near 4500. Each resume goes back to the last resume point (every 1000 rounds) and
    on; metrics.csv ends byte for byte the loopback run's, every row once."""
    out = str(tmp_path / "run")
    run = Launched(out, *(a for k, v in RESUMED.items() for a in (f"--{k}", str(v))))
    for at, how in ((1500, "launcher"), (3000, "SIGINT"), (4500, "all")):
        w = Watcher(run)
        try:
            w.until_round(at)
        finally:
            w.close()
        children = [p["pid"] for p in run.processes()]
        if how == "SIGINT":
            run.proc.send_signal(signal.SIGINT)
            assert run.proc.wait(timeout=60) == 130
            err = run.proc.stderr.read().decode(errors="replace")
            assert re.search(rf"continue it from round [23]000 with: cmarl run --resume {out}",
                             err), err
            assert run.summary()["completed"] is False
        else:
            for pid in [run.proc.pid] + (children if how == "all" else []):
                os.kill(pid, signal.SIGKILL)
            run.proc.wait(timeout=60)
        _children_gone(run, children)
        run.stop()
        run = Launched(out, resume=True)
    assert run.wait() == 0, run.stderr_text
    s = run.summary()
    assert s["completed"] is True
    resumes = [r for r in s["restarts"] if r["role"] == "run"]
    # a SIGINT stops the agents where they are: near 3000, they may not all have committed it
    assert [r["round"] for r in resumes] in ([1000, 2000, 4000], [1000, 3000, 4000]), resumes
    assert metrics(out) == loopback_metrics(out, tmp_path / "loop")
