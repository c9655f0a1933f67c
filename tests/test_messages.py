"""Tests of runtime/messages.py: every message round-trips bit for bit, and hostile input raises
MessageError and only MessageError (property-style loops, no hypothesis)."""

from __future__ import annotations

import math
import struct

import msgpack
import numpy as np
import pytest

from runtime import messages as M
from runtime.messages import (ALL_MESSAGES, MAX_INT, VERSION, Action, Event, Gossip, JoinReply,
    JoinRequest, Message, MessageError, Observation, Report, Restart, Stop, Tick, Weights, decode)

TRICKY = np.array([-0.0, 1e-300, 1 / 3, -2.5e300, 5e-324, 0.1, -1.0, 2.0 ** 52 + 1])


def f8(*xs) -> np.ndarray:
    return np.array(xs, dtype=float)


SAMPLES: dict[str, list[Message]] = {
    "observation": [
        Observation(0, 2, None, None, 3, None, None),  # first: s^k only
        Observation(7, 2, (0, 2, 5), (1, 0, 9), 4, -1 / 3, f8(1 / 3, -0.0, 1e-300)),
        Observation(9, 0, (0,), (4,), None, None, None),  # final: a^{k-1}, no state
        Observation(MAX_INT - 1, MAX_INT - 1, (MAX_INT - 1,), (0,), 0, 1e-300, TRICKY),
    ],
    "action": [Action(7, 2, 9), Action(0, 0, 0), Action(MAX_INT - 1, 3, MAX_INT - 1)],
    "gossip": [
        Gossip(3, 1, 2, TRICKY, f8(-0.0), f8(0.7512)),
        Gossip(0, 0, 1, np.zeros(0), f8(1 / 3, 2 / 3), f8(-1e-300, 5.0)),
    ],
    "weights": [
        Weights(1, 10, ((0, 1), (1,), (1, 2, 3)),
                (f8(0.5, 0.5), f8(1.0), f8(1 / 3, 1 / 3, 1 / 3))),
        Weights(0, 0, ((0, 4),), (f8(0.25, 0.75),)),
    ],
    "tick": [Tick(5, (0, 1, 4)), Tick(0, ())],
    "report": [
        Report(10, 1, f8(0.3), TRICKY, f8(0.2, 0.3, 0.5, 1 / 3, 1 / 3, 1 / 3), 2, 3),
        Report(0, 0, f8(-0.0, 1e-300), f8(1.0), None, 10, 10),
        Report(20, 3, f8(0.3, 1.2), f8(1.0), None, 10, 10, f8(0.5, 0.0)),  # the PID's lambda_eff
    ],
    "event": [Event(3, 1, "join", "free id ünïcode ✓"), Event(0, 0, "leave", "")],
    "stop": [Stop("done"), Stop(""), Stop("x" * 4096)],
    "restart": [Restart("env", 1500, "exited with code -9"), Restart("topology", 0, "")],
    "join_request": [JoinRequest(None), JoinRequest(3), JoinRequest(0)],
    "join_reply": [JoinReply(2, True, "ok", 17), JoinReply(0, False, "full", 0)],
}
if hasattr(M, "Document"):
    SAMPLES["document"] = [M.Document("config", 'seed = 0\nm = [0.1, 0.3]\n# ünïcode\n'),
                           M.Document("status", ""), M.Document("x", "y" * 5000)]


def all_samples():
    return [m for kind in SAMPLES for m in SAMPLES[kind]]


def same_value(a, b) -> bool:
    """Equality with arrays compared bit for bit (and -0.0 kept distinct from 0.0)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                == np.float64 and a.shape == b.shape and a.tobytes() == b.tobytes())
    if isinstance(a, tuple):
        return (isinstance(b, tuple) and len(a) == len(b)
                and all(same_value(x, y) for x, y in zip(a, b)))
    return type(a) is type(b) and a == b


def body(msg: Message) -> list:
    """The msgpack body of a valid message, for tampering."""
    return msgpack.unpackb(msg.encode(), raw=False)


def pack(items) -> bytes:
    return msgpack.packb(items, use_bin_type=True)


def nan_bytes(n=3, pos=1, value=math.nan) -> bytes:
    a = np.full(n, 0.5)
    a[pos] = value
    return a.astype("<f8").tobytes()


# --------------------------------------------------------------------------- round trips


def test_samples_cover_every_message_class():
    assert {cls.KIND for cls in ALL_MESSAGES} == set(SAMPLES)
    assert len(ALL_MESSAGES) == len(SAMPLES)


@pytest.mark.parametrize("msg", all_samples(), ids=lambda m: type(m).__name__)
def test_round_trip_bit_identical(msg):
    payload = msg.encode()
    assert isinstance(payload, bytes)
    assert payload == M.encode(msg)
    out = decode(payload)
    assert type(out) is type(msg)
    for name, _check in msg.SCHEMA:
        assert same_value(getattr(out, name), getattr(msg, name)), name
    # typed decode, bytearray and memoryview payloads give the same
    assert type(decode(bytearray(payload), expected=type(msg))) is type(msg)
    assert type(decode(memoryview(payload), expected=(Action, type(msg)))) is type(msg)
    # encoding the decoded message gives the same bytes
    assert out.encode() == payload


def test_tricky_floats_survive_bit_for_bit():
    out = decode(Gossip(3, 1, 2, TRICKY, f8(-0.0), f8(5e-324)).encode())
    assert np.signbit(out.critic[0]) and out.critic[0] == 0.0  # -0.0 stays -0.0
    assert out.critic[1] == 1e-300
    assert out.critic[2] == 1 / 3
    assert out.critic[4] == 5e-324  # a subnormal
    assert np.signbit(out.multiplier[0])
    obs = decode(SAMPLES["observation"][1].encode())
    assert obs.cost == -1 / 3 and isinstance(obs.cost, float)
    assert obs.members == (0, 2, 5) and obs.actions == (1, 0, 9)
    rep = decode(SAMPLES["report"][0].encode())
    np.testing.assert_array_equal(rep.policy_table(), [[0.2, 0.3, 0.5], [1 / 3, 1 / 3, 1 / 3]])
    assert decode(SAMPLES["report"][1].encode()).policy_table() is None


def test_observation_flags():
    first, mid, final, _ = SAMPLES["observation"]
    assert decode(first.encode()).first and not decode(first.encode()).final
    assert not decode(mid.encode()).first and not decode(mid.encode()).final
    assert decode(final.encode()).final and not decode(final.encode()).first


def test_encoding_layout():
    assert body(Action(7, 2, 9)) == [VERSION, "action", 7, 2, 9]
    b = body(Gossip(3, 1, 2, f8(1.5), f8(-0.0), f8(0.25)))
    assert b[:5] == [VERSION, "gossip", 3, 1, 2]
    assert b[5] == struct.pack("<d", 1.5) and b[6] == struct.pack("<d", -0.0)
    assert b[7] == struct.pack("<d", 0.25) and len(b) == 8


# --------------------------------------------------------------------------- hostile input


def assert_refused(payload, expected=None):
    with pytest.raises(MessageError):
        decode(payload, expected=expected)


def decode_or_message_error(payload):
    """A payload either decodes to a message or raises MessageError; nothing else."""
    try:
        out = decode(payload)
    except MessageError:
        return None
    except Exception as exc:  # pragma: no cover - the failure this test looks for
        pytest.fail(f"decode raised {type(exc).__name__}: {exc} on {payload[:60]!r}")
    assert isinstance(out, ALL_MESSAGES)
    return out


def test_random_bytes_raise_message_error_only():
    for seed in range(300):
        rng = np.random.default_rng(seed)
        for n in (0, 1, 2, 3, 5, 8, 13, 21, 40, 100, 333):
            decode_or_message_error(rng.bytes(n))
    # random bytes behind a valid-looking header: fixarray of 5, version, "action"
    for seed in range(300):
        rng = np.random.default_rng(10_000 + seed)
        for n in (1, 3, 9, 27):
            decode_or_message_error(b"\x95" + bytes([VERSION]) + b"\xa6action" + rng.bytes(n))


def test_non_bytes_and_non_message_payloads():
    for payload in ("text", None, 5, [1, "action", 1, 2, 3], 1.5):
        assert_refused(payload)
    for obj in ({}, {"a": 1}, [], [1], 1, "action", None, b"\x00" * 8, [[1, "action"]]):
        assert_refused(pack(obj))


@pytest.mark.parametrize("msg", all_samples(), ids=lambda m: type(m).__name__)
def test_truncated_payloads_refused(msg):
    payload = msg.encode()
    for n in range(len(payload)):
        assert_refused(payload[:n])
    assert_refused(payload + b"\x00")  # trailing bytes
    assert_refused(payload + payload)


def test_bit_flips_of_valid_payloads_raise_message_error_only():
    rng = np.random.default_rng(99)
    for msg in all_samples():
        payload = bytearray(msg.encode())
        for _ in range(150):
            p = bytearray(payload)
            for _ in range(int(rng.integers(1, 4))):
                i = int(rng.integers(len(p)))
                p[i] ^= 1 << int(rng.integers(8))
            decode_or_message_error(bytes(p))


def test_wrong_version_refused():
    good = body(Action(7, 2, 9))
    for version in (0, VERSION - 1, VERSION + 1, -1, 255, 2**40, "1", None, b"\x01", [1], 1.5):
        assert_refused(pack([version, *good[1:]]))
    with pytest.raises(MessageError, match="version"):
        decode(pack([VERSION + 1, *good[1:]]))


def test_version_must_be_an_integer_not_bool_or_float():
    good = body(Action(7, 2, 9))
    for version in (True, float(VERSION)):
        assert_refused(pack([version, *good[1:]]))


def test_unknown_kind_refused():
    good = body(Action(7, 2, 9))
    for kind in ("nope", "Action", "ACTION", "", 5, None, b"action", ["action"], True, 1.0):
        assert_refused(pack([VERSION, kind, *good[2:]]))
    with pytest.raises(MessageError, match="unknown message kind"):
        decode(pack([VERSION, "nope", 1, 2, 3]))


@pytest.mark.parametrize("msg", all_samples(), ids=lambda m: type(m).__name__)
def test_wrong_field_count_refused(msg):
    b = body(msg)
    assert_refused(pack(b[:-1]))
    assert_refused(pack(b + [0]))
    assert_refused(pack(b + [None]))
    assert_refused(pack(b[:2]))


def test_expected_kind_enforced():
    payload = SAMPLES["gossip"][0].encode()
    with pytest.raises(MessageError, match="unexpected message kind"):
        decode(payload, expected=Action)
    assert_refused(payload, expected=(Action, Tick, Report))
    assert type(decode(payload, expected=Gossip)) is Gossip
    assert type(decode(payload, expected=(Action, Gossip))) is Gossip
    assert_refused(Action(1, 2, 3).encode(), expected=Gossip)


# Values that each field check must refuse (beyond those it accepts).
BAD = {
    M._int: ["3", True, False, -1, MAX_INT, 2**64 - 1, 1.0, None, [1], b"\x01", {"a": 1}],
    M._FLOAT: ["1.0", True, None, math.nan, math.inf, -math.inf, [1.0], b"\x00" * 8, {"a": 1}],
    M._BOOL: [1, 0, "true", None, 1.0, [True]],
    M._TEXT: [5, None, b"abc", "x" * 4097, [""], True],
    M._ints: [5, "abc", [1, "a"], [True], [-1], [MAX_INT], None, [1.5], b"\x01", [[1]], {1: 2}],
    M._vector: ["abc", [1.0], b"\x00" * 7, b"\x00" * 9, nan_bytes(), nan_bytes(value=math.inf),
                nan_bytes(value=-math.inf), None, 1.0, 0, [b"\x00" * 8]],
    M._vector_list: [b"\x00" * 8, [b"\x00" * 7], ["a"], [nan_bytes()], None, [[1.0]], 5],
    M._ints_list: [[1, 2], [[1, "a"]], [[-1]], None, "x", [b"\x01"], 3],
}
BAD[M._DOCUMENT] = [5, None, b"abc", "x" * (M.MAX_DOCUMENT + 1), [""], True]


def bad_values(check):
    inner = getattr(check, "inner", None)
    if inner is not None:  # optional(X): X's bad values except None
        return [v for v in BAD[inner] if v is not None]
    return BAD[check]


def test_every_field_refuses_wrong_types():
    tried = 0
    for msg in all_samples():
        good = body(msg)
        for i, (name, check) in enumerate(msg.SCHEMA):
            values = bad_values(check)
            assert values, (msg.KIND, name)
            for v in values:
                tampered = list(good)
                tampered[2 + i] = v
                with pytest.raises(MessageError):
                    decode(pack(tampered))
                tried += 1
    assert tried > 500


def test_random_typed_bodies_raise_message_error_only():
    """Bodies of the right shape with values of random types: any outcome but another error."""
    rng = np.random.default_rng(123)
    pool = [0, 1, 3, -1, -2**63, 2**64 - 1, MAX_INT, MAX_INT - 1, 1.5, -0.0, math.nan, math.inf,
            True, False, None, "", "join", "x" * 5000, b"", b"\x00" * 8, b"\x00" * 7,
            nan_bytes(), [], [0], [1, 0], [0, 0], [b"\x00" * 8], [[0]], [[0, 1]], {"k": 1},
            np.full(2, 0.5).tobytes(), f8(1.0).tobytes()]
    kinds = [cls.KIND for cls in ALL_MESSAGES]
    ok = 0
    for _ in range(4000):
        cls = ALL_MESSAGES[int(rng.integers(len(ALL_MESSAGES)))]
        n = len(cls.SCHEMA) + int(rng.integers(-1, 2))
        items = [VERSION, cls.KIND if rng.random() < 0.9 else kinds[int(rng.integers(len(kinds)))]]
        items += [pool[int(rng.integers(len(pool)))] for _ in range(max(n, 0))]
        if decode_or_message_error(pack(items)) is not None:
            ok += 1
    assert ok < 4000  # (sanity: the loop exercised refusals)


def test_nan_and_inf_refused_in_scalars_and_arrays():
    for bad in (math.nan, math.inf, -math.inf):
        b = body(SAMPLES["observation"][1])
        b[7] = bad  # cost
        assert_refused(pack(b))
        for pos in range(3):
            b = body(SAMPLES["observation"][1])
            b[8] = nan_bytes(3, pos, bad)  # constraint_costs
            assert_refused(pack(b))
        for field_index in (5, 6, 7):  # gossip critic, multiplier, tracker
            b = body(SAMPLES["gossip"][0])
            b[field_index] = nan_bytes(4, 3, bad)
            assert_refused(pack(b))
        b = body(SAMPLES["report"][0])
        b[4] = nan_bytes(1, 0, bad)  # multiplier
        assert_refused(pack(b))
        b = body(SAMPLES["weights"][1])
        b[5] = [nan_bytes(2, 0, bad)]
        assert_refused(pack(b))
    # NaN hidden as a quiet NaN with payload bits, and a signalling NaN
    for bits in (0x7FF8000000000001, 0x7FF0000000000001, 0xFFF8000000000000):
        raw = struct.pack("<Q", bits)
        b = body(SAMPLES["gossip"][0])
        b[6] = raw
        assert_refused(pack(b))


def test_float_bytes_of_length_not_multiple_of_8_refused():
    for n in (1, 2, 3, 4, 5, 6, 7, 9, 15, 17, 63):
        b = body(SAMPLES["gossip"][0])
        b[5] = b"\x00" * n
        with pytest.raises(MessageError, match="float64"):
            decode(pack(b))
        b = body(SAMPLES["report"][0])
        b[6] = b"\x00" * n  # policy (optional vector)
        assert_refused(pack(b))


def test_inconsistent_observations_refused():
    def obs(**kw):
        base = dict(round=7, agent=2, members=[0, 2, 5], actions=[1, 0, 9], state=4,
                    cost=-0.5, constraint_costs=f8(0.1).tobytes())
        base.update(kw)
        return pack([VERSION, "observation", *base.values()])

    assert type(decode(obs())) is Observation  # the base case is valid
    assert_refused(obs(actions=[1, 0]))  # lengths differ
    assert_refused(obs(actions=[1, 0, 9, 9]))
    assert_refused(obs(members=[0, 5, 2], actions=[1, 0, 9]))  # unsorted
    assert_refused(obs(members=[2, 2, 5]))  # duplicate
    assert_refused(obs(members=[0, 1, 5]))  # recipient 2 not in members
    assert_refused(obs(members=[], actions=[]))  # empty joint action
    assert_refused(obs(members=None))  # members without actions
    assert_refused(obs(actions=None))
    assert_refused(obs(cost=None))  # cost and constraint costs go together
    assert_refused(obs(constraint_costs=None))
    assert_refused(obs(members=None, actions=None))  # first observation with costs
    assert_refused(obs(state=None))  # final with costs
    assert_refused(obs(members=None, actions=None, state=None, cost=None,
                       constraint_costs=None))  # nothing at all
    assert_refused(obs(cost=None, constraint_costs=None))  # a state step without costs
    with pytest.raises(MessageError, match="recipient"):
        decode(obs(members=[0, 1, 5]))


def test_weights_rows_must_be_distributions():
    def w(ids, rows, agent=1):
        return pack([VERSION, "weights", agent, 0, ids, [f8(*r).tobytes() for r in rows]])

    assert type(decode(w([[0, 1]], [[0.5, 0.5]]))) is Weights
    assert_refused(w([[0, 1]], [[0.5, 0.4]]))  # sums to 0.9
    assert_refused(w([[0, 1]], [[0.5, 0.5 + 1e-6]]))
    assert_refused(w([[0, 1]], [[1.5, -0.5]]))  # negative weight
    assert_refused(w([[1, 0]], [[0.5, 0.5]]))  # ids not ascending
    assert_refused(w([[1, 1]], [[0.5, 0.5]]))  # duplicate ids
    assert_refused(w([[0, 2]], [[0.5, 0.5]]))  # the agent is missing from its own row
    assert_refused(w([[0, 1]], [[1.0]]))  # ids and weights differ in length
    assert_refused(w([[0, 1], [1]], [[0.5, 0.5]]))  # row counts differ
    assert_refused(w([], []))  # no rows
    assert_refused(w([[0, 1], [1]], [[0.5, 0.5], [0.9]]))  # second row bad
    assert_refused(w([[0, 1]], [[1e308, -1e308 + 1]]))


def test_report_policy_rows_must_be_distributions():
    def rep(policy, n_states=2, n_actions=2):
        return pack([VERSION, "report", 10, 1, f8(0.3).tobytes(), f8(1.0).tobytes(),
                     None if policy is None else f8(*policy).tobytes(), n_states, n_actions,
                     None])

    assert type(decode(rep([0.5, 0.5, 1.0, 0.0]))) is Report
    assert type(decode(rep(None))) is Report
    assert_refused(rep([0.5, 0.4, 1.0, 0.0]))  # a row sums to 0.9
    assert_refused(rep([1.5, -0.5, 1.0, 0.0]))  # negative entry
    assert_refused(rep([0.5, 0.5, 1.0]))  # size 3 != 2 x 2
    assert_refused(rep([0.5, 0.5, 1.0, 0.0], n_states=4, n_actions=1))  # rows of one: 0.5
    assert_refused(rep([], n_states=0, n_actions=2))  # empty table
    assert_refused(rep([1.0, 0.0, 0.0, 1.0], n_states=MAX_INT - 1, n_actions=MAX_INT - 1))


def test_report_effective_multiplier_must_be_finite():
    def rep(effective):
        return pack([VERSION, "report", 10, 1, f8(0.3).tobytes(), f8(1.0).tobytes(), None, 2, 2,
                     effective])

    assert decode(rep(f8(0.7).tobytes())).effective.tolist() == [0.7]
    assert decode(rep(None)).effective is None
    assert_refused(rep(f8(np.nan).tobytes()))
    assert_refused(rep(f8(np.inf).tobytes()))
    assert_refused(rep("0.7"))


def test_gossip_tracker_of_another_size_than_the_multiplier_refused():
    for tracker in (f8(), f8(0.1, 0.2)):
        b = body(SAMPLES["gossip"][0])
        b[7] = tracker.tobytes()
        with pytest.raises(MessageError, match="tracker"):
            decode(pack(b))


def test_gossip_to_itself_refused():
    good = body(SAMPLES["gossip"][0])
    b = list(good)
    b[3] = b[4] = 2
    with pytest.raises(MessageError, match="same agent"):
        decode(pack(b))


def test_other_consistency_checks():
    assert_refused(pack([VERSION, "tick", 5, [0, 4, 1]]))  # unsorted members
    assert_refused(pack([VERSION, "tick", 5, [1, 1]]))
    assert_refused(pack([VERSION, "event", 3, 1, "died", "x"]))  # what not join/leave
    assert type(decode(pack([VERSION, "event", 3, 1, "leave", "x"]))) is Event


def test_message_error_is_a_value_error_with_a_reason():
    assert issubclass(MessageError, ValueError)
    with pytest.raises(MessageError, match="round"):
        decode(pack([VERSION, "action", -1, 2, 3]))
