"""docker compose: build the images, run the experiment as containers, kill one agent
container, add one, and check what the recorder wrote. Skips only where no Docker engine (or no
Compose) is reachable; tears everything down even on failure."""

from __future__ import annotations

import json
import os
import select
import subprocess
import time
import uuid

import pytest

from runtime.keys import Keys
from runtime.messages import Event, MessageError, Tick, decode
from dockerhelpers import COMPOSE, DEPLOY
from zhelpers import loopback_metrics, metrics, pump_until

pytestmark = pytest.mark.docker


class Compose:
    def __init__(self, tmp_path, steps: int, agents: int, files=("compose.yaml",)):
        from cmarl.launcher import free_port

        self.project = f"cmarltest{uuid.uuid4().hex[:8]}"
        self.run_id = f"dockertest-{uuid.uuid4().hex[:6]}"
        self.port = free_port()
        self.files = [a for f in files for a in ("-f", f)]
        self.runs = str(tmp_path / "runs")
        os.makedirs(self.runs)
        # the paper preset: these runs test the deployment, not the learning
        self.env = dict(os.environ, CMARL_RUN=self.run_id, CMARL_STEPS=str(steps),
                        CMARL_AGENTS=str(agents), CMARL_ROUTER_PORT=str(self.port),
                        CMARL_RUNS_DIR=self.runs, CMARL_PRESET="paper")

    def __call__(self, *args, timeout=300, check=True):
        r = subprocess.run([*COMPOSE, "-p", self.project, *self.files, *args],
                           cwd=DEPLOY, env=self.env, capture_output=True, text=True,
                           timeout=timeout)
        if check:
            assert r.returncode == 0, f"compose {' '.join(args)}: {r.stdout}{r.stderr}"
        return r

    def ids(self, service: str) -> list[str]:
        return self("ps", "-q", service).stdout.split()

    def state(self, service: str) -> str:
        """What a failure message needs of ``service``'s container: its state, exit code,
        restart count, start and end times, and its last log lines with their times."""
        cids = self("ps", "-a", "-q", service, check=False).stdout.split()
        if not cids:
            return f"{service}: no container"
        st = subprocess.run(["docker", "inspect", "-f", "{{.State.Status}} "
                             "exit={{.State.ExitCode}} restarts={{.RestartCount}} "
                             "started={{.State.StartedAt}} finished={{.State.FinishedAt}}",
                             cids[0]], capture_output=True, text=True, timeout=60)
        logs = subprocess.run(["docker", "logs", "-t", "--tail", "20", cids[0]],
                              capture_output=True, text=True, timeout=60)
        return f"{service}: {st.stdout.strip()}\n{(logs.stdout + logs.stderr)[-2000:]}"

    def recorder_done(self, timeout: float = 300.0) -> dict:
        """Wait for the recorder container to exit 0 (its logs, and the router's state, say
        why not) and return the run's summary.json."""
        (recorder,) = self.ids("recorder")
        r = subprocess.run(["docker", "wait", recorder], capture_output=True, text=True,
                           timeout=timeout)
        assert r.stdout.strip() == "0", (self("logs", "-t", "recorder", check=False).stdout[-3000:]
                                         + "\n" + self.state("router"))
        with open(os.path.join(self.runs, self.run_id, "summary.json")) as fh:
            return json.load(fh)

    def down(self):
        self("down", "--remove-orphans", "--timeout", "5", check=False, timeout=180)


def _client(endpoint: str):
    from runtime.zenoh_transport import ZenohTransport, make_config

    return ZenohTransport.open(make_config("client", [endpoint], [], 2000), retry_for=60.0)


def _until_round(t, keys: Keys, r: int) -> dict:
    """Follow the run's ticks on transport ``t`` until round ``r``; the state it keeps."""
    state = {"round": 0}
    t.subscribe(keys.tick, lambda k, p: state.__setitem__(
        "round", max(state["round"], decode(p, Tick).round)))
    pump_until(t, lambda: state["round"] >= r, 300, f"round {r}")
    return state


def test_compose_run_survives_a_kill_an_add_and_a_restart(images, tmp_path):
    """A killed agent container leaves, a new one joins in its free id, and a restarted one
    (SIGTERM: it checkpoints) asks for its id again and resumes from its checkpoint; with the
    neural policy, whose parameters the checkpoint carries (the linear one: the other tests)."""
    # on a fast day (400-600 rounds/s) the restart and rejoin after round 2000 took longer
    # than 3,000 rounds: the run ended first and the rejoin was never seen
    steps = 12000
    c = Compose(tmp_path, steps=steps, agents=5)
    c.env["CMARL_SET"] = "checkpoint_every=200 policy=mlp_softmax"
    watcher = None
    try:
        c("up", "-d", "--scale", "agent=5", timeout=600)
        keys = Keys(c.run_id)
        watcher = _client(f"tcp/127.0.0.1:{c.port}")
        state = {"round": 0, "events": []}

        def on_tick(key, payload):
            try:
                state["round"] = max(state["round"], decode(payload, Tick).round)
            except MessageError:
                pass

        def on_event(key, payload):
            try:
                state["events"].append(decode(payload, Event))
            except MessageError:
                pass

        def events(what):
            return [e for e in state["events"] if e.what == what]

        def id_of(container):
            """The id the agent in ``container`` was granted (its id file), or None: not
            written yet, or the container is not running."""
            r = subprocess.run(["docker", "exec", container, "cat", "/var/lib/cmarl/id"],
                               capture_output=True, text=True)
            return int(r.stdout) if r.returncode == 0 and r.stdout.strip() else None

        def agent(pick):
            """(container, id) of the agent ``pick`` chooses among the service's containers
            that run and hold an id, waited for while the run goes on; the failure lists the
            containers' states."""
            got = {}

            def ready():
                found = [(k, n) for k in c.ids("agent") if (n := id_of(k)) is not None]
                if found:
                    got["agent"] = pick(found)
                return bool(found)

            try:
                pump_until(watcher, ready, 60, "an agent container with its id")
            except AssertionError as exc:
                ps = subprocess.run(["docker", "ps", "-a", "--filter", f"name={c.project}"],
                                    capture_output=True, text=True).stdout
                raise AssertionError(f"{exc}\n{ps}") from None
            return got["agent"]

        watcher.subscribe(keys.tick, on_tick)
        watcher.subscribe(keys.event, on_event)
        pump_until(watcher, lambda: state["round"] >= 800, 300, "round 800")

        victim, victim_id = agent(lambda found: found[0])
        subprocess.run(["docker", "kill", victim], check=True, capture_output=True)
        try:
            pump_until(watcher, lambda: len(events("leave")) == 1, 30, "the leave event")
        except AssertionError as exc:
            logs = c("logs", "--no-color", "--tail", "40", "env", "topology", check=False)
            raise AssertionError(f"{exc} (killed {victim_id}, watcher at round "
                                 f"{state['round']})\n{logs.stdout[-6000:]}") from None
        subprocess.run(["docker", "rm", victim], check=True, capture_output=True)
        c("up", "-d", "--no-deps", "--no-recreate", "--scale", "agent=5", "agent")
        pump_until(watcher, lambda: [e for e in events("join") if e.agent == victim_id], 120,
                   f"the join of a new agent in id {victim_id}")

        pump_until(watcher, lambda: state["round"] >= 2000, 300, "round 2000")
        target, target_id = agent(lambda found: found[-1])
        subprocess.run(["docker", "restart", "-t", "10", target], check=True,
                       capture_output=True, timeout=120)
        pump_until(watcher, lambda: len(events("join")) == 2, 120, "the rejoin")
        watcher.close()
        watcher = None
        logs = subprocess.run(["docker", "logs", target], capture_output=True, text=True).stderr
        assert f"[agent {target_id}] resumes from its checkpoint of round" in logs

        s = c.recorder_done()
        assert s["steps"] == steps and s["metrics_rows"] == steps // 10 + 1
        with open(os.path.join(c.runs, c.run_id, "config.toml")) as fh:
            assert 'policy = "mlp_softmax"' in fh.read()
        assert len(s["live_agents"]) == 5
        assert [(e["event"], e["agent"]) for e in s["events"]] == \
            [("leave", victim_id), ("join", victim_id), ("leave", target_id),
             ("join", target_id)]
        assert s["lambda_spread"] < 5e-3
        logs = c("logs", "--no-color", check=False).stdout
        assert "Traceback" not in logs
    finally:
        if watcher is not None:
            watcher.close()
        c.down()
    left = subprocess.run(["docker", "ps", "-a", "-q", "--filter", f"name={c.project}"],
                          capture_output=True, text=True).stdout.split()
    assert left == [], "compose down left containers behind"


def _cmarl_pid(container: str, service: str, timeout: float = 180.0) -> int:
    """The host pid of the cmarl process of ``service`` in ``container``. A container that is
    restarting (an earlier kill's, or a role that exited while its peer was away), or whose
    entrypoint has not yet started cmarl, is waited for: on its start events, checked again
    every second, for at most ``timeout`` seconds."""
    events = subprocess.Popen(["docker", "events", "--since", f"{time.time():.3f}",
                               "--filter", f"container={container}", "--filter", "event=start",
                               "--format", "{{.Status}}"], stdout=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + timeout
        while True:
            top = subprocess.run(["docker", "top", container, "-eo", "pid,args"],
                                 capture_output=True, text=True)
            pids = [int(line.split()[0]) for line in top.stdout.splitlines()[1:]
                    if f" {service} " in f"{line} " and "cmarl" in line
                    and "entrypoint" not in line] if top.returncode == 0 else []
            if len(pids) == 1:
                return pids[0]
            left = deadline - time.monotonic()
            assert left > 0, f"no running cmarl {service} in its container: {top.stderr}"
            ready, _, _ = select.select([events.stdout], [], [], min(1.0, left))
            if ready:
                events.stdout.readline()
    finally:
        events.kill()
        events.wait()
        events.stdout.close()


def _kill_until_restarted(c, service: str) -> None:
    """SIGKILL the cmarl process of ``service`` in its container (by its pid, as the host sees
    it); return once compose's restart policy has started the container again."""
    (container,) = c.ids(service)
    pid = _cmarl_pid(container, service)
    # its start events from now on: the restart
    events = subprocess.Popen(["docker", "events", "--since", f"{time.time():.3f}",
                               "--filter", f"container={container}",
                               "--filter", "event=start", "--format", "{{.Status}}"],
                              stdout=subprocess.PIPE, text=True)
    try:
        os.kill(pid, 9)
        ready, _, _ = select.select([events.stdout], [], [], 120)
        assert ready and events.stdout.readline().strip() == "start", \
            f"{service} was not restarted"
    finally:
        events.kill()
        events.wait()
        events.stdout.close()


def test_a_secure_compose_run_completes_and_refuses_strangers(images, tmp_path):
    from cmarl.secure import create
    from runtime.transport import TransportError
    from runtime.zenoh_transport import ZenohTransport, make_config
    from zhelpers import zenoh_transport

    # long enough that the router's kill after round 700 comes well before the end on a fast
    # day (3 agents: 500-600 rounds/s), or the router has exited with the run when it is due
    steps = 5000
    c = Compose(tmp_path, steps=steps, agents=3, files=("compose.yaml", "compose.secure.yaml"))
    secure = str(tmp_path / "secure")
    create(secure, c.run_id, 6, hosts=["router"], listen=["tls/0.0.0.0:7447"],
           paths_as="/secure")
    c.env["CMARL_SECURE_DIR"] = secure
    endpoint = f"tls/127.0.0.1:{c.port}"
    watcher = None
    try:
        c("up", "-d", "--scale", "agent=3", timeout=600)
        keys = Keys(c.run_id)
        watcher = zenoh_transport(endpoint, identity=os.path.join(secure, "observer"))
        _until_round(watcher, keys, 200)
        with pytest.raises(TransportError, match="refused this session"):
            ZenohTransport.open(make_config("peer", [f"tcp/127.0.0.1:{c.port}"],
                                            ["tcp/127.0.0.1:0"]), retry_for=20.0,
                                endpoint=endpoint)
        _until_round(watcher, keys, 700)
        watcher.close()
        watcher = None
        # every role is a client of the router: killed, compose restarts it, they reconnect,
        # and within token_grace nobody leaves
        _kill_until_restarted(c, "router")
        s = c.recorder_done()
        assert s["steps"] == steps and s["metrics_rows"] == steps // 10 + 1
        assert s["live_agents"] == [0, 1, 2] and s["events"] == []
        # the stack ends by itself with its run: every container exits, the router with 0
        every = [i for name in ("router", "topology", "env", "agent") for i in c.ids(name)]
        codes = subprocess.run(["docker", "wait", *every], capture_output=True, text=True,
                               timeout=180).stdout.split()
        assert len(codes) == len(every) and codes[0] == "0", codes
        logs = c("logs", "--no-color", check=False).stdout
        assert "Traceback" not in logs
    finally:
        if watcher is not None:
            watcher.close()
        c.down()


@pytest.mark.twin("paper", steps=5000, agents=5, seed=0)
def test_killed_router_env_topology_and_recorder_restart_and_the_run_is_unchanged(
        images, tmp_path):
    """The router, the environment, the topology, then the recorder: each process killed in
    its own container, each restarted by compose's restart policy; the others resume from their
    checkpoints, and metrics.csv is byte for byte the loopback run's, no row lost."""
    # long enough for the four kill-and-restart cycles, which take seconds each whatever the
    # rounds a second (1-3 s idle, 5-10 s under load, seen): a run that ends first leaves the
    # next kill's watcher waiting for ever
    steps = 5000
    c = Compose(tmp_path, steps=steps, agents=5)
    try:
        c("up", "-d", "--scale", "agent=5", timeout=600)
        keys = Keys(c.run_id)
        kills = (("router", 300), ("env", 600), ("topology", 900), ("recorder", 1200))
        for service, at in kills:
            try:
                w = _client(f"tcp/127.0.0.1:{c.port}")
            except Exception as exc:  # the router unreachable: say in what state it is
                raise AssertionError(f"{exc}\n{c.state('router')}") from None
            _until_round(w, keys, at)
            w.close()
            _kill_until_restarted(c, service)
        s = c.recorder_done()
        run_dir = os.path.join(c.runs, c.run_id)
        assert s["metrics_rows"] == steps // 10 + 1 and s["events"] == []
        assert [r["role"] for r in s["restarts"]] == ["env", "topology", "recorder"]
        assert metrics(run_dir) == loopback_metrics(run_dir, tmp_path / "loop")
    finally:
        c.down()


WIRELESS_3 = {"steps": 1500, "agents": 3, "seed": 4, "game.q": [0.4, 0.9], "game.b": [0.5, 0.12]}


@pytest.mark.twin("wireless-tuned", **WIRELESS_3)
def test_a_compose_run_of_the_wireless_game_is_its_loopback_run(images, tmp_path):
    """`CMARL_SET=game=wireless ...`: the stack takes the game's own preset (none named), its
    parameters reach every container through the run's config, and the recorder writes the
    loopback run's bytes: two constraints, a multiplier per agent and constraint."""
    c = Compose(tmp_path, steps=1500, agents=3)
    del c.env["CMARL_PRESET"]  # the game's own: wireless-tuned
    c.env.update(CMARL_SEED="4", CMARL_SET="game=wireless game.q=[0.4,0.9] game.b=[0.5,0.12]")
    try:
        c("up", "-d", "--scale", "agent=3", timeout=600)
        s = c.recorder_done()
        out = os.path.join(c.runs, c.run_id)
        assert s["game"] == "wireless" and len(s["G"]) == 2 and s["live_agents"] == [0, 1, 2]
        assert metrics(out) == loopback_metrics(out, tmp_path / "loop")
    finally:
        c.down()
