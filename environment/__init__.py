"""Games for cmarl: the constrained Markov game interface and the Cournot game of the seed."""

from __future__ import annotations

from .cournot import Cournot
from .game import ConstrainedMarkovGame

__all__ = ["Cournot", "ConstrainedMarkovGame", "make_game", "game_from_config", "GAMES"]

GAMES = {"cournot": Cournot}


def make_game(name: str, **kwargs) -> ConstrainedMarkovGame:
    """Build the game called ``name`` with constructor keyword arguments ``kwargs``."""
    try:
        cls = GAMES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown game {name!r}; known games: {sorted(GAMES)}") from None
    return cls(**kwargs)


def game_from_config(cfg) -> ConstrainedMarkovGame:
    """The game a run's config describes (every process of a run builds the same one)."""
    return make_game(cfg.game, n_agents=cfg.agents, m=list(cfg.m), m_default=cfg.m_default,
                     b=cfg.b, h=cfg.h, features=cfg.features, feature_seed=cfg.feature_seed,
                     noise=cfg.noise)
