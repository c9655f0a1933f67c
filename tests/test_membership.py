"""Membership on the loopback bus, deterministic: an agent dies, hangs, or joins mid-run."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.config import PRESETS, load_config
from agent import checkpoint as ckpt
from cmarl.loopback_run import LoopbackRun, run_loopback
from zhelpers import lambdas, rows


TUNED = {key: value for key, value in PRESETS["tuned"].items() if key != "steps"}


def make(tmp_path, name, **over):
    cfg = load_config("paper", None, {"transport": "loopback", "steps": 2000, **over})
    now = [0.0]
    run = LoopbackRun(cfg, str(tmp_path / name), quiet=True, clock=lambda: now[0])
    run.start()
    return run, now


def kill(run, n):
    agent = next(a for a in run.agents if a.id == n)
    agent.transport.close()  # its token goes: liveliness tells everyone, as a SIGKILL would
    agent.finished = True


def test_an_agent_that_dies_is_dropped_and_the_survivors_agree(tmp_path):
    run, _ = make(tmp_path, "a")
    run.advance(until=700)
    kill(run, 2)
    run.advance()
    s = run.finish(figures=False)
    assert s["live_agents"] == [0, 1, 3, 4]
    assert [(e["event"], e["agent"], e["round"]) for e in s["events"]] == [("leave", 2, 700)]
    body = rows(tmp_path / "a")
    assert int(body[-1]["round"]) == 2000
    after = [r for r in body if int(r["round"]) > 720]
    assert after and all(r["live"] == "4" and r["lambda_2"] == "" for r in after)
    final = lambdas(body[-1])
    assert max(final.values()) - min(final.values()) < 5e-3
    assert 2 not in run.topology.members
    # the final J is judged against the LP of the market it is J of: the four survivors'
    from environment.evaluation import lp_bound

    four, five = lp_bound(run.game, members=(0, 1, 3, 4)), lp_bound(run.game)
    assert four.j_star != five.j_star
    assert s["lp_market"] == [0, 1, 3, 4] and s["lp_bound"]["J_star"] == four.j_star
    assert s["J_over_J_star"] == s["J"] / four.j_star
    assert s["lp_bound"]["lambda_star"] == [float(x) for x in four.lambda_star]


def test_a_fault_is_deterministic_too(tmp_path):
    for name in ("x", "y"):
        run, _ = make(tmp_path, name, steps=1200)
        run.advance(until=400)
        kill(run, 0)
        run.advance()
        run.finish(figures=False)
    assert (tmp_path / "x" / "metrics.csv").read_bytes() == \
        (tmp_path / "y" / "metrics.csv").read_bytes()


def test_a_hung_but_alive_agent_is_dropped_at_the_round_deadline(tmp_path):
    run, now = make(tmp_path, "h", steps=1500, round_deadline=5.0)
    run.advance(until=600)
    hung = next(a for a in run.agents if a.id == 1)
    hung.finished = True  # alive (token held) but silent: it never acts or gossips again
    run.advance()
    assert run.env.k < 1500, "the run must wait for a live agent until the deadline"
    stalled_at = run.env.k
    now[0] += 4.0
    run.env.poll(now[0])
    run.advance()
    assert run.env.k == stalled_at, "not before the deadline"
    now[0] += 2.0
    run.env.poll(now[0])
    for a in run.agents:
        a.poll(now[0])
    run.advance()
    s = run.finish(figures=False)
    assert s["live_agents"] == [0, 2, 3, 4]
    (ev,) = s["events"]
    assert (ev["event"], ev["agent"]) == ("leave", 1) and "deadline" in ev["reason"]
    assert int(rows(tmp_path / "h")[-1]["round"]) == 1500


def test_a_new_agent_joins_gets_a_free_id_and_converges(tmp_path):
    run, _ = make(tmp_path, "j", agents=4, steps=3000)
    run.advance(until=400)
    new = run.add_agent()
    assert new.id == 4
    assert new.first_gossip_round >= 400, "its first round in the weights lies ahead"
    run.advance()
    s = run.finish(figures=False)
    assert s["live_agents"] == [0, 1, 2, 3, 4]
    assert [(e["event"], e["agent"]) for e in s["events"]] == [("join", 4)]
    body = rows(tmp_path / "j")
    assert body[0]["live"] == "4" and body[-1]["live"] == "5"
    final = lambdas(body[-1])
    others = [v for n, v in final.items() if n != 4]
    assert min(others) - 1e-3 <= final[4] <= max(others) + 1e-3


def test_join_refuses_a_live_id_and_ids_beyond_the_limit(tmp_path):
    run, _ = make(tmp_path, "r", steps=50)
    run.advance(until=10)  # the tokens of agents 0-4 have reached the topology service
    with pytest.raises(RuntimeError, match="live already"):
        run.add_agent(3)
    with pytest.raises(RuntimeError, match="max_agents"):
        run.add_agent(99)
    run.advance()
    run.finish(figures=False)


def test_agent_mixing_folds_absent_neighbours_into_its_own_weight():
    """Unit level: the consensus row is restricted to the agents of the round."""
    from runtime.keys import Keys
    from agent.role import AgentRole
    from environment import game_from_config
    from runtime.loopback import LoopbackBus, LoopbackTransport

    cfg = load_config("paper", None, {"transport": "loopback"})
    game = game_from_config(cfg)
    bus = LoopbackBus()
    agent = AgentRole.from_config(cfg, game, LoopbackTransport(bus), Keys("u"), 1)
    from agent.role import _Mixing

    agent.rows[5] = ((0, 1, 2, 3), np.array([0.25, 0.25, 0.25, 0.25]))
    agent.dead = {3}
    agent.mixing = _Mixing(5, frozenset({1, 2, 3}))
    agent._start_mixing()
    ids, w = agent.mixing.row
    assert list(ids) == [1, 2] and np.allclose(w, [0.75, 0.25])  # 0 not in the market, 3 dead


def test_a_granted_id_whose_agent_never_comes_is_freed(tmp_path):
    from runtime.messages import JoinReply, JoinRequest, decode
    from runtime.loopback import LoopbackTransport

    run, now = make(tmp_path, "g", steps=300, round_deadline=5.0)
    run.topology.clock = lambda: now[0]
    run.advance(until=50)
    t = LoopbackTransport(run.bus)
    reply = decode(t.query(run.keys.join, JoinRequest(None).encode(), 1.0), JoinReply)
    assert reply.accepted and reply.agent == 5 and 5 in run.topology.members
    now[0] += 6.0
    run.topology.poll(now[0])
    assert 5 not in run.topology.members and 5 not in run.topology.granted
    again = decode(t.query(run.keys.join, JoinRequest(None).encode(), 1.0), JoinReply)
    assert again.agent == 5, "the id is free again"
    run.advance()
    assert run.finish(figures=False)["live_agents"] == [0, 1, 2, 3, 4]


def test_a_joiner_keeps_the_rows_sent_before_its_first_observation():
    """Regression: rows resent when a joiner's token appears come before it knows the round;
    they begin at its first round in the weights, far beyond round 0, and must be kept."""
    from runtime.keys import Keys
    from runtime.messages import Weights
    from agent.role import AgentRole
    from environment import game_from_config
    from runtime.loopback import LoopbackBus, LoopbackTransport

    cfg = load_config("paper", None, {"transport": "loopback"})
    game = game_from_config(cfg)
    agent = AgentRole.from_config(cfg, game, LoopbackTransport(LoopbackBus()), Keys("u"), 5,
                        first_gossip_round=3808)
    rows = Weights(5, 3808, tuple((4, 5) for _ in range(16)),
                   tuple(np.array([0.5, 0.5]) for _ in range(16)))
    agent.on_weights(rows)
    assert sorted(agent.rows) == list(range(3808, 3824))
    assert not agent.dropped
    far = Weights(5, 3808 + 10 * cfg.weights_ahead, ((4, 5),), (np.array([0.5, 0.5]),))
    agent.on_weights(far)
    assert agent.dropped["weights too far ahead"] == 1


def test_an_agent_gives_up_when_the_environment_is_missing_or_gone():
    """With env_timeout set (process runs): no environment within it before the first
    observation, or gone for a round deadline mid-run, ends the agent with a reason."""
    from runtime.keys import Keys
    from runtime.messages import Observation
    from agent.role import AgentRole
    from environment import game_from_config
    from runtime.loopback import LoopbackBus, LoopbackTransport

    cfg = load_config("paper", None, {"transport": "loopback", "round_deadline": 5.0})
    game = game_from_config(cfg)
    bus = LoopbackBus()
    now = [0.0]

    env = LoopbackTransport(bus)  # subscribes where the environment and recorder would
    env.subscribe(Keys("u").action(0), lambda key, payload: None)
    env.subscribe(Keys("u").report(0), lambda key, payload: None)

    def agent():
        a = AgentRole.from_config(cfg, game, LoopbackTransport(bus), Keys("u"), 0, env_timeout=30.0)
        a.clock = lambda: now[0]
        a.start()
        bus.run()
        return a

    def gives_up_at(a, t: float) -> bool:
        now[0] = t
        a.poll(t)
        return a.finished

    lonely = agent()
    assert not gives_up_at(lonely, 29.0), "still within env_timeout"
    assert gives_up_at(lonely, 31.0)
    assert "no environment of run 'u' within 30 s" in lonely.failed

    now[0] = 0.0
    token = env.declare_token(Keys("u").alive_role("env"))
    a = agent()
    env.put(Keys("u").obs(0), Observation(0, 0, None, None, 3, None, None).encode())
    bus.run()
    assert a.pipeline.round == 0 and a.env_up
    assert not gives_up_at(a, 1000.0), "an environment that is up is never given up on"
    token.close()
    bus.run()
    assert not gives_up_at(a, 1004.0), "within the round deadline"
    assert gives_up_at(a, 1006.0)
    assert "has been gone for 5 s since round 0" in a.failed


def test_an_agent_that_dies_after_the_last_step_does_not_stall_the_last_row(tmp_path):
    """The environment announces no leave after its last step; the recorder then goes by
    liveliness (regression: the last row waited forever for the dead agent's report)."""
    run, now = make(tmp_path, "end", steps=200)
    run.advance(until=200)
    while not run.env.finished:
        run.bus.run(max_deliveries=1)
    kill(run, 2)  # its last gossip and report were still to come
    run.advance()
    assert run.recorder.complete, f"the last row waits: {sorted(run.recorder.pending)}"
    s = run.finish(figures=False)
    assert int(rows(run.out_dir)[-1]["round"]) == 200
    assert s["live_agents"] == [0, 1, 3, 4]


@pytest.mark.parametrize("change", ["leave", "join", "resume"])
def test_the_pid_trackers_restart_on_a_market_change_and_track_the_survivors(tmp_path, change):
    """agent/dual.py: after a kill or a join every agent of the market restarts y_n := G_n in
    the same round, so sum_n y_n = sum_n G_n holds over the new market (a leaver would
    otherwise take its y_n - G_n along), and the trackers agree again."""
    run, _ = make(tmp_path, change, steps=1500, **TUNED)
    run.advance(until=600)
    if change == "join":
        run.add_agent()
    else:
        victim = next(a for a in run.agents if a.id == 2)
        state, done = victim.committed
        ckpt.save(str(tmp_path), 2, victim.learner.state_arrays(state), victim.rng, done)
        kill(run, 2)
    if change == "resume":  # back from its checkpoint, with a tracker of its own
        run.advance(until=800)
        saved_state, rng, _round = ckpt.load(str(tmp_path), 2, victim.learner)
        assert np.array_equal(saved_state.tracker, saved_state.constraint_avg)
        run.agents = [a for a in run.agents if a.id != 2]
        run.add_agent(2, resume=(saved_state, rng))
    run.advance()
    s = run.finish(figures=False)
    live = [a for a in run.agents if a.id in s["live_agents"]]
    assert len(live) == {"leave": 4, "join": 6, "resume": 5}[change]
    y = np.array([a.learner.state.tracker[0] for a in live])
    G = np.array([a.learner.state.constraint_avg[0] for a in live])
    assert y.sum() == pytest.approx(G.sum(), abs=1e-9)
    assert y.max() - y.min() < 0.05  # each tracks the network average, not its own G_n
    assert G.max() - G.min() > 0.3  # whose spread is wide: m_n differs from agent to agent
    assert all(np.isfinite(a.learner.multiplier).all() for a in live)


def test_an_agent_restarted_within_the_rows_sent_ahead_gossips_where_they_list_it(tmp_path):
    """Killed at step 600 and back at 605, from its checkpoint: the rows sent before it left
    still list it, and its neighbours expect its gossip there once it is in the market again;
    the topology tells it the first of those rounds, so it gossips in them and nobody waits."""
    run, now = make(tmp_path, "q", steps=1200)
    run.advance(until=600)
    victim = next(a for a in run.agents if a.id == 2)
    state, done = victim.committed
    ckpt.save(str(tmp_path), 2, victim.learner.state_arrays(state), victim.rng, done)
    kill(run, 2)
    run.advance(until=605)
    assert run.topology.sent_until > 610  # its old rows reach past the step it comes back at
    saved_state, rng, _round = ckpt.load(str(tmp_path), 2, victim.learner)
    run.agents = [a for a in run.agents if a.id != 2]
    back = run.add_agent(2, resume=(saved_state, rng))
    assert back.first_gossip_round <= 606
    run.advance()
    assert run.env.k == 1200, "no round may wait on a gossip that never comes"
    s = run.finish(figures=False)
    assert s["live_agents"] == [0, 1, 2, 3, 4]
    assert [(e["event"], e["agent"]) for e in s["events"]] == [("leave", 2), ("join", 2)]
    final = lambdas(rows(tmp_path / "q")[-1])
    assert max(final.values()) - min(final.values()) < 5e-3


def test_an_environment_restarted_just_after_readmitting_an_agent_sends_it_its_first_step(
        tmp_path):
    """Both agents leave at step 600 and agent 1 comes back: the market was empty, so the
    environment admits it at that same step with a first observation, and is killed at once.
    Resumed, it sends agent 1 that first observation again (not the full one of step 600,
    which agent 1 played before it left), and the run goes on."""
    cfg = load_config("paper", None, {"transport": "loopback", "steps": 1000, "agents": 2})
    now = [0.0]
    run = LoopbackRun(cfg, str(tmp_path / "e"), quiet=True, clock=lambda: now[0],
                      checkpoints=str(tmp_path / "ckpt"))
    run.start()
    run.advance(until=600)
    victim = next(a for a in run.agents if a.id == 1)
    state, done = victim.committed
    ckpt.save(str(tmp_path), 1, victim.learner.state_arrays(state), victim.rng, done)
    kill(run, 0)
    kill(run, 1)
    run.advance()
    assert run.env.market == [] and run.env.k == 600
    saved_state, rng, _round = ckpt.load(str(tmp_path), 1, victim.learner)
    run.agents = [a for a in run.agents if a.id not in (0, 1)]
    back = run.add_agent(1, resume=(saved_state, rng))
    while 1 not in run.env.market:
        run.bus.run(max_deliveries=1)
    assert run.env.fresh == {1} and 1 in run.env.last[0]
    run.restart("env")
    run.advance()
    assert run.env.k == 1000
    # the observation sent again is the one it acted on (a full one would be out of sequence;
    # on the loopback bus the first one, already queued, still arrives, but over Zenoh it can
    # die with the environment)
    assert not back.dropped, back.dropped
    s = run.finish(figures=False)
    assert s["live_agents"] == [1]


def test_an_environment_restarted_after_its_last_step_sends_it_again_and_ends(tmp_path):
    from cmarl.loopback_run import run_loopback

    cfg = load_config("paper", None, {"transport": "loopback", "steps": 300, "seed": 5})
    run_loopback(cfg, str(tmp_path / "plain"), quiet=True, figures=False)
    run = LoopbackRun(cfg, str(tmp_path / "r"), quiet=True, checkpoints=str(tmp_path / "c"))
    run.start()
    while not run.env.finished:
        run.bus.run(max_deliveries=1)
    run.restart("env")
    assert run.env.final_pending and not run.env.finished
    run.advance()
    assert run.env.finished  # it sent the last step again, and ended
    run.finish(figures=False)
    assert (tmp_path / "r" / "metrics.csv").read_bytes() == \
        (tmp_path / "plain" / "metrics.csv").read_bytes()


def _flap(run, transports, deliveries: int) -> None:
    """Their links go (as a router's death takes a client's), the rest of the run goes on
    for ``deliveries`` deliveries, and the links come back, in the order given."""
    for t in transports:
        t.link(False)
    run.bus.run(max_deliveries=deliveries)
    for t in transports:
        t.link(True)


def _flapping_run(tmp_path, name, **over):
    cfg = load_config("paper", None, {"transport": "loopback", "steps": 1500, **over})
    now = [0.0]
    run = LoopbackRun(cfg, str(tmp_path / name), quiet=True, clock=lambda: now[0],
                      tokens_follow_links=True)
    run.start()
    return cfg, run, now


def test_links_that_come_back_within_the_grace_lose_nothing(tmp_path):
    """Each role's link goes in turn, then every link at once (a lone router restarted): what
    was in flight is lost and every token goes for a moment. Within token_grace nobody counts
    as gone, each role sends again what the others may have missed, and the bytes are those
    of the run that lost nothing."""
    cfg, run, _ = _flapping_run(tmp_path, "flap")
    flaps = [(300, lambda: [run.agents[2].transport]), (500, lambda: [run.env.transport]),
             (700, lambda: [run.topology.transport]), (900, lambda: [run.recorder.transport]),
             (1100, lambda: [r.transport for r in reversed(run.roles())])]
    for at, which in flaps:
        run.advance(until=at)
        _flap(run, which(), 40)
    run.advance()
    s = run.finish(figures=False)
    assert s["events"] == [] and s["live_agents"] == [0, 1, 2, 3, 4]
    run_loopback(cfg, str(tmp_path / "calm"), quiet=True, figures=False)
    assert (tmp_path / "flap" / "metrics.csv").read_bytes() == \
        (tmp_path / "calm" / "metrics.csv").read_bytes()


def test_without_the_grace_a_flapping_link_is_a_leave(tmp_path):
    _, run, _ = _flapping_run(tmp_path, "nograce", token_grace=0.0)
    run.advance(until=300)
    _flap(run, [run.agents[2].transport], 40)
    run.advance()
    assert ("leave", 2, "liveliness lost") in [(e[2], e[1], e[3]) for e in run.env.events]


def test_a_link_gone_longer_than_the_grace_is_a_leave(tmp_path):
    cfg, run, now = _flapping_run(tmp_path, "long")
    run.advance(until=300)
    agent = run.agents[2]
    agent.transport.link(False)
    run.advance()
    assert run.env.k < 310, "the others wait for it within the grace"
    now[0] += cfg.token_grace + 0.1
    for role in run.roles():
        role.poll(now[0])
    run.advance()
    assert [(e[1], e[2]) for e in run.env.events] == [(2, "leave")]
    assert 2 not in run.topology.members
    assert run.env.k == cfg.steps


def test_an_agent_restarted_within_the_grace_is_asked_to_wait_then_rejoins(tmp_path):
    """A client's new process asks for its id while the others still hold its old token: the
    topology tells it to ask again (JOIN_AGAIN) until the grace has ended everywhere, so that no
    role takes the new process's token for the old one's return."""
    from runtime.messages import JOIN_AGAIN

    cfg, run, now = _flapping_run(tmp_path, "quick")
    run.advance(until=400)
    kill(run, 2)
    run.advance()
    with pytest.raises(RuntimeError, match=JOIN_AGAIN):
        run.add_agent(2)
    now[0] += cfg.token_grace + 0.1
    for role in run.roles():
        role.poll(now[0])
    with pytest.raises(RuntimeError, match=JOIN_AGAIN):  # just ended: not yet everywhere
        run.add_agent(2)
    now[0] += 1.1
    run.add_agent(2)
    run.advance()
    s = run.finish(figures=False)
    assert [(e["event"], e["agent"]) for e in s["events"]] == [("leave", 2), ("join", 2)]
    assert s["live_agents"] == [0, 1, 2, 3, 4]


def test_fold_row_folds_the_absent_into_the_own_weight_in_id_order():
    """agent/role.fold_row: absent neighbours' weights go to the agent's own, summed in
    ascending id; the agent keeps its place among the present, ascending."""
    from agent.role import fold_row

    ids, w, own = fold_row(2, (0, 1, 2, 5), [0.1, 0.2, 0.3, 0.4], {0, 5})
    assert ids == [0, 2, 5] and own == 1
    assert w == [0.1, (0.0 + 0.2) + 0.3, 0.4]
    assert sum(w) == pytest.approx(1.0, abs=1e-15)
    ids, w, own = fold_row(7, (3, 7), [0.5, 0.5], set())  # everyone gone: alone, weight 1
    assert ids == [7] and w == [1.0] and own == 0
    ids, w, own = fold_row(0, (0, 1, 2), [0.2, 0.3, 0.5], {1, 2, 9})  # 9: not in the row
    assert ids == [0, 1, 2] and w == [0.2, 0.3, 0.5] and own == 0


def test_resend_puts_the_last_payloads_again_in_order():
    """runtime/role.Resend: keeps the last ``keep`` puts of its key and puts the last few
    again, oldest first; ``sent`` counts every put."""
    from runtime.role import Resend

    class Wire:
        def __init__(self):
            self.puts = []

        def put(self, key, payload):
            self.puts.append((key, payload))

    wire, r = Wire(), Resend("k", 3)
    for i in range(5):
        r.put(wire, bytes([i]))
    assert r.sent == 5 and [p for _, p in wire.puts] == [bytes([i]) for i in range(5)]
    wire.puts.clear()
    r.again(wire)
    assert wire.puts == [("k", b"\x02"), ("k", b"\x03"), ("k", b"\x04")]
    wire.puts.clear()
    r.again(wire, 2)
    assert wire.puts == [("k", b"\x03"), ("k", b"\x04")]
    wire.puts.clear()
    r.again(wire, 10)  # more than kept: what is kept
    assert len(wire.puts) == 3


def test_observation_fault_names_what_an_agent_cannot_take():
    """agent/pipeline.observation_fault: a state or action outside the game, constraint costs of
    another K, a joint action that is not the step after the agent's own; None for the next
    step in sequence, and for a first observation whatever the agent played before."""
    from agent.pipeline import observation_fault
    from runtime.messages import Observation

    def obs(round=8, actions=(4, 2), state=3, g=(0.5,), members=(0, 2)):
        return Observation(round, 2, members, actions, state, -1.0,
                           None if g is None else np.array(g))

    last = (7, 2)  # agent 2 played action 2 at step 7
    assert observation_fault(obs(), 10, 10, 1, last) is None
    assert observation_fault(obs(state=10), 10, 10, 1, last) == ("observation state out of range",)
    assert observation_fault(obs(g=(0.5, 0.1)), 10, 10, 1, last) == \
        ("observation constraint costs of the wrong length",)
    assert observation_fault(obs(actions=(4, 10)), 10, 10, 1, last) == \
        ("observation action out of range",)
    for wrong in (obs(actions=(4, 3)), obs(round=9)):  # not its action, or a step skipped
        assert observation_fault(wrong, 10, 10, 1, last)[0] == "observation out of sequence"
    assert observation_fault(obs(), 10, 10, 1, None)[0] == "observation out of sequence"
    first = Observation(30, 2, None, None, 5, None, None)
    assert observation_fault(first, 10, 10, 1, last) is None
    # agent 0 has 4 actions of the game's 10: its 4 is outside its own set
    assert observation_fault(obs(), 10, 10, 1, last, lambda n: 4 if n == 0 else 10) == \
        ("observation action outside its player's action set",)
    assert observation_fault(obs(), 10, 10, 1, last, lambda n: 5) is None


def test_the_pipeline_completes_round_k_minus_2_with_observation_k():
    """agent/pipeline.Pipeline (SPEC 6): a first observation starts it at step k; observation
    k+1 completes nothing; observation k+2 completes round k with (s^k, a^k), (s^{k+1},
    c^{k+1}, g^{k+1}) and a^{k+1}; the final observation completes the last round and ends it.
    A first observation again (a readmission) restarts it at its step."""
    from agent.pipeline import Pipeline
    from runtime.messages import Observation

    def step(k, actions, state, cost, members=(1, 3), final=False):
        return Observation(k, 3, members, actions, None if final else state,
                           None if final else cost, None if final else np.array([cost / 2]))

    p = Pipeline()
    assert p.take(Observation(5, 3, None, None, 7, None, None)) is None
    assert (p.round, p.done) == (5, False)
    assert p.take(step(6, (0, 1), 8, -1.0)) is None  # a^5: round 5 waits for a^6
    r = p.take(step(7, (2, 2), 9, -2.0, members=(1, 2, 3)))
    assert (r.t, r.state, r.members, r.actions) == (5, 7, (1, 3), (0, 1))
    assert (r.next_state, r.cost, r.next_members, r.next_actions) == (8, -1.0, (1, 2, 3), (2, 2))
    assert r.constraint_costs.tolist() == [-0.5]
    assert p.round == 6
    r = p.take(step(8, (1, 0, 1), None, None, members=(1, 2, 3), final=True))
    assert (r.t, r.state, r.cost, r.next_actions) == (6, 8, -2.0, (1, 0, 1))
    assert p.done
    p.take(Observation(40, 3, None, None, 2, None, None))  # readmitted: a fresh start
    assert (p.round, p.done, p.before) == (40, False, None)


def test_a_neighbour_that_acts_but_never_gossips_costs_time_but_nobody_is_dropped(tmp_path):
    """agent/role.GOSSIP_SHARE: agents wait half the round deadline for a neighbour's gossip,
    the environment the whole of it for their actions, which wait on that mixing. With equal
    waits the two expired together, and the environment dropped every agent that waited for
    the silent one (0, 2, 3 and 4, one by one) and kept it."""
    steps = 700
    run, now = make(tmp_path, "s", steps=steps, round_deadline=5.0)
    run.advance(until=600)
    silent = next(a for a in run.agents if a.id == 1)
    put = silent.transport.put
    silent.transport.put = lambda key, payload: None if "/gossip/" in key else put(key, payload)
    for _ in range(4 * steps):  # each wait is bounded: the run ends
        if run.env.finished and all(a.finished for a in run.agents):
            break
        now[0] += 3.0  # past an agent's wait (2.5 s), within the environment's (5 s)
        for role in (run.env, *run.agents):
            if not role.finished:
                role.poll(now[0])
        run.advance()
    s = run.finish(figures=False)
    assert s["events"] == [] and s["live_agents"] == [0, 1, 2, 3, 4]
    body = rows(tmp_path / "s")
    assert int(body[-1]["round"]) == steps and all(r["live"] == "5" for r in body)
