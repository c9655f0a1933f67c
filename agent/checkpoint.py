"""Agent checkpoints: the learner's state (theta, w, lambda, G, L and the policy's name), the
generator state and the round, in one .npz written atomically (temporary file, fsync, rename),
so that a crash leaves the old checkpoint or the new one, never half of either.

A checkpoint also records the run it belongs to and a fingerprint of the config keys that shape
the learner (``fingerprint``): an agent pointed at another run's checkpoints, or at those of
another config, refuses them (``CheckpointMismatch``) unless told to warm-start from them."""

from __future__ import annotations

import io
import json
import os

import numpy as np

from runtime import snapshots
from runtime.files import _jsonable, atomic_write
from runtime.seeds import generator_at



class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (say which and why)."""


class CheckpointMismatch(CheckpointError):
    """A readable checkpoint of another run or another learner config."""


# What shapes an agent's learner: its game (and every game.<name>.<key>), its policy, its step
# sizes, its dual and its mixing.
LEARNER_KEYS = ("game", "policy", "mlp_hidden", "mlp_init", "alpha0", "alpha_exp", "alpha_t0",
                "beta0", "beta_exp", "beta_t0", "gamma0", "gamma_exp", "gamma_t0", "theta_max",
                "lambda_max", "dual", "pid_kp", "pid_kd", "pid_margin", "pid_i_margin",
                "pid_smooth", "consensus", "trim_f")


# Learner keys added after checkpoints existed, with the value that means the rule as it was:
# left out at that value, so that a checkpoint saved before they existed still matches.
LATER_KEYS = {"pid_smooth": 0.0}


def learner_config(cfg) -> dict:
    """The keys of ``cfg`` that shape the learner, as load_config takes them."""
    return {k: v for k, v in cfg.to_dict().items()
            if (k in LEARNER_KEYS or k.startswith("game.")) and
            not (k in LATER_KEYS and v == LATER_KEYS[k])}


def fingerprint(cfg) -> str:
    """A short hash of ``learner_config(cfg)``."""
    import hashlib

    text = json.dumps(learner_config(cfg), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_role(directory: str, agent, run_id: str, cfg, resume: dict | None = None) -> str:
    """An AgentRole's checkpoint (its ``checkpoint`` callable): its state after the last round
    it committed, and, with ``resume`` (its ``resume_fields`` at a resume point), that point's
    snapshot, the whole state with it."""
    state, done = agent.committed
    return save(directory, agent.id, agent.learner.state_arrays(state, whole=resume is not None),
                agent.rng, done, run_id, cfg, resume=resume)


def checkpoint_path(directory: str, agent_id: int) -> str:
    return os.path.join(directory, f"agent-{agent_id}.npz")


def save(directory: str, agent_id: int, arrays: dict, rng: np.random.Generator,
         round_done: int, run_id: str = "", cfg=None, resume: dict | None = None) -> str:
    """Write ``arrays`` (a learner's ``state_arrays``), the generator, the round, and whose it
    is: the run id and the learner keys of ``cfg``. With ``resume`` (the role's
    ``resume_fields`` at a resume point), the same file is also the agent's snapshot of that
    point, under resume/ (runtime/snapshots.py), and its older ones beyond the last few go."""
    learner = "" if cfg is None else json.dumps(learner_config(cfg), sort_keys=True)
    extra = {} if resume is None else \
        {"resume": np.array(json.dumps(resume, default=_jsonable))}
    buf = io.BytesIO()
    np.savez(buf, **arrays, rng_state=np.array(json.dumps(rng.bit_generator.state)),
             round=np.array(round_done), agent=np.array(agent_id), run_id=np.array(run_id),
             learner_config=np.array(learner),
             fingerprint=np.array("" if cfg is None else fingerprint(cfg)), **extra)
    path = checkpoint_path(directory, agent_id)
    if resume is None:
        atomic_write(path, buf.getvalue())
        return path
    folder = snapshots.folder(directory)
    point = snapshots.agent_path(folder, agent_id, round_done)
    atomic_write(point, buf.getvalue())
    snapshots.link_as(point, path)
    snapshots.prune(folder, f"agent-{agent_id}", snapshots.KEEP_AGENT)
    return path


def load(directory: str, agent_id: int, learner, run_id: str | None = None, cfg=None,
         warm_start: bool = False):
    """-> (state, rng, round) or None when there is no checkpoint for this agent; the state
    checked against ``learner`` (its policy and dimensions), which restores it. With ``run_id``
    and ``cfg``, a checkpoint of another run or another learner config is a CheckpointMismatch,
    unless ``warm_start``."""
    path = checkpoint_path(directory, agent_id)
    if not os.path.exists(path):
        return None
    state, rng, round_done, _ = _read(path, agent_id, learner, run_id, cfg, warm_start)
    return state, rng, round_done


def load_point(directory: str, agent_id: int, point: int, learner, run_id: str, cfg):
    """-> (state, rng, resume fields) of agent ``agent_id``'s snapshot of resume point
    ``point`` (runtime/snapshots.py); CheckpointError if it is missing, damaged, of another
    run or config, or not of that round."""
    path = snapshots.agent_path(snapshots.folder(directory), agent_id, point)
    if not os.path.exists(path):
        raise CheckpointError(f"{path} does not exist: agent {agent_id} has no snapshot of "
                              f"round {point}")
    state, rng, round_done, fields = _read(path, agent_id, learner, run_id, cfg, False,
                                           whole=True)
    try:
        if fields is None:
            raise ValueError("it holds no resume fields")
        check_fields(fields, point, cfg, learner)
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise CheckpointError(f"{path} is damaged: {exc}") from None
    if round_done != point:
        raise CheckpointError(f"{path} is of round {round_done}, not {point}")
    return state, rng, fields


def check_fields(f: dict, point: int, cfg, learner) -> None:
    """ValueError unless ``f`` is what AgentRole.resume_fields writes for round ``point``."""
    if f["round"] != point:
        raise ValueError(f"its fields are of round {f['round']}")
    k, a = f["last_action"]
    if not (isinstance(k, int) and isinstance(a, int) and k == point + 1 and 0 <= a):
        raise ValueError("its last action is not of the step after the resume point")
    obs = f["acted_on"]
    if obs is None or obs["round"] != point + 1 or obs["members"] is None or \
            len(obs["members"]) != len(obs["actions"]) or not isinstance(obs["state"], int):
        raise ValueError("its last observation is not a whole one of the step after it")
    p = f["pipeline"]
    if p["round"] != point or p["before"] is None or p["after"] is None or \
            len(p["before"][1]) != len(p["before"][2]) or \
            len(p["after"][2]) != learner.b.size:
        raise ValueError("its pipeline is not that of the resume point")
    if not isinstance(f["first_gossip_round"], int):
        raise ValueError("its first gossip round is not a round")


def _read(path: str, agent_id: int, learner, run_id, cfg, warm_start: bool,
          whole: bool = False):
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:
        raise CheckpointError(f"{path} is not a readable checkpoint: {exc}") from None
    try:
        if int(data["agent"]) != agent_id:
            raise CheckpointError(f"{path} belongs to agent {int(data['agent'])}")
        if not warm_start and run_id is not None:
            _check_owner(path, data, run_id, cfg)
        state = learner.restore(data, whole=whole)
        rng = generator_at(json.loads(str(data["rng_state"])))
        round_done = int(data["round"])
        fields = json.loads(str(data["resume"])) if "resume" in data else None
    except CheckpointError:
        raise
    except ValueError as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    except Exception as exc:
        raise CheckpointError(f"{path} is missing or has bad fields: {exc}") from None
    return state, rng, round_done, fields


def _check_owner(path: str, data: dict, run_id: str, cfg) -> None:
    hint = "pass --warm-start to start from it anyway"
    saved_run = str(data["run_id"]) if "run_id" in data else None
    if not saved_run:
        raise CheckpointMismatch(f"{path} records no run id (written before checkpoints said "
                                 f"whose they are); {hint}")
    if saved_run != run_id:
        raise CheckpointMismatch(f"{path} is of run {saved_run!r}, not of this run {run_id!r}; "
                                 f"{hint}")
    if cfg is not None and str(data.get("fingerprint", "")) != fingerprint(cfg):
        try:
            saved = json.loads(str(data.get("learner_config", "")))
        except ValueError:
            saved = {}
        saved = saved if isinstance(saved, dict) else {}
        mine = learner_config(cfg)
        keys = sorted(k for k in mine.keys() | saved.keys() if mine.get(k) != saved.get(k))
        raise CheckpointMismatch(f"{path} was written under another learner config "
                                 f"({', '.join(keys) or 'its keys'} differ); {hint}")
