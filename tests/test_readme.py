"""The README stays true: its two commands lead it, and its config reference is complete."""

from __future__ import annotations

import os
import re
from dataclasses import fields

from runtime.config import Config, _toml_value
from runtime.games import BUILTIN, game_class

README = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md")


def _text():
    with open(README) as fh:
        return fh.read()


def test_readme_starts_with_the_two_commands():
    text = _text()
    block = re.search(r"```sh\n(.*?)```", text, re.S)
    assert block and text.index(block.group(0)) < 20, "the first thing after the title"
    lines = block.group(1).strip().splitlines()
    assert lines == ["python3 -m pip install . && python3 -m cmarl run",
                     "python3 -m pip install '.[test]' && python3 -m pytest"]


def test_config_reference_lists_every_key_with_its_default():
    text = _text()
    default = Config()
    for f in fields(Config):
        if f.name == "game_params":  # the games' tables, below
            continue
        row = f"| `{f.name}` | `{_toml_value(getattr(default, f.name))}` | {f.metadata['doc']} |"
        assert row in text, f"README config reference is missing or stale for {f.name}"


def test_config_reference_lists_every_parameter_of_every_built_in_game():
    text = _text()
    for name in BUILTIN:
        for f in fields(game_class(name).Params):
            row = (f"| `game.{name}.{f.name}` | `{_toml_value(f.default)}` | "
                   f"{f.metadata['doc']} |")
            assert row in text, f"README game reference is missing or stale for {name}.{f.name}"
