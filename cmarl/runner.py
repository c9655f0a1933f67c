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

from .config import Config, check_lambda_max
from .keys import Keys
from .recorder import Recorder
from .results import atomic_write, write_json, write_npy
from .transport import LoopbackBus, LoopbackTransport

ROLE_ENV, ROLE_TOPOLOGY, ROLE_AGENT = 1, 2, 3


def role_rng(seed: int, role: int, agent: int = 0) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(role, agent))))


def max_agents(cfg: Config) -> int:
    return max(2 * cfg.agents, cfg.agents + 4)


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
                rng=None, first_gossip_round: int = 0, log=None, checkpoint=None):
    from agent.role import AgentRole

    rng = rng if rng is not None else role_rng(cfg.seed, ROLE_AGENT, agent_id)
    return AgentRole(agent_id, cfg, game, transport, keys, rng, state=state,
                     first_gossip_round=first_gossip_round, log=log, checkpoint=checkpoint)


def build_env(cfg: Config, game, transport, keys: Keys, log=None):
    from environment.server import EnvironmentServer

    return EnvironmentServer(cfg, game, transport, keys, role_rng(cfg.seed, ROLE_ENV),
                             range(cfg.agents), log=log)


def build_topology(cfg: Config, transport, keys: Keys, log=None):
    from topology import make_generator
    from topology.service import TopologyService

    params = {"edge_prob": cfg.edge_prob} if cfg.topology == "erdos_renyi" else {}
    return TopologyService(cfg, make_generator(cfg.topology, **params), transport, keys,
                           role_rng(cfg.seed, ROLE_TOPOLOGY), range(cfg.agents),
                           max_agents(cfg), log=log)


def build_recorder(cfg: Config, game, transport, keys: Keys, out_dir: str, log=None):
    return Recorder(transport, keys, out_dir, max_agents(cfg), game.n_constraints, game.b,
                    cfg.steps, cfg.log_every, game.exact, range(cfg.agents), log=log)


def rho_estimate(cfg: Config, n: int | None = None, samples: int = 2000) -> float:
    """SPEC: the spectral norm of E[Xi^T (I - 11^T/N) Xi] for the configured generator."""
    from topology import estimate_rho, make_generator

    params = {"edge_prob": cfg.edge_prob} if cfg.topology == "erdos_renyi" else {}
    gen = make_generator(cfg.topology, **params)
    return float(estimate_rho(gen, n or cfg.agents, np.random.default_rng(12345), samples))


def default_out_dir() -> str:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return os.path.join("runs", stamp)


def run_loopback(cfg: Config, out_dir: str, progress=None, quiet: bool = False) -> dict:
    """Every role on one in-process bus; deterministic for a given config."""
    log = (lambda text: None) if quiet else None
    game = build_game(cfg)
    lp = lp_bound(cfg, game)
    check_lambda_max(cfg, lp[1])
    bus = LoopbackBus()
    keys = Keys("loopback")
    recorder = build_recorder(cfg, game, LoopbackTransport(bus), keys, out_dir, log=log)
    agents = [build_agent(cfg, game, LoopbackTransport(bus), keys, n, log=log)
              for n in range(cfg.agents)]
    topology = build_topology(cfg, LoopbackTransport(bus), keys, log=log)
    env = build_env(cfg, game, LoopbackTransport(bus), keys, log=log)
    started = time.perf_counter()
    recorder.start()
    for a in agents:
        a.start()
    topology.start()
    env.start()
    while bus.pending():
        bus.run(max_deliveries=20000)
        if progress is not None:
            progress(min(env.k, cfg.steps))
    wall = time.perf_counter() - started
    recorder.flush_all()
    roles = [recorder, *agents, topology, env]
    for r in roles:
        r.close()
    if not recorder.complete:
        raise RuntimeError(f"the loopback run stopped at round {recorder.last_row} of {cfg.steps}")
    dropped = sum(sum(r.dropped.values()) for r in roles)
    return finish_run(cfg, out_dir, game, lp, recorder, wall, transport="loopback",
                      live=[a.id for a in agents if a.finished], events=env.events,
                      dropped=dropped)


def finish_run(cfg: Config, out_dir: str, game, lp, recorder: Recorder, wall: float,
               transport: str, live, events, dropped: int, extra: dict | None = None) -> dict:
    """config.toml, summary.json, policy.npy and the two figures."""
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
    from .plots import draw_figures

    draw_figures(out_dir)
    return summary
