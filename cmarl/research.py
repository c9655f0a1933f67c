"""Research commands (sweep, bench): registered into the `cmarl` CLI by ``add_commands``."""

from __future__ import annotations


def add_commands(sub) -> dict:
    """Add subparsers to ``sub``; return {command name: function(args) -> exit code}."""
    return {}
