"""Agent checkpoints: theta, w, lambda, G, L, the generator state and the round, in one .npz
written atomically (temporary file, fsync, rename), so that a crash leaves the old checkpoint or
the new one, never half of either."""

from __future__ import annotations

import io
import json
import os

import numpy as np

from runtime.files import atomic_write
from runtime.seeds import generator_at

from .learner import AgentState


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (say which and why)."""


def checkpoint_path(directory: str, agent_id: int) -> str:
    return os.path.join(directory, f"agent-{agent_id}.npz")


def save(directory: str, agent_id: int, state: AgentState, rng: np.random.Generator,
         round_done: int) -> str:
    buf = io.BytesIO()
    np.savez(
        buf,
        theta=state.theta,
        critic=state.critic,
        multiplier=state.multiplier,
        constraint_avg=state.constraint_avg,
        lagrangian_avg=np.array(state.lagrangian_avg),
        rng_state=np.array(json.dumps(rng.bit_generator.state)),
        round=np.array(round_done),
        agent=np.array(agent_id),
    )
    path = checkpoint_path(directory, agent_id)
    atomic_write(path, buf.getvalue())
    return path


def load(directory: str, agent_id: int, expect_dims: tuple[int, int, int]):
    """-> (state, rng, round) or None when there is no checkpoint for this agent."""
    path = checkpoint_path(directory, agent_id)
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:
        raise CheckpointError(f"{path} is not a readable checkpoint: {exc}") from None
    try:
        if int(data["agent"]) != agent_id:
            raise CheckpointError(f"{path} belongs to agent {int(data['agent'])}")
        state = AgentState(
            theta=np.array(data["theta"], dtype=float),
            critic=np.array(data["critic"], dtype=float),
            multiplier=np.array(data["multiplier"], dtype=float),
            constraint_avg=np.array(data["constraint_avg"], dtype=float),
            lagrangian_avg=float(data["lagrangian_avg"]),
            # the tracker restarts from the agent's own estimate, y_n := G_n: the agents in the
            # market restarted theirs when it left or as it comes back (agent/dual.py), so
            # sum y = sum G holds again with it
            tracker=np.array(data["constraint_avg"], dtype=float),
            tracker_prev=np.array(data["constraint_avg"], dtype=float),
        )
        rng = generator_at(json.loads(str(data["rng_state"])))
        round_done = int(data["round"])
    except CheckpointError:
        raise
    except Exception as exc:
        raise CheckpointError(f"{path} is missing or has bad fields: {exc}") from None
    dims = (state.theta.size, state.critic.size, state.multiplier.size)
    if dims != tuple(expect_dims):
        raise CheckpointError(f"{path} has dimensions {dims}, this run needs {tuple(expect_dims)}")
    if state.constraint_avg.shape != state.multiplier.shape:
        raise CheckpointError(f"{path}: constraint_avg has {state.constraint_avg.size} entries, "
                              f"the multiplier {state.multiplier.size}")
    for name in ("theta", "critic", "multiplier", "constraint_avg"):
        if not np.all(np.isfinite(getattr(state, name))):
            raise CheckpointError(f"{path}: {name} is not finite")
    return state, rng, round_done
