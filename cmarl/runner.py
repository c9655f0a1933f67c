"""Wiring of the roles into a run, and the run directory it leaves.

``build_*`` make each role from the config alone (every process of a distributed run calls the
same ones); ``run_loopback`` puts all roles on one in-process bus. Generators derive from the one
seed by role and agent id (SeedSequence spawn keys), never from time or process ids.
"""

from __future__ import annotations

import datetime
import os
import time

import numpy as np

from .config import Config, check_lambda_max, max_agents
from .keys import Keys
from .recorder import Recorder
from .results import atomic_write, write_json, write_npy
from .transport import LoopbackBus, LoopbackTransport

ROLE_ENV, ROLE_TOPOLOGY, ROLE_AGENT = 1, 2, 3


def role_rng(seed: int, role: int, agent: int = 0) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(role, agent))))


def build_game(cfg: Config):
    from environment import make_game

    return make_game(cfg.game, n_agents=cfg.agents, m=list(cfg.m), m_default=cfg.m_default,
                     b=cfg.b, h=cfg.h, features=cfg.features, feature_seed=cfg.feature_seed,
                     noise=cfg.noise)


def lp_bound(cfg: Config, game=None):
    game = game if game is not None else build_game(cfg)
    j_star, lam_star = game.lp_bound()
    return float(j_star), np.atleast_1d(np.asarray(lam_star, dtype=float))


def build_agent(cfg: Config, game, transport, keys: Keys, agent_id: int, state=None,
                rng=None, first_gossip_round: int = 0, log=None, checkpoint=None,
                env_timeout: float | None = None):
    from agent.role import AgentRole

    rng = rng if rng is not None else role_rng(cfg.seed, ROLE_AGENT, agent_id)
    return AgentRole(agent_id, cfg, game, transport, keys, rng, state=state,
                     first_gossip_round=first_gossip_round, log=log, checkpoint=checkpoint,
                     max_agents=max_agents(cfg), env_timeout=env_timeout)


def build_env(cfg: Config, game, transport, keys: Keys, log=None):
    from environment.server import EnvironmentServer

    return EnvironmentServer(cfg, game, transport, keys, role_rng(cfg.seed, ROLE_ENV),
                             range(cfg.agents), log=log)


def weight_generator(cfg: Config):
    """The configured consensus-weight generator (the one the topology service uses)."""
    from topology import make_generator

    params = {"edge_prob": cfg.edge_prob} if cfg.topology == "erdos_renyi" else {}
    return make_generator(cfg.topology, **params)


def build_topology(cfg: Config, transport, keys: Keys, log=None):
    from topology.service import TopologyService

    return TopologyService(cfg, weight_generator(cfg), transport, keys,
                           role_rng(cfg.seed, ROLE_TOPOLOGY), range(cfg.agents),
                           max_agents(cfg), log=log)


def build_recorder(cfg: Config, game, transport, keys: Keys, out_dir: str, log=None):
    return Recorder(transport, keys, out_dir, max_agents(cfg), game.n_constraints, game.b,
                    cfg.steps, cfg.log_every, game.exact, range(cfg.agents),
                    (game.n_states, game.n_actions, game.critic_dim), log=log)


def rho_estimate(cfg: Config, n: int | None = None, samples: int = 2000) -> float:
    """SPEC: the spectral norm of E[Xi^T (I - 11^T/N) Xi] for the configured generator."""
    from topology import estimate_rho

    return float(estimate_rho(weight_generator(cfg), n or cfg.agents,
                              np.random.default_rng(12345), samples))


def default_out_dir() -> str:
    """runs/<timestamp>, made unique: two runs started in the same second get two folders."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    path, n = os.path.join("runs", stamp), 1
    while os.path.exists(path):
        n += 1
        path = os.path.join("runs", f"{stamp}-{n}")
    return path


class LoopbackRun:
    """Every role on one in-process bus; deterministic for a given config.

    ``advance(until)`` delivers messages until the environment reaches step ``until`` (or the
    run ends); tests use it to act on a run between steps (kill, freeze or add an agent)."""

    def __init__(self, cfg: Config, out_dir: str, quiet: bool = False, clock=None):
        self.cfg = cfg
        self.out_dir = out_dir
        self.log = (lambda text: None) if quiet else None
        self.game = build_game(cfg)
        self.lp = lp_bound(cfg, self.game)
        check_lambda_max(cfg, self.lp[1])
        self.bus = LoopbackBus()
        self.keys = Keys("loopback")
        self.recorder = build_recorder(cfg, self.game, LoopbackTransport(self.bus), self.keys,
                                       out_dir, log=self.log)
        self.agents = [build_agent(cfg, self.game, LoopbackTransport(self.bus), self.keys, n,
                                   log=self.log) for n in range(cfg.agents)]
        self.topology = build_topology(cfg, LoopbackTransport(self.bus), self.keys, log=self.log)
        self.env = build_env(cfg, self.game, LoopbackTransport(self.bus), self.keys, log=self.log)
        if clock is not None:
            self.env.clock = clock
            for a in self.agents:
                a.clock = clock
        self.wall = 0.0

    def start(self) -> None:
        self.recorder.start()
        for a in self.agents:
            a.start()
        self.topology.start()
        self.env.start()

    def add_agent(self, agent_id: int | None = None):
        """A new agent joins as over Zenoh: a join query for an id, then its role starts."""
        from .messages import JoinReply, JoinRequest, decode

        t = LoopbackTransport(self.bus)
        reply = decode(t.query(self.keys.join, JoinRequest(agent_id, None).encode(), 1.0),
                       JoinReply)
        if not reply.accepted:
            raise RuntimeError(reply.reason)
        agent = build_agent(self.cfg, self.game, t, self.keys, reply.agent, log=self.log,
                            first_gossip_round=reply.round)
        agent.clock = self.env.clock
        self.agents.append(agent)
        agent.start()
        return agent

    def advance(self, until: int | None = None, progress=None) -> None:
        started = time.perf_counter()
        while self.bus.pending() and (until is None or self.env.k < until):
            self.bus.run(max_deliveries=20000 if until is None else 1)
            if progress is not None:
                progress(min(self.env.k, self.cfg.steps))
        self.wall += time.perf_counter() - started

    def roles(self):
        return [self.recorder, *self.agents, self.topology, self.env]

    def finish(self, figures: bool = True) -> dict:
        self.recorder.flush_all()
        for r in self.roles():
            r.close()
        if not self.recorder.complete:
            failed = [r for r in self.roles() if r.failed]
            why = ""
            if failed:
                more = f"; and {len(failed) - 1} more" if len(failed) > 1 else ""
                why = f" ({failed[0].name}: {failed[0].failed}{more})"
            raise RuntimeError(f"the loopback run stopped at round {self.recorder.last_row} of "
                               f"{self.cfg.steps}{why}")
        dropped = sum(sum(r.dropped.values()) for r in self.roles())
        return finish_run(self.cfg, self.out_dir, self.game, self.lp, self.recorder, self.wall,
                          transport="loopback", live=self.recorder.final["ids"],
                          events=self.env.events, dropped=dropped, figures=figures)


def run_loopback(cfg: Config, out_dir: str, progress=None, quiet: bool = False,
                 figures: bool = True) -> dict:
    """Every role on one in-process bus; deterministic for a given config."""
    run = LoopbackRun(cfg, out_dir, quiet=quiet)
    run.start()
    run.advance(progress=progress)
    return run.finish(figures=figures)


def finish_run(cfg: Config, out_dir: str, game, lp, recorder: Recorder, wall: float,
               transport: str, live, events, dropped: int, extra: dict | None = None,
               figures: bool = True) -> dict:
    """config.toml, summary.json, policy.npy and (unless ``figures`` is off) the two figures."""
    final = recorder.final
    lams = final["multipliers"]
    J, G = final["J"], final["G"]
    summary = {
        "steps": cfg.steps,
        "agents": cfg.agents,
        "seed": cfg.seed,
        "transport": transport,
        "features": cfg.features,
        "J": J,
        "G": None if G is None else [float(g) for g in G],
        "b": [float(x) for x in np.atleast_1d(game.b)],
        "G_minus_b": None if G is None else [float(g - bb) for g, bb in zip(G, np.atleast_1d(game.b))],
        "lambda_mean": [float(x) for x in lams.mean(axis=0)],
        "lambda_spread": float(np.max(lams.max(axis=0) - lams.min(axis=0))),
        "lp_bound": {"J_star": lp[0], "lambda_star": [float(x) for x in lp[1]]},
        "J_over_J_star": None if J is None or lp[0] == 0 else J / lp[0],
        "steps_per_s": cfg.steps / wall if wall > 0 else None,
        "wall_s": wall,
        "live_agents": sorted(int(x) for x in live),
        "events": [{"round": r, "agent": a, "event": w, "reason": why}
                   for (r, a, w, why) in events],
        "dropped_messages": dropped,
        "metrics_rows": recorder.rows_written,
    }
    if extra:
        summary.update(extra)
    atomic_write(os.path.join(out_dir, "config.toml"), cfg.as_toml().encode())
    if final.get("policy") is not None:
        write_npy(os.path.join(out_dir, "policy.npy"), final["policy"])
    write_json(os.path.join(out_dir, "summary.json"), summary)
    if figures:
        from .plots import draw_figures

        draw_figures(out_dir)
    return summary
