"""Process shells: each role as its own OS process over Zenoh.

Every shell has the same shape: open a session (retrying until the router answers), build the
role, run one loop that pumps the transport and gives the role the clock, end on the role's own
finish, on a Stop message, on SIGTERM/SIGINT, or when the parent that started it is gone; close
the session on every path.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time

from .config import Config, load_config
from .keys import Keys
from .messages import Document, JoinReply, JoinRequest, MessageError, Stop, decode
from .results import atomic_write
from .transport import TransportError
from .zenoh_transport import ZenohTransport, make_config

POLL = 0.05  # seconds the loop waits for a message before giving the role the clock
LINGER = 30.0  # seconds a finished agent waits for the run's Stop before it exits anyway


_SIGNALLED: dict = {}  # the process's stop flag: the retry loops of start-up give up on it too
_told = os.environ.get("CMARL_PARENT_PID", "")
LAUNCHER = int(_told) if _told.isascii() and _told.isdigit() else None  # set by `cmarl run`


def _stopped() -> bool:
    """A signal arrived, or the launcher that started us is gone (start-up waits end too)."""
    return bool(_SIGNALLED.get("stop")) or LAUNCHER is not None and os.getppid() != LAUNCHER


def _install_signals(flag: dict) -> None:
    def on_signal(signum, _frame):
        flag["stop"] = _SIGNALLED["stop"] = signal.Signals(signum).name

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)


class Health:
    """Touches $CMARL_HEALTH_FILE at most once a second while the loop runs (a container
    healthcheck reads its age)."""

    def __init__(self):
        self.path = os.environ.get("CMARL_HEALTH_FILE")
        self.last = 0.0

    def beat(self) -> None:
        if self.path:
            now = time.monotonic()
            if now - self.last >= 1.0:
                self.last = now
                with open(self.path, "a"):
                    os.utime(self.path)


def _parent(watch: bool) -> tuple[int, bool]:
    """The process whose exit ends us, and whether to watch for it. A child of `cmarl run`
    is told its launcher's pid (if the launcher is gone before we look, our parent is another
    one already); otherwise the parent we have now, unless that is init (a container's role, or
    one started by hand and detached)."""
    if LAUNCHER is not None:
        return LAUNCHER, watch
    parent = os.getppid()
    return parent, watch and parent != 1


def serve(role, transport: ZenohTransport, flag: dict, watch_parent: bool = True,
          until=None) -> str:
    """The loop of every role process. Returns why it ended."""
    parent, watch_parent = _parent(watch_parent)
    health = Health()
    done = until or (lambda: role.finished)
    role.start()
    profile = os.environ.get("CMARL_PROFILE")  # a path prefix: write cProfile stats per process
    if profile:
        import cProfile

        prof = cProfile.Profile(time.thread_time)  # CPU of this thread, not wall time
        prof.enable()
    next_parent_check = 0.0
    try:
        while not done():
            transport.pump(POLL)
            now = time.monotonic()
            role.poll(now)
            health.beat()
            if flag.get("stop"):
                return flag["stop"]
            if watch_parent and now >= next_parent_check:  # a syscall: at most 20 times a second
                if os.getppid() != parent:
                    return "parent exited"
                next_parent_check = now + POLL
        return "finished"
    finally:
        if profile:
            prof.disable()
            prof.dump_stats(f"{profile}.{role.name.replace(' ', '-')}.{os.getpid()}")
        role.close()


def session_for(args, mode: str | None = None, lease_ms: int = 2000, listen=None
                ) -> ZenohTransport:
    mode = mode or os.environ.get("CMARL_ZENOH_MODE", "peer")
    if mode not in ("peer", "client"):
        raise TransportError(f"CMARL_ZENOH_MODE must be peer or client, got {mode!r}")
    if mode == "client":
        listen = []  # a client reaches everyone through the router
    listen = listen if listen is not None else (args.listen or ["tcp/127.0.0.1:0"])
    conf = make_config(mode, [args.connect], listen, lease_ms, args.zenoh_config)
    return ZenohTransport.open(conf, retry_for=args.connect_timeout, stopped=_stopped)


def _ask(transport: ZenohTransport, key: str, request: bytes, expected, timeout: float, what: str):
    """Query ``key`` until a valid ``expected`` reply comes (the answering role may still be
    starting); TransportError after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return decode(transport.query(key, request, timeout=min(2.0, timeout)), expected)
        except (TransportError, MessageError) as exc:
            if time.monotonic() >= deadline:
                raise TransportError(f"{what} ({exc})") from None
            if _stopped():
                raise KeyboardInterrupt from None


def fetch_config(transport: ZenohTransport, keys: Keys, timeout: float) -> Config:
    """The run's resolved config, from the topology service (for agents that join by hand)."""
    doc = _ask(transport, keys.config, b"", Document, timeout,
               f"no run {keys.run_id!r} answers at this endpoint")
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as fh:
        fh.write(doc.body)
        path = fh.name
    try:
        return load_config(None, path)
    finally:
        os.unlink(path)


def ask_to_join(transport: ZenohTransport, keys: Keys, agent_id, timeout: float) -> JoinReply:
    reply = _ask(transport, keys.join, JoinRequest(agent_id, None).encode(), JoinReply, timeout,
                 f"the topology service of run {keys.run_id!r} did not answer the join request")
    if not reply.accepted:
        raise TransportError(f"join refused: {reply.reason}")
    return reply


# -- role mains -----------------------------------------------------------------------------------


def router_main(args) -> int:
    import zenoh

    flag: dict = {}
    _install_signals(flag)
    listen = args.listen or ["tcp/127.0.0.1:7447"]
    conf = make_config("router", None, listen, args.lease_ms, args.zenoh_config)
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        print(f"cmarl router: cannot listen on {', '.join(listen)}: {exc}", file=sys.stderr)
        return 1
    try:
        print(f"cmarl router: ready on {', '.join(listen)}", flush=True)
        health = Health()
        parent, watch = _parent(True)
        while not flag.get("stop"):
            time.sleep(0.2)  # the router works on Zenoh's threads; this thread waits for a signal
            health.beat()
            if watch and os.getppid() != parent:
                break  # the launcher that started us is gone: do not hold the port forever
        return 0
    finally:
        session.close()


def _role_setup(args):
    flag: dict = {}
    _install_signals(flag)
    keys = Keys(args.run)
    return flag, keys


def env_main(args) -> int:
    from .runner import build_env, build_game

    flag, keys = _role_setup(args)
    cfg = load_config(None, args.config)
    game = build_game(cfg)
    t = session_for(args, lease_ms=cfg.lease_ms)
    try:
        t.use_inbox(f"{keys.prefix}/env/**")
        role = build_env(cfg, game, t, keys)
        why = serve(role, t, flag)
        role.log(f"exits: {why}; dropped {dict(role.dropped) or 'nothing'}")
    finally:
        t.close()
    # 0 only when the game was played to its end: the launcher takes that exit for finished
    return 0 if why == "finished" and not role.stopped else 1


def topology_main(args) -> int:
    from .runner import build_topology

    flag, keys = _role_setup(args)
    cfg = load_config(None, args.config)
    t = session_for(args, lease_ms=cfg.lease_ms)
    try:
        role = build_topology(cfg, t, keys)
        text = cfg.as_toml()
        t.serve(keys.config, lambda _req: Document("config", text).encode())
        why = serve(role, t, flag)
        role.log(f"exits: {why}; {role.matrices_checked} matrices checked doubly stochastic; "
                 f"dropped {dict(role.dropped) or 'nothing'}")
    finally:
        t.close()
    return 0


def agent_main(args) -> int:
    from agent import checkpoint as ckpt

    from .runner import build_agent, build_game

    flag, keys = _role_setup(args)
    t = None
    try:
        if args.config:
            cfg = load_config(None, args.config)
            t = session_for(args, lease_ms=cfg.lease_ms)
        else:
            t = session_for(args)
            cfg = fetch_config(t, keys, args.connect_timeout)
            if cfg.lease_ms != 2000:  # the run's lease, on this process too (SPEC 6)
                t.close()
                t = session_for(args, lease_ms=cfg.lease_ms)
        game = build_game(cfg)
        wanted = args.id
        if wanted is None and args.id_file and os.path.exists(args.id_file):
            with open(args.id_file, "rb") as fh:  # a restarted container asks for its id again
                text = fh.read(64).decode("ascii", errors="replace").strip()
            if not (text.isascii() and text.isdigit() and len(text) <= 9):
                print(f"cmarl agent: {args.id_file} must hold an agent id, got {text[:20]!r}",
                      file=sys.stderr)
                return 2
            wanted = int(text)
        saved = None
        if wanted is not None and not args.checkpoint_dir:
            print(f"[agent {wanted}] no --checkpoint-dir: starts afresh (to resume a run's agent, "
                  f"pass --checkpoint-dir DIR/checkpoints of its run directory)",
                  file=sys.stderr, flush=True)
        if wanted is not None and args.checkpoint_dir:
            saved = ckpt.load(args.checkpoint_dir, wanted,
                              (game.actor_dim, game.critic_dim, game.n_constraints))
        reply = ask_to_join(t, keys, wanted, args.connect_timeout)
        n = reply.agent
        if args.id_file:
            atomic_write(args.id_file, f"{n}\n".encode())
        t.use_inbox(keys.agent_inbox(n))
        state = rng = None
        if saved is not None:
            state, rng, done = saved
            print(f"[agent {n}] resumes from its checkpoint of round {done} (lambda = "
                  + ", ".join(repr(float(x)) for x in state.multiplier) + ")",
                  file=sys.stderr, flush=True)

        def save_checkpoint(agent):
            state, done = agent.committed
            ckpt.save(args.checkpoint_dir, agent.id, state, agent.rng, done)

        checkpoint = save_checkpoint if args.checkpoint_dir else None

        role = build_agent(cfg, game, t, keys, n, state=state, rng=rng,
                           first_gossip_round=reply.round, checkpoint=checkpoint,
                           env_timeout=args.connect_timeout)
        if wanted is None:
            role.log(f"joined with id {n}; in the consensus weights from round {reply.round}")
        linger = {}

        def done() -> bool:
            # Finished learning, stay live until the run's Stop: if our token went before the
            # recorder had our last report, it would write the last row without us.
            if role.stopped or role.failed:
                return True
            if not role.finished:
                return False
            return time.monotonic() > linger.setdefault("until", time.monotonic() + LINGER)

        why = serve(role, t, flag, watch_parent=not args.detached, until=done)
        why = "failed" if role.failed else "stopped" if role.stopped else why
        if why != "finished" and checkpoint is not None:  # what it has, on every other way out
            checkpoint(role)
        role.log(f"exits: {why} after {role.rounds_done} rounds; dropped "
                 f"{dict(role.dropped) or 'nothing'}")
        if role.failed:
            print(f"cmarl agent: {role.failed}", file=sys.stderr)
            return 1
    except (TransportError, ckpt.CheckpointError) as exc:
        print(f"cmarl agent: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"cmarl agent: {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    finally:
        if t is not None:
            t.close()
    return 0


def recorder_main(args) -> int:
    """The recorder as its own process (Docker): writes the run directory, and when the last
    round is in, the summary and figures, then tells every role to stop."""
    from .runner import build_game, build_recorder, finish_run, lp_bound

    flag, keys = _role_setup(args)
    cfg = load_config(None, args.config)
    game = build_game(cfg)
    lp = lp_bound(cfg, game)
    try:
        os.makedirs(args.out, exist_ok=True)
        atomic_write(os.path.join(args.out, "config.toml"), cfg.as_toml().encode())
    except OSError as exc:
        print(f"cmarl recorder: cannot write the run directory {args.out}: {exc.strerror}",
              file=sys.stderr)
        return 2
    t = session_for(args, lease_ms=cfg.lease_ms)
    try:
        t.use_inbox(f"{keys.prefix}/metrics/**")
        role = build_recorder(cfg, game, t, keys, args.out)
        clock = {}

        def complete():
            if "start" not in clock and role.last_row >= 0:
                clock["start"] = time.perf_counter()
            return role.complete

        why = serve(role, t, flag, watch_parent=False, until=complete)
        if why != "finished":
            role.flush_all()
            role.log(f"exits: {why} at round {role.last_row}")
            return 1
        wall = time.perf_counter() - clock["start"]
        t.put(keys.stop, Stop("run complete").encode())
        events = [(e["round"], e["agent"], e["event"], e["reason"]) for e in role.events]
        summary = finish_run(cfg, args.out, game, lp, role, wall, transport="zenoh",
                             live=role.final["ids"], events=events,
                             dropped=sum(role.dropped.values()), extra={"run_id": args.run})
        role.log(f"run complete: J = {summary['J']:.6g}, G - b = {summary['G_minus_b']}, "
                 f"live {summary['live_agents']}, {summary['steps_per_s']:.0f} rounds/s")
    finally:
        t.close()
    return 0


def status_main(args) -> int:
    keys = Keys(args.run)
    t = session_for(args, mode="client", listen=[])
    try:
        try:
            doc = decode(t.query(keys.status, b"", timeout=args.connect_timeout), Document)
        except (TransportError, MessageError) as exc:
            print(f"cmarl status: no recorder of run {args.run!r} answers: {exc}",
                  file=sys.stderr)
            return 1
    finally:
        t.close()
    try:
        text = format_status(json.loads(doc.body))
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        print(f"cmarl status: the status of run {args.run!r} is not a status document "
              f"({type(exc).__name__}: {exc})", file=sys.stderr)
        return 1
    print(text)
    return 0


def format_status(s: dict) -> str:
    lines = [f"run {s['run']}: round {s['round']} of {s['steps']}, "
             f"{len(s['live_agents'])} agents live: {s['live_agents']}"]
    for n, lam in sorted(s["multipliers"].items(), key=lambda kv: int(kv[0])):
        lines.append(f"  agent {n}: lambda = " + ", ".join(f"{x:.6g}" for x in lam))
    spread = s.get("lambda_spread")
    lines.append("  lambda spread (max - min): " + ("-" if spread is None else f"{spread:.3e}"))
    if s.get("J") is not None:
        lines.append(f"  exact J = {s['J']:.6g} at round {s['eval_round']}, G = "
                     + ", ".join(f"{g:.6g}" for g in s["G"]))
    events = s.get("events", [])[-10:]
    for e in events:
        lines.append(f"  event: round {e['round']}: agent {e['agent']} {e['event']} ({e['reason']})")
    total = s.get("events_total", len(events))
    if total > len(events):
        lines.append(f"  ({total} events in all; the run's summary.json will list them)")
    return "\n".join(lines)
