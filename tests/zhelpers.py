"""Helpers of the tests that start Zenoh sessions and processes."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

from runtime.keys import Keys
from runtime.messages import Event, MessageError, Tick, decode

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def free_endpoint() -> str:
    from cmarl.launcher import free_port

    return f"tcp/127.0.0.1:{free_port()}"


def zenoh_transport(endpoint: str, inbox: str | None = None, identity: str | None = None):
    """A peer session on a run's router; with ``identity`` (a directory of a secure run), a
    client that logs in as it."""
    from runtime.secure import load_identity
    from runtime.zenoh_transport import ZenohTransport, make_config

    conf = make_config("peer", [endpoint], ["tcp/127.0.0.1:0"], 2000)
    if identity is not None:
        load_identity(identity).apply(conf)
    return ZenohTransport.open(conf, retry_for=20.0, inbox=inbox,
                               endpoint=endpoint if identity is not None else None)


class Launched:
    """A `cmarl run --transport zenoh` child, its ready line parsed; ended by pid. The paper
    preset unless ``args`` name another: these runs test the runtime, whose figures (spreads,
    rounds) the paper's dual makes simple to state. No figures drawn: test_cli checks them."""

    def __init__(self, out_dir: str, *args: str, timeout: float = 240.0, env: dict | None = None,
                 python: str = sys.executable, cwd=REPO, resume: bool = False):
        """``python``: the interpreter of the launcher, and so of every role it starts (a
        venv's); ``cwd``: where it runs; ``resume``: `cmarl run --resume out_dir` instead."""
        self.out_dir = out_dir
        preset = [] if "--preset" in args or resume else ["--preset", "paper"]
        where = ["--resume", out_dir] if resume else ["--transport", "zenoh", "--out", out_dir]
        self.proc = subprocess.Popen(
            [python, "-m", "cmarl.cli", "run", *where, "--quiet",
             "--print-ready", "--no-figures", *preset, *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=cwd,
            env=dict(os.environ, **(env or {})))
        self.timeout = timeout
        self.endpoint = self.run_id = "\0"  # until the ready line names them
        line = self.proc.stdout.readline().decode()
        if not line.startswith("cmarl: ready"):
            err = self.proc.stderr.read().decode()[-2000:] if self.proc.poll() is not None else ""
            self.stop()
            raise AssertionError(f"run did not get ready: {line!r} {err}")
        fields = dict(part.split("=", 1) for part in line.split()[2:])
        self.endpoint, self.run_id = fields["endpoint"], fields["run"]

    def processes(self) -> list[dict]:
        with open(os.path.join(self.out_dir, "processes.json")) as fh:
            return json.load(fh)

    def pid_of_agent(self, n: int) -> int:
        return next(p["pid"] for p in self.processes() if p["agent"] == n)

    def wait(self) -> int:
        try:
            code = self.proc.wait(timeout=self.timeout)
            self.stderr_text = self.proc.stderr.read().decode(errors="replace")
            return code
        finally:
            self.stop()

    def summary(self) -> dict:
        with open(os.path.join(self.out_dir, "summary.json")) as fh:
            return json.load(fh)

    def owns(self, pid: int) -> bool:
        """A pid still running a process of this run (its command line names the run directory
        or the run's endpoint), not a recycled pid of someone else."""
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                cmdline = fh.read()
        except OSError:
            return False
        return self.out_dir.encode() in cmdline or self.endpoint.encode() in cmdline

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        # children of a launcher that was killed: end them by the pids it recorded
        try:
            procs = self.processes()
        except (OSError, ValueError):
            procs = []
        for p in procs:
            if self.owns(p["pid"]):
                os.kill(p["pid"], 9)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream:
                stream.close()


JOIN_TIMEOUT = 300.0  # a joiner's bound: it fails at once if it or the run exits first


def pump_until(transport, predicate, timeout: float, what: str, alive=()):
    """Run a Zenoh transport's handlers until ``predicate()`` holds; fail after ``timeout``,
    or as soon as one of the processes ``alive`` (Popen objects the wait depends on) exits."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        for p in alive:
            if p.poll() is not None:
                raise AssertionError(f"process {p.pid} ({' '.join(map(str, p.args[2:5]))} ...) "
                                     f"exited with code {p.returncode} while waiting for {what}")
        transport.pump(0.05)


def kill_until_restarted(run: "Launched", watcher: "Watcher", role: str,
                         timeout: float = 60.0) -> None:
    """SIGKILL the running process of ``role`` (its last entry in processes.json); return once
    the launcher lists the one it started in its place."""
    entries = [p for p in run.processes() if p["role"] == role]
    os.kill(entries[-1]["pid"], signal.SIGKILL)
    deadline = time.monotonic() + timeout
    while len([p for p in run.processes() if p["role"] == role]) <= len(entries):
        assert time.monotonic() < deadline, f"the {role} was not restarted"
        watcher.t.pump(0.05)


# The fault tests that compare with loopback share one config where they can (FAULT_RUN), so
# that this process computes its loopback twin once: the twins are in-process work in the runs'
# lane, whose time is the session's. A test marked ``twin(preset, key=value...)`` has its twin
# computed ahead, while the lane waits for the image build (tests/conftest.py).
FAULT = {"steps": 2000, "seed": 5}
FAULT_RUN = tuple(a for k, v in FAULT.items() for a in (f"--{k}", str(v)))
_twins: dict[str, bytes] = {}
TWIN_AHEAD = False  # set by tests/conftest.py while a test runs whose twin marker was computed


def _loopback_twin(cfg, out_dir: str) -> bytes:
    """metrics.csv of the loopback run of ``cfg``, once per config in this process."""
    from cmarl.loopback_run import run_loopback

    key = cfg.as_toml()
    if key not in _twins:
        # the comparison never rests on the marker; a wrong one would only cost the runs lane
        # this twin's time again, unseen: it fails the test instead, so that it is mended
        assert not TWIN_AHEAD, f"the test's twin marker is not its run's config:\n{key}"
        run_loopback(cfg, str(out_dir), quiet=True, figures=False)
        _twins[key] = metrics(str(out_dir))
    return _twins[key]


def twin_config(preset: str, **overrides):
    """The loopback config of a run started with ``--preset preset`` and these keys, as
    `cmarl run` and `cmarl config` resolve it."""
    from runtime.config import align_log_every, load_config

    return load_config(preset, None, align_log_every(preset, {**overrides,
                                                              "transport": "loopback"}))


def prepare_twin(out_dir: str, preset: str, **overrides) -> None:
    _loopback_twin(twin_config(preset, **overrides), out_dir)


def loopback_metrics(run_dir: str, out_dir: str) -> bytes:
    """metrics.csv of the loopback run of ``run_dir``'s config.toml (in ``out_dir``, without
    figures; once per config in this process): what a fault-free run of any transport must
    write, byte for byte."""
    from runtime.config import load_config

    cfg = load_config(None, os.path.join(run_dir, "config.toml"), {"transport": "loopback"})
    return _loopback_twin(cfg, out_dir)


def metrics(run_dir: str) -> bytes:
    with open(os.path.join(run_dir, "metrics.csv"), "rb") as fh:
        return fh.read()


def rows(out_dir):
    with open(os.path.join(out_dir, "metrics.csv"), newline="") as fh:
        return list(csv.DictReader(fh))


def lambdas(row):
    return {int(k[7:]): float(v) for k, v in row.items() if k.startswith("lambda_")
            and k[7:].isdigit() and v != ""}


class Watcher:
    """The test's own Zenoh session on a run: ticks and membership events."""

    def __init__(self, run: "Launched", identity: str | None = None):
        self.keys = Keys(run.run_id)
        self.t = zenoh_transport(run.endpoint, identity=identity)
        self.round = 0
        self.events: list[tuple[float, Event]] = []
        self.t.subscribe(self.keys.tick, self._tick)
        self.t.subscribe(self.keys.event, self._event)

    def _tick(self, key, payload):
        try:  # the hostile test puts junk on these keys too
            self.round = max(self.round, decode(payload, Tick).round)
        except MessageError:
            pass

    def _event(self, key, payload):
        try:
            self.events.append((time.monotonic(), decode(payload, Event)))
        except MessageError:
            pass

    def until_round(self, r: int, timeout: float = 120.0):
        pump_until(self.t, lambda: self.round >= r, timeout, f"round {r}")

    def until_event(self, what: str, agent: int, timeout: float = 30.0, alive=()) -> float:
        """The time the event arrived. A join of a process the test started waits on it:
        ``alive`` (it and the run's launcher), under JOIN_TIMEOUT, rather than on a guess of
        how long a loaded machine takes to start a Python process."""
        def seen():
            return any(e.what == what and e.agent == agent for _, e in self.events)

        pump_until(self.t, seen, JOIN_TIMEOUT if alive else timeout, f"{what} of agent {agent}",
                   alive)
        return next(ts for ts, e in self.events if e.what == what and e.agent == agent)

    def signal_until_leave(self, pid: int, agent: int, sig, timeout: float) -> float:
        """Send ``sig`` to the agent's process; seconds until its leave event arrived."""
        sent_at = time.monotonic()
        os.kill(pid, sig)
        return self.until_event("leave", agent, timeout=timeout) - sent_at

    def close(self):
        self.t.close()
