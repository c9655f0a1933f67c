"""Agent checkpoints: the learner's state (theta, w, lambda, G, L and the policy's name), the
generator state and the round, in one .npz written atomically (temporary file, fsync, rename),
so that a crash leaves the old checkpoint or the new one, never half of either."""

from __future__ import annotations

import io
import json
import os

import numpy as np

from runtime.files import atomic_write
from runtime.seeds import generator_at



class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (say which and why)."""


def checkpoint_path(directory: str, agent_id: int) -> str:
    return os.path.join(directory, f"agent-{agent_id}.npz")


def save(directory: str, agent_id: int, arrays: dict, rng: np.random.Generator,
         round_done: int) -> str:
    """Write ``arrays`` (a learner's ``state_arrays``), the generator and the round."""
    buf = io.BytesIO()
    np.savez(buf, **arrays, rng_state=np.array(json.dumps(rng.bit_generator.state)),
             round=np.array(round_done), agent=np.array(agent_id))
    path = checkpoint_path(directory, agent_id)
    atomic_write(path, buf.getvalue())
    return path


def load(directory: str, agent_id: int, learner):
    """-> (state, rng, round) or None when there is no checkpoint for this agent; the state
    checked against ``learner`` (its policy and dimensions), which restores it."""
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
        state = learner.restore(data)
        rng = generator_at(json.loads(str(data["rng_state"])))
        round_done = int(data["round"])
    except CheckpointError:
        raise
    except ValueError as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    except Exception as exc:
        raise CheckpointError(f"{path} is missing or has bad fields: {exc}") from None
    return state, rng, round_done
