"""The plug-in path end to end: the example package examples/cmarl-tiny-game, installed with pip
into a venv that sees cmarl and its dependencies (``--system-site-packages``), registers the game
``tiny`` under the entry-point group ``cmarl.games``; that venv's interpreter then prints its
config table and its LP bound, runs it over Zenoh with every role its own process, and on
loopback to the same bytes. Without the plug-in, ``game=tiny`` is a usage error naming the
group.

Offline: the venv is made without pip (the system's pip runs in it, through the system site),
and the package is built by the system's setuptools (``--no-build-isolation --no-index``), from
a copy of the example, so that the build's own files (build/, the egg-info) stay out of the
repository. Setuptools before 70.1 builds wheels through the ``wheel`` package: an interpreter
that has neither skips the venv tests with that reason."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from types import SimpleNamespace

import pytest

from zhelpers import REPO, Launched, metrics

PLUGIN = os.path.join(REPO, "examples", "cmarl-tiny-game")
GROUP = "cmarl.games"
RUN = ("--set", "game=tiny", "--steps", "600", "--quiet", "--no-figures")

# what the no-isolation build needs of the interpreter: a bdist_wheel command, built into
# setuptools >= 70.1 and given to older ones by the wheel package; the reason where it is missing
_CAN_BUILD = """
import sys
import setuptools
from distutils.errors import DistutilsModuleError
from setuptools.dist import Distribution
try:
    Distribution().get_command_class("bdist_wheel")
except DistutilsModuleError:
    sys.exit(f"setuptools {setuptools.__version__} has no bdist_wheel command without the "
             "'wheel' package, which this interpreter lacks (pip install wheel, or "
             "setuptools>=70.1): the plug-in cannot be built offline")
"""


def _run(argv, timeout: float, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout, **kw)


@pytest.fixture(scope="module")
def venv(tmp_path_factory):
    """A venv with the plug-in installed: its interpreter, a scratch directory, and how long
    making it took."""
    root = tmp_path_factory.mktemp("plugin")
    t0 = time.monotonic()
    made = _run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip",
                 str(root / "venv")], timeout=120)
    assert made.returncode == 0, made.stderr
    python = str(root / "venv" / "bin" / "python")
    t1 = time.monotonic()
    why = _run([python, "-c", _CAN_BUILD], timeout=60)
    if why.returncode != 0:
        pytest.skip(why.stderr.strip().splitlines()[-1])
    src = root / "src"
    shutil.copytree(PLUGIN, src, ignore=shutil.ignore_patterns("build", "*.egg-info",
                                                               "__pycache__"))
    t_pip = time.monotonic()
    pip = _run([python, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
                "--no-index", "--no-cache-dir", str(src)], timeout=300, cwd=root)
    assert pip.returncode == 0, pip.stdout[-3000:] + pip.stderr[-3000:]
    t2 = time.monotonic()
    # the venv's interpreter lists the entry point's game
    listed = _run([python, "-c", "from runtime.games import names; print(names())"],
                  timeout=60, cwd=root)
    assert listed.returncode == 0 and "'tiny'" in listed.stdout, listed.stderr
    print(f"venv {t1 - t0:.2f} s, pip install {t2 - t_pip:.2f} s")
    return SimpleNamespace(python=python, root=root, venv_s=t1 - t0, install_s=t2 - t_pip)


def test_the_plugins_config_table(venv):
    out = _run([venv.python, "-m", "cmarl", "config", "--set", "game=tiny"], timeout=120,
               cwd=venv.root)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "[game]\n" in text and 'name = "tiny"' in text
    table = text.split("[game.tiny]\n", 1)[1].splitlines()
    assert table == [
        "# probability that the load rises when nobody uses the resource (and falls when "
        "everyone does); in (0, 0.5)",
        "background = 0.1",
        "# cost an agent pays in a slot it leaves the resource unused (under-use); finite, >= 0",
        "idle_cost = 1.0",
        "# bound (K = 1) on the long-run fraction of slots the resource is congested (load 2)",
        "b = [0.3]",
    ]
    # a value its from_params refuses: one line, exit 2, what to change
    bad = _run([venv.python, "-m", "cmarl", "config", "--set", "game=tiny",
                "--set", "game.tiny.b=0.001"], timeout=120, cwd=venv.root)
    assert bad.returncode == 2, bad.stderr
    assert bad.stderr.count("\n") == 1 and "raise b or lower background" in bad.stderr


def test_the_plugins_lp_bound(venv):
    out = _run([venv.python, "-m", "cmarl", "bound", "--set", "game=tiny"], timeout=120,
               cwd=venv.root)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert re.search(r"^game +tiny$", text, re.M) and re.search(r"^agents +5$", text, re.M)
    j_star = float(re.search(r"^J\* \(LP bound\) +(\S+)$", text, re.M).group(1))
    lam_star = float(re.search(r"^lambda\* \(dual\) +(\S+)$", text, re.M).group(1))
    assert abs(j_star - 0.35625) < 1e-9 and abs(lam_star - 0.6875) < 1e-9, text


def test_the_plugins_game_passes_the_conformance_checker(venv):
    out = _run([venv.python, "-m", "cmarl", "check-game", "tiny", "--agents", "3", "--quick"],
               timeout=180, cwd=venv.root)
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 10 and all(line.startswith("ok   ") for line in lines), out.stdout
    assert any(line.startswith("ok   lp-bound: J* = 0.356") for line in lines), out.stdout


@pytest.fixture(scope="module")
def zenoh_run(venv):
    """The plug-in's game over Zenoh (the launcher is the recorder); its run directory, the
    launcher's pid, its exit code and the command line of every child while it ran."""
    out = str(venv.root / "zenoh")
    run = Launched(out, *RUN, python=venv.python, cwd=venv.root)
    try:
        # every child is up once the ready line is out, and lives until the run's Stop
        cmdlines = {}
        for p in run.processes():
            with open(f"/proc/{p['pid']}/cmdline", "rb") as fh:
                cmdlines[p["pid"]] = fh.read().split(b"\0")
        launcher = run.proc.pid
        code = run.wait()
    finally:
        run.stop()
    return SimpleNamespace(out=out, code=code, stderr=run.stderr_text, launcher=launcher,
                           procs=run.processes(), cmdlines=cmdlines, summary=run.summary)


@pytest.mark.zenoh
@pytest.mark.run
def test_the_plugins_game_runs_over_zenoh_every_role_its_own_process(venv, zenoh_run):
    assert zenoh_run.code == 0, zenoh_run.stderr[-3000:]
    procs = zenoh_run.procs
    assert sorted(p["role"] for p in procs) == ["agent"] * 5 + ["env", "router", "topology"]
    assert sorted(p["agent"] for p in procs if p["role"] == "agent") == [0, 1, 2, 3, 4]
    pids = [p["pid"] for p in procs]
    assert len(set(pids)) == len(pids) and zenoh_run.launcher not in pids
    for p in procs:  # each started by the venv's interpreter, which alone sees the plug-in
        argv = zenoh_run.cmdlines[p["pid"]]
        assert argv[0].decode() == venv.python and p["role"].encode() in argv, argv
    s = zenoh_run.summary()
    assert s["game"] == "tiny" and s["transport"] == "zenoh" and s["evaluation"] == "exact"
    assert s["steps"] == 600 and s["live_agents"] == [0, 1, 2, 3, 4] and s["events"] == []
    assert isinstance(s["J"], float) and math.isfinite(s["J"])
    assert s["lp_bound"] == {"J_star": pytest.approx(0.35625), "lambda_star":
                             [pytest.approx(0.6875)]}


@pytest.mark.zenoh
@pytest.mark.run
def test_the_plugins_game_on_loopback_writes_the_same_metrics(venv, zenoh_run):
    assert zenoh_run.code == 0, zenoh_run.stderr[-3000:]
    out = str(venv.root / "loopback")
    done = _run([venv.python, "-m", "cmarl", "run", *RUN, "--transport", "loopback", "--out",
                 out], timeout=300, cwd=venv.root)
    assert done.returncode == 0, done.stderr[-3000:]
    with open(os.path.join(out, "summary.json")) as fh:
        assert json.load(fh)["game"] == "tiny"
    assert metrics(out) == metrics(zenoh_run.out)


def test_without_the_plugin_game_tiny_is_a_usage_error():
    from importlib.metadata import entry_points

    if any(ep.name == "tiny" for ep in entry_points(group=GROUP)):
        pytest.skip(f"a 'tiny' game is installed under {GROUP!r} in this interpreter")
    out = _run([sys.executable, "-m", "cmarl", "config", "--set", "game=tiny"], timeout=120,
               cwd=REPO)
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert out.stdout == ""
    err = out.stderr
    assert err.count("\n") == 1 and err.startswith("cmarl: "), err
    assert "no game named 'tiny'" in err and f"entry-point group {GROUP!r}" in err
