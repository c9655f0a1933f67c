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


def peer_listen(endpoint: str) -> list[str]:
    """Where a peer of the router at ``endpoint`` listens: the same kind of link."""
    import os
    import tempfile

    if endpoint.startswith("unixsock-stream/"):
        return [f"unixsock-stream/{tempfile.gettempdir()}/cmarl-bench-{os.getpid()}.sock"]
    return ["tcp/127.0.0.1:0"]
