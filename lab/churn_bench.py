"""State under churn: a run with a leave and a join every few rounds, printing at intervals the
events so far, the bytes of every role's checkpoint, the process's resident memory and the
rounds per second of the interval. Every role's code is the runtime's own, on the in-process
loopback bus (one process: the memory figure is all of them together), with checkpoints on,
so that the recorder, the environment and the topology save at every change as they do in
their own processes. A piece of state that grows with the events shows as a column that does.

    python3 -m lab.churn_bench [--events 10000] [--every 3] [--report-every 1000]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _bytes(folder: str) -> dict[str, tuple[int, int]]:
    """Each checkpoint file's (bytes, bytes of its last line: the state a restart reads)."""
    out = {}
    for name in sorted(os.listdir(folder)):
        with open(os.path.join(folder, name), "rb") as fh:
            data = fh.read()
        lines = data.rstrip(b"\n").rsplit(b"\n", 1)
        out[name] = (len(data), len(lines[-1]) if data else 0)
    return out


def churn(events: int, every: int, report_every: int, preset: str = "paper", out=print) -> list:
    """Run until ``events`` joins and leaves have happened (one leave and one join every
    ``every`` rounds); returns the printed rows as tuples."""
    from cmarl.loopback_run import LoopbackRun
    from runtime.config import load_config

    rows = []
    with tempfile.TemporaryDirectory(prefix="cmarl-churn-") as tmp:
        steps = events // 2 * every + 10 * every
        cfg = load_config(preset, None, {"steps": steps, "log_every": 1, "eval_every": steps})
        ckpt = os.path.join(tmp, "checkpoints")
        os.makedirs(ckpt)
        run = LoopbackRun(cfg, os.path.join(tmp, "run"), quiet=True, checkpoints=ckpt)
        run.start()
        out("| round | events | recorder checkpoint: file / state (B) | its event log (B) | "
            "environment: file / state (B) | topology: file / state (B) | resident memory (MB) "
            "| rounds/s |")
        out("|---|---|---|---|---|---|---|---|")
        victim, t0, r0, next_report = 0, time.perf_counter(), 0, report_every
        while len(run.recorder.events) < events and not run.env.finished:
            run.advance(until=run.env.k + every)
            live = [a for a in run.agents if not a.finished]
            if len(live) > 2:
                a = live[victim % len(live)]
                a.transport.close()  # a SIGKILL: its token goes, liveliness tells everyone
                a.finished = True
                victim += 1
            run.agents = [a for a in run.agents if not a.finished]
            run.add_agent()
            if len(run.recorder.events) >= next_report:
                next_report += report_every
                now, r = time.perf_counter(), run.env.k
                sizes = _bytes(ckpt)
                def both(name):
                    size, state = sizes.get(name, (0, 0))
                    return f"{size} / {state}"

                row = (r, len(run.recorder.events), both("recorder.jsonl"),
                       sizes.get("recorder.jsonl.events", (0, 0))[0], both("environment.jsonl"),
                       both("topology.jsonl"), round(_rss_mb(), 1),
                       round((r - r0) / (now - t0), 1))
                rows.append(row)
                out("| " + " | ".join(str(x) for x in row) + " |")
                t0, r0 = now, r
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--events", type=int, default=10_000)
    ap.add_argument("--every", type=int, default=3, help="rounds between a leave and a join")
    ap.add_argument("--report-every", type=int, default=1000, help="events between rows")
    ap.add_argument("--preset", default="paper")
    args = ap.parse_args(argv)
    if args.events < 2 or args.every < 1 or args.report_every < 1:
        print("lab.churn_bench: --events >= 2, --every >= 1 and --report-every >= 1",
              file=sys.stderr)
        return 2
    churn(args.events, args.every, args.report_every, args.preset)
    return 0


if __name__ == "__main__":
    sys.exit(main())
