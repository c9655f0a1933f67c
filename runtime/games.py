"""The game registry: a game's name to its class, for the built-in games and for plug-ins.

A plug-in package registers its game class under the entry-point group ``cmarl.games``
(``[project.entry-points."cmarl.games"] mygame = "my_game:MyGame"``); after ``pip install`` it
runs wherever cmarl runs: every engine, every role process, sweeps, compose images. The class
follows ``environment.game.GameClass``: a ``Params`` dataclass (the keys of the config table
``[game.<name>]``) and ``from_params(n_agents, params)``.

Classes are named by "module:attribute" strings and imported on first use, so that the floor
imports no game (and a role loads only the game of its run). A built-in name cannot be taken by
a plug-in.
"""

from __future__ import annotations

import importlib
from dataclasses import MISSING, fields

ENTRY_POINT_GROUP = "cmarl.games"
BUILTIN = {
    "cournot": "environment.cournot:Cournot",
    "wireless": "environment.wireless:Wireless",
    "pettingzoo": "environment.pettingzoo:PettingZooGame",  # a hosted ParallelEnv (an extra)
}

_loaded: dict[str, type] = {}
_plugins: dict[str, object] | None = None


class GameLookupError(ValueError):
    """No game of that name, or a game class that cannot be used; the message says why."""


def _entry_points() -> dict[str, object]:
    global _plugins
    if _plugins is None:
        from importlib.metadata import entry_points

        _plugins = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)
                    if ep.name not in BUILTIN}
    return _plugins


def names() -> list[str]:
    """Every game that can run here: the built-in ones, then the installed plug-ins'."""
    return [*BUILTIN, *sorted(_entry_points())]


def game_class(name: str) -> type:
    """The class registered as ``name``; GameLookupError if there is none or it is unusable."""
    cls = _loaded.get(name)
    if cls is not None:
        return cls
    if not isinstance(name, str) or not name:
        raise GameLookupError(f"a game name must be a non-empty string, got {name!r}")
    try:
        if name in BUILTIN:
            module, _, attr = BUILTIN[name].partition(":")
            cls = getattr(importlib.import_module(module), attr)
        else:
            ep = _entry_points().get(name)
            if ep is None:
                raise GameLookupError(f"no game named {name!r}; games here: "
                                      f"{', '.join(names())} (a plug-in registers one under "
                                      f"the entry-point group {ENTRY_POINT_GROUP!r})")
            cls = ep.load()
    except GameLookupError:
        raise
    except Exception as exc:  # a broken plug-in: say which, not a traceback
        raise GameLookupError(f"game {name!r} cannot be loaded: {type(exc).__name__}: "
                              f"{exc}") from None
    params = getattr(cls, "Params", None)
    if params is None or not hasattr(params, "__dataclass_fields__") \
            or not callable(getattr(cls, "from_params", None)):
        raise GameLookupError(f"game {name!r} ({cls!r}) needs a Params dataclass and a "
                              "from_params(n_agents, params) classmethod")
    for f in fields(params):
        if f.default is MISSING:
            raise GameLookupError(f"game {name!r}: parameter {f.name!r} has no default")
    _loaded[name] = cls
    return cls
