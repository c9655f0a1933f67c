"""Helpers of the benchmark scripts."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys


@contextlib.contextmanager
def router(endpoint: str | None = None):
    """A Zenoh router child on a free loopback port (or the given endpoint, started by you)."""
    if endpoint:
        yield endpoint
        return
    from cmarl.launcher import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "cmarl.cli", "router", "--listen", endpoint],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        line = proc.stdout.readline().decode()
        if "ready" not in line:
            raise RuntimeError(f"router did not start: {line}")
        yield endpoint
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
