"""Role processes on their own, without a whole run: a missing peer, a role that cannot start,
a reused run directory, signals while connecting, a malformed status document, a launcher gone
before its children looked, a router told to exit. They start a router and a process or two, so
they run beside the in-process tests rather than in the runs' one-at-a-time group."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from runtime.config import load_config
from runtime.keys import Keys
from zhelpers import REPO, free_endpoint, pump_until, zenoh_transport

pytestmark = pytest.mark.zenoh


def test_a_run_directory_with_checkpoints_is_not_reused(tmp_path):
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "agent-0.npz").write_bytes(b"an earlier run's")
    r = subprocess.run([sys.executable, "-m", "cmarl.cli", "run", "--transport", "zenoh",
                        "--steps", "500", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "checkpoints of an earlier run" in err[0]
    assert not (out / "processes.json").exists()  # refused before any process started


def test_a_recorder_started_alone_refuses_a_lambda_max_below_the_games_need(tmp_path):
    """The recorder of a compose run checks lambda_max against the LP as `cmarl run` does:
    one line, exit 2, before it connects anywhere."""
    cfg = tmp_path / "run.toml"
    cfg.write_text(load_config("paper", None, {"lambda_max": 5.0}).as_toml())
    r = subprocess.run([sys.executable, "-m", "cmarl.cli", "recorder", "--connect",
                        free_endpoint(), "--run", "r", "--config", str(cfg), "--out",
                        str(tmp_path / "out")], capture_output=True, text=True, timeout=120,
                       cwd=REPO)
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "lambda_max=5.0 is not well above" in err[0], r.stderr


def test_a_role_that_cannot_start_fails_the_run_cleanly(tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, CMARL_ZENOH_CONFIG=str(tmp_path / "missing.json5"))
    r = subprocess.run([sys.executable, "-m", "cmarl.cli", "run", "--transport", "zenoh",
                        "--steps", "500", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, timeout=120, cwd=REPO, env=env)
    assert r.returncode == 1
    err = r.stderr.strip().splitlines()
    # the first role to die is named, or every agent when all of them failed alike
    assert len(err) == 1 and ("process exited with code" in err[0]
                              or "every agent process failed" in err[0]), r.stderr
    assert "Traceback" not in r.stderr
    logs = "".join(f.read_text() for f in (out / "logs").iterdir())
    assert "cannot load Zenoh config" in logs
    with open(out / "processes.json") as fh:
        pids = [p["pid"] for p in json.load(fh)]
    for pid in pids:  # every child ended and reaped
        assert not os.path.exists(f"/proc/{pid}") or \
            str(out).encode() not in open(f"/proc/{pid}/cmdline", "rb").read()


def test_an_agent_without_an_environment_gives_up_with_an_error(tmp_path):
    """A missing peer is an error with an exit code, not a silent wait: router and topology
    service up, no environment."""
    from cmarl.launcher import start_router, stop_process

    cfg = tmp_path / "config.toml"
    cfg.write_text(load_config("paper", None, {}).as_toml())
    endpoint = free_endpoint()
    keys = Keys("noenv")
    router = start_router(endpoint)
    procs = []
    t = None
    try:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "cmarl.cli", "topology", "--connect", endpoint, "--run",
             keys.run_id, "--config", str(cfg)], cwd=REPO, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL))
        t = zenoh_transport(endpoint)
        up = set()
        t.watch_liveliness(keys.alive_role("topology"), lambda key, alive: up.add(alive))
        pump_until(t, lambda: True in up, 60.0, "the topology service's token")
        agent = subprocess.Popen(
            [sys.executable, "-m", "cmarl.cli", "agent", "--connect", endpoint, "--run",
             keys.run_id, "--config", str(cfg), "--connect-timeout", "3"], cwd=REPO,
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs.append(agent)
        _, err = agent.communicate(timeout=90)
        assert agent.returncode == 1, err
        assert "no environment of run 'noenv' within 3 s; giving up" in err
        assert "Traceback" not in err
    finally:
        if t is not None:
            t.close()
        for p in procs:
            stop_process(p)
        stop_process(router)


def test_a_signal_ends_an_agent_that_is_still_connecting():
    """Start-up retries (no router answers) give up on SIGTERM at once, with exit code 130."""
    import socket

    with socket.socket() as mute:  # a listener that never speaks Zenoh: the agent keeps trying
        mute.bind(("127.0.0.1", 0))
        mute.listen()
        mute.settimeout(60)
        proc = subprocess.Popen([sys.executable, "-m", "cmarl.cli", "agent", "--connect",
                                 f"tcp/127.0.0.1:{mute.getsockname()[1]}", "--run", "nobody",
                                 "--connect-timeout", "60"],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True)
        try:
            conn, _ = mute.accept()  # it connects after its signal handlers are in place
            conn.close()
            sent = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=30)
            assert proc.returncode == 130, err
            assert time.monotonic() - sent < 5.0
            assert "Traceback" not in err and "interrupted" in err
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.mark.parametrize("body", ["not json", "[1, 2]", '{"run": "x"}',
                                  '{"run": "x", "round": 1, "steps": 2, "live_agents": [0], '
                                  '"multipliers": {"a": [1]}}'])
def test_status_of_a_malformed_status_document_is_a_clear_error(body):
    from cmarl.launcher import start_router, stop_process
    from runtime.messages import Document

    endpoint = free_endpoint()
    keys = Keys("fake")
    router = start_router(endpoint)
    t = proc = None
    try:
        t = zenoh_transport(endpoint)
        asked = []

        def answer(_request):
            asked.append(1)
            return Document("status", body).encode()

        t.serve(keys.status, answer)
        proc = subprocess.Popen([sys.executable, "-m", "cmarl.cli", "status", "--connect",
                                 endpoint, "--run", keys.run_id, "--connect-timeout", "20"],
                                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        pump_until(t, lambda: proc.poll() is not None, 60.0, "cmarl status to end")
        out, err = proc.communicate()
        assert asked, "the status query reached the fake recorder"
        assert proc.returncode == 1, (out, err)
        assert "Traceback" not in err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "is not a status document" in lines[0], err
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        if t is not None:
            t.close()
        stop_process(router)


def _reaped_pid() -> int:
    """The pid of a process that has exited (a launcher that died before a child looked)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.mark.parametrize("role", ["router", "agent"])
def test_a_child_whose_launcher_died_before_it_looked_ends_itself(role):
    """Regression: a child read its parent's pid only once in its loop; if `cmarl run` was
    SIGKILLed during start-up it had been re-parented already, and ran on for good. Told the
    launcher's pid (CMARL_PARENT_PID, here one that has exited), it ends: the router from its
    loop, an agent from its connection retries (exit 130, long before its 60 s timeout)."""
    endpoint = free_endpoint()
    argv = {"router": ["router", "--listen", endpoint],
            "agent": ["agent", "--connect", endpoint, "--run", "orphan", "--connect-timeout",
                      "60"]}[role]
    env = dict(os.environ, CMARL_PARENT_PID=str(_reaped_pid()))
    proc = subprocess.Popen([sys.executable, "-m", "cmarl.cli", *argv], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == (0 if role == "router" else 130), out
        assert "Traceback" not in out
        if role == "router":
            assert "ready" in out  # it started, then saw that its launcher was gone
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_router_told_to_exits_on_its_runs_stop_and_ignores_junk():
    from runtime.messages import Stop

    endpoint = free_endpoint()
    router = subprocess.Popen([sys.executable, "-m", "cmarl.cli", "router", "--listen", endpoint,
                               "--run", "r1", "--exit-on-stop"], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, cwd=REPO)
    t = None
    try:
        assert "ready" in router.stdout.readline().decode()
        t = zenoh_transport(endpoint)
        keys = Keys("r1")
        assert t.await_subscribers([keys.stop], 20.0) == []  # the router's own subscriber
        t.put(keys.stop, b"junk")  # not a Stop: ignored
        t.put(Keys("r2").stop, Stop("another run").encode())
        assert router.poll() is None
        t.put(keys.stop, Stop("run complete").encode())
        assert router.wait(timeout=20) == 0
    finally:
        if t is not None:
            t.close()
        if router.poll() is None:
            router.kill()
            router.wait()
        router.stdout.close()
