"""The Docker side of the tests: whether an engine with Compose is reachable, and the image build
that the session starts in the background (tests/conftest.py) so that it overlaps the tests that
need no Docker."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile

from zhelpers import REPO

DEPLOY = os.path.join(REPO, "deploy")


def _compose_cmd():
    if shutil.which("docker") is None:
        return None, "no docker client on PATH"
    if subprocess.run(["docker", "info"], capture_output=True).returncode != 0:
        return None, "no Docker engine reachable (docker info failed)"
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"], None
    if shutil.which("docker-compose") and subprocess.run(
            ["docker-compose", "version"], capture_output=True).returncode == 0:
        return ["docker-compose"], None
    return None, "neither `docker compose` nor `docker-compose` is installed"


COMPOSE, WHY_NOT = _compose_cmd()


class ImageBuild:
    """`deploy/build.sh` as a child in its own process group (the base image is cached by tag
    across runs, the wheelhouse in deploy/); ended by that pid if the session ends first."""

    def __init__(self):
        self.log = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(["bash", os.path.join(DEPLOY, "build.sh")], cwd=REPO,
                                     stdout=self.log, stderr=subprocess.STDOUT,
                                     start_new_session=True)

    def wait(self, timeout: float = 1800.0) -> tuple[int, str]:
        """The build's exit code and output, once it has ended."""
        code = self.proc.wait(timeout=timeout)
        self.log.seek(0)
        return code, self.log.read()

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.log.close()
