"""Resume points: the rounds at which every role of a run keeps what it needs to go on from
there, so that a whole run (every process gone at once) can continue exactly (`cmarl run
--resume`, cmarl/resume.py).

A role's own checkpoint (agent/checkpoint.py, runtime/files.StateLog) holds where that role
stands now, and serves its restart alone while the others go on. After every role is gone, those
states do not fit together: the environment is a step or two ahead of the agents, and the
topology a batch of weights ahead of both. A resume point R is a round all of them pass through
in the same way:

- agent n, at the moment it commits round R - 1 (its critic mixed, ``done`` = R): its learner
  state, its generator, the action it drew for step R + 1, the observation of that step and its
  pipeline (``agent-<n>-<R>.npz``);
- the environment, at step R + 1 before it sends anything of it (``env-<R>.json``);
- the topology, before it draws the batch of weights holding round R (``topology-<F>.json``,
  F the batch's first round: it draws the rows of F and later again, the same ones);
- the recorder: the rows of metrics.csv before R (the agents report round R again).

R is a multiple of ``checkpoint_every`` and of ``log_every`` strictly inside the run. Each file
is written whole (temporary file, fsync, rename) into ``<checkpoint dir>/resume/``, and the last
few of each kind are kept: the roles are a round or two apart, and the recorder may lag.
"""

from __future__ import annotations

import json
import math
import os
import re

from .files import atomic_write, _jsonable

FOLDER = "resume"
KEEP_AGENT = 3  # an agent's newest snapshots kept
KEEP_ENV = 4
KEEP_TOPOLOGY = 12  # the topology draws ahead of the others by up to weights_ahead + a batch

_NAME = re.compile(r"^(agent-(\d+)|env|topology)-(\d+)\.(npz|json)$")


def folder(checkpoint_dir: str) -> str:
    return os.path.join(checkpoint_dir, FOLDER)


def is_point(cfg, done: int) -> bool:
    """Whether round ``done`` is a resume point of ``cfg``'s run."""
    every = cfg.checkpoint_every
    return bool(every) and done % every == 0 and done % cfg.log_every == 0 and \
        0 < done < cfg.steps


def points_in(cfg, first: int, stop: int) -> bool:
    """Whether a resume point lies in rounds first..stop-1."""
    every = cfg.checkpoint_every
    if not every:
        return False
    step = math.lcm(every, cfg.log_every)
    r = -(-max(first, 1) // step) * step
    return r < min(stop, cfg.steps)


def agent_path(directory: str, n: int, r: int) -> str:
    return os.path.join(directory, f"agent-{n}-{r}.npz")


def env_path(directory: str, r: int) -> str:
    return os.path.join(directory, f"env-{r}.json")


def topology_path(directory: str, first: int) -> str:
    return os.path.join(directory, f"topology-{first}.json")


def listing(directory: str) -> dict:
    """What ``directory`` holds: {"env": rounds, "topology": first rounds, "agents": {n:
    rounds}}, each sorted."""
    out = {"env": [], "topology": [], "agents": {}}
    try:
        names = os.listdir(directory)
    except FileNotFoundError:
        return out
    for name in names:
        m = _NAME.match(name)
        if m is None:
            continue
        r = int(m.group(3))
        if m.group(2) is not None:
            if m.group(4) == "npz":
                out["agents"].setdefault(int(m.group(2)), []).append(r)
        elif m.group(4) == "json":
            out[m.group(1)].append(r)
    for rounds in (out["env"], out["topology"], *out["agents"].values()):
        rounds.sort()
    return out


def write_doc(path: str, doc: dict) -> None:
    atomic_write(path, (json.dumps(doc, separators=(",", ":"), default=_jsonable) + "\n")
                 .encode())


def link_as(point: str, path: str) -> None:
    """``path`` becomes a second name of the snapshot ``point`` (an agent's own checkpoint is
    its latest snapshot), renamed over whatever ``path`` was: no second copy is written."""
    tmp = f"{path}.link-{os.getpid()}"
    if os.path.lexists(tmp):
        os.unlink(tmp)
    os.link(point, tmp)
    os.replace(tmp, path)


def prune(directory: str, kind: str, keep: int) -> None:
    """Remove all but the ``keep`` newest files of ``kind`` ("env", "topology" or
    "agent-<n>")."""
    found = listing(directory)
    if kind.startswith("agent-"):
        rounds = found["agents"].get(int(kind[6:]), [])
        path = lambda r: agent_path(directory, int(kind[6:]), r)  # noqa: E731
    else:
        rounds = found[kind]
        path = (lambda r: env_path(directory, r)) if kind == "env" else \
            (lambda r: topology_path(directory, r))
    for r in rounds[:-keep] if keep else rounds:
        try:
            os.unlink(path(r))
        except FileNotFoundError:
            pass
