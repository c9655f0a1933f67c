"""The lab's commands in the `cmarl` command line: ``cmarl sweep`` and ``cmarl bench``."""

from __future__ import annotations

import os


# -- registration ---------------------------------------------------------------------------------


def add_commands(sub) -> dict:
    """Add the lab's subparsers to ``sub``; return {command name: function(args) -> exit
    code}. The commands' modules are imported when one runs, not here."""
    p = sub.add_parser("sweep", help="seeds x grid of config keys in parallel workers, "
                                     "with an aggregate over seeds")
    p.add_argument("--preset", default=None,
                   help="a preset of cmarl run (default: the game's tuned one)")
    p.add_argument("--config", metavar="FILE", help="TOML file of config keys")
    p.add_argument("--agents", type=int, metavar="N")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key in every run (repeatable)")
    p.add_argument("--seeds", default="0-4", help="seeds, e.g. 0-4 or 0,3,7 (default 0-4)")
    p.add_argument("--steps", type=int, metavar="T", help="learning rounds of every run")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="a config key and its values; several --grid make a product")
    p.add_argument("--mode", default="distributed",
                   help="distributed, centralized, independent, or a comma list of them")
    p.add_argument("--engine", default="fast", choices=("fast", "loopback"),
                   help="fast (vectorised, default) or loopback (the per-agent runtime)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="worker processes (default min(2, cores))")
    p.add_argument("--log-every", type=int, metavar="L", help="rounds between metric rows")
    p.add_argument("--eval-every", type=int, metavar="E", help="rounds between exact evals")
    p.add_argument("--no-run-figures", action="store_true",
                   help="no figures in the run directories (the aggregate figure is drawn)")
    p.add_argument("--out", required=True, metavar="DIR", help="sweep directory")
    p.add_argument("--quiet", action="store_true")

    p = sub.add_parser("bench", help="rounds/s and memory of the fast path and the per-agent "
                                     "runtime against N; exact evaluator time; Zenoh")
    p.add_argument("--preset", default="tuned")
    p.add_argument("--sizes", default="5,10,20,50", help="agent counts (default 5,10,20,50)")
    p.add_argument("--steps", type=int, default=20000, help="rounds of each fast-path run")
    p.add_argument("--loopback-steps", type=int, default=2000,
                   help="rounds of each loopback run")
    p.add_argument("--zenoh-steps", type=int, default=500,
                   help="rounds of each Zenoh run")
    p.add_argument("--zenoh-sizes", default="5,10",
                   help="agent counts of the Zenoh runs (N + 3 processes each; default 5,10)")
    p.add_argument("--no-zenoh", action="store_true", help="skip the Zenoh figures")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    p.add_argument("--out-dir", metavar="DIR", help="keep the bench runs' directories here")
    return {"sweep": _lazy("sweep", "cmd_sweep"), "bench": _lazy("bench", "cmd_bench")}


def _lazy(module: str, name: str):
    def command(args) -> int:
        import importlib

        return getattr(importlib.import_module(f"lab.{module}"), name)(args)

    return command
