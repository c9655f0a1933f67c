"""`cmarl status`: the state of a running experiment, from its recorder's status query."""

from __future__ import annotations

import json
import sys

from runtime.keys import Keys
from runtime.messages import Document, MessageError, decode
from runtime.shell import session_for
from runtime.transport import TransportError


def main(args) -> int:
    keys = Keys(args.run)
    with session_for(args, mode="client", listen=[]) as t:
        try:
            doc = decode(t.query(keys.status, b"", timeout=args.connect_timeout), Document)
        except (TransportError, MessageError) as exc:
            print(f"cmarl status: no recorder of run {args.run!r} answers: {exc}",
                  file=sys.stderr)
            return 1
    try:
        text = format_status(json.loads(doc.body))
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        print(f"cmarl status: the status of run {args.run!r} is not a status document "
              f"({type(exc).__name__}: {exc})", file=sys.stderr)
        return 1
    print(text)
    return 0


def format_status(s: dict) -> str:
    lines = [f"run {s['run']}: round {s['round']} of {s['steps']}, "
             f"{len(s['live_agents'])} agents live: {s['live_agents']}"]
    for n, lam in sorted(s["multipliers"].items(), key=lambda kv: int(kv[0])):
        lines.append(f"  agent {n}: lambda = " + ", ".join(f"{x:.6g}" for x in lam))
    spread = s.get("lambda_spread")
    lines.append("  lambda spread (max - min): " + ("-" if spread is None else f"{spread:.3e}"))
    if s.get("J") is not None:
        lines.append(f"  exact J = {s['J']:.6g} at round {s['eval_round']}, G = "
                     + ", ".join(f"{g:.6g}" for g in s["G"]))
    events = s.get("events", [])[-10:]
    for e in events:
        lines.append(f"  event: round {e['round']}: agent {e['agent']} {e['event']} ({e['reason']})")
    for r in s.get("restarts", [])[-10:]:
        lines.append(f"  restart: round {r['round']}: the {r['role']} ({r['reason']})")
    total = s.get("events_total", len(events))
    if total > len(events):
        lines.append(f"  ({total} events in all; the run's summary.json will list them)")
    return "\n".join(lines)
