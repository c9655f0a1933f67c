"""The house rules of docs/architecture.md, checked on the code itself.

Imports run one way: runtime <- roles (agent, environment, topology, recorder) <- cmarl and lab.
A role process loads neither the lab, nor scipy, nor matplotlib.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROLES = ("agent", "environment", "topology", "recorder")
# what each layer may import of the project's own packages
ALLOWED = {
    "runtime": {"runtime"},
    "agent": {"runtime", "agent", "environment"},
    "environment": {"runtime", "environment"},
    "topology": {"runtime", "topology"},
    "recorder": {"runtime", "recorder", "environment"},
    "cmarl": {"runtime", *ROLES, "cmarl", "lab"},
    "lab": {"runtime", *ROLES, "cmarl", "lab"},
}
OWN = set(ALLOWED)


def imports_of(path: str, package: str) -> set[str]:
    """The project packages a module imports (at any depth: lazy imports count too)."""
    with open(path) as fh:
        tree = ast.parse(fh.read(), path)
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            found.add(package if node.level else (node.module or "").split(".")[0])
    return found & OWN


def modules():
    for package in ALLOWED:
        for folder, _dirs, files in os.walk(os.path.join(ROOT, package)):
            for f in files:
                if f.endswith(".py"):
                    yield package, os.path.relpath(os.path.join(folder, f), ROOT)


def test_every_package_is_checked():
    assert {p for p, _ in modules()} == OWN
    assert sum(1 for _ in modules()) >= 40


@pytest.mark.parametrize("package,path", list(modules()), ids=lambda x: str(x))
def test_imports_run_one_way(package, path):
    wrong = imports_of(os.path.join(ROOT, path), package) - ALLOWED[package]
    assert not wrong, f"{path} imports {sorted(wrong)}"


@pytest.mark.parametrize("command", ["router", "env", "topology", "agent", "status",
                                     "recorder"])
def test_a_role_process_loads_no_lab_scipy_or_matplotlib(command):
    """What `cmarl <role>` loads before it opens a session: its parser and its main module."""
    code = (
        "import importlib, sys\n"
        "from cmarl import cli\n"
        f"cli.build_parser(lab=not ({command!r} in cli.ROLES))\n"
        f"importlib.import_module(cli.MAINS[{command!r}])\n"
        "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'lab', 'scipy', 'matplotlib'})\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "", f"cmarl {command} loads {out}"


def test_the_lab_commands_are_there_for_a_user():
    code = ("import sys\nfrom cmarl import cli\ncli.build_parser()\n"
            "print(sorted(cli.LAB_COMMANDS), 'lab' in {m.split('.')[0] for m in sys.modules})")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "['bench', 'sweep'] True"
