"""Simulated hosts on this machine: every role of a run in its own network namespace, and the
network faults of a schedule (`cmarl netfaults`; tests/test_netfaults.py).

A lab is a hub namespace holding one bridge, and one namespace per host, joined to the bridge
by a veth pair, with an address 10.<a>.<b>.<k>/24 (a, b from the lab's tag). Nothing is added
to the machine's own namespace: traffic stays on the bridge, and deleting the namespaces
removes every interface and firewall rule the lab made. Faults:

- cut: drop everything on a host's link (iptables DROP, both ways); heal removes it;
- pair cut: drop what one host sends to another (and, unless one way, what it gets from it),
  both still reaching every other host;
- loss p: drop each packet on a host's link with probability p (iptables statistic match);
- latency d: the host's roles reach the router through a userspace TCP relay that holds each
  chunk d ms in each direction (this kernel has no netem), as Zenoh clients;
- SIGSTOP / SIGCONT, kill and restart of a role's process, by its pid.

Needs root (network namespaces, iptables). Every process started is ended by its pid, and
every namespace is deleted, on every exit path (``with NetLab() as lab``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid

class NetLabError(RuntimeError):
    pass


def available() -> str | None:
    """None when a lab can be made here, else the reason it cannot."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed"
    probe = f"cmprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot make a network namespace: {r.stderr.strip()}"
    try:
        r = subprocess.run(["ip", "netns", "exec", probe, "iptables", "-L", "-n"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            return f"iptables does not work in a namespace: {r.stderr.strip()}"
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _run(*argv: str) -> str:
    r = subprocess.run(list(argv), capture_output=True, text=True)
    if r.returncode != 0:
        raise NetLabError(f"{' '.join(argv)}: {r.stderr.strip() or r.stdout.strip()}")
    return r.stdout


STOP_GRACE_S = 5.0  # what a role may take to checkpoint on SIGTERM before SIGKILL


def stop(procs, grace: float = STOP_GRACE_S) -> None:
    """SIGCONT and SIGTERM to each of ``procs`` still running (a stopped process takes its
    TERM when it goes on), then SIGKILL to those not gone ``grace`` seconds later; each
    reaped. By the pids started, never by name."""
    import signal
    import time

    running = [p for p in procs if p.poll() is None]
    for p in running:
        for sig in (signal.SIGCONT, signal.SIGTERM):
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + grace
    try:
        for p in running:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
    finally:  # on every way out (a second Ctrl-C included): none is left running
        for p in running:
            if p.poll() is None:
                try:
                    p.kill()
                except ProcessLookupError:
                    pass
                p.wait()


class NetLab:
    def __init__(self, tag: str | None = None):
        self.tag = tag or uuid.uuid4().hex[:6]
        n = int(self.tag, 16) if all(c in "0123456789abcdef" for c in self.tag) else 0
        self.net = f"10.{200 + n % 50}.{(n >> 8) % 250}"
        self.hub = f"cm{self.tag}-hub"
        self.hosts: dict[str, tuple[str, str]] = {}  # name -> (namespace, address)
        self.procs: list[subprocess.Popen] = []
        self.namespaces: list[str] = []

    # -- the network -----------------------------------------------------------------------------

    def __enter__(self) -> "NetLab":
        try:
            self._netns(self.hub)
            _run("ip", "-n", self.hub, "link", "add", "br0", "type", "bridge")
            _run("ip", "-n", self.hub, "link", "set", "br0", "up")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _netns(self, name: str) -> None:
        _run("ip", "netns", "add", name)
        self.namespaces.append(name)
        _run("ip", "-n", name, "link", "set", "lo", "up")

    def add_host(self, name: str) -> str:
        """A new simulated host; returns its address."""
        if name in self.hosts:
            raise NetLabError(f"host {name} exists already")
        k = len(self.hosts) + 1
        if k > 250:
            raise NetLabError("a lab holds at most 250 hosts")
        ns, address = f"cm{self.tag}-{k}", f"{self.net}.{k}"
        self._netns(ns)
        # made in the hub with its peer end straight in the host: never in our own namespace
        _run("ip", "-n", self.hub, "link", "add", f"h{k}", "type", "veth", "peer", "name",
             "eth0", "netns", ns)
        _run("ip", "-n", self.hub, "link", "set", f"h{k}", "master", "br0", "up")
        _run("ip", "-n", ns, "addr", "add", f"{address}/24", "dev", "eth0")
        _run("ip", "-n", ns, "link", "set", "eth0", "up")
        self.hosts[name] = (ns, address)
        return address

    def address(self, host: str) -> str:
        return self.hosts[host][1]

    def _iptables(self, host: str, *rule: str) -> None:
        _run("ip", "netns", "exec", self.hosts[host][0], "iptables", *rule)

    def cut(self, host: str) -> None:
        """Drop every packet to and from ``host`` on its link (a partition of one host)."""
        self._iptables(host, "-I", "INPUT", "1", "-i", "eth0", "-j", "DROP")
        self._iptables(host, "-I", "OUTPUT", "1", "-o", "eth0", "-j", "DROP")

    def _pair_rules(self, a: str, b: str, one_way: bool) -> list[tuple]:
        """The rules on ``a`` that drop what goes to ``b`` (and, unless ``one_way``, what comes
        from it): a lost link between two hosts that both still reach everyone else."""
        if a == b or a not in self.hosts or b not in self.hosts:
            raise NetLabError(f"a pair cut needs two hosts of the lab, got {a!r} and {b!r}")
        rules = [("OUTPUT", "-o", "eth0", "-d", self.address(b), "-j", "DROP")]
        if not one_way:
            rules.append(("INPUT", "-i", "eth0", "-s", self.address(b), "-j", "DROP"))
        return rules

    def cut_pair(self, a: str, b: str, one_way: bool = False) -> None:
        """Drop the traffic between hosts ``a`` and ``b`` (a firewall rule or a NAT table
        between two hosts); with ``one_way``, only what ``a`` sends to ``b``."""
        for chain, *rule in self._pair_rules(a, b, one_way):
            self._iptables(a, "-I", chain, "1", *rule)

    def heal_pair(self, a: str, b: str, one_way: bool = False) -> None:
        for chain, *rule in self._pair_rules(a, b, one_way):
            self._iptables(a, "-D", chain, *rule)

    def loss(self, host: str, p: float) -> None:
        """Drop each packet to and from ``host`` with probability ``p``."""
        if not 0 < p < 1:
            raise NetLabError(f"loss must lie in (0, 1), got {p}")
        for chain, flag in (("INPUT", "-i"), ("OUTPUT", "-o")):
            self._iptables(host, "-A", chain, flag, "eth0", "-m", "statistic", "--mode",
                           "random", "--probability", f"{p:.6f}", "-j", "DROP")

    def heal(self, host: str) -> None:
        """Remove every cut and loss rule of ``host`` (its namespace holds no other rules)."""
        self._iptables(host, "-F", "INPUT")
        self._iptables(host, "-F", "OUTPUT")

    # -- processes -------------------------------------------------------------------------------

    def popen(self, host: str, argv: list[str], **kw) -> subprocess.Popen:
        """``argv`` on ``host`` (`ip netns exec` execs it: the pid is the program's own)."""
        proc = subprocess.Popen(["ip", "netns", "exec", self.hosts[host][0], *argv], **kw)
        self.procs.append(proc)
        return proc

    def relay(self, host: str, port: int, to: str, delay_ms: float) -> subprocess.Popen:
        """A delaying TCP relay on ``host``'s loopback port ``port`` to ``to`` (host:port)."""
        proc = self.popen(host, [sys.executable, "-m", "cmarl.relay", "--listen",
                                 f"127.0.0.1:{port}", "--to", to, "--delay-ms", str(delay_ms)],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        import select

        # its ready line, or a clear error: never a lab that hangs on a relay that stalled
        ready, _, _ = select.select([proc.stdout], [], [], 10.0)
        line = proc.stdout.readline().decode() if ready else "(no ready line within 10 s)"
        if "ready" not in line:
            raise NetLabError(f"the relay on {host} did not start: {line.strip()}")
        return proc

    def close(self, grace: float = STOP_GRACE_S) -> None:
        """End every process it started, by pid: SIGTERM first, so that a role writes its exit
        checkpoint, then SIGKILL for any still running after ``grace`` seconds in all."""
        stop(self.procs, grace)
        for proc in self.procs:
            for stream in (proc.stdout, proc.stderr):
                if stream:
                    stream.close()
        self.procs.clear()
        for ns in reversed(self.namespaces):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self.namespaces.clear()


class NetRun:
    """One run with every role on its own host of ``lab``: the router, the topology service,
    the environment, the recorder (its own process: it writes ``out_dir``) and the agents,
    peers that reach each other by address. Agents in ``latency`` (id -> one-way ms) are
    clients of the router through a delaying relay on their own host instead."""

    ROUTER_PORT = 7447
    RELAY_PORT = 17447

    def __init__(self, lab: NetLab, cfg, out_dir: str, latency: dict | None = None,
                 run_id: str | None = None, mode: str = "peer"):
        from runtime.config import max_agents

        self.lab, self.cfg, self.out_dir = lab, cfg, out_dir
        self.latency = dict(latency or {})
        self.run_id = run_id or f"net-{lab.tag}"
        self.config = os.path.join(out_dir, "config.toml")
        self.ckpt = os.path.join(out_dir, "checkpoints")
        self.agents: dict[int, subprocess.Popen] = {}
        self.roles: dict[str, subprocess.Popen] = {}
        self.max_agents = max_agents(cfg)
        if mode not in ("peer", "client"):
            raise NetLabError(f"mode must be peer or client, got {mode!r}")
        self.env = dict(os.environ, CMARL_ZENOH_MODE=mode)

    def _log(self, name: str):
        return open(os.path.join(self.out_dir, "logs", f"{name}.log"), "ab")

    def _role(self, name: str, argv: list[str], env: dict | None = None) -> subprocess.Popen:
        with self._log(name) as log:
            return self.lab.popen(name, [sys.executable, "-m", "cmarl.cli", *argv],
                                  stdin=subprocess.DEVNULL, stdout=log,
                                  stderr=subprocess.STDOUT, env=env or self.env)

    def start(self) -> "NetRun":
        from runtime.files import atomic_write

        os.makedirs(os.path.join(self.out_dir, "logs"), exist_ok=True)
        os.makedirs(self.ckpt, exist_ok=True)
        atomic_write(self.config, self.cfg.as_toml().encode())
        router = self.lab.add_host("router")
        self.endpoint = f"tcp/{router}:{self.ROUTER_PORT}"
        for name in ("topology", "env", "recorder"):
            self.lab.add_host(name)
        for n in range(self.cfg.agents):
            self.lab.add_host(f"agent-{n}")
        lease = str(self.cfg.lease_ms)
        self.roles["router"] = self._role("router", [
            "router", "--listen", self.endpoint, "--lease-ms", lease, "--run", self.run_id,
            "--exit-on-stop"])
        for name in ("topology", "env"):
            self.roles[name] = self._role(name, [name, *self._common(name), "--config",
                                                 self.config])
        self.roles["recorder"] = self._role("recorder", [
            "recorder", *self._common("recorder"), "--config", self.config, "--out",
            self.out_dir])
        for n in range(self.cfg.agents):
            self.start_agent(n)
        return self

    def _common(self, host: str) -> list[str]:
        return ["--connect", self.endpoint, "--run", self.run_id, "--listen",
                f"tcp/{self.lab.address(host)}:0"]

    def start_agent(self, n: int) -> subprocess.Popen:
        """Agent n on its host (again, after a kill: from its checkpoint, with its id)."""
        host = f"agent-{n}"
        argv = ["agent", *self._common(host), "--config", self.config, "--id", str(n),
                "--checkpoint-dir", self.ckpt]
        env = None
        if n in self.latency:
            if n not in self.agents:  # one relay for the host's whole life
                self.lab.relay(host, self.RELAY_PORT,
                               f"{self.lab.address('router')}:{self.ROUTER_PORT}",
                               self.latency[n])
            argv[2] = f"tcp/127.0.0.1:{self.RELAY_PORT}"
            env = dict(os.environ, CMARL_ZENOH_MODE="client")
        self.agents[n] = self._role(host, argv, env)
        return self.agents[n]

    def kill_agent(self, n: int) -> None:
        """The crash fault: SIGKILL, by its pid; it writes nothing on the way out."""
        p = self.agents[n]
        if p.poll() is None:
            p.kill()
            p.wait()

    def stop_agent(self, n: int, grace: float = STOP_GRACE_S) -> None:
        """An agent ended as an operator would: SIGTERM (it writes its exit checkpoint), and
        SIGKILL only if it is still there after ``grace`` seconds."""
        stop([self.agents[n]], grace)

    def rows(self) -> list[list[str]]:
        try:
            with open(os.path.join(self.out_dir, "metrics.csv")) as fh:
                lines = fh.read().splitlines()
        except FileNotFoundError:
            return []
        return [ln.split(",") for ln in lines[1:] if ln]

    def last_round(self) -> int:
        rows = self.rows()
        return int(rows[-1][0]) if rows else -1

    def listed(self) -> set[int]:
        """The agents the last metrics row counts: those in the market (joined, not left)."""
        try:
            with open(os.path.join(self.out_dir, "metrics.csv")) as fh:
                lines = fh.read().splitlines()
        except FileNotFoundError:
            return set()
        if len(lines) < 2:
            return set()
        from recorder.metrics import agents_listed

        return agents_listed(lines[0].split(","), [lines[-1].split(",")])[0]

    def failed(self) -> str | None:
        """Why the run cannot go on: a core role that exited early."""
        for name in ("router", "topology", "env", "recorder"):
            code = self.roles[name].poll()
            # 0 is an end, not a failure: the recorder wrote the last row, the environment
            # played its last step, the router saw the run's Stop
            if code is not None and code != 0:
                return f"the {name} process exited with code {code}"
        return None


class Soak:
    """Mixed faults on a NetRun about every ``every`` seconds, from a seeded generator: kill and
    restart an agent, add one, freeze one (SIGSTOP) or cut it off (iptables DROP) past its
    lease and then restart it, and random loss on one agent's link for a while. Each fault is recorded with the time, the
    round and the agent; ``effects`` matches them to the run's join and leave events."""

    def __init__(self, run: NetRun, seed: int = 0, every: float = 10.0, max_live: int = 8,
                 pair_cuts: bool = False):
        import random

        self.run, self.rng, self.every, self.max_live = run, random.Random(seed), every, max_live
        # with ``pair_cuts``, also a lost link between an agent and one other host (the
        # recorder, the environment, the topology or another agent), one way or both
        self.pair_cuts = pair_cuts
        self.faults: list[dict] = []
        self.pending: list[tuple[float, str, int]] = []  # (when, action, agent)
        self.lossy: set[int] = set()
        self.frozen: set[int] = set()
        self.next_at = None
        self.started = None

    def _live(self) -> list[int]:
        """Agents a fault may hit: running, not frozen, and in the market. One restarted a
        moment ago and not joined yet (seconds on a loaded machine) would leave no leave
        event to check the fault by."""
        listed = self.run.listed()
        return [n for n, p in self.run.agents.items() if p.poll() is None
                and n not in self.frozen and n in listed]

    def _note(self, now: float, fault: str, agent: int, **kw) -> None:
        self.faults.append({"t": round(now - self.started, 2), "round": self.run.last_round(),
                            "fault": fault, "agent": agent, **kw})
        print(f"soak t={now - self.started:6.1f}s round {self.run.last_round():6d}: {fault} "
              f"agent {agent}", flush=True)

    def step(self, now: float) -> None:
        import signal

        run = self.run
        if self.started is None:
            self.started, self.next_at = now, now + self.every
        for item in [p for p in self.pending if p[0] <= now]:
            self.pending.remove(item)
            _, action, n = item
            if action == "restart":  # after kill -9 (gone already) or SIGSTOP
                run.stop_agent(n)
                run.start_agent(n)
                self.frozen.discard(n)
                self._note(now, "restart", n)
            elif action == "heal":
                self.run.lab.heal(f"agent-{n}")
                self.lossy.discard(n)
                self._note(now, "heal loss", n)
            elif action.startswith("heal pair "):
                _, _, a, b, one_way = action.split()
                self.run.lab.heal_pair(a, b, one_way == "1")
                self.frozen.discard(n)
                self._note(now, "heal pair cut", n, hosts=[a, b])
            elif action == "reconnect":  # healed: it was dropped, so it restarts
                self.run.lab.heal(f"agent-{n}")
                run.stop_agent(n)
                run.start_agent(n)
                self.frozen.discard(n)
                self._note(now, "heal cut, restart", n)
        if now < self.next_at:
            return
        self.next_at = now + self.every * self.rng.uniform(0.7, 1.3)
        live = self._live()
        busy = {n for _, _, n in self.pending}
        running = sum(1 for p in run.agents.values() if p.poll() is None)
        choices = ["kill", "freeze", "cut", "loss"] + (["add"] if running < self.max_live
                                                       else []) + \
            (["pair", "pair"] if self.pair_cuts else [])
        fault = self.rng.choice(choices)
        idle = [n for n in live if n not in busy and n not in self.lossy]
        if fault == "add":
            n = next((k for k in range(run.max_agents) if k not in run.agents), None)
            if n is None:
                return
            run.lab.add_host(f"agent-{n}")
            run.start_agent(n)
            self._note(now, "add", n)
            return
        if len(idle) < 3:  # keep a market to speak of
            return
        n = self.rng.choice(idle)
        if fault == "kill":
            run.kill_agent(n)
            self._note(now, "kill -9", n)
            self.pending.append((now + 3.0, "restart", n))
        elif fault == "freeze":
            os.kill(run.agents[n].pid, signal.SIGSTOP)
            self.frozen.add(n)
            self._note(now, "SIGSTOP", n, seconds=4.0)
            self.pending.append((now + 4.0, "restart", n))  # past the lease: it was dropped
        elif fault == "cut":
            run.lab.cut(f"agent-{n}")
            self.frozen.add(n)  # not live for the choice of the next faults
            self._note(now, "cut", n, seconds=5.0)
            self.pending.append((now + 5.0, "reconnect", n))  # past the lease: it was dropped
        elif fault == "pair":
            # each kind of partner alike, whatever the number of agents
            other = self.rng.choice(["recorder", "env", "topology", "agent"])
            if other == "agent":
                other = f"agent-{self.rng.choice([m for m in idle if m != n])}"
            one_way = self.rng.random() < 0.5
            a, b = (f"agent-{n}", other) if self.rng.random() < 0.5 else (other, f"agent-{n}")
            run.lab.cut_pair(a, b, one_way)
            self.frozen.add(n)
            self._note(now, "pair cut", n, hosts=[a, b], one_way=one_way, seconds=6.0)
            self.pending.append((now + 6.0, f"heal pair {a} {b} {int(one_way)}", n))
        else:
            p = round(self.rng.uniform(0.01, 0.05), 3)
            run.lab.loss(f"agent-{n}", p)
            self.lossy.add(n)
            self._note(now, "loss", n, p=p, seconds=8.0)
            self.pending.append((now + 8.0, "heal", n))

    def effects(self, events: list[dict]) -> list[dict]:
        """Each fault with the first leave and the first join of its agent after it."""
        out = []
        for f in self.faults:
            after = [e for e in events if e["agent"] == f["agent"] and e["round"] >= f["round"]]
            leave = next((e["round"] for e in after if e["event"] == "leave"), None)
            join = next((e["round"] for e in after if e["event"] == "join"), None)
            out.append({**f, "left_at": leave, "joined_at": join})
        return out


def rows_missing_an_agent(header: list[str], rows: list[list[str]]) -> list[str]:
    """The rounds of metrics.csv rows whose ``live`` count differs from the agents they list:
    data lost without a word."""
    from recorder.metrics import agents_listed

    return [r[0] for r, listed in zip(rows, agents_listed(header, rows))
            if int(r[1]) != len(listed)]


def silent_drops(header: list[str], rows: list[list[str]], events: list[dict],
                 log_every: int) -> list[str]:
    """"round:agent" for each metrics.csv row that lacks an agent the row before it listed,
    with no leave event of that agent near it: an agent gone from the rows without a word
    (the ``live`` count of such a row agrees with what it lists)."""
    from recorder.metrics import agents_listed

    listed = agents_listed(header, rows)
    out = []
    for i in range(1, len(rows)):
        before, r = int(rows[i - 1][0]), int(rows[i][0])
        for m in sorted(listed[i - 1] - listed[i]):
            if not any(e["agent"] == m and e["event"] == "leave" and
                       before - 2 * log_every <= e["round"] <= r + 2 * log_every
                       for e in events):
                out.append(f"{r}:{m}")
    return out


def main(argv=None) -> int:
    """`python3 -m cmarl.netlab`: one run across simulated hosts, with faults from the start
    (--loss AGENT:P, --latency AGENT:MS) or at a round (--cut AGENT:ROUND:SECONDS, healed and
    the agent restarted from its checkpoint after SECONDS). Prints the summary's figures."""
    import argparse
    import time

    from runtime.config import ConfigError, load_config

    p = argparse.ArgumentParser(prog="python3 -m cmarl.netlab", description=main.__doc__)
    p.add_argument("--preset", default="paper")
    p.add_argument("--agents", type=int, default=5)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--loss", action="append", default=[], metavar="AGENT:P")
    p.add_argument("--latency", action="append", default=[], metavar="AGENT:MS")
    p.add_argument("--cut", action="append", default=[], metavar="AGENT:ROUND:SECONDS")
    p.add_argument("--cut-pair", action="append", default=[], metavar="A:B:ROUND[:one]",
                   help="from ROUND on, drop what host A sends to host B and (unless :one) "
                        "what it gets from it; hosts: router, topology, env, recorder, agent-N")
    p.add_argument("--mode", choices=("peer", "client"), default="peer",
                   help="Zenoh mode of every role (peers reach each other by address; clients "
                        "only through the router)")
    p.add_argument("--pair-cuts", action="store_true",
                   help="with --soak: lost links between two hosts among the faults")
    p.add_argument("--time-limit", type=float, default=600.0, metavar="S")
    p.add_argument("--soak", action="store_true",
                   help="mixed faults (kill, add, freeze, cut, loss) about every --every "
                        "seconds")
    p.add_argument("--every", type=float, default=10.0, metavar="S")
    p.add_argument("--fault-seed", type=int, default=0)
    args = p.parse_args(argv)
    why = available()
    if why:
        print(f"cmarl netlab: {why}", file=sys.stderr)
        return 2
    try:
        loss = {int(a): float(b) for a, b in (x.split(":") for x in args.loss)}
        latency = {int(a): float(b) for a, b in (x.split(":") for x in args.latency)}
        cuts = sorted((int(r), int(a), float(s)) for a, r, s in (x.split(":")
                                                                 for x in args.cut))
        pairs = []
        for x in args.cut_pair:
            parts = x.split(":")
            if len(parts) not in (3, 4) or (len(parts) == 4 and parts[3] != "one"):
                raise ValueError(f"--cut-pair takes A:B:ROUND or A:B:ROUND:one, got {x!r}")
            pairs.append((int(parts[2]), parts[0], parts[1], len(parts) == 4))
        pairs.sort()
        hosts = {"router", "topology", "env", "recorder",
                 *(f"agent-{n}" for n in range(args.agents))}
        for _, a, b, _ in pairs:
            if a not in hosts or b not in hosts or a == b:
                raise ValueError(f"--cut-pair needs two hosts of {sorted(hosts)}, got {a}:{b}")
        cfg = load_config(args.preset, None, {"agents": args.agents, "steps": args.steps,
                                              "checkpoint_every": 200,
                                              "eval_every": min(args.steps, 5000)})
        for n in [*loss, *latency, *(a for _, a, _ in cuts)]:
            if not 0 <= n < args.agents:
                raise ValueError(f"agent {n} is not one of the run's 0..{args.agents - 1}")
        for q in loss.values():
            if not 0 < q < 1:
                raise ValueError(f"loss must lie in (0, 1), got {q}")
    except (ValueError, ConfigError) as exc:
        print(f"cmarl netlab: {exc}", file=sys.stderr)
        return 2
    started = time.monotonic()
    try:
        return _netrun(args, cfg, loss, latency, cuts, started, pairs)
    except NetLabError as exc:
        print(f"cmarl netlab: {exc}", file=sys.stderr)
        return 1


def _netrun(args, cfg, loss, latency, cuts, started, pairs=()) -> int:
    import json
    import time

    pairs = list(pairs)
    with NetLab() as lab:
        run = NetRun(lab, cfg, args.out, latency=latency, mode=args.mode).start()
        for n, q in loss.items():
            lab.loss(f"agent-{n}", q)
        healed: list[tuple[float, int]] = []
        soak = Soak(run, args.fault_seed, args.every, pair_cuts=args.pair_cuts) \
            if args.soak else None
        rec = run.roles["recorder"]
        while rec.poll() is None:
            now = time.monotonic()
            if now - started > args.time_limit or run.failed():
                print(f"cmarl netlab: {run.failed() or 'time limit reached'} at round "
                      f"{run.last_round()} (see {args.out}/logs)", file=sys.stderr)
                return 1
            while cuts and run.last_round() >= cuts[0][0]:
                _, n, secs = cuts.pop(0)
                lab.cut(f"agent-{n}")
                healed.append((now + secs, n))
                print(f"round {run.last_round()}: cut agent {n} off for {secs:g} s", flush=True)
            while pairs and run.last_round() >= pairs[0][0]:
                _, a, b, one_way = pairs.pop(0)
                lab.cut_pair(a, b, one_way)
                print(f"round {run.last_round()}: cut what {a} sends to {b}"
                      + ("" if one_way else " and what it gets from it"), flush=True)
            for due, n in [h for h in healed if h[0] <= now]:
                healed.remove((due, n))
                lab.heal(f"agent-{n}")
                run.stop_agent(n)
                run.start_agent(n)
                print(f"round {run.last_round()}: healed agent {n}, restarted", flush=True)
            if soak is not None and run.last_round() >= 0:
                soak.step(now)
            time.sleep(0.05)  # between reads of metrics.csv
        code = rec.returncode
    try:
        with open(os.path.join(args.out, "summary.json")) as fh:
            s = json.load(fh)
    except (OSError, ValueError):
        print(f"cmarl netlab: the recorder exited with {code} and wrote no summary",
              file=sys.stderr)
        return 1
    if soak is not None:
        from runtime.files import write_json

        s["faults"] = soak.effects(s["events"])
        rows = run.rows()
        with open(os.path.join(args.out, "metrics.csv")) as fh:
            header = fh.readline().strip().split(",")
        short = rows_missing_an_agent(header, rows)
        silent = silent_drops(header, rows, s["events"], cfg.log_every)
        s["soak"] = {"faults": len(soak.faults), "rows": len(rows),
                     "rows_expected": s["steps"] // cfg.log_every + 1,
                     "rows_missing_an_agent": short[:20], "silent_drops": silent[:20],
                     "seconds": time.monotonic() - started}
        write_json(os.path.join(args.out, "summary.json"), s)
        print(f"soak: {len(soak.faults)} faults, {len(rows)} rows of "
              f"{s['soak']['rows_expected']}, {len(short)} rows missing an agent, "
              f"{len(silent)} agents gone from the rows without an event, final "
              f"spread {s['lambda_spread']:.2e}")
    ratio = s.get("J_over_J_star")
    print(f"{s['steps']} rounds, {s['steps_per_s']:.1f} rounds/s, J/J* "
          f"{'-' if ratio is None else format(ratio, '.4f')}, live {s['live_agents']}, events "
          + ", ".join(f"{e['event']} {e['agent']}@{e['round']}" for e in s["events"]))
    return code


if __name__ == "__main__":
    sys.exit(main())
