"""`cmarl run --transport zenoh`: every role its own OS process on this machine.

The launcher starts a Zenoh router, the topology service, the environment server and N agents
as child processes (exec'd fresh: no session ever crosses a fork), hosts the recorder itself,
and stops every child by its pid on completion, on Ctrl-C and on SIGTERM. It writes
DIR/endpoint.json (so that other processes can join) and DIR/processes.json (role, agent id and
pid of every child, so that a user can kill a chosen agent).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import uuid

from environment import game_from_config
from environment.evaluation import Bound, run_bound
from recorder.recorder import Recorder
from recorder.summary import finish_interrupted_run, finish_recorded_run
from runtime.config import Config, ConfigError, max_agents
from runtime.files import atomic_write, write_json
from runtime.keys import Keys
from runtime.messages import Stop
from runtime.secure import load_identity
from runtime.shell import POLL
from runtime.zenoh_transport import ZenohTransport, make_config

from .resume import mark, resumable
from .secure import create as create_credentials
from .secure import identity_dir

STOP_GRACE = 10.0  # seconds children get to exit after Stop before SIGTERM, then SIGKILL
RESTARTS = 3  # a router, environment or topology that dies is started again, this many times


AGENTS_FAIL_TOGETHER_S = 5.0  # how long a first agent failure waits for the others to follow


def _all_failed(procs: list[dict], within: float = 0.0) -> bool:
    """Whether every one of ``procs`` ended with an error exit (not a signal), waiting up to
    ``within`` seconds for the ones still running."""
    until = time.monotonic() + within
    while True:
        codes = [p["proc"].poll() for p in procs]
        if any(c is not None and c <= 0 for c in codes):
            return False
        if all(c is not None for c in codes):
            return True
        if time.monotonic() >= until:
            return False
        time.sleep(POLL)


def _every_agent_failed(procs: list[dict], out_dir: str) -> str:
    p = procs[0]
    name = f"agent-{p['agent']}"
    why = _last_line(os.path.join(out_dir, "logs", f"{name}.log"))
    return f"every agent process failed; {name} exited with code {p['proc'].returncode}: {why}"


def _last_line(path: str) -> str:
    """The last non-empty line of a log file (what a failed role said last)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(max(0, os.fstat(fh.fileno()).st_size - 4096))
            lines = fh.read().decode(errors="replace").strip().splitlines()
    except OSError:
        return f"(no log at {path})"
    return lines[-1] if lines else "(empty log)"


def _how_to_resume(out_dir: str, cfg: Config, kept: bool) -> str:
    """The end of the line a stopped run prints: the command that continues it, and from where,
    or why none can."""
    if not kept:
        return ""
    point = resumable(out_dir)
    if point is None:
        return (f"; it has no resume point to continue from yet (one every checkpoint_every = "
                f"{cfg.checkpoint_every} rounds)")
    return f"; continue it from round {point} with: cmarl run --resume {out_dir}"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_router(endpoint: str, lease_ms: int = 2000,
                 zenoh_config: str | None = None) -> subprocess.Popen:
    """A `cmarl router` child, returned once it has printed its ready line; ``zenoh_config``:
    a Zenoh config file of its own (the zenoh.json5 of a secure run's credentials)."""
    extra = ["--zenoh-config", zenoh_config] if zenoh_config else []
    proc = subprocess.Popen([sys.executable, "-m", "cmarl.cli", "router", "--listen", endpoint,
                             "--lease-ms", str(lease_ms), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    line = proc.stdout.readline().decode()
    if "ready" not in line:
        stop_process(proc)
        raise RuntimeError(f"the router did not start on {endpoint}: {line.strip()}")
    return proc


def stop_process(proc: subprocess.Popen, grace: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after ``grace`` seconds; by the Popen's own pid."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if proc.stdout:
        proc.stdout.close()


class Children:
    """Child processes, ended by their pid and nothing else."""

    def __init__(self, out_dir: str, env: dict | None = None):
        self.out_dir = out_dir
        self.env = dict(env or {})  # set in every child's environment
        self.procs: list[dict] = []
        os.makedirs(os.path.join(out_dir, "logs"), exist_ok=True)

    def start(self, role: str, argv: list[str], agent: int | None = None, info: bool = False,
              env: dict | None = None):
        """A child; its Popen, or with ``info`` its entry (role, agent, pid, proc). ``env``:
        variables to set in its environment."""
        name = role if agent is None else f"agent-{agent}"
        log = open(os.path.join(self.out_dir, "logs", f"{name}.log"), "ab")
        proc = subprocess.Popen(
            [sys.executable, "-m", "cmarl.cli", *argv],
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True,  # a terminal's Ctrl-C reaches the launcher, which stops us
            # whom to outlive never: a child that finds another parent (we were SIGKILLed,
            # even before it started looking) ends itself
            env={**os.environ, "CMARL_PARENT_PID": str(os.getpid()), **self.env,
                 **(env or {})},
        )
        log.close()
        self.procs.append({"role": role, "agent": agent, "pid": proc.pid, "proc": proc})
        self.write()
        return self.procs[-1] if info else proc

    def write(self) -> None:
        write_json(os.path.join(self.out_dir, "processes.json"),
                   [{"role": p["role"], "agent": p["agent"], "pid": p["pid"]} for p in self.procs])

    def role(self, role: str):
        return [p for p in self.procs if p["role"] == role]

    def stop_all(self, grace: float = STOP_GRACE) -> None:
        """Roles end on the Stop message; whoever has not within ``grace`` (and the router,
        which serves until told) gets SIGTERM, then SIGKILL."""
        deadline = time.monotonic() + grace
        for p in self.procs:
            if p["role"].startswith("router"):
                continue
            try:
                p["proc"].wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for sig in (signal.SIGTERM, signal.SIGKILL):
            alive = [p for p in self.procs if p["proc"].poll() is None]
            for p in alive:
                try:
                    os.kill(p["pid"], sig)
                except ProcessLookupError:
                    pass
            for p in alive:
                try:
                    p["proc"].wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    pass


# Above this many agents the roles of `cmarl run` are clients of the router rather than peers
# (unless CMARL_ZENOH_MODE says which): peers link every pair of processes, and at 50 agents on
# this 2-core machine their mesh was not made within a role's 30 s connect timeout, while
# clients ran 100 agents; at 20 the two ran at the same speed (docs/speed.md).
PEER_MESH_MAX = 20


def zenoh_mode(cfg: Config) -> str:
    """The Zenoh mode of a run's roles: CMARL_ZENOH_MODE if set, else peers for up to
    PEER_MESH_MAX agents and clients above."""
    mode = os.environ.get("CMARL_ZENOH_MODE")
    if mode:
        return mode  # runtime/shell.py refuses any other value than peer or client
    return "peer" if cfg.agents <= PEER_MESH_MAX else "client"


def run_zenoh(cfg: Config, out_dir: str, progress=None, quiet: bool = False,
              run_id: str | None = None, endpoint: str | None = None,
              bound: Bound | None = None, secure: bool = False,
              role_checkpoints: bool = True, routers: int = 1, figures: bool = True,
              ready_line: bool | None = None, resume=None) -> dict:
    """With ``secure``, DIR/secure/ gets the run's credentials (cmarl/secure.py), the router
    enforces its access control, and every role, this process included, is a client of it over
    mutual TLS with its own identity. ``role_checkpoints=False`` (for lab/supervision_bench.py):
    the environment and the topology keep no checkpoint, and their loss ends the run.
    ``routers`` > 1: that many routers meshed with each other (open runs), each role connected
    to all of them, each child listing them from a different one first (a client attaches to
    the first it reaches). ``ready_line``: print "cmarl: ready endpoint=E run=R dir=D" on
    stdout once every role is up (default: unless ``quiet``). ``resume``: a prepared
    cmarl/resume.Plan of ``out_dir``: every role starts from its snapshot of that point."""
    if routers > 1 and secure:
        raise ConfigError("meshed routers are for open runs; a secure run has one router")
    game = game_from_config(cfg)
    bound = run_bound(cfg, game) if bound is None else bound
    if resume is not None:
        if secure:
            raise ConfigError("a secure run cannot be resumed yet: its credentials name the "
                              "router's first endpoint")
        run_id = resume.run_id
    run_id = run_id or f"run-{uuid.uuid4().hex[:8]}"
    endpoint = endpoint or f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_port()}"
    keys = Keys(run_id)
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    if resume is None and os.path.isdir(ckpt_dir) and os.listdir(ckpt_dir):
        # the agents would resume from them: a new run must not warm-start silently
        raise ConfigError(f"{out_dir} holds the checkpoints of an earlier run; choose another "
                          f"--out (or remove {ckpt_dir})")
    os.makedirs(out_dir, exist_ok=True)
    config_path = os.path.join(out_dir, "config.toml")
    atomic_write(config_path, cfg.as_toml().encode())
    endpoints = [endpoint] + [f"tcp/127.0.0.1:{free_port()}" for _ in range(routers - 1)]

    def common(i: int) -> list[str]:
        """--connect and --run of the i-th child: every router, from router i % R on."""
        at = i % len(endpoints)
        return ["--connect", ",".join(endpoints[at:] + endpoints[:at]), "--run", run_id]

    secure_dir = os.path.join(out_dir, "secure")
    router_names = ["router"] if routers == 1 else [f"router-{i}" for i in range(routers)]
    router_argvs = {}
    for i, name in enumerate(router_names):
        argv = ["router", "--listen", endpoints[i], "--lease-ms", str(cfg.lease_ms)]
        for other in endpoints[:i] + endpoints[i + 1:]:
            argv += ["--connect", other]
        router_argvs[name] = argv
    if secure:
        router_argvs["router"] += ["--zenoh-config", create_credentials(
            secure_dir, run_id, max_agents(cfg), listen=[endpoint])]
    write_json(os.path.join(out_dir, "endpoint.json"),
               {"endpoint": endpoint, "run": run_id,
                **({"endpoints": endpoints} if routers > 1 else {}),
                **({"identities": os.path.abspath(secure_dir)} if secure else {})})

    def identity(name: str) -> list[str]:
        return ["--identity", identity_dir(secure_dir, name)] if secure else []

    stop = {}

    def on_signal(signum, _frame):
        stop["why"] = signal.Signals(signum).name

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    children = Children(out_dir, env={"CMARL_ZENOH_MODE": zenoh_mode(cfg)})
    transport = None
    recorder = None
    started = None

    def shut_down() -> None:
        """Stop every role (the Stop message, then signals) and close our session."""
        nonlocal transport
        if transport is not None:
            try:
                transport.put(keys.stop, Stop("launcher stopping").encode())
            except Exception:
                pass
            if recorder is not None:
                recorder.close()
            transport.close()
            transport = None
        children.stop_all(grace=3.0)

    def summary_extra(recorder) -> dict:
        return {"run_id": run_id, "endpoint": endpoint, **({"secure": True} if secure else {}),
                **({"restarts": recorder.restarts} if recorder.restarts else {})}

    try:
        # Every child first, our own session after: no process is forked once a session
        # exists here. The environment starts the game only when the recorder's token is up.
        saving = ["--checkpoint-dir", ckpt_dir] if role_checkpoints else []
        argvs = {
            **router_argvs,
            "topology": ["topology", *common(1), "--config", config_path, *saving,
                         *identity("topology")],
            "env": ["env", *common(0), "--config", config_path, *saving, *identity("env")],
        }
        for name in router_names:
            children.start(name, argvs[name])
        # every agent of the market starts afresh too: the environment and the topology wait
        # for them longer than for one agent (about 0.5 s each to start on this machine)
        why = {} if resume is None else \
            {"CMARL_RESTART_REASON": f"cmarl run --resume at round {resume.point}",
             "CMARL_RESUME_WAIT": str(max(cfg.round_deadline, 60 + 0.5 * len(resume.market)))}
        children.start("topology", argvs["topology"], env=why)
        children.start("env", argvs["env"], env=why)
        agents = list(range(cfg.agents)) if resume is None else resume.market
        point = [] if resume is None else ["--resume-point", str(resume.point)]
        for n in agents:
            children.start("agent", ["agent", *common(n), "--config", config_path, "--id",
                                     str(n), "--checkpoint-dir", ckpt_dir, *point,
                                     *identity(f"agent-{n}")], agent=n)
        # this process is a role too (the recorder): the same mode as the others
        mode = "client" if zenoh_mode(cfg) == "client" else "peer"
        conf = make_config(mode, endpoints, ["tcp/127.0.0.1:0"] if mode == "peer" else [],
                           cfg.lease_ms)
        if secure:  # this process is the recorder, and the one identity that may stop the run
            load_identity(os.path.join(secure_dir, "recorder")).apply(conf)
        transport = ZenohTransport.open(conf, retry_for=30.0, inbox=keys.metrics_inbox,
                                        endpoint=endpoint if secure else None)
        log = (lambda text: None) if quiet else None
        # with the roles' checkpoints, ours too: a resume continues from it
        recorder = Recorder.from_config(
            cfg, game, transport, keys, out_dir, log=log,
            checkpoint=os.path.join(ckpt_dir, "recorder.jsonl") if role_checkpoints else None)
        if resume is not None:
            mark(recorder, resume)
        recorder.start()
        ready = False
        seen_roles: set[str] = set()  # every role whose token has been up, if only once

        def on_alive(key: str, alive: bool) -> None:
            if alive:
                seen_roles.add(key.rsplit("/alive/", 1)[-1])

        transport.watch_liveliness(f"{keys.prefix}/alive/**", on_alive)
        wanted = {"env", "topology", *(f"agent/{n}" for n in agents)}
        # The supervised roles. The router: the roles are peers that reach each other directly
        # once introduced, so a run goes on without it (measured byte-identical); it is started
        # again on its endpoint, where the roles reconnect and joiners find the run. The
        # environment and the topology resume from their checkpoints: the agents wait for them
        # within the round deadline, and the game goes on as if nothing had happened.
        supervised = {role: children.role(role)[0]
                      for role in (*router_names, "topology", "env")[
                          :len(router_names) + (2 if role_checkpoints else 0)]}
        count = {role: 0 for role in supervised}
        mine = children.role("agent")
        stall_limit = max(60.0, 3 * cfg.round_deadline)
        last_row, last_progress = recorder.last_row, time.monotonic()
        while not recorder.complete:
            transport.pump(POLL)
            recorder.poll(time.monotonic())
            # one line a script or test can wait on (no sleeps); also for a run over before
            # every token was seen: all were up
            if not ready and (wanted <= seen_roles or recorder.complete):
                ready = True
                if (not quiet) if ready_line is None else ready_line:
                    print(f"cmarl: ready endpoint={endpoint} run={run_id} dir={out_dir}",
                          flush=True)
            if recorder.complete:
                break  # the last row is in: whoever exits now has finished, not failed
            if recorder.last_row != last_row:
                last_row, last_progress = recorder.last_row, time.monotonic()
            elif time.monotonic() - last_progress > stall_limit:
                raise RuntimeError(f"no progress for {stall_limit:.0f} s at round {last_row}: a "
                                   f"row waits for reports that did not come (was this process "
                                   f"paused or cut off for longer than the lease?) "
                                   f"(see {out_dir}/logs/)")
            if started is None and recorder.last_row >= 0:
                started = time.perf_counter()  # the clock starts with the first round
            if progress is not None:
                progress(max(recorder.last_row, 0))
            if stop:
                raise KeyboardInterrupt(stop["why"])
            if ready:
                for role, p in supervised.items():
                    code = p["proc"].poll()
                    # the environment exits 0 once it has played its last step; the last
                    # reports may still be on their way (a row waits for its reports)
                    if code is None or role == "env" and code == 0:
                        continue
                    if count[role] >= RESTARTS:
                        log = os.path.join(out_dir, "logs", f"{role}.log")
                        raise RuntimeError(f"the {role} process exited with code {code} after "
                                           f"{RESTARTS} restarts: {_last_line(log)} (see {log})")
                    count[role] += 1
                    why = f"exited with code {code}"
                    if role.startswith("router"):  # it cannot say so; the others do, resumed
                        recorder.note_restart(role, max(recorder.last_row, 0), why)
                    if not quiet:
                        print(f"cmarl: the {role} process {why} at round {recorder.last_row}; "
                              f"restarting it", file=sys.stderr, flush=True)
                    supervised[role] = children.start(role, argvs[role], info=True,
                                                      env={"CMARL_RESTART_REASON": why})
            # before the game starts every agent is needed (the environment waits for all of
            # them); after, agents may come and go, and only a role not supervised is missed
            # (the environment's exit 0 says it played its last step)
            watched = [p for p in children.procs if p["role"] in ("env", "topology")
                       and p["role"] not in supervised
                       and not (p["role"] == "env" and p["proc"].poll() == 0)] \
                if ready else children.procs
            if ready and mine and _all_failed(mine):
                # every agent we started ended by an error of its own (a kill would be a
                # signal): say why now rather than stall until one started by hand comes
                raise RuntimeError(_every_agent_failed(mine, out_dir))
            dead = [p for p in watched if p["proc"].poll() is not None]
            if dead:
                if not ready and dead[0]["agent"] is not None and dead[0]["proc"].returncode > 0 \
                        and _all_failed(mine, within=AGENTS_FAIL_TOGETHER_S):
                    # agents that share a config fail alike (a divergence, a bad value): the
                    # first to die is not the news, all of them dying is
                    raise RuntimeError(_every_agent_failed(mine, out_dir))
                p = dead[0]
                name = p["role"] if p["agent"] is None else f"agent-{p['agent']}"
                log = os.path.join(out_dir, "logs", f"{name}.log")
                said = f": {_last_line(log)}" if p["proc"].returncode > 0 else ""
                raise RuntimeError(f"the {name} process exited with code "
                                   f"{p['proc'].returncode}{said} (see {log})")
        wall = time.perf_counter() - (started or time.perf_counter())
        transport.put(keys.stop, Stop("run complete").encode())
        recorder.close()
        transport.close()
        transport = None
        children.stop_all()
        return finish_recorded_run(cfg, out_dir, game, bound, recorder, wall,
                                   extra=summary_extra(recorder), figures=figures)
    except KeyboardInterrupt as exc:
        # a signal: the roles stop first, then what the rows so far say is written
        why = str(exc) or "SIGINT"
        shut_down()
        if recorder is not None and recorder.final is not None:
            wall = time.perf_counter() - (started or time.perf_counter())
            try:
                s = finish_interrupted_run(cfg, out_dir, game, bound, recorder, wall, why,
                                           figures=figures, extra=summary_extra(recorder))
                print(f"cmarl: stopped by {why} at round {s['round_reached']} of {cfg.steps}; "
                      f"{out_dir}/summary.json says so (\"completed\": false)"
                      + ("" if s["evaluated_at"] is None else
                         f", with the exact evaluation of round {s['evaluated_at']}")
                      + _how_to_resume(out_dir, cfg, role_checkpoints and not secure),
                      file=sys.stderr, flush=True)
            except Exception as err:  # the interrupt is the news; this is said beside it
                print(f"cmarl: no summary of the stopped run: {err}", file=sys.stderr)
        raise
    finally:
        shut_down()
        for s, h in old.items():
            signal.signal(s, h)
