"""`cmarl agent`: one agent as its own process.

Without ``--id`` it asks the topology service for a free id and the round it starts at; with
``--id`` and ``--checkpoint-dir`` it resumes from its checkpoint; without ``--config`` it fetches
the run's config from the topology service.
"""

from __future__ import annotations

import os
import sys
import time

from environment import game_from_config
from runtime.config import Config, load_config
from runtime.files import atomic_write
from runtime.keys import Keys
from runtime.messages import JOIN_AGAIN, Document, JoinReply, JoinRequest
from runtime.shell import ask, identity_of, serve, session_for, setup, stopped
from runtime.transport import Transport, TransportError

from . import checkpoint as ckpt
from .learner import learner_from_config
from .role import AgentRole

LINGER = 30.0  # seconds a finished agent waits for the run's Stop before it exits anyway


def fetch_config(transport: Transport, keys: Keys, timeout: float) -> Config:
    """The run's resolved config, from the topology service (for agents that join by hand)."""
    doc = ask(transport, keys.config, b"", Document, timeout,
               f"no run {keys.run_id!r} answers at this endpoint")
    return load_config(None, text=doc.body)


def ask_to_join(transport: Transport, keys: Keys, agent_id, timeout: float) -> JoinReply:
    """The topology's grant; TransportError on a refusal, or after ``timeout`` seconds of
    refusals to ask again (an id whose previous process still counts as live)."""
    deadline = time.monotonic() + timeout
    while True:
        reply = ask(transport, keys.join, JoinRequest(agent_id).encode(), JoinReply, timeout,
                    f"the topology service of run {keys.run_id!r} did not answer the join "
                    f"request")
        if reply.accepted:
            return reply
        if not reply.reason.startswith(JOIN_AGAIN) or time.monotonic() >= deadline:
            raise TransportError(f"join refused: {reply.reason}")
        if stopped():
            raise KeyboardInterrupt
        time.sleep(0.25)  # a back-off between requests: the grace ends on the topology's clock


def pool_of(args) -> str | None:
    """The folder of agent identities the agent takes one from (a scaled compose service
    mounts it), or None when --identity names one identity or there is none. A single identity
    fixes ``args.id``."""
    path = args.identity
    if not path:
        return None
    if os.path.isfile(os.path.join(path, "identity.json")):
        agent = identity_of(args).agent
        if agent is None:
            raise TransportError(f"{path} is not an agent's identity")
        if args.id is not None and args.id != agent:
            raise TransportError(f"--id {args.id} does not match the identity {path} "
                                 f"(agent {agent})")
        args.id = agent
        return None
    try:
        names = sorted(os.listdir(path))
    except OSError as exc:
        raise TransportError(f"--identity {path}: {exc.strerror}") from None
    if not any(x.startswith("agent-") and x[6:].isdigit()
               and os.path.isfile(os.path.join(path, x, "identity.json")) for x in names):
        raise TransportError(f"--identity {path} is neither an agent's identity nor a folder "
                             f"of agent identities (agent-<n>/)")
    return path


def pool_identity(pool: str, n: int | None) -> str:
    """Agent n's identity in ``pool``, or with n None any one (to ask for a free id)."""
    if n is None:
        n = min(int(x[6:]) for x in os.listdir(pool) if x.startswith("agent-")
                and x[6:].isdigit() and os.path.isfile(os.path.join(pool, x, "identity.json")))
    path = os.path.join(pool, f"agent-{n}")
    if not os.path.isfile(os.path.join(path, "identity.json")):
        raise TransportError(f"--identity {pool} holds no identity for agent {n}")
    return path


def open_and_join(args, keys: Keys, wanted, resume: bool = True):
    """A session, the run's config, the checkpoint to resume from (if ``resume``) and the
    topology's answer to our join request."""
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
        game = game_from_config(cfg)
        saved = None
        if wanted is not None and not args.checkpoint_dir:
            print(f"[agent {wanted}] no --checkpoint-dir: starts afresh (to resume a run's agent, "
                  f"pass --checkpoint-dir DIR/checkpoints of its run directory)",
                  file=sys.stderr, flush=True)
        point = getattr(args, "resume_point", None)
        if point is not None:
            if wanted is None or not args.checkpoint_dir:
                raise TransportError("--resume-point needs --id and --checkpoint-dir")
            saved = ckpt.load_point(args.checkpoint_dir, wanted, point,
                                    learner_from_config(wanted, cfg, game), keys.run_id, cfg)
        elif wanted is not None and args.checkpoint_dir and resume:
            saved = ckpt.load(args.checkpoint_dir, wanted, learner_from_config(wanted, cfg, game),
                              keys.run_id, cfg, getattr(args, "warm_start", False))
        reply = ask_to_join(t, keys, wanted, args.connect_timeout)
        return t, cfg, game, saved, reply
    except BaseException:
        if t is not None:
            t.close()
        raise


def main(args) -> int:
    flag, keys = setup(args)
    t = None
    try:
        remembered = None
        if args.id is None and args.id_file and os.path.exists(args.id_file):
            with open(args.id_file, "rb") as fh:  # a restarted container asks for its id again
                text = fh.read(64).decode("ascii", errors="replace").strip()
            if not (text.isascii() and text.isdigit() and len(text) <= 9):
                print(f"cmarl agent: {args.id_file} must hold an agent id, got {text[:20]!r}",
                      file=sys.stderr)
                return 2
            remembered = int(text)
        pool = pool_of(args)
        wanted = args.id if args.id is not None else remembered
        if pool is not None:
            args.identity = pool_identity(pool, wanted)
        t, cfg, game, saved, reply = open_and_join(args, keys, wanted)
        if pool is not None and wanted is None:
            # granted a free id while logged in as another agent: log in again as that id's
            # identity and ask for the id itself (the topology grants it again until our
            # token appears; its first reply holds the round we enter the weights at). A free
            # id is a new agent: no checkpoint is resumed.
            t.close()
            t = None
            args.identity = pool_identity(pool, reply.agent)
            t, cfg, game, saved, _ = open_and_join(args, keys, reply.agent, resume=False)
        n = reply.agent
        if args.id_file:
            atomic_write(args.id_file, f"{n}\n".encode())
        t.use_inbox(keys.agent_inbox(n))
        state = rng = fields = None
        if saved is not None:
            state, rng, done = saved
            if isinstance(done, dict):  # a resume point's snapshot: its fields
                fields, done = done, done["round"]
            print(f"[agent {n}] resumes from its {'snapshot' if fields else 'checkpoint'} of "
                  f"round {done} (lambda = "
                  + ", ".join(repr(float(x)) for x in state.multiplier) + ")",
                  file=sys.stderr, flush=True)

        def save_checkpoint(agent, resume=None):
            ckpt.save_role(args.checkpoint_dir, agent, keys.run_id, cfg, resume)

        checkpoint = save_checkpoint if args.checkpoint_dir else None

        role = AgentRole.from_config(cfg, game, t, keys, n, state=state, rng=rng,
                                     first_gossip_round=reply.round, checkpoint=checkpoint,
                                     env_timeout=args.connect_timeout)
        if fields is not None:
            role.resume_at(fields)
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
    except ckpt.CheckpointMismatch as exc:
        print(f"cmarl agent: {exc}", file=sys.stderr)
        return 2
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
