"""The recorder role: turns the agents' reports into metrics.csv, one row per logged round.

A row holds each agent's multiplier, their spread (max - min), the critic disagreement (root mean
square distance of the critics to their mean) and, at evaluation rounds, the exact J and G of the
joint policy the agents reported. It holds no wall-clock value, so two runs with the same seed
write the same bytes. Each row is written with a single write and flushed: a crash leaves whole
rows only.

With a checkpoint path (a recorder in its own process), it saves what it knows of the run besides
metrics.csv (the market, the events, the restarts) whenever that changes, and a recorder started on
that file continues metrics.csv where it ends. The events and restarts are appended to a log of
their own beside it, one line each, so that a save costs the same at the ten-thousandth event as
at the first. The agents send their recent reports again when they
see it come back, and the environment starts no step while it is away: no row is lost.

The recorder is an observer, not a learner: it sees what agents publish for measurement
(multipliers and critics, which they gossip anyway, and their policy tables at evaluation
rounds), never their costs or their generators.
"""

from __future__ import annotations

import time

import numpy as np

from runtime.config import Config, max_agents
from runtime.files import AppendLog, StateFileError, StateLog, fields_of
from runtime.keys import Keys
from runtime.messages import TICK_SLACK, Document, Event, Report, Restart, Tick
from runtime.role import Role, TokenGrace
from environment.evaluation import evaluator
from runtime.transport import Transport

from .metrics import MetricsFile, multiplier_spread

MAX_EVENTS = 100_000  # joins and leaves a run keeps (summary.json); further ones are counted
MAX_REASON = 200  # characters of an event's reason kept
RESENT_EVENTS = 1000  # the latest events an event sent again is matched against
STATUS_EVENTS = 100  # the last events a status document carries


class Recorder(Role):
    name = "recorder"

    KIND = "cmarl-recorder"

    @classmethod
    def from_config(cls, cfg: Config, game, transport: Transport, keys: Keys, out_dir: str,
                    log=None, checkpoint: str | None = None) -> "Recorder":
        """The run's recorder, writing ``out_dir``/metrics.csv; when ``checkpoint`` names a
        saved one of this run, continuing it."""
        rec = cls(transport, keys, out_dir, max_agents(cfg), game.n_constraints, game.b,
                  cfg.steps, cfg.log_every, evaluator(game), range(cfg.agents),
                  (game.n_states, game.n_actions, game.critic_dim), log=log,
                  checkpoint=checkpoint)
        rec.effective = cfg.dual != "paper"  # the PID's step 1 uses lambda_eff: a column each
        rec.grace = TokenGrace.of(cfg, transport)
        saved = rec.state_log.load(keys.run_id) if rec.state_log else None
        if saved is not None:
            rec._restore(saved, checkpoint)
        elif rec.history is not None:
            rec.history.remove()  # a new run: no events of another run's
        return rec

    def __init__(self, transport: Transport, keys: Keys, out_dir: str, max_agents: int,
                 n_constraints: int, b, steps: int, log_every: int, evaluate, initial_agents,
                 shapes: tuple[int, int, int], log=None, checkpoint: str | None = None):
        super().__init__(transport, keys, log)
        self.out_dir = out_dir
        self.max_agents = max_agents
        self.K = n_constraints
        self.b = np.asarray(b, dtype=float)
        self.steps = steps
        self.log_every = log_every
        self.evaluate = evaluate  # (policy tables (N,S,A), agent ids) -> (J, G)
        self.pending: dict[int, dict[int, Report]] = {}
        self.market: set[int] = set(initial_agents)  # who acts, as the environment's ticks say
        self.joined_at: dict[int, int] = {n: -1 for n in initial_agents}  # step it entered
        self.effective = False  # whether metrics.csv has the effective multipliers' columns
        self.n_states, self.n_actions, self.critic_dim = shapes
        self.dead: set[int] = set()
        self.events: list[dict] = []
        self.unreported: set[int] = set()  # market agents the rows are written without
        # of other roles: told by the role that resumed, or by the launcher (the router)
        self.restarts: list[dict] = []
        self.last_eval = None  # (round, J, G)
        self.latest_report = 0
        self.tick_round = 0
        self.metrics: MetricsFile | None = None  # opened by start()
        self.state_log = StateLog(checkpoint, self.KIND) if checkpoint else None
        self.history = AppendLog(checkpoint + ".events") if checkpoint else None
        self.resumed = False
        self.first_row = -1
        self.restart_reason = ""  # why we were restarted, as our supervisor tells it
        self.restart_role = "recorder"  # "run": the whole run resumed (cmarl run --resume)
        self.restart_round: int | None = None  # where that resume began (default: our last row)
        self.clock = time.monotonic
        self.grace = TokenGrace(0.0)  # from_config sets the run's

    # -- checkpoint -------------------------------------------------------------------------------

    def _save(self) -> None:
        if self.state_log is None:
            return
        self.state_log.save({
            "run": self.keys.run_id, "steps": self.steps, "market": sorted(self.market),
            "joined_at": {str(n): r for n, r in self.joined_at.items()},
            "tick_round": self.tick_round, "latest_report": self.latest_report,
            "last_eval": self.last_eval})

    def _remember(self, kind: str, entry: dict) -> None:
        """An event or a restart: kept, and appended to the checkpoint's log of them."""
        (self.events if kind == "event" else self.restarts).append(entry)
        if self.history is not None:
            self.history.append({"kind": kind, **entry})

    def note_restart(self, role: str, round_: int, reason: str) -> None:
        """A restart the recorder learns of other than by a message (the router's, from the
        launcher that restarted it)."""
        self._remember("restart", {"role": role, "round": int(round_), "reason": reason})
        self._save()

    def _restore(self, doc: dict, path: str) -> None:
        with fields_of(path):
            if doc["steps"] != self.steps:
                raise StateFileError(f"{path} was saved by a run of {doc['steps']} steps")
            self.market = {int(n) for n in doc["market"]}
            self.joined_at = {int(n): int(r) for n, r in doc["joined_at"].items()}
            self.tick_round, self.latest_report = int(doc["tick_round"]), int(doc["latest_report"])
        log = self.history.path
        with fields_of(path):  # a checkpoint of an earlier cmarl held them in its state line
            older = [{"kind": "event", **e} for e in doc.get("events", [])] + \
                [{"kind": "restart", **r} for r in doc.get("restarts", [])]
        with fields_of(log):
            records = self.history.load()
            for e in older if older and not records else []:
                self.history.append(e)
            for e in records or older:
                if e["kind"] == "event":
                    self.events.append({"round": int(e["round"]), "agent": int(e["agent"]),
                                        "event": str(e["event"]), "reason": str(e["reason"])})
                elif e["kind"] == "restart":
                    self.restarts.append({"role": str(e["role"]), "round": int(e["round"]),
                                          "reason": str(e["reason"])})
                else:
                    raise StateFileError(f"{log} holds a record of kind {e['kind']!r}")
        with fields_of(path):
            last = doc["last_eval"]
            self.last_eval = None if last is None else (
                int(last[0]), float(last[1]), [float(g) for g in last[2]])
        self.resumed = True

    @property
    def progress(self) -> int:
        """Where the run is, as far as we know: the last tick's step or the latest report's
        round, whichever is later (after a cut-off of our own link, reports tell us first)."""
        return max(self.tick_round, self.latest_report)

    # the metrics file's account of what it wrote: the last row, how many, the final values
    @property
    def last_row(self) -> int:
        return -1 if self.metrics is None else self.metrics.last_row

    @property
    def rows_written(self) -> int:
        return 0 if self.metrics is None else self.metrics.rows_written

    @property
    def final(self) -> dict | None:
        return None if self.metrics is None else self.metrics.final

    def start(self) -> None:
        try:
            self.metrics = MetricsFile(self.out_dir, self.max_agents, self.K, resume=self.resumed,
                                       effective=self.effective)
        except ValueError as exc:
            raise StateFileError(str(exc)) from None
        self.first_row = self.last_row  # a resumed recorder times the rounds it saw
        if self.resumed:
            self._remember("restart", {"role": self.restart_role,
                                       "round": self.last_row if self.restart_round is None
                                       else self.restart_round,
                                       "reason": self.restart_reason or "resumed"})
            self.log(f"resumes after row {self.last_row} of {self.out_dir}/metrics.csv")
        self._save()
        t = self.transport
        self._handles = [
            t.subscribe(self.keys.reports, self.on_report),
            t.subscribe(self.keys.event, self.on_event),
            t.subscribe(self.keys.restart, self.on_restart),
            t.subscribe(self.keys.tick, self.on_tick),
            t.subscribe(self.keys.stop, self.on_stop),
            t.watch_liveliness(self.keys.alive_agents, self.on_liveliness),
            t.serve(self.keys.status, self.on_status),
            t.declare_token(self.keys.alive_role("recorder")),
        ]

    def close(self) -> None:
        super().close()
        if self.metrics is not None:
            self.metrics.close()
        if self.state_log is not None:
            self.state_log.close()
            self.history.close()

    def on_stop(self, key: str, payload: bytes) -> None:
        super().on_stop(key, payload)
        if self.finished:
            self.flush_all()

    def on_event(self, key: str, payload: bytes) -> None:
        msg = self.decode(payload, Event)
        if msg is None:
            return
        if msg.agent >= self.max_agents:
            return self.drop("event of an id beyond max_agents")
        if msg.round > self.steps + 1:
            return self.drop("event of a step past the run's end", f"step {msg.round}")
        entry = {"round": msg.round, "agent": msg.agent, "event": msg.what,
                 "reason": msg.reason[:MAX_REASON]}
        if entry in self.events[-RESENT_EVENTS:]:
            return  # the environment's again, after we were away: we have it
        if len(self.events) >= MAX_EVENTS:
            return self.drop(f"event beyond the {MAX_EVENTS} a run keeps")
        self._remember("event", entry)
        self._save()

    def on_restart(self, key: str, payload: bytes) -> None:
        msg = self.decode(payload, Restart)
        if msg is None:
            return
        if msg.role not in ("env", "topology"):
            return self.drop("restart of a role that does not resume", msg.role[:40])
        if msg.round > self.steps + 1:
            return self.drop("restart at a step past the run's end", f"step {msg.round}")
        if len(self.restarts) >= MAX_EVENTS:
            return self.drop(f"restart beyond the {MAX_EVENTS} a run keeps")
        self._remember("restart", {"role": msg.role, "round": msg.round,
                                   "reason": msg.reason[:MAX_REASON]})
        self._save()

    def on_tick(self, key: str, payload: bytes) -> None:
        msg = self.decode(payload, Tick)
        if msg is None:
            return
        if msg.round < self.tick_round:
            return self.drop("tick of a past step")
        if msg.round > self.steps + 1 or msg.round > self.progress + TICK_SLACK:
            return self.drop("tick too far ahead of the run", f"step {msg.round}")
        if msg.members and msg.members[-1] >= self.max_agents:
            return self.drop("tick lists an id beyond max_agents")
        self.tick_round = msg.round
        before = dict(self.joined_at)
        self.market = set(msg.members)
        for n in self.market:
            self.joined_at.setdefault(n, msg.round)
        for n in list(self.joined_at):
            if n not in self.market:
                del self.joined_at[n]  # a later return is a new join
        if self.joined_at != before:  # a resumed recorder learns the round from reports
            self._save()
        self._flush_ready()

    def status(self) -> dict:
        """A snapshot for `cmarl status`: live agents, round, each multiplier, the spread."""
        f = self.final or {}
        ids = f.get("ids", [])
        lams = f.get("multipliers")
        return {
            "run": self.keys.run_id,
            "round": self.last_row,
            "steps": self.steps,
            "live_agents": sorted(self.market - self.dead),
            "multipliers": {str(n): [float(x) for x in lams[i]] for i, n in enumerate(ids)},
            "lambda_spread": None if lams is None else multiplier_spread(lams),
            "J": self.last_eval[1] if self.last_eval else None,
            "G": self.last_eval[2] if self.last_eval else None,
            "eval_round": self.last_eval[0] if self.last_eval else None,
            "events": self.events[-STATUS_EVENTS:],
            "events_total": len(self.events),
            "restarts": self.restarts[-STATUS_EVENTS:],
        }

    def on_status(self, request: bytes) -> bytes:
        import json

        return Document("status", json.dumps(self.status())).encode()

    def on_liveliness(self, key: str, alive: bool) -> None:
        n = self.keys.agent_of(key)
        if n is None:
            return
        if alive:
            self.grace.back(n, self.clock())
            self.dead.discard(n)
        elif not self.grace.hold(n, self.clock()):
            self._gone(n)

    def _gone(self, n: int) -> None:
        self.dead.add(n)
        self._flush_ready()

    def poll(self, now: float) -> None:
        """A token lost for longer than the grace counts as its agent's end."""
        for n in self.grace.expired(now):
            self._gone(n)
        self.grace.due(now)  # nothing to send again: only the schedule to clear

    def on_report(self, key: str, payload: bytes) -> None:
        msg = self.decode(payload, Report)
        if msg is None:
            return
        if self.keys.agent_of(key) != msg.agent:
            return self.drop("report sender differs from its key")
        if msg.agent >= self.max_agents:
            return self.drop("report from an id beyond max_agents")
        if msg.agent not in self.market:
            return self.drop("report from an agent outside the market")
        if msg.multiplier.shape != (self.K,) or msg.critic.shape != (self.critic_dim,) or (
                msg.effective is not None and msg.effective.shape != (self.K,)):
            return self.drop("report vectors of the wrong size")
        if msg.policy is not None and (msg.n_states, msg.n_actions) != (self.n_states,
                                                                         self.n_actions):
            return self.drop("report policy of the wrong shape")
        if msg.round <= self.last_row:
            return self.drop("report of a row already written", f"round {msg.round}")
        if msg.round > self.steps or (
                msg.round % self.log_every and msg.round != self.steps):
            return self.drop("report of a round that is not pending",
                             f"round {msg.round}, last row {self.last_row}")
        box = self.pending.setdefault(msg.round, {})
        if msg.agent in box:
            return self.drop("duplicate report")
        box[msg.agent] = msg
        self.latest_report = max(self.latest_report, msg.round)
        self._flush_ready()

    def _flush_ready(self) -> None:
        while self.pending:
            r = min(self.pending)
            got = self.pending[r]
            # an agent that entered at step k reports rounds after k only
            # once the environment is at its last step it announces no more leaves: an agent
            # that dies then (its last gossip and report still to come) is known by liveliness
            gone = self.dead if self.tick_round >= self.steps else set()
            expected = {n for n in self.market - gone if self.joined_at.get(n, -1) < r}
            # No timing rule: a row waits for every agent of the market, however late its
            # report (the run's determinism rests on it); one that leaves stops being waited
            # for when the environment's tick says so. Not on our own view of liveliness: if
            # our link to the run is cut, every token seems gone, and rows written then would
            # silently hold a part of the market (such rows wait instead, and the launcher's
            # stall limit fails the run).
            if not expected <= got.keys():
                return
            self._write_row(r, self.pending.pop(r))

    def flush_all(self) -> None:
        while self.pending:
            r = min(self.pending)
            self._write_row(r, self.pending.pop(r))

    @property
    def complete(self) -> bool:
        return self.last_row == self.steps

    def _write_row(self, r: int, reports: dict[int, Report]) -> None:
        # A row written without an agent of the market (its token lost to us at the run's end,
        # or the run's Stop): never silently. Once per absence, an event says who and why: a
        # dead process, or a link to us alone lost while it went on.
        for n in sorted(n for n in self.market if self.joined_at.get(n, -1) < r
                        and n not in reports and n not in self.unreported):
            self.unreported.add(n)
            why = ("its token was lost to the recorder" if n in self.dead else
                   "the run stopped before its report came")
            self.log(f"row {r}: written without agent {n}: {why}")
            self._remember("event", {"round": r, "agent": n, "event": "leave",
                                     "reason": f"no report from round {r} on reached the "
                                               f"recorder ({why})"})
            self._save()
        self.unreported -= set(reports)  # back in a row: a later absence counts again
        ids = sorted(reports)
        lams = np.array([reports[n].multiplier for n in ids])
        critics = [reports[n].critic for n in ids]
        critics = np.stack(critics) if len({c.shape for c in critics}) == 1 else None
        tables = [reports[n].policy_table() for n in ids]
        tables = np.stack(tables) if all(tb is not None for tb in tables) else None
        eff = [reports[n].effective for n in ids]
        eff = np.array(eff) if all(e is not None for e in eff) else None
        J, G = self.metrics.write(r, ids, lams, critics, tables, self.evaluate, eff)
        if J is not None:
            self.last_eval = (r, float(J), [float(g) for g in G])
