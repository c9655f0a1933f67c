"""Helpers of the benchmark scripts."""

from __future__ import annotations

import contextlib


@contextlib.contextmanager
def router(endpoint: str | None = None):
    """A Zenoh router child on a free loopback port (or the given endpoint, started by you)."""
    if endpoint:
        yield endpoint
        return
    from cmarl.launcher import free_port, start_router, stop_process

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_router(endpoint)
    try:
        yield endpoint
    finally:
        stop_process(proc)
