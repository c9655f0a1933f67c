"""Every generator of a run derives from its one seed by role and agent id (SPEC 6): numpy
SeedSequence spawn keys, never time or process ids."""

from __future__ import annotations

import numpy as np

ROLE_ENV, ROLE_TOPOLOGY, ROLE_AGENT = 1, 2, 3
ROLE_POLICY = 4  # an agent's initial policy parameters, where they are random (agent/policy.py)


def role_rng(seed: int, role: int, agent: int = 0) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(role, agent))))


def generator_at(state) -> np.random.Generator:
    """A generator where a checkpoint left one: ``state`` is its ``bit_generator.state``."""
    rng = np.random.Generator(np.random.PCG64())
    rng.bit_generator.state = state
    return rng
