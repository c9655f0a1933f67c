"""Secure runs (`cmarl run --secure`): strangers are refused, an identity reaches only its own
keys, a bad password or certificate is a clear error, and kill, join and restart still work.
Every test waits on ready lines, ticks and events, never on sleeps, and ends every process it
started by pid."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from cmarl.secure import acl, create
from runtime.keys import Keys
from runtime.messages import Gossip, Stop
from runtime.secure import load_identity
from runtime.transport import TransportError
from runtime.zenoh_transport import ZenohTransport, make_config
from zhelpers import (FAULT, FAULT_RUN, REPO, Launched, Watcher, kill_until_restarted, lambdas,
                      loopback_metrics, metrics, pump_until, rows, zenoh_transport)

pytestmark = pytest.mark.zenoh


def copy_identity(src: str, dst: str, **changes) -> str:
    shutil.copytree(src, dst)
    path = os.path.join(dst, "identity.json")
    doc = json.loads(open(path).read())
    doc.update(changes)
    with open(path, "w") as fh:
        json.dump(doc, fh)
    os.chmod(path, 0o600)
    return dst


def agent_cmd(run, identity: str, *extra: str) -> list[str]:
    """`cmarl agent` on ``run`` (a Launched run or a SecureRouter) as ``identity``."""
    return [sys.executable, "-m", "cmarl.cli", "agent", "--connect", run.endpoint, "--run",
            run.run_id, "--identity", identity, "--config",
            os.path.join(run.out_dir, "config.toml"), *extra]


@pytest.mark.run
@pytest.mark.twin("paper", **FAULT)
def test_a_secure_run_keeps_strangers_out_and_stays_byte_identical(tmp_path):
    steps = FAULT["steps"]  # its loopback twin is the fault tests' (zhelpers.FAULT)
    out = str(tmp_path / "run")
    run = Launched(out, "--secure", *FAULT_RUN)
    ids = os.path.join(out, "secure")
    agents = os.path.join(ids, "agents")
    keys = Keys(run.run_id)
    w = Watcher(run, identity=os.path.join(ids, "observer"))
    stranger = writer = None
    try:
        w.until_round(300)
        # agent 3's identity, held by a stranger beside the real agent 3: one session reads,
        # another writes (a session delivers its own puts to its own subscribers directly).
        # Strangers with no credentials at all: the test after this one, whose run does not
        # end while its logins are refused (each takes three attempts of 1 s).
        stranger = zenoh_transport(run.endpoint, identity=os.path.join(agents, "agent-3"))
        writer = zenoh_transport(run.endpoint, identity=os.path.join(agents, "agent-3"))
        seen = {"agent0": [], "all": [], "own": []}

        def count(name):
            def on(key, payload):
                seen[name].append(key)
            return on

        stranger.subscribe(keys.agent_inbox(0), count("agent0"))
        stranger.subscribe(f"{keys.prefix}/**", count("all"))
        stranger.subscribe(keys.obs(3), count("own"))
        r = w.round
        for k in range(r + 1, r + 200):
            forged = Gossip(k, 2, 0, np.full(20, 5.0), np.full(1, 20.0), np.zeros(1))
            writer.put(keys.gossip(0, 2), forged.encode())
        writer.put(keys.stop, Stop("a stranger").encode())
        # its own observations still arrive: the session is live, and sees only what is its own
        w.until_round(r + 300)
        assert w.round < steps, "the run ended before the stranger's puts could matter"
        pump_until(stranger, lambda: seen["own"], 60.0, "agent 3's own observations")
    finally:
        w.close()
        for t in (stranger, writer):
            if t is not None:
                t.close()
    assert run.wait() == 0, run.stderr_text
    assert seen["agent0"] == []
    # the subscription to the whole run was refused: at most it shares what the permitted one
    # brought into the session, agent 3's own observations
    assert set(seen["all"]) <= {keys.obs(3)}, set(seen["all"])
    assert metrics(out) == loopback_metrics(out, tmp_path / "loop")
    s = run.summary()
    assert s["secure"] is True and s["live_agents"] == [0, 1, 2, 3, 4] and s["events"] == []


class SecureRouter:
    """A secure run's credentials and its router alone, as `cmarl run --secure` makes them: who
    may log in is the router's to decide, so refusals need no run behind it. Ended by pid."""

    def __init__(self, tmp_path):
        from cmarl.launcher import free_port, start_router
        from runtime.config import load_config

        self.run_id = "refusals"
        self.out_dir = str(tmp_path / "run")
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        os.makedirs(self.out_dir)
        with open(os.path.join(self.out_dir, "config.toml"), "w") as fh:
            fh.write(load_config("paper", None, {}).as_toml())
        self.ids = os.path.join(self.out_dir, "secure")
        zenoh_config = create(self.ids, self.run_id, 6, listen=[self.endpoint])
        self.proc = start_router(self.endpoint, zenoh_config=zenoh_config)

    def stop(self):
        from cmarl.launcher import stop_process

        stop_process(self.proc, grace=10.0)


def test_no_credentials_a_wrong_password_or_an_untrusted_certificate_are_refused(tmp_path):
    run = SecureRouter(tmp_path)
    ids = run.ids
    agents = os.path.join(ids, "agents")
    try:
        # no credentials: a plain peer, and a TLS client that trusts the run's CA
        with pytest.raises(TransportError, match="refused this session"):
            ZenohTransport.open(make_config("peer", [run.endpoint.replace("tls/", "tcp/")],
                                            ["tcp/127.0.0.1:0"]), retry_for=10.0,
                                endpoint=run.endpoint)
        bare = make_config("client", [run.endpoint], [])
        bare.insert_json5("transport/link/tls/root_ca_certificate",
                          json.dumps(os.path.join(ids, "ca.pem")))
        started = time.monotonic()
        with pytest.raises(TransportError, match="refused this session"):
            ZenohTransport.open(bare, retry_for=10.0, endpoint=run.endpoint)
        assert time.monotonic() - started < 5.0
        # the run's own observer identity gets in: the refusals above are the credentials'
        zenoh_transport(run.endpoint, identity=os.path.join(ids, "observer")).close()
        # a wrong password, a certificate of another CA: `cmarl agent` says so in one line
        wrong_password = copy_identity(os.path.join(agents, "agent-5"),
                                       str(tmp_path / "pw"), password="not-the-password")
        foreign = str(tmp_path / "foreign")
        create(foreign, run.run_id, 6)  # another CA: a certificate this router does not trust
        untrusted = copy_identity(os.path.join(agents, "agent-5"), str(tmp_path / "cert"))
        for name in ("key.pem", "cert.pem"):
            shutil.copy(os.path.join(foreign, "agents", "agent-5", name),
                        os.path.join(untrusted, name))
        for identity in (wrong_password, untrusted):
            started = time.monotonic()
            p = subprocess.run(agent_cmd(run, identity), capture_output=True, text=True,
                               timeout=60, cwd=REPO)
            lines = p.stderr.strip().splitlines()
            assert p.returncode == 1, p.stderr
            assert len(lines) == 1 and "refused this session" in lines[0], p.stderr
            assert time.monotonic() - started < 20.0  # the connect timeout is 30 s
        # an identity that is not an agent's, or does not match --id: refused before connecting
        p = subprocess.run(agent_cmd(run, os.path.join(ids, "env")), capture_output=True,
                           text=True, timeout=60, cwd=REPO)
        assert p.returncode == 1 and "not an agent's identity" in p.stderr
        p = subprocess.run(agent_cmd(run, os.path.join(agents, "agent-5"), "--id", "6"),
                           capture_output=True, text=True, timeout=60, cwd=REPO)
        assert p.returncode == 1 and "does not match" in p.stderr
    finally:
        run.stop()


@pytest.mark.run
def test_kill_join_and_restart_work_in_a_secure_run(tmp_path):
    started: list[subprocess.Popen] = []
    try:
        _kill_join_and_restart(tmp_path, started)
    finally:  # whatever failed, no agent this test started outlives it
        for p in started:
            if p.poll() is None:
                p.kill()
                p.wait()


def _kill_join_and_restart(tmp_path, started):
    def agent(*argv):
        p = subprocess.Popen(agent_cmd(run, *argv), stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, cwd=REPO)
        started.append(p)
        return p

    steps = 3000
    out = str(tmp_path / "run")
    run = Launched(out, "--secure", "--steps", str(steps), "--agents", "4",
                   "--set", "checkpoint_every=200")
    ids = os.path.join(out, "secure")
    agents = os.path.join(ids, "agents")
    w = Watcher(run, identity=os.path.join(ids, "observer"))
    try:
        w.until_round(400)
        # the operator hands a new agent the identity of a spare id
        joiner = agent(os.path.join(agents, "agent-6"))
        w.until_event("join", 6, alive=(joiner, run.proc))
        # or the pool of agent identities, as a scaled compose service: it takes a free id
        pooled = agent(agents)
        w.until_event("join", 4, alive=(pooled, run.proc))
        w.until_round(1000)
        os.kill(run.pid_of_agent(1), signal.SIGKILL)
        # restarted at once: the others hold its token for token_grace still, and the topology
        # has it ask again until the grace is over
        restarted = agent(os.path.join(agents, "agent-1"), "--checkpoint-dir",
                          os.path.join(out, "checkpoints"))
        w.until_event("leave", 1)
        w.until_event("join", 1, alive=(restarted, run.proc))
        status = subprocess.run(
            [sys.executable, "-m", "cmarl.cli", "status", "--connect", run.endpoint, "--run",
             run.run_id, "--identity", os.path.join(ids, "observer")],
            capture_output=True, text=True, timeout=60, cwd=REPO)
        assert status.returncode == 0, status.stderr
        assert "6 agents live" in status.stdout
        # and the router: every role is its client, and reconnects to the one the launcher
        # starts again on its endpoint; the tokens are back within token_grace, nobody leaves
        w.until_round(2000)
        kill_until_restarted(run, w, "router")
    finally:
        w.close()
    assert run.wait() == 0, run.stderr_text
    for p in (joiner, pooled):
        said = p.communicate(timeout=60)[0].decode()
        assert p.returncode == 0, said
    assert "joined with id 4" in said
    log = restarted.communicate(timeout=60)[0].decode()
    assert restarted.returncode == 0, log
    assert "resumes from its checkpoint of round" in log
    s = run.summary()
    assert [r["role"] for r in s["restarts"]] == ["router"]
    assert s["live_agents"] == [0, 1, 2, 3, 4, 6]
    assert [(e["event"], e["agent"]) for e in s["events"]] == \
        [("join", 6), ("join", 4), ("leave", 1), ("join", 1)]
    final = lambdas(rows(out)[-1])
    assert sorted(final) == [0, 1, 2, 3, 4, 6]
    assert max(final.values()) - min(final.values()) < 5e-3


def test_the_acl_grants_each_agent_only_its_own_keys():
    keys = Keys("r")
    doc = acl(keys, 3)
    rules = {r["id"]: r for r in doc["rules"]}
    policy = next(p for p in doc["policies"] if p["subjects"] == ["agent-1"])
    granted = [rules[r] for r in policy["rules"]]
    puts = sorted(e for r in granted if r["flows"] == ["ingress"] and "put" in r["messages"]
                  for e in r["key_exprs"])
    assert puts == ["cmarl/r/agent/*/gossip/1", "cmarl/r/env/action/1",
                    "cmarl/r/metrics/report/1"]
    subs = sorted(e for r in granted if "declare_subscriber" in r["messages"]
                  and r["flows"] == ["ingress"] for e in r["key_exprs"])
    assert subs == ["cmarl/r/agent/1/**", "cmarl/r/stop"]
    tokens = [e for r in granted if r["messages"] == ["liveliness_token"]
              and r["flows"] == ["ingress"] for e in r["key_exprs"]]
    assert tokens == ["cmarl/r/alive/agent/1"]
    # only the recorder (the launcher's identity) may put stop
    stoppers = {p["subjects"][0] for p in doc["policies"]
                for r in p["rules"] if rules[r]["flows"] == ["ingress"]
                and "put" in rules[r]["messages"] and keys.stop in rules[r]["key_exprs"]}
    assert stoppers == {"recorder"}
    assert doc["default_permission"] == "deny"


def test_an_identity_with_a_secret_others_can_read_is_refused(tmp_path):
    create(str(tmp_path / "s"), "r", 1)
    path = str(tmp_path / "s" / "agents" / "agent-0")
    assert load_identity(path).agent == 0
    os.chmod(os.path.join(path, "key.pem"), 0o644)
    with pytest.raises(TransportError, match="readable by others"):
        load_identity(path)
