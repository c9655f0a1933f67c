"""Helpers of the tests that start Zenoh sessions and processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def free_endpoint() -> str:
    from cmarl.launcher import free_port

    return f"tcp/127.0.0.1:{free_port()}"


def zenoh_transport(endpoint: str, inbox: str | None = None):
    from runtime.zenoh_transport import ZenohTransport, make_config

    conf = make_config("peer", [endpoint], ["tcp/127.0.0.1:0"], 2000)
    return ZenohTransport.open(conf, retry_for=20.0, inbox=inbox)


class Launched:
    """A `cmarl run --transport zenoh` child, its ready line parsed; ended by pid. The paper
    preset unless ``args`` name another: these runs test the runtime, whose figures (spreads,
    rounds) the paper's dual makes simple to state."""

    def __init__(self, out_dir: str, *args: str, timeout: float = 240.0):
        self.out_dir = out_dir
        preset = [] if "--preset" in args else ["--preset", "paper"]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cmarl.cli", "run", "--transport", "zenoh", "--quiet",
             "--out", out_dir, *preset, *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO)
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


def pump_until(transport, predicate, timeout: float, what: str):
    """Run a Zenoh transport's handlers until ``predicate()`` holds; fail after ``timeout``."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        transport.pump(0.05)
