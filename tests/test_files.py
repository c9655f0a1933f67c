"""runtime/files.py: writes that a crash leaves consistent, and the checkpoint log."""

from __future__ import annotations

import os
import stat
import tempfile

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


def test_an_append_log_keeps_whole_lines_and_drops_a_torn_tail(tmp_path):
    """AppendLog: records come back in order; a torn last line (a kill mid-write) is dropped
    and cut from the file, so the next record starts a line of its own."""
    from runtime.files import AppendLog

    path = str(tmp_path / "x.events")
    log = AppendLog(path)
    assert log.load() == []
    for i in range(3):
        log.append({"i": i})
    log.close()
    with open(path, "ab") as fh:
        fh.write(b'{"i": 3, "tor')  # a write cut short
    again = AppendLog(path)
    assert again.load() == [{"i": 0}, {"i": 1}, {"i": 2}]
    again.append({"i": 4})
    again.close()
    assert AppendLog(path).load() == [{"i": 0}, {"i": 1}, {"i": 2}, {"i": 4}]
    # a whole record whose newline was not written is kept, and the next starts a line
    with open(path, "ab") as fh:
        fh.write(b'{"i": 5}')
    third = AppendLog(path)
    assert third.load()[-1] == {"i": 5}
    third.append({"i": 6})
    third.close()
    assert [d["i"] for d in AppendLog(path).load()] == [0, 1, 2, 4, 5, 6]
    # a damaged line before others is not silently cut away with them
    with open(path, "rb") as fh:
        lines = fh.read().split(b"\n")
    lines[1] = b"{garbage"
    with open(path, "wb") as fh:
        fh.write(b"\n".join(lines))
    with pytest.raises(StateFileError, match="damaged at line 2"):
        AppendLog(path).load()


def test_a_recorders_save_costs_the_same_at_the_thousandth_event(tmp_path):
    """The recorder's checkpoint line holds no event: events and restarts go one line each to
    its log beside it (10^4 events no longer write O(E^2) bytes), and a recorder started on
    the files gets every one back."""
    from environment import game_from_config
    from recorder.recorder import Recorder
    from runtime.config import load_config
    from runtime.keys import Keys
    from runtime.loopback import LoopbackBus, LoopbackTransport
    from runtime.messages import Event, Restart

    cfg = load_config("paper", None, {"steps": 100000})
    game, keys = game_from_config(cfg), Keys("run-x")
    path = str(tmp_path / "recorder.jsonl")

    def recorder():
        return Recorder.from_config(cfg, game, LoopbackTransport(LoopbackBus()), keys,
                                    str(tmp_path / "out"), checkpoint=path)

    rec = recorder()
    rec.start()
    sizes = []
    for i in range(1000):
        rec.on_event("", Event(i, i % 5, "leave" if i % 2 else "join", f"reason {i}").encode())
        with open(path, "rb") as fh:
            sizes.append(len(fh.read().splitlines()[-1]))
    rec.on_restart("", Restart("env", 7, "exited with code -9").encode())
    rec.close()
    assert max(sizes) - min(sizes) <= 8  # the counters' digits, not the events
    again = recorder()
    assert again.events == rec.events and len(again.events) == 1000
    assert again.events[999] == {"round": 999, "agent": 4, "event": "leave",
                                 "reason": "reason 999"}
    assert again.restarts == [{"role": "env", "round": 7, "reason": "exited with code -9"}]
    again.start()  # its own restart goes to the log too
    again.close()
    assert [r["role"] for r in recorder().restarts] == ["env", "recorder"]


def test_a_recorder_checkpoint_of_an_earlier_cmarl_keeps_its_events(tmp_path):
    """A state line that holds the events and restarts itself (as cmarl wrote them before
    their log of their own) resumes with them, and they go to the log from then on."""
    import json

    from environment import game_from_config
    from recorder.recorder import Recorder
    from runtime.config import load_config
    from runtime.keys import Keys
    from runtime.loopback import LoopbackBus, LoopbackTransport

    cfg = load_config("paper", None, {"steps": 1000})
    path = tmp_path / "recorder.jsonl"
    events = [{"round": 5, "agent": 2, "event": "leave", "reason": "x"}]
    restarts = [{"role": "env", "round": 4, "reason": "exited"}]
    path.write_text(json.dumps({
        "kind": "cmarl-recorder", "version": 1, "run": "run-x", "steps": 1000,
        "market": [0, 1, 3, 4], "joined_at": {"0": -1}, "tick_round": 6, "latest_report": 6,
        "events": events, "restarts": restarts, "last_eval": None}) + "\n")

    def recorder():
        return Recorder.from_config(cfg, game_from_config(cfg), LoopbackTransport(LoopbackBus()),
                                    Keys("run-x"), str(tmp_path / "out"), checkpoint=str(path))

    rec = recorder()
    assert rec.events == events and rec.restarts == restarts
    rec.close()
    again = recorder()
    assert again.events == events and again.restarts == restarts  # once each, from the log


def test_multiplier_columns_are_read_for_one_and_for_several_constraints():
    """recorder/metrics.multiplier_columns and agents_listed, which the figures, lab.targets
    and the netlab soak's count of short rows read metrics.csv with: lambda_<n> for K = 1,
    lambda_<n>_<k> for K > 1, the effective ones apart, and the summary columns never."""
    from cmarl.netlab import rows_missing_an_agent
    from recorder.metrics import MetricsFile, agents_listed, multiplier_columns

    for K in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            m = MetricsFile(d, max_agents=12, n_constraints=K, effective=True)
            header = m.header
            m.close()
        cols = multiplier_columns(header)
        assert sorted(cols) == [(n, k) for n in range(12) for k in range(K)]
        eff = multiplier_columns(header, effective=True)
        assert sorted(eff) == sorted(cols) and all(v.startswith("eff_") for v in eff.values())
        assert not {"lambda_mean", "lambda_spread"} & set(cols.values())
        row = [""] * len(header)
        row[0], row[1] = "10", "2"
        for n in (3, 11):  # agents 3 and 11 listed, every constraint
            for k in range(K):
                row[header.index(cols[(n, k)])] = "1.5"
        assert agents_listed(header, [row]) == [{3, 11}]
        short = list(row)
        short[0], short[1] = "20", "3"  # counts 3 live, lists 2: a row that lost an agent
        assert rows_missing_an_agent(header, [row, short]) == ["20"]


def test_silent_drops_finds_an_agent_gone_from_the_rows_without_a_leave_event():
    from cmarl.netlab import silent_drops

    cols = ["round", "live", "lambda_0", "lambda_1", "lambda_2", "lambda_mean"]
    rows = [["0", "3", "1", "1", "1", "1"], ["10", "3", "1", "1", "1", "1"],
            ["20", "2", "1", "", "1", "1"], ["30", "2", "1", "", "1", "1"]]
    assert silent_drops(cols, rows, [], 10) == ["20:1"]
    left = [{"round": 18, "agent": 1, "event": "leave", "reason": "deadline"}]
    assert silent_drops(cols, rows, left, 10) == []
    far = [{"round": 300, "agent": 1, "event": "leave", "reason": "later"}]
    assert silent_drops(cols, rows, far, 10) == ["20:1"]
