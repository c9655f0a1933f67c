"""Games for cmarl: the constrained Markov game interface, the built-in games (Cournot, the
seed's; wireless, two constraints) and whatever plug-ins registered under ``cmarl.games``."""

from __future__ import annotations

from runtime.config import ConfigError
from runtime.games import GameLookupError, game_class, names

from .game import ConstrainedMarkovGame, JointModel

__all__ = ["ConstrainedMarkovGame", "JointModel", "make_game", "game_from_config", "names"]


def make_game(name: str, n_agents: int = 5, **params) -> ConstrainedMarkovGame:
    """The game called ``name`` for a market of ``n_agents``, with its parameters ``params``
    (the rest its defaults); ValueError for an unknown game or parameters it refuses."""
    try:
        cls = game_class(name)
    except GameLookupError as exc:
        raise ValueError(str(exc)) from None
    return cls.from_params(n_agents, cls.Params(**params))


def game_from_config(cfg) -> ConstrainedMarkovGame:
    """The game a run's config describes (every process of a run builds the same one); a
    ConfigError that says what to change where the game refuses its parameters."""
    try:
        cls = game_class(cfg.game)
        return cls.from_params(cfg.agents, cls.Params(**dict(cfg.game_params)))
    except (GameLookupError, TypeError, ValueError) as exc:
        raise ConfigError(f"game {cfg.game!r}: {exc}") from None
