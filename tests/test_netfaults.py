"""Network faults between simulated hosts (cmarl/netlab.py): every role in its own network
namespace on a bridge: a run between them writes the bytes of the loopback run, a lossy link
slows it but loses nothing, a cut-off agent is dropped and rejoins. The tests wait on the
recorder's metrics rows (the run's own progress, read from its file: no session of ours can
sit in the lab's namespaces), bounded in time; every namespace and process is removed on every path.
They skip, with the reason, only where namespaces cannot be made."""

from __future__ import annotations

import json
import os
import subprocess
import time

import pytest

from cmarl.netlab import NetLab, NetRun, available
from runtime.config import load_config
from zhelpers import loopback_metrics, metrics

WHY_NOT = available()
pytestmark = [pytest.mark.zenoh, pytest.mark.run, pytest.mark.netlab,
              pytest.mark.skipif(WHY_NOT is not None, reason=f"no network lab: {WHY_NOT}")]


def wait_for(run: NetRun, predicate, timeout: float, what: str) -> float:
    """Poll the run's files until ``predicate()``; the seconds it took."""
    started = time.monotonic()
    while not predicate():
        why = run.failed()
        if why:
            raise AssertionError(f"{why} while waiting for {what} (see {run.out_dir}/logs)")
        if time.monotonic() - started > timeout:
            raise AssertionError(f"no {what} within {timeout} s (at round "
                                 f"{run.last_round()})")
        try:  # between reads of metrics.csv; ends at once if the recorder exits
            run.roles["recorder"].wait(timeout=0.05)
        except subprocess.TimeoutExpired:
            pass
    return time.monotonic() - started


def summary(out: str) -> dict:
    with open(os.path.join(out, "summary.json")) as fh:
        return json.load(fh)


def test_five_percent_loss_on_one_agents_link_loses_no_row(tmp_path):
    steps = 300
    out = str(tmp_path / "run")
    cfg = load_config("paper", None, {"steps": steps, "eval_every": 150, "log_every": 10})
    with NetLab() as lab:
        run = NetRun(lab, cfg, out).start()
        wait_for(run, lambda: run.last_round() >= 0, 120, "the first row")
        lab.loss("agent-1", 0.05)
        assert run.last_round() < steps // 2  # the loss is on for most of the run
        assert run.roles["recorder"].wait(timeout=600) == 0
    s = summary(out)
    assert s["metrics_rows"] == steps // 10 + 1 and s["events"] == []
    assert all(r[1] == "5" for r in run.rows())  # every row holds all five agents
    print(f"5 % loss on agent 1's link: {s['steps_per_s']:.0f} rounds/s")


@pytest.mark.twin("paper", steps=500, eval_every=250, seed=4)
def test_a_run_across_namespaces_writes_the_bytes_of_the_loopback_run(tmp_path):
    steps = 500
    cfg = load_config("paper", None, {"steps": steps, "eval_every": 250, "seed": 4})
    with NetLab() as lab:
        run = NetRun(lab, cfg, str(tmp_path / "net")).start()
        assert run.roles["recorder"].wait(timeout=300) == 0
        namespaces = list(lab.namespaces)
    assert len(namespaces) == 5 + 4 + 1  # agents, router/topology/env/recorder, the hub
    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(ns in left for ns in namespaces), "the lab left namespaces behind"
    net = str(tmp_path / "net")
    assert metrics(net) == loopback_metrics(net, tmp_path / "loop")


def test_a_short_soak_of_mixed_faults_loses_no_row(tmp_path):
    """Kill, add, freeze, cut and loss, every 2 s or so, from a seed: the run completes, every row
    holds every agent it lists, and summary.json lists each fault with what it did. Every 2 s, so
    that the first kill's restart comes early enough to be checked on a fast machine too."""
    from cmarl.netlab import main

    out = str(tmp_path / "soak")
    steps = 3500
    assert main(["--soak", "--every", "2", "--steps", str(steps), "--out", out,
                 "--time-limit", "240", "--fault-seed", "2"]) == 0
    s = summary(out)
    assert s["soak"]["rows"] == s["soak"]["rows_expected"] == steps // 10 + 1
    assert s["soak"]["rows_missing_an_agent"] == []
    assert len(s["faults"]) >= 3 and all("round" in f and "fault" in f for f in s["faults"])
    # every agent killed, frozen or cut off past its lease left, and came back once restarted
    # (if the restart came more than 1000 rounds, a few seconds, before the run's end)
    faults = s["faults"]
    checked = []
    for i, f in enumerate(faults):
        if f["fault"] not in ("kill -9", "SIGSTOP", "cut"):
            continue
        restart = next((g for g in faults[i + 1:] if g["agent"] == f["agent"]
                        and g["fault"] in ("restart", "heal cut, restart")), None)
        if restart is not None and restart["round"] < steps - 1000:
            checked.append(f)
            assert f["left_at"] is not None and f["joined_at"] is not None, f
    assert checked, faults
    assert s["lambda_spread"] < 5e-2


def test_a_cut_off_agent_is_dropped_the_others_go_on_and_it_rejoins(tmp_path):
    """Agent 2 loses every packet from round 600 for 5 s: it is dropped within the lease (its
    token goes), nobody else is, and after the heal it is back from its checkpoint with its id
    and agrees with the others again."""
    from cmarl.netlab import main

    out = str(tmp_path / "cut")
    assert main(["--steps", "3000", "--out", out, "--cut", "2:600:5",
                 "--time-limit", "240"]) == 0
    s = summary(out)
    assert [(e["event"], e["agent"]) for e in s["events"]] == [("leave", 2), ("join", 2)]
    leave, join = s["events"]
    assert leave["round"] >= 600 and leave["reason"] == "liveliness lost"
    assert join["round"] > leave["round"]
    assert s["live_agents"] == [0, 1, 2, 3, 4] and s["metrics_rows"] == 3000 // 10 + 1
    assert s["lambda_spread"] < 5e-3


CHILD = """
import signal, sys
def on_term(*_):
    open(sys.argv[1], "w").write("checkpoint")
    sys.exit(0)
signal.signal(signal.SIGTERM, on_term if sys.argv[2] == "writes" else signal.SIG_IGN)
print("ready", flush=True)
while True:
    signal.pause()  # until a signal: it waits on nothing else
"""


def test_the_lab_ends_its_processes_with_term_then_kill(tmp_path):
    """NetLab.close (and NetRun.stop_agent, through the same ``stop``): a role that handles
    SIGTERM writes its exit file, one that is stopped (SIGSTOP) takes its TERM when continued,
    and one that ignores TERM is killed once the grace is over; all reaped."""
    import signal
    import sys

    lab = NetLab()
    kinds = ("writes", "writes", "ignores")
    for i, kind in enumerate(kinds):
        p = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path / f"exit-{i}"), kind],
                             stdout=subprocess.PIPE)
        lab.procs.append(p)
        assert p.stdout.readline() == b"ready\n"  # its handler is in place
    os.kill(lab.procs[1].pid, signal.SIGSTOP)
    procs = list(lab.procs)
    started = time.monotonic()
    lab.close(grace=3.0)
    assert (tmp_path / "exit-0").read_text() == "checkpoint"
    assert (tmp_path / "exit-1").read_text() == "checkpoint"
    assert not (tmp_path / "exit-2").exists()
    assert [p.returncode for p in procs] == [0, 0, -signal.SIGKILL]
    assert time.monotonic() - started < 30.0


def test_a_recorder_stopped_by_sigterm_writes_a_summary_of_the_rows_so_far(tmp_path):
    """`docker compose down` mid-run, as a standalone recorder sees it: SIGTERM. It stops every
    role and writes summary.json from its last whole row, marked as not the run's end."""
    out = str(tmp_path / "run")
    cfg = load_config("paper", None, {"steps": 100000, "eval_every": 200, "log_every": 10})
    with NetLab() as lab:
        run = NetRun(lab, cfg, out).start()
        wait_for(run, lambda: run.last_round() >= 300, 180, "round 300")
        rec = run.roles["recorder"]
        rec.terminate()
        assert rec.wait(timeout=60) == 1  # the run did not complete
    s = summary(out)
    rows = run.rows()
    assert s["completed"] is False and s["interrupted"] == "SIGTERM"
    assert s["round_reached"] == int(rows[-1][0]) >= 300
    assert s["metrics_rows"] == len(rows) and s["steps"] == 100000
    assert s["evaluated_at"] == max(int(r[0]) for r in rows if int(r[0]) % 200 == 0)
    assert s["live_agents"] == [0, 1, 2, 3, 4] and s["J"] is not None


PAIRS = {  # a lost link between an agent and one other host, each way: (host with the rules, other)
    "both": [("agent-1", "recorder"), ("agent-2", "env"), ("agent-3", "agent-4")],
    "from-agent": [("agent-1", "recorder"), ("agent-2", "env"), ("agent-3", "agent-4")],
    "to-agent": [("recorder", "agent-1"), ("env", "agent-2"), ("agent-4", "agent-3")],
}


@pytest.mark.twin("paper", steps=1000, eval_every=500, seed=6)
@pytest.mark.parametrize("how", list(PAIRS))
def test_clients_of_the_router_lose_nothing_to_links_lost_between_two_hosts(tmp_path, how):
    """From round 200 to the end, agent 1 and the recorder, agent 2 and the environment, agent 3
    and its neighbour agent 4 lose the link between them (both ways, or one way from or to the
    agent), every host still reaching the others. As clients, the roles reach each other only
    through the router: the run is the loopback run's, byte for byte, with no event."""
    out = str(tmp_path / "net")
    cfg = load_config("paper", None, {"steps": 1000, "eval_every": 500, "seed": 6})
    with NetLab() as lab:
        run = NetRun(lab, cfg, out, mode="client").start()
        wait_for(run, lambda: run.last_round() >= 200, 180, "round 200")
        for a, b in PAIRS[how]:
            lab.cut_pair(a, b, one_way=how != "both")
        assert run.last_round() < 800  # cut for most of the run
        assert run.roles["recorder"].wait(timeout=300) == 0
    assert summary(out)["events"] == []
    assert metrics(out) == loopback_metrics(out, tmp_path / "loop")


def test_peers_that_lose_the_link_to_the_recorder_are_not_dropped_from_its_rows_silently(tmp_path):
    """As peers, agent 4 and the recorder reach each other directly only: a lost link between
    them leaves the rows without agent 4 (no other peer carries its reports). The run still
    completes, and the rows do not lose agent 4 without a word: the recorder records why."""
    from cmarl.netlab import silent_drops

    out = str(tmp_path / "net")
    cfg = load_config("paper", None, {"steps": 1500, "eval_every": 500})
    with NetLab() as lab:
        run = NetRun(lab, cfg, out, mode="peer").start()
        wait_for(run, lambda: run.last_round() >= 200, 180, "round 200")
        lab.cut_pair("agent-4", "recorder")
        assert run.roles["recorder"].wait(timeout=300) == 0
    s = summary(out)
    with open(os.path.join(out, "metrics.csv")) as fh:
        header = fh.readline().strip().split(",")
    rows = run.rows()
    assert len(rows) == 1500 // 10 + 1
    assert [(e["agent"], e["event"]) for e in s["events"]] == [(4, "leave")]
    assert "reached the recorder" in s["events"][0]["reason"]
    assert silent_drops(header, rows, s["events"], 10) == []
    assert rows[-1][1] == "4"
