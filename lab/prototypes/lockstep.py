"""A bare lockstep prototype over Zenoh: cmarl's message pattern without cmarl's runtime.

One environment process and N agent processes, peers of one router, the message flow of a cmarl
round (SPEC 6) with msgpack payloads and no validation, membership or metrics: each step the
environment puts one observation on each agent's key; an agent answers with its action, then
gossips two vectors to each of its neighbours on per-recipient keys (the nearest on a ring) and
waits for theirs; the environment waits for every action and steps on. The agents do no work,
a fixed busy CPU time (``--work-before``/``--work-after``), or cmarl's own learning code on the
seed's game (``--learn``: features, steps 1-10 before the action, step 11 after the gossip). It
measures the floor that the per-message cost of Zenoh and Python sets on this machine, beside
the real run:

    python3 -m lab.prototypes.lockstep [--agents 5] [--steps 5000] [--neighbours 2] [--learn]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import queue
import sys
import threading
import time
import uuid

from lab.prototypes.common import peer_session


def _await_matching(publishers, timeout: float = 30.0) -> None:
    """Until every publisher has a subscriber to reach (a put before that is lost)."""
    for pub in publishers:
        ready = threading.Event()
        listener = pub.declare_matching_listener(
            lambda status, ready=ready: status.matching and ready.set())
        if not pub.matching_status.matching and not ready.wait(timeout):
            raise RuntimeError(f"no subscriber for {pub.key_expr} within {timeout} s")
        listener.undeclare()


def _switches() -> int:
    """Voluntary context switches of every thread of this process so far (0 without /proc)."""
    import os

    total = 0
    try:
        for task in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{task}/status") as fh:
                for line in fh:
                    if line.startswith("voluntary_ctxt_switches"):
                        total += int(line.split()[1])
    except OSError:
        return 0
    return total


def _offsets(agents: int, degree: int) -> list[int]:
    """The ``degree`` nearest ring offsets +1, -1, +2, -2, ... that are distinct mod ``agents``:
    every agent sends to n + d and receives from n - d, ``degree`` messages each way."""
    out: list[int] = []
    d = 1
    while len(out) < degree:
        for step in (d, -d):
            if len(out) < degree and step % agents and step % agents not in out:
                out.append(step % agents)
        d += 1
    return out


def _neighbours(n: int, agents: int, degree: int) -> list[int]:
    return sorted((n + d) % agents for d in _offsets(agents, degree))


def _spin(us: float) -> None:
    """Busy CPU work of ``us`` microseconds, holding the GIL as learning code does."""
    if us > 0:
        end = time.thread_time() + us * 1e-6  # CPU time: a preemption does not count
        while time.thread_time() < end:
            pass


class _Spin:
    """Synthetic work: a fixed CPU time before the action and after the gossip."""

    def __init__(self, before_us: float, after_us: float, dim: int):
        import numpy as np

        self.before_us, self.after_us = before_us, after_us
        self.vectors = (np.zeros(dim).tobytes(), np.zeros(1).tobytes())

    def act(self, k: int) -> int:
        _spin(self.before_us)
        return 1

    def mix(self, k: int, received) -> None:
        _spin(self.after_us)


class _Learner:
    """cmarl's own learner (agent/learner.py) on the seed's game, without cmarl's runtime: the
    features of one joint action, steps 1 and 4-10, the softmax draw of the action, and step 11
    over the neighbours' vectors."""

    def __init__(self, n: int, agents: int):
        import numpy as np

        from agent.learner import Learner, Shared
        from environment import game_from_config
        from runtime.config import load_config

        self.np, self.n, self.Shared = np, n, Shared
        cfg = load_config("paper", None, {"agents": agents, "theta_max": float("inf")})
        self.cfg, self.game = cfg, game_from_config(cfg)
        self.learner = Learner(n, cfg, self.game)
        self.rng = np.random.default_rng(n)
        self.members = tuple(range(agents))
        self.before = None  # (s, joint actions, features of the alternatives)
        self.pending = False  # a local update waits for its mixing
        self.g = np.full(len(self.game.b), 0.5)

    @property
    def vectors(self):
        sh = self.learner.shared()
        return sh.critic.tobytes(), sh.multiplier.tobytes()

    def act(self, k: int) -> int:
        game = self.game
        s = k % game.n_states
        a = self.learner.act(s, self.rng)
        joint = tuple(a if j == self.n else (j + k) % game.n_actions for j in self.members)
        alts = game.critic_features_alternatives(s, self.members, joint, self.n)
        if self.before is not None:
            s0, joint0, alts0 = self.before
            self.learner.local(k, 1.0, self.g, s0, joint0[self.n], alts0, alts[a], restart=False)
            self.pending = True
        self.before = (s, joint, alts)
        return a

    def mix(self, k: int, received) -> None:
        if not self.pending:
            return
        np = self.np
        own = self.learner.shared()
        others = [self.Shared(np.frombuffer(c), np.frombuffer(m), own.tracker)
                  for c, m in received]
        w = np.full(len(others) + 1, 1.0 / (len(others) + 1))
        self.learner.mix(k, w, others, 0)
        self.pending = False


def agent(endpoint, run, n, agents, degree, dim, before_us=0.0, after_us=0.0, learn=False,
          out=None):
    import msgpack
    import zenoh

    work = _Learner(n, agents) if learn else _Spin(before_us, after_us, dim)
    s = peer_session(endpoint)
    bc = zenoh.CongestionControl.BLOCK
    inbox = s.declare_subscriber(f"{run}/agent/{n}/**", zenoh.handlers.FifoChannel(1 << 16))
    act = s.declare_publisher(f"{run}/action/{n}", congestion_control=bc, express=True)
    peers = _neighbours(n, agents, degree)
    gossip = {j: s.declare_publisher(f"{run}/agent/{j}/gossip/{n}", congestion_control=bc,
                                     express=True) for j in peers}
    _await_matching([act, *gossip.values()])
    gone_key = f"{run}/agent/{n}/env-gone"
    gone = s.declare_publisher(gone_key, allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def on_env(sample):
        # the environment's token goes when it ends or dies: then stop, rather than wait forever
        if sample.kind == zenoh.SampleKind.DELETE:
            try:
                gone.put(b"")
            except zenoh.ZError:  # we are closing already
                pass

    env_watch = s.liveliness().declare_subscriber(f"{run}/alive/env", on_env)
    token = s.liveliness().declare_token(f"{run}/alive/agent/{n}")
    inboxes: dict[int, list] = {}  # round -> the neighbours' vectors received so far
    waiting = []  # observations held until the gossip of the current round is complete
    obs_key = f"{run}/agent/{n}/obs"
    current = None  # the round whose gossip is in progress
    marks = {}  # CPU and switches at step 1, where the environment starts its clock too

    def on_obs(o):
        k = o[0]
        if k == 1:
            marks["cpu"], marks["switches"] = time.process_time(), _switches()  # every thread
        a = work.act(k)  # the local update comes before the action (SPEC 2)
        act.put(msgpack.packb((k, n, a)))
        payload = msgpack.packb((k, n, *work.vectors))
        for pub in gossip.values():
            pub.put(payload)
        return k

    def complete() -> bool:
        if current is None or len(inboxes.get(current, ())) < len(peers):
            return False
        work.mix(current, inboxes.pop(current))
        return True

    while True:
        sample = inbox.recv()
        key = str(sample.key_expr)
        if key == gone_key:
            break
        msg = msgpack.unpackb(sample.payload.to_bytes())
        if key == obs_key:
            if msg[0] < 0:
                break
            if current is not None:
                waiting.append(msg)
                continue
            current = on_obs(msg)
        else:
            inboxes.setdefault(msg[0], []).append((msg[2], msg[3]))
        while complete():
            current = on_obs(waiting.pop(0)) if waiting else None
    if out is not None:
        out.put((time.process_time() - marks["cpu"], _switches() - marks["switches"])
                if marks else None)
    env_watch.undeclare()
    token.undeclare()
    s.close()


def measure(endpoint: str, agents: int = 5, steps: int = 5000, degree: int = 2,
            dim: int = 16, before_us: float = 0.0, after_us: float = 0.0,
            learn: bool = False, start_timeout: float = 60.0) -> dict:
    """Lockstep steps per second of the bare prototype, and the CPU a round of the environment
    (this process) and of an agent on average, every thread counted, from step 1 on.
    Raises RuntimeError when the agents do not start or one of them goes away."""
    if agents < 2 or steps < 1 or not 1 <= degree < agents:
        raise ValueError("need at least 2 agents, 1 step and 1 <= neighbours < agents")
    import msgpack
    import zenoh

    run = f"lockstep-{uuid.uuid4().hex[:12]}"
    ctx = mp.get_context("spawn")
    cpu = ctx.Queue()
    procs = [ctx.Process(target=agent, args=(endpoint, run, n, agents, degree, dim, before_us,
                                                    after_us, learn, cpu), daemon=True)
             for n in range(agents)]
    s = None
    try:
        for p in procs:
            p.start()
        s = peer_session(endpoint)
        env_token = s.liveliness().declare_token(f"{run}/alive/env")
        actions = s.declare_subscriber(f"{run}/action/*", zenoh.handlers.FifoChannel(1 << 16))
        lost_key = f"{run}/action/lost"
        lost = s.declare_publisher(lost_key, allowed_destination=zenoh.Locality.SESSION_LOCAL)
        up: set = set()
        change = threading.Condition()

        def on_agent(sample):
            with change:
                if sample.kind == zenoh.SampleKind.PUT:
                    up.add(str(sample.key_expr))
                elif up:  # an agent that was up is gone: the lockstep would wait forever
                    try:
                        lost.put(str(sample.key_expr).encode())
                    except zenoh.ZError:  # we are closing already
                        pass
                change.notify_all()

        watch = s.liveliness().declare_subscriber(f"{run}/alive/agent/*", on_agent, history=True)
        obs = [s.declare_publisher(f"{run}/agent/{n}/obs",
                                   congestion_control=zenoh.CongestionControl.BLOCK, express=True)
               for n in range(agents)]
        with change:  # every agent is subscribed and reaches its neighbours
            if not change.wait_for(lambda: len(up) == agents, timeout=start_timeout):
                raise RuntimeError(f"{len(up)} of {agents} agents started within "
                                   f"{start_timeout} s")
        _await_matching(obs, start_timeout)
        t0, received = None, 0
        for k in range(steps + 1):
            if k == 1:
                t0, env_cpu0, env_sw0 = time.perf_counter(), time.process_time(), _switches()
            for n in range(agents):
                obs[n].put(msgpack.packb((k, 3, 1.5, 0.25)))
            got = 0
            while got < agents:
                sample = actions.recv()
                if str(sample.key_expr) == lost_key:
                    who = sample.payload.to_bytes().decode().rsplit("/", 1)[-1]
                    raise RuntimeError(f"agent {who} went away at step {k}")
                msgpack.unpackb(sample.payload.to_bytes())
                got += 1
            received += got
        rate = steps / (time.perf_counter() - t0)
        env_cpu, env_sw = time.process_time() - env_cpu0, _switches() - env_sw0
        for n in range(agents):
            obs[n].put(msgpack.packb((-1,)))
        got = []
        for _ in range(agents):  # an agent that dies now must not leave us waiting
            try:
                got.append(cpu.get(timeout=30.0))
            except queue.Empty:
                raise RuntimeError("an agent did not report its CPU time within 30 s") from None
        if None in got:
            raise RuntimeError("an agent never saw step 1")
        agent_cpu = sum(c for c, _ in got) / agents
        agent_sw = sum(w for _, w in got) / agents
        watch.undeclare()
        env_token.undeclare()
    finally:
        if s is not None:
            s.close()  # our token goes: agents still waiting for an observation end
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
                p.join()
    return {"rounds_per_s": rate, "actions_received": received,
            "env_us": 1e6 * env_cpu / steps, "agent_us": 1e6 * agent_cpu / steps,
            # a thread that ends mid-run takes its count along: never report below zero
            "env_switches": max(env_sw, 0) / steps, "agent_switches": max(agent_sw, 0) / steps}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", type=int, default=5)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--neighbours", type=int, default=2, help="gossip recipients of each agent")
    ap.add_argument("--dim", type=int, default=16)
    ap.add_argument("--work-before", type=float, default=0.0, metavar="US",
                    help="busy CPU microseconds an agent spends before its action")
    ap.add_argument("--work-after", type=float, default=0.0, metavar="US",
                    help="busy CPU microseconds an agent spends when its gossip is complete")
    ap.add_argument("--learn", action="store_true",
                    help="run cmarl's learning code on the seed's game instead of busy work")
    args = ap.parse_args(argv)
    from lab.prototypes.common import router

    try:
        with router() as endpoint:
            m = measure(endpoint, args.agents, args.steps, args.neighbours, args.dim,
                        args.work_before, args.work_after, args.learn)
    except (RuntimeError, ValueError) as exc:
        print(f"lockstep: {exc}", file=sys.stderr)
        return 1
    rate = m["rounds_per_s"]
    print(f"bare lockstep prototype, {args.agents} agents, {args.neighbours} neighbours each: "
          f"{rate:,.0f} rounds/s = {1e6 / rate:.0f} us a round")
    print(f"  CPU a round: environment {m['env_us']:.0f} us, "
          f"one agent {m['agent_us']:.0f} us")
    print(f"  voluntary context switches a round: environment {m['env_switches']:.1f}, "
          f"one agent {m['agent_switches']:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
