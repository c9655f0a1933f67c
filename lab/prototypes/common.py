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


def peer_session(endpoint: str, lease_ms: int = 2000):
    """A Zenoh peer session of the router at ``endpoint``, listening on the same kind of link
    (a free loopback port, or a socket file of its own when the router is on a Unix socket)."""
    import os
    import tempfile

    from runtime.zenoh_transport import make_config, open_session

    if endpoint.startswith("unixsock-stream/"):
        listen = [f"unixsock-stream/{tempfile.gettempdir()}/cmarl-bench-{os.getpid()}.sock"]
    else:
        listen = ["tcp/127.0.0.1:0"]
    return open_session(make_config("peer", [endpoint], listen, lease_ms))
