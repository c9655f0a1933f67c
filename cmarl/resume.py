"""`cmarl run --resume DIR`: the run of DIR goes on from its last resume point, every role
restarted from its snapshot there (runtime/snapshots.py), as if it had never stopped.

``plan`` reads DIR and chooses the point; it writes nothing, so a refusal (a completed run, no
resume point, a damaged file, a --set that would change the run) leaves DIR as it was.
``prepare`` then puts each role's state of that point where the role resumes from it: the
environment's, the topology's and the recorder's checkpoint files, metrics.csv cut to the rows
before the point, the events after it dropped, and the snapshots after it removed (they belong
to the lost stretch; a later resume must not mix them with this one's).

The point R is the latest round for which the environment, the topology and every agent of
the environment's market have a snapshot, and metrics.csv holds every row before R. The agents
report round R again, so row R is written anew.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from types import SimpleNamespace

from runtime import snapshots
from runtime.config import Config, ConfigError, load_config
from runtime.files import AppendLog, StateFileError, StateLog, atomic_write

# Config keys a resume may change: they say how the processes wait and watch, and never what
# the run computes.
MAY_CHANGE = ("round_deadline", "lease_ms", "token_grace")


class ResumeError(StateFileError):
    """DIR cannot be resumed (one line: what and why)."""


@dataclass
class Plan:
    out_dir: str
    cfg: Config
    run_id: str
    point: int  # the resume point R: rounds before it are done
    market: list  # the agents that act at step R + 1
    topology_first: int  # the first round of the topology's snapshot
    env_doc: dict
    topology_doc: dict
    rows: bytes  # metrics.csv's header and its rows before R
    last_eval: list | None  # (round, J, G) of the last evaluation row kept
    records: list  # the recorder's events and restarts, as its log holds them

    @property
    def checkpoint_dir(self) -> str:
        return os.path.join(self.out_dir, "checkpoints")


def _read_json(path: str, what: str) -> dict:
    try:
        with open(path, "rb") as fh:
            doc = json.loads(fh.read())
    except FileNotFoundError:
        raise ResumeError(f"{path} is missing: {what}") from None
    except (OSError, ValueError, RecursionError) as exc:
        raise ResumeError(f"{path} is damaged: {exc}") from None
    if not isinstance(doc, dict):
        raise ResumeError(f"{path} is damaged: not a JSON object")
    return doc


def config_of(out_dir: str, overrides: dict) -> Config:
    """DIR's config, with ``overrides`` of the MAY_CHANGE keys only."""
    path = os.path.join(out_dir, "config.toml")
    if not os.path.isfile(path):
        raise ResumeError(f"{out_dir} is not a run directory of cmarl run (no config.toml)")
    try:
        saved = load_config(None, path)
    except ConfigError as exc:
        raise ResumeError(f"{path}: {exc}") from None
    cfg = load_config(None, path, overrides)  # a bad key or value: ConfigError, exit 2
    before, after = saved.to_dict(), cfg.to_dict()
    refused = sorted(k for k in before.keys() | after.keys()
                     if before.get(k) != after.get(k) and k not in MAY_CHANGE)
    if refused:
        raise ResumeError(f"--resume continues the run of {out_dir} as it was configured; "
                          f"{', '.join(refused)} would change it (a resume may change only "
                          f"{', '.join(MAY_CHANGE)})")
    if cfg.transport != "zenoh":
        raise ResumeError(f"{out_dir} is a loopback run: it runs in one process and keeps no "
                          f"checkpoints to resume from")
    return cfg


def _rows(out_dir: str, log_every: int):
    """metrics.csv's bytes as whole lines, and the round of each row."""
    path = os.path.join(out_dir, "metrics.csv")
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        raise ResumeError(f"{path} is missing: nothing was recorded to continue") from None
    except OSError as exc:
        raise ResumeError(f"{path}: {exc.strerror}") from None
    lines = data[:data.rfind(b"\n") + 1].splitlines(keepends=True)
    if not lines or not lines[0].startswith(b"round,live,"):
        raise ResumeError(f"{path} is not a metrics file of cmarl")
    rounds = []
    for i, line in enumerate(lines[1:]):
        try:
            r = int(line.split(b",", 1)[0])
        except ValueError:
            raise ResumeError(f"{path} is damaged at line {i + 2}") from None
        if rounds and r <= rounds[-1]:
            raise ResumeError(f"{path} is damaged at line {i + 2}: rounds out of order")
        rounds.append(r)
    return lines, rounds


def plan(out_dir: str, overrides: dict | None = None) -> Plan:
    """What a resume of ``out_dir`` would do; ResumeError (nothing written) if it cannot."""
    if not os.path.isdir(out_dir):
        raise ResumeError(f"{out_dir} does not exist")
    summary = os.path.join(out_dir, "summary.json")
    if os.path.exists(summary) and _read_json(summary, "").get("completed", True) is not False:
        raise ResumeError(f"{out_dir} holds a completed run (summary.json): nothing to resume")
    running = _still_running(out_dir)
    if running:
        raise ResumeError(f"the run of {out_dir} is still running (pid {running}); stop it "
                          f"first")
    cfg = config_of(out_dir, dict(overrides or {}))
    run_id = _read_json(os.path.join(out_dir, "endpoint.json"),
                        "the run's id is kept there").get("run")
    if not isinstance(run_id, str) or not run_id:
        raise ResumeError(f"{out_dir}/endpoint.json names no run id")
    folder = snapshots.folder(os.path.join(out_dir, "checkpoints"))
    found = snapshots.listing(folder)
    if not found["env"]:
        raise ResumeError(f"{out_dir} holds no resume point ({folder} has no snapshot of the "
                          f"environment; a run keeps one every checkpoint_every = "
                          f"{cfg.checkpoint_every} rounds)")
    lines, rounds = _rows(out_dir, cfg.log_every)
    last_row = rounds[-1] if rounds else -1
    why = []
    for r in reversed(found["env"]):
        if last_row < r - cfg.log_every:
            why.append(f"round {r}: metrics.csv ends at row {last_row}")
            continue
        path = snapshots.env_path(folder, r)
        doc = _read_json(path, "")
        market = doc.get("market")
        if doc.get("run") != run_id or doc.get("k") != r + 1 or not isinstance(market, list):
            raise ResumeError(f"{path} is damaged: not the environment of run {run_id!r} at "
                              f"step {r + 1}")
        lacking = [n for n in market if r not in found["agents"].get(n, [])]
        if lacking:
            why.append(f"round {r}: no snapshot of agent{'s' if len(lacking) > 1 else ''} "
                       f"{', '.join(map(str, lacking))}")
            continue
        firsts = [f for f in found["topology"] if f <= r]
        if not firsts:
            why.append(f"round {r}: no snapshot of the topology")
            continue
        tpath = snapshots.topology_path(folder, firsts[-1])
        tdoc = _read_json(tpath, "")
        if tdoc.get("run") != run_id or tdoc.get("sent_until") != firsts[-1]:
            raise ResumeError(f"{tpath} is damaged: not the topology of run {run_id!r}")
        if tdoc.get("members") != market:
            # a join or leave between the draw of that batch and R: the batches drawn again
            # from it would hold other members than the ones the run drew them over
            why.append(f"round {r}: the membership changed just before it")
            continue
        _check_roles(cfg, run_id, path, doc, tpath, tdoc)
        _check_agents(cfg, folder, market, r, run_id)
        kept = [line for line, row in zip(lines[1:], rounds) if row < r]
        try:
            last_eval = _last_eval(lines[0], kept, cfg)
        except (ValueError, IndexError):
            raise ResumeError(f"{out_dir}/metrics.csv is damaged: a row before round {r} is "
                              f"not whole") from None
        events = os.path.join(out_dir, "checkpoints", "recorder.jsonl.events")
        records = AppendLog(events).load() if os.path.exists(events) else []
        return Plan(out_dir, cfg, run_id, r, [int(n) for n in market], firsts[-1], doc, tdoc,
                    b"".join([lines[0], *kept]), last_eval, records)
    raise ResumeError(f"{out_dir} holds no resume point every role reached: "
                      + "; ".join(why[:3]))


def _still_running(out_dir: str) -> int | None:
    """A pid of processes.json still running a role of this directory's run, if any (its
    command line names the directory's config; a recycled pid does not)."""
    try:
        with open(os.path.join(out_dir, "processes.json")) as fh:
            procs = json.load(fh)
    except (OSError, ValueError):
        return None
    config = os.path.realpath(os.path.join(out_dir, "config.toml"))
    for p in procs if isinstance(procs, list) else []:
        pid = p.get("pid") if isinstance(p, dict) else None
        if not isinstance(pid, int):
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                argv = fh.read().split(b"\0")
        except OSError:
            continue
        if any(a.endswith(b"config.toml") and
               os.path.realpath(a.decode(errors="replace")) == config for a in argv):
            return pid
    return None


def resumable(out_dir: str) -> int | None:
    """The round a resume of ``out_dir`` would go back to, or None if it would be refused."""
    try:
        return plan(out_dir).point
    except (ResumeError, ConfigError):
        return None


def _check_roles(cfg: Config, run_id: str, env_path: str, env_doc: dict, topology_path: str,
                 topology_doc: dict) -> None:
    """The environment's and the topology's snapshots, read as each role reads its checkpoint
    when it resumes: a damaged one is refused now, before anything is written."""
    import numpy as np

    from environment import game_from_config
    from environment.server import EnvironmentServer
    from runtime.config import max_agents
    from runtime.keys import Keys
    from topology.service import TopologyService
    from topology.weights import generator_from_config

    keys, rng = Keys(run_id), np.random.default_rng(0)
    offline = SimpleNamespace(tokens_follow_links=False)  # no transport: nothing is sent
    quiet = lambda text: None  # noqa: E731
    try:
        EnvironmentServer(cfg, game_from_config(cfg), offline, keys, rng, range(cfg.agents),
                          log=quiet)._restore(env_doc, env_path)
        TopologyService(cfg, generator_from_config(cfg), offline, keys, rng, range(cfg.agents),
                        max_agents(cfg), log=quiet)._restore(topology_doc, topology_path)
    except StateFileError as exc:
        raise ResumeError(str(exc)) from None


def _check_agents(cfg: Config, folder: str, market, r: int, run_id: str) -> None:
    """Each agent's snapshot of round r is readable, this run's and this config's."""
    from agent.checkpoint import CheckpointError, load_point
    from agent.learner import learner_from_config
    from environment import game_from_config

    game = game_from_config(cfg)
    for n in market:
        try:
            load_point(os.path.dirname(folder), n, r, learner_from_config(n, cfg, game),
                       run_id, cfg)
        except CheckpointError as exc:
            raise ResumeError(str(exc)) from None


def _last_eval(header: bytes, kept: list, cfg: Config):
    """(round, J, G) of the last evaluation row among ``kept``, as the recorder keeps it."""
    cols = header.decode().rstrip("\n").split(",")
    j = cols.index("J")
    g = [i for i, c in enumerate(cols) if c == "G" or c.startswith("G_")]
    for line in reversed(kept):
        cells = line.decode().rstrip("\n").split(",")
        if cells[j]:
            return [int(cells[0]), float(cells[j]), [float(cells[i]) for i in g]]
    return None


def prepare(p: Plan) -> None:
    """Put every role's state of the point where it resumes from (see the module's text)."""
    d = p.checkpoint_dir
    folder = snapshots.folder(d)
    _state_line(os.path.join(d, "environment.jsonl"), "cmarl-environment", p.env_doc)
    _state_line(os.path.join(d, "topology.jsonl"), "cmarl-topology", p.topology_doc)
    _state_line(os.path.join(d, "recorder.jsonl"), "cmarl-recorder", {
        "run": p.run_id, "steps": p.cfg.steps, "market": p.market,
        "joined_at": {str(n): -1 for n in p.market}, "tick_round": p.point,
        "latest_report": p.point - p.cfg.log_every, "last_eval": p.last_eval})
    events = os.path.join(d, "recorder.jsonl.events")
    records = [e for e in p.records if e.get("kind") != "event" or e.get("round", 0) <= p.point]
    atomic_write(events, b"".join((json.dumps(e, separators=(",", ":")) + "\n").encode()
                                  for e in records))
    atomic_write(os.path.join(p.out_dir, "metrics.csv"), p.rows)
    found = snapshots.listing(folder)
    later = [snapshots.env_path(folder, r) for r in found["env"] if r > p.point] + \
        [snapshots.topology_path(folder, f) for f in found["topology"] if f > p.topology_first] + \
        [snapshots.agent_path(folder, n, r) for n, rs in found["agents"].items() for r in rs
         if r > p.point]
    for path in later:
        os.unlink(path)
    for n in p.market:  # an agent restarted alone later resumes from R, not the lost stretch
        snapshots.link_as(snapshots.agent_path(folder, n, p.point),
                          os.path.join(d, f"agent-{n}.npz"))
    summary = os.path.join(p.out_dir, "summary.json")
    if os.path.exists(summary):  # the interrupted run's: the resumed one writes its own
        os.unlink(summary)


def mark(recorder, p: Plan) -> None:
    """The resumed run's recorder records the resume as a restart of the whole run, at R."""
    recorder.restart_role, recorder.restart_round = "run", p.point
    recorder.restart_reason = f"cmarl run --resume: every role from round {p.point}"


def _state_line(path: str, kind: str, doc: dict) -> None:
    """``doc`` as the one state of the StateLog at ``path``, as its role reads it back."""
    log = StateLog(path, kind)
    log.save(doc)  # its first save writes the file whole, renamed over the old one
    log.close()
