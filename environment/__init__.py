"""Games for cmarl: the constrained Markov game interface and the Cournot game of the seed."""

from __future__ import annotations

from .cournot import Cournot
from .game import ConstrainedMarkovGame

__all__ = ["Cournot", "ConstrainedMarkovGame", "make_game", "GAMES"]

GAMES = {"cournot": Cournot}


def make_game(name: str, **kwargs) -> ConstrainedMarkovGame:
    """Build the game called ``name`` with constructor keyword arguments ``kwargs``."""
    try:
        cls = GAMES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown game {name!r}; known games: {sorted(GAMES)}") from None
    return cls(**kwargs)
