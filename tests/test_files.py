"""runtime/files.py: writes that a crash leaves consistent, and the checkpoint log."""

from __future__ import annotations

import os
import stat

import pytest

from runtime.files import StateFileError, StateLog, atomic_write


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_an_atomic_write_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "f.bin"
    atomic_write(str(path), b"one")
    atomic_write(str(path), b"two", durable=False)
    assert path.read_bytes() == b"two"
    assert os.listdir(path.parent) == ["f.bin"]
    mask = os.umask(0)
    os.umask(mask)
    assert _mode(path) == 0o666 & ~mask  # what open() would have made
    atomic_write(str(tmp_path / "secret"), b"k", mode=0o600)
    assert _mode(tmp_path / "secret") == 0o600


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path):
    path = tmp_path / "f.bin"
    atomic_write(str(path), b"old")
    with pytest.raises(TypeError):
        atomic_write(str(path), "not bytes")
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["f.bin"]


def test_a_state_log_reads_its_last_complete_line(tmp_path):
    path = str(tmp_path / "env.jsonl")
    log = StateLog(path, "env", compact_every=3)
    for k in range(5):
        log.save({"run": "r", "k": k})
    log.close()
    with open(path, "ab") as fh:
        fh.write(b'{"kind": "env", "version": 1, "run": "r", "k": 9')  # torn by a kill
    assert StateLog(path, "env").load("r")["k"] == 4
    assert len(open(path).read().splitlines()) == 3  # compacted at the fourth save
    with pytest.raises(StateFileError, match="belongs to run 'r', not 'x'"):
        StateLog(path, "env").load("x")
    with pytest.raises(StateFileError, match="is not a topology checkpoint"):
        StateLog(path, "topology").load("r")
