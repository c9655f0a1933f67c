"""Shared fixtures (a Zenoh router on a free loopback port, the Docker images) and the shape of a
session (docs/testing.md).

The tests that start whole runs (marked `run`) or Docker stacks form one xdist group: under
`-n 2` (the default, pyproject.toml) one worker runs them one after another, since a 5-agent run
keeps most of both cores busy and their timing assertions want that; the other tests run in the
other worker beside them. In that group the network-lab runs come after the others (their
faults come by the clock, so their length grows with the load), then Docker's, when the other
worker is done. Without xdist the whole session runs in that order, the other tests first.

The image build (deploy/build.sh) starts with the session, in the background, when Docker tests
are collected and an engine is reachable: the first process to collect them starts it, and the
first test of the group waits for it to end, so that it overlaps only the tests of one process.
Before it waits, that process computes the loopback twins its tests declare (``twin`` markers):
work the group would otherwise do between its runs.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import subprocess
import tempfile
import threading

import pytest

from zhelpers import REPO, free_endpoint

SHARED = "CMARL_TEST_SHARED"  # a directory every process of the session sees
_build = None


OTHER, RUNS, NETLAB, DOCKER = range(4)  # the phases, in the order they run


def _phase(item) -> int:
    """OTHER: the other lane; then the runs lane, in this order: the runs, the network-lab runs
    (their faults come by the clock, so a loaded machine stretches them: the soak took 18 s
    alone and 47 s beside the other lane), and Docker's last (a container's restart took 1-3 s
    on an idle machine and 5-10 s under load)."""
    if item.get_closest_marker("docker"):
        return DOCKER
    if item.get_closest_marker("netlab"):
        return NETLAB
    if item.get_closest_marker("run"):
        return RUNS
    return OTHER


def _compile_sources() -> None:
    """Where the machine sets PYTHONDONTWRITEBYTECODE no process writes bytecode, and every child
    a test starts (a run starts eight) compiles the packages' sources again: 0.15-0.2 s of CPU
    each, measured. Python still reads bytecode that exists, so the session compiles them once
    (into the __pycache__ folders git ignores)."""
    import compileall
    import sys

    if not sys.dont_write_bytecode:
        return  # every process writes what it compiled
    for name in sorted(os.listdir(REPO)):
        if os.path.isfile(os.path.join(REPO, name, "__init__.py")):
            compileall.compile_dir(os.path.join(REPO, name), quiet=1)


def pytest_configure(config):
    if not hasattr(config, "workerinput"):  # the controller (or the only process)
        config._cmarl_shared = tempfile.mkdtemp(prefix="cmarl-tests-")
        os.environ[SHARED] = config._cmarl_shared  # inherited by the workers
        _compile_sources()


def pytest_unconfigure(config):
    shared = getattr(config, "_cmarl_shared", None)
    if shared:
        shutil.rmtree(shared, ignore_errors=True)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(session, config, items):
    # first: xdist's own hook of this name reads the groups (in its versions before 3.9), and
    # deselection by -k or -m, which comes later, keeps this order
    items.sort(key=_phase)  # stable: each phase keeps its files' order
    for item in items:
        if _phase(item) > OTHER:
            item.add_marker(pytest.mark.xdist_group("runs"))


def pytest_collection_finish(session):
    _start_build(session)


class _Build:
    """The one background build of a session. Every process that collects Docker tests races to
    link its locked file as the session's lock; the winner builds, holding that lock until the
    result (exit code, output) is written, and the others wait on the lock: no polling."""

    def __init__(self, shared: str):
        self.result = os.path.join(shared, "build.json")
        self.lock = os.path.join(shared, "build.lock")
        self.image = None
        self.done = threading.Event()
        mine = os.path.join(shared, f"build.lock.{os.getpid()}")
        fd = os.open(mine, os.O_CREAT | os.O_WRONLY, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            os.link(mine, self.lock)
        except FileExistsError:
            os.close(fd)  # another process of the session builds
            return
        finally:
            os.unlink(mine)
        from dockerhelpers import ImageBuild

        self.image = ImageBuild()
        threading.Thread(target=self._record, args=(fd,), daemon=True).start()

    def _record(self, fd: int):
        try:
            try:
                code, out = self.image.wait()
            except subprocess.TimeoutExpired:
                self.image.stop()
                code, out = -1, "the image build did not end within its 1800 s"
            tmp = self.result + ".tmp"
            with open(tmp, "w") as fh:
                json.dump({"code": code, "output": out[-20000:]}, fh)
            os.replace(tmp, self.result)
        finally:
            os.close(fd)  # releases the lock
            self.done.set()

    def wait(self) -> dict:
        if self.image is not None:
            self.done.wait()
        else:
            with open(self.lock) as fh:
                fcntl.flock(fh, fcntl.LOCK_SH)  # returns once the builder has let go
        try:
            with open(self.result) as fh:
                return json.load(fh)
        except FileNotFoundError:
            return {"code": -1, "output": "the process building the images ended without a "
                                          "result"}


def _start_build(session):
    global _build
    if session.config.option.collectonly or not any(_phase(i) == DOCKER for i in session.items):
        return
    from dockerhelpers import COMPOSE

    if COMPOSE is not None and os.environ.get(SHARED):
        _build = _Build(os.environ[SHARED])


_twins_ready = False


def _prepare_twins(session) -> None:
    """The loopback twins the runs lane's tests declare (``twin`` markers), computed by the
    process that will compare them, in the time it would wait for the image build anyway."""
    from zhelpers import prepare_twin

    wanted = []
    for item in session.items:
        mark = item.get_closest_marker("twin")
        if mark is None or _phase(item) == OTHER or (_phase(item) == DOCKER and _build is None):
            continue
        spec = (mark.args[0], tuple(sorted(mark.kwargs.items())))
        if spec not in wanted:
            wanted.append(spec)
    scratch = tempfile.mkdtemp(prefix="cmarl-twins-")
    try:
        for i, (preset, keys) in enumerate(wanted):
            prepare_twin(os.path.join(scratch, str(i)), preset, **dict(keys))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


_BUILD_NICE = 5  # a weight of 335 against 1024 at nice 0: a third of a contended core
_yielding = False  # this process runs its tests at _BUILD_NICE until the build has ended


def _can_renice() -> bool:
    """Whether this process may return to nice 0 after raising its niceness (root, or an
    RLIMIT_NICE that allows it): without that, it never yields, rather than stay niced."""
    import resource

    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_NICE)[0] >= 20


def _yield_to_build(item) -> None:
    """While the image build runs, the other lane's tests run at nice _BUILD_NICE: the runs
    lane waits for the build, so the build is on the session's critical path, and the other lane
    is not (it ends long before the runs lane). Once the build has ended they run at nice 0 again
    (the whole session niced stretched the other lane into the Docker runs; docs/testing.md).
    Niceness is per thread on Linux: this one, and the threads and children it starts."""
    global _yielding
    if _build is None:
        return  # no build in this session
    building = not os.path.exists(_build.result)  # written by the builder when it ends
    if building and not _yielding and _phase(item) == OTHER and _can_renice():
        os.setpriority(os.PRIO_PROCESS, 0, _BUILD_NICE)
        _yielding = True
    elif _yielding and (not building or _phase(item) > OTHER):
        # every thread of this process: those started meanwhile (Zenoh's runtime) took the
        # niceness of the thread that started them
        for tid in os.listdir("/proc/self/task"):
            try:
                if os.getpriority(os.PRIO_PROCESS, int(tid)) == _BUILD_NICE:
                    os.setpriority(os.PRIO_PROCESS, int(tid), 0)
            except ProcessLookupError:
                pass  # a thread that has ended
        _yielding = False


def pytest_runtest_setup(item):
    global _twins_ready
    _yield_to_build(item)
    if _phase(item) > OTHER:
        if not _twins_ready:
            _twins_ready = True
            _prepare_twins(item.session)
        if _build is not None:
            _build.wait()
    import zhelpers

    # a marked test's twin is computed already: a miss means its marker names another config
    zhelpers.TWIN_AHEAD = _twins_ready and item.get_closest_marker("twin") is not None


def pytest_runtest_teardown(item):
    import zhelpers

    zhelpers.TWIN_AHEAD = False


def pytest_sessionfinish(session, exitstatus):
    if _build is not None and _build.image is not None:
        try:
            if exitstatus != pytest.ExitCode.INTERRUPTED:
                _build.wait()  # a worker done early still owes the others the build
        finally:
            _build.image.stop()


@pytest.fixture(scope="session")
def images():
    """The image cmarl:latest, built by deploy/build.sh; skips where no Docker engine is."""
    from dockerhelpers import WHY_NOT

    if _build is None:
        pytest.skip(WHY_NOT or "no Docker test was collected at the session's start")
    result = _build.wait()
    assert result["code"] == 0, result["output"]
    return "cmarl:latest"


@pytest.fixture(scope="session")
def router():
    """A `cmarl router` child; yields its endpoint once it has printed its ready line."""
    from cmarl.launcher import start_router, stop_process

    endpoint = free_endpoint()
    proc = start_router(endpoint)
    try:
        yield endpoint
    finally:
        stop_process(proc, grace=10.0)
