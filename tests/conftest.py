"""Shared fixtures: a Zenoh router on a free loopback port."""

from __future__ import annotations

import subprocess
import sys

import pytest

from zhelpers import REPO, free_endpoint


@pytest.fixture(scope="session")
def router():
    """A `cmarl router` child; yields its endpoint once it has printed its ready line."""
    endpoint = free_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "cmarl.cli", "router", "--listen", endpoint],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO)
    try:
        line = proc.stdout.readline().decode()
        assert "ready" in line, f"router did not start: {line!r}"
        yield endpoint
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


