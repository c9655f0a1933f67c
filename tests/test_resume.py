"""`cmarl run --resume`: a run whose every role is gone at once goes on from its last resume
point (runtime/snapshots.py, cmarl/resume.py) and writes the bytes of the run never stopped.

Here on the in-process bus, where "every role gone at once" is a LoopbackRun dropped between two
deliveries (nothing closed, nothing flushed), and the refusals of the command line. The same over
Zenoh, with the launcher SIGKILLed, SIGINTed and killed with all its children:
tests/test_zenoh_runs.py."""

from __future__ import annotations

import hashlib
import os

import numpy as np
import pytest

from cmarl import resume
from cmarl.cli import main
from cmarl.loopback_run import LoopbackRun
from runtime import snapshots
from runtime.config import load_config
from runtime.files import write_json

STEPS = 600
# resume points every 100 rounds, rows every 10, evaluations every 100 (the row of a point is
# an evaluation row, rewritten from the agents' reports again)
KEYS = {"steps": STEPS, "checkpoint_every": 100, "eval_every": 100, "seed": 3}


def config(**more):
    # the run directory of a Zenoh run: `cmarl run --resume` refuses a loopback one
    return load_config("paper", overrides={**KEYS, "transport": "zenoh", **more})


def undisturbed(cfg, out, join_at=None) -> LoopbackRun:
    run = LoopbackRun(cfg, str(out), quiet=True)
    run.start()
    if join_at is not None:
        run.advance(until=join_at)
        run.add_agent()
    run.advance()
    run.finish(figures=False)
    return run


def run_dir(cfg, out) -> str:
    """What `cmarl run` leaves beside the roles' files: the config and the run id."""
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "config.toml"), "w") as fh:
        fh.write(cfg.as_toml())
    write_json(os.path.join(out, "endpoint.json"), {"run": "loopback", "endpoint": "tcp/x:1"})
    return str(out)


def interrupted(cfg, out, at: int, join_at=None) -> LoopbackRun:
    """A run with its roles' checkpoints, abandoned as a kill -9 of every process would: in the
    middle of step ``at``, whatever is in flight lost."""
    run = LoopbackRun(cfg, run_dir(cfg, out), quiet=True,
                      checkpoints=os.path.join(out, "checkpoints"))
    run.start()
    if join_at is not None:
        run.advance(until=join_at)
        run.add_agent()
    run.advance(until=at)
    run.bus.run(max_deliveries=7)  # part of the step's messages
    return run


def resumed(cfg, out) -> tuple[resume.Plan, dict]:
    plan = resume.plan(str(out))
    resume.prepare(plan)
    run = LoopbackRun(cfg, str(out), quiet=True, checkpoints=plan.checkpoint_dir, resume=plan)
    run.start()
    run.advance()
    return plan, run.finish(figures=False)


def read(path) -> bytes:
    with open(path, "rb") as fh:
        return fh.read()


@pytest.mark.parametrize("at", [205, 298, 301, 555])
def test_a_run_resumed_from_its_last_point_writes_the_bytes_of_the_undisturbed_run(tmp_path, at):
    cfg = config()
    undisturbed(cfg, tmp_path / "a")
    interrupted(cfg, tmp_path / "b", at)
    plan, s = resumed(cfg, tmp_path / "b")
    # the latest point every agent had committed: at step 301 they have not all done round 300
    assert plan.point == {205: 200, 298: 200, 301: 200, 555: 500}[at]
    assert read(tmp_path / "b" / "metrics.csv") == read(tmp_path / "a" / "metrics.csv")
    assert s["completed"] is True
    assert s["restarts"][0] == {"role": "run", "round": plan.point,
                                "reason": f"cmarl run --resume: every role from round "
                                          f"{plan.point}"}


@pytest.mark.parametrize("preset", ["tuned", "wireless-tuned"])
def test_the_pid_duals_tracker_resumes_as_it_stood(tmp_path, preset):
    """The default presets' dual (a PID on the tracker y, its filter z and y^{t-1}): an agent
    restarted alone restarts its tracker, but at a resume point every agent goes on as it
    stood, or lambda_eff, the critic's steps and every later round would differ."""
    cfg = load_config(preset, overrides={**KEYS, "transport": "zenoh"})
    undisturbed(cfg, tmp_path / "a")
    interrupted(cfg, tmp_path / "b", 333)
    plan, _ = resumed(cfg, tmp_path / "b")
    assert plan.point == 300
    assert read(tmp_path / "b" / "metrics.csv") == read(tmp_path / "a" / "metrics.csv")


def test_a_join_just_before_a_point_makes_the_resume_go_back_to_the_one_before(tmp_path):
    """Agent 5 joins at step 185: the topology had drawn the batch holding round 200 over the
    five before it, and drawing it again would not give the rows the run had. The resume goes
    back to 100, before the join; from there it is the run without that join."""
    cfg = config()
    undisturbed(cfg, tmp_path / "a")
    interrupted(cfg, tmp_path / "b", 260, join_at=185)
    plan, s = resumed(cfg, tmp_path / "b")
    assert plan.point == 100 and plan.market == [0, 1, 2, 3, 4]
    assert s["events"] == []  # the join at 186 is of the lost stretch
    assert read(tmp_path / "b" / "metrics.csv") == read(tmp_path / "a" / "metrics.csv")


def test_a_run_resumed_twice_keeps_its_events_and_records_each_resume(tmp_path):
    """A join before the first point: the resumed market holds the joiner, its join event
    stays, and the bytes are those of the run with the same join that never stopped."""
    cfg = config()
    a = undisturbed(cfg, tmp_path / "a", join_at=150)
    interrupted(cfg, tmp_path / "b", 260, join_at=150)
    plan = resume.plan(str(tmp_path / "b"))
    assert plan.point == 200 and plan.market == [0, 1, 2, 3, 4, 5]
    resume.prepare(plan)
    # resumed, and lost again before its end
    again = LoopbackRun(cfg, str(tmp_path / "b"), quiet=True, checkpoints=plan.checkpoint_dir,
                        resume=plan)
    again.start()
    again.advance(until=470)
    plan2, s = resumed(cfg, tmp_path / "b")
    assert plan2.point == 400
    assert read(tmp_path / "b" / "metrics.csv") == read(tmp_path / "a" / "metrics.csv")
    assert [(e["round"], e["agent"], e["event"]) for e in a.recorder.events] == \
        [(e["round"], e["agent"], e["event"]) for e in again.recorder.events] == [(151, 5, "join")]
    assert [(e["round"], e["agent"], e["event"]) for e in s["events"]] == [(151, 5, "join")]
    assert [(r["role"], r["round"]) for r in s["restarts"] if r["role"] == "run"] == \
        [("run", 200), ("run", 400)]


def test_resume_points_keep_only_the_last_few_of_each_role(tmp_path):
    cfg = config()
    interrupted(cfg, tmp_path / "b", 590)
    found = snapshots.listing(snapshots.folder(str(tmp_path / "b" / "checkpoints")))
    assert found["env"] == [200, 300, 400, 500]
    assert all(r == [300, 400, 500] for r in found["agents"].values())
    assert found["topology"][-1] <= 500 < found["topology"][-1] + cfg.weights_ahead // 2


# -- the command line's refusals: one line, exit 2, nothing in DIR changed ----------------------


def tree(d) -> dict:
    out = {}
    for root, _, files in os.walk(d):
        for f in files:
            p = os.path.join(root, f)
            out[p] = hashlib.sha256(read(p)).hexdigest()
    return out


def refused(capsys, d, *argv) -> str:
    before = tree(d)
    assert main(["run", "--resume", str(d), "--quiet", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("cmarl"), err
    assert tree(d) == before
    return err


@pytest.fixture(scope="module")
def stopped(tmp_path_factory):
    d = tmp_path_factory.mktemp("stopped") / "run"
    interrupted(config(), d, 330)
    return d


def copy_of(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_resume_refuses_a_completed_run(tmp_path, capsys, stopped):
    d = copy_of(stopped, tmp_path / "d")
    write_json(os.path.join(d, "summary.json"), {"completed": True})
    assert "holds a completed run" in refused(capsys, d)


def test_resume_refuses_a_directory_without_resume_points(tmp_path, capsys, stopped):
    d = copy_of(stopped, tmp_path / "d")
    import shutil

    shutil.rmtree(os.path.join(d, "checkpoints"))
    assert "holds no resume point" in refused(capsys, d)
    assert "not a run directory" in refused(capsys, tmp_path)
    assert "does not exist" in refused(capsys, tmp_path / "nowhere")


@pytest.mark.parametrize("what", ["agent", "env", "topology", "metrics"])
def test_resume_refuses_a_damaged_file_and_names_it(tmp_path, capsys, stopped, what):
    d = copy_of(stopped, tmp_path / "d")
    folder = snapshots.folder(os.path.join(d, "checkpoints"))
    path = {"agent": snapshots.agent_path(folder, 2, 300),
            "env": snapshots.env_path(folder, 300),
            "topology": snapshots.topology_path(  # the one a resume at 300 draws from
                folder, max(f for f in snapshots.listing(folder)["topology"] if f <= 300)),
            "metrics": os.path.join(d, "metrics.csv")}[what]
    data = read(path)
    if what == "metrics":
        data = data.replace(b"\n300,", b"\nx00,")
    else:
        data = data[:len(data) // 2]
    with open(path, "wb") as fh:
        fh.write(data)
    err = refused(capsys, d)
    assert os.path.basename(path) in err, err


def test_resume_refuses_a_change_of_the_run_and_takes_a_change_of_waiting(tmp_path, capsys,
                                                                          stopped):
    d = copy_of(stopped, tmp_path / "d")
    assert "alpha0 would change it" in refused(capsys, d, "--set", "alpha0=0.5")
    assert "--steps" in refused(capsys, d, "--steps", "900")
    assert "unknown" in refused(capsys, d, "--set", "no_such_key=1").lower()
    plan = resume.plan(str(d), {"round_deadline": 4.0, "alpha0": 1.0})
    assert plan.cfg.round_deadline == 4.0 and plan.point == 300


def test_a_resumed_agent_answers_the_observation_it_had_answered(tmp_path, stopped):
    """The agent's half of the exactness: its snapshot holds observation R + 1 and the action
    it drew for it; asked again, it sends that action, not a new draw."""
    from agent import checkpoint as ckpt
    from agent.learner import learner_from_config
    from environment import game_from_config

    cfg = config()
    game = game_from_config(cfg)
    state, rng, fields = ckpt.load_point(os.path.join(stopped, "checkpoints"), 1, 300,
                                         learner_from_config(1, cfg, game), "loopback", cfg)
    assert fields["round"] == 300 and fields["last_action"][0] == 301
    assert fields["acted_on"]["round"] == 301 and fields["pipeline"]["round"] == 300
    assert np.all(np.isfinite(state.multiplier))


def test_resume_refuses_a_run_whose_processes_still_run(tmp_path, capsys, stopped):
    import subprocess
    import sys

    d = copy_of(stopped, tmp_path / "d")
    # a stand-in for a role of the run: its command line names the run's config
    role = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()",
                             os.path.join(d, "config.toml")], stdin=subprocess.PIPE)
    try:
        write_json(os.path.join(d, "processes.json"),
                   [{"role": "env", "agent": None, "pid": role.pid}])
        assert f"still running (pid {role.pid})" in refused(capsys, d)
    finally:
        role.stdin.close()
        role.wait(timeout=30)
    assert resume.plan(str(d)).point == 300  # once it has ended
