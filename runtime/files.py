"""Run-directory files, written so that a crash leaves a consistent file: write a temporary file
in the same folder, fsync it, rename it over the target (atomic on POSIX), fsync the folder.

``durable=False`` skips both fsyncs: the rename alone is atomic against a process kill, though
not against a power loss (the file may then be empty on some filesystems). ``StateLog`` is the checkpoint of a role
that saves every step: appends, not renames."""

from __future__ import annotations

import contextlib
import io
import json
import os

import numpy as np


def _file_mode() -> int:
    """What open() would give a new file: 0666 less the umask (mkstemp's own is 0600)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


_FILE_MODE = _file_mode()


def _new_temporary(folder: str) -> tuple[int, str]:
    """A new file of mode 0600 beside the target, as tempfile.mkstemp makes it (O_EXCL, a
    random name) without the import of tempfile, shutil and random in every role process."""
    for _ in range(100):
        tmp = os.path.join(folder, f".tmp-{os.urandom(6).hex()}")
        try:
            return os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name in {folder}")


def atomic_write(path: str, data: bytes, mode: int | None = None, durable: bool = True) -> None:
    """``mode``: the new file's permission bits (default: what open() would give); a secret
    passes 0o600, set before a byte is written. ``durable=False``: no fsync (see above)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = _new_temporary(folder)
    try:
        os.fchmod(fd, _FILE_MODE if mode is None else mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            if durable:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    if not durable:
        return
    dfd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def write_json(path: str, obj) -> None:
    atomic_write(path, (json.dumps(obj, indent=2, default=_jsonable) + "\n").encode())


def write_npy(path: str, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array))
    atomic_write(path, buf.getvalue())


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")



class StateFileError(ValueError):
    """A role's checkpoint that cannot be used (the message says which file and why)."""


# what reading the fields of a hostile or damaged checkpoint can raise
BAD_FIELDS = (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError)


@contextlib.contextmanager
def fields_of(path: str):
    """Reading a checkpoint's fields inside the block: what a damaged or hostile one raises
    (BAD_FIELDS) becomes a StateFileError naming ``path``."""
    try:
        yield
    except StateFileError:
        raise  # a ValueError too, and said already
    except BAD_FIELDS as exc:
        raise StateFileError(f"{path} is missing or has bad fields: {exc!r}") from None


class _AppendedFile:
    """A file a role appends to through one descriptor, opened on first use."""

    def __init__(self, path: str):
        self.path = path
        self.fd: int | None = None

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def remove(self) -> None:
        self.close()
        if os.path.exists(self.path):
            os.unlink(self.path)


class AppendLog(_AppendedFile):
    """Records that only grow (a recorder's events and restarts), one JSON line each, appended
    to ``path``, so that a save costs the new record and not all of them (a StateLog line
    holding every event would make a run of E events write O(E^2) bytes). ``load`` returns
    every complete line and drops a torn last one, rewriting the file without it so that the
    next append starts on a line of its own."""

    def load(self) -> list[dict]:
        try:
            with open(self.path, "rb") as fh:
                data = fh.read()
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise StateFileError(f"{self.path} is not a readable log: {exc}") from None
        lines = data.split(b"\n")
        tail = lines.pop()  # what follows the last newline: b"" when the log is whole
        out = []
        for i, line in enumerate(lines):
            try:
                doc = json.loads(line)
            except (ValueError, RecursionError):
                raise StateFileError(f"{self.path} is damaged at line {i + 1}: not a record"
                                     ) from None
            if not isinstance(doc, dict):
                raise StateFileError(f"{self.path} holds a record that is not an object")
            out.append(doc)
        if tail:
            try:  # a record whose newline was not written yet is whole; a torn one is not
                doc = json.loads(tail)
            except (ValueError, RecursionError):
                doc = None
            if isinstance(doc, dict):
                out.append(doc)
                data += b"\n"
            else:
                data = data[:len(data) - len(tail)]
            atomic_write(self.path, data, durable=False)
        return out

    def append(self, record: dict) -> None:
        if self.fd is None:
            self.fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        line = (json.dumps(record, separators=(",", ":"), default=_jsonable) + "\n").encode()
        while line:  # a short write (a full disk) must not leave a line glued to the next
            line = line[os.write(self.fd, line):]


class StateLog(_AppendedFile):
    """A role's checkpoint taken as often as every step: one JSON line per save, appended to
    ``path``; the last complete line is the state (a kill mid-write, or a power loss, can leave a
    torn last line: it is skipped, and the line before it holds the previous state).
    Every ``compact_every`` saves the file is rewritten as its last line and renamed over itself
    (a rename over a file costs ~0.3 ms on ext4, which flushes the data first: measured, too much
    for every step; an append costs a few microseconds)."""

    def __init__(self, path: str, kind: str, compact_every: int = 1000):
        super().__init__(path)
        self.kind, self.compact_every = kind, compact_every
        self.lines = 0

    def save(self, state: dict) -> None:
        line = (json.dumps({"kind": self.kind, "version": 1, **state}, separators=(",", ":"),
                           default=_jsonable) + "\n").encode()
        if self.fd is None or self.lines >= self.compact_every:
            self.close()
            atomic_write(self.path, line, durable=False)
            self.fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
            self.lines = 1
            return
        os.write(self.fd, line)
        self.lines += 1

    def load(self, run: str) -> dict | None:
        """The last state saved at ``path`` (None if there is none), checked to be this log's
        kind, of ``run``."""
        try:
            with open(self.path, "rb") as fh:
                lines = fh.read().splitlines()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise StateFileError(f"{self.path} is not a readable checkpoint: {exc}") from None
        doc = None
        for line in reversed(lines):
            try:
                doc = json.loads(line)
                break
            except (ValueError, RecursionError):
                continue  # a torn last line
        if doc is None:
            raise StateFileError(f"{self.path} is not a readable checkpoint: no complete record")
        if not isinstance(doc, dict) or doc.get("kind") != self.kind:
            raise StateFileError(f"{self.path} is not a {self.kind} checkpoint")
        if doc.get("version") != 1:
            raise StateFileError(f"{self.path} has version {doc.get('version')!r}; this cmarl "
                                 f"reads 1")
        if doc.get("run") != run:
            raise StateFileError(f"{self.path} belongs to run {doc.get('run')!r}, not {run!r}: "
                                 f"remove it or choose another run id")
        return doc
