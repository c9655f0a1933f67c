"""Shared fixtures: a Zenoh router on a free loopback port."""

from __future__ import annotations

import pytest

from zhelpers import free_endpoint


@pytest.fixture(scope="session")
def router():
    """A `cmarl router` child; yields its endpoint once it has printed its ready line."""
    from cmarl.launcher import start_router, stop_process

    endpoint = free_endpoint()
    proc = start_router(endpoint)
    try:
        yield endpoint
    finally:
        stop_process(proc, grace=10.0)
