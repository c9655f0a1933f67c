"""Wire messages: small typed records with a versioned msgpack encoding.

Every message is a msgpack array ``[VERSION, kind, field, field, ...]`` in the order of its
``FIELDS``. Float vectors travel as raw little-endian float64 bytes, so a value crosses every
transport bit for bit (the determinism of SPEC section 6 depends on it).

``decode`` validates everything it can know without the game: version, kind, field count and
types, integer ranges, finite floats, array lengths that are whole float64s. Checks that need the
receiver's context (the critic dimension, whether a sender is a neighbour, whether a round is
stale) are the receiving role's job. Every failure raises ``MessageError`` and nothing else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import ClassVar

import msgpack
import numpy as np

VERSION = 4  # 4: Report carries the effective multiplier (3: Gossip the tracker y_n)

MAX_INT = 2**53  # ids and rounds above this are refused: no legitimate run gets there
MAX_LIST = 1 << 16  # member lists and batches: bound what a hostile sender can make us allocate
MAX_BYTES = 1 << 24  # one float array: 16 MiB
MAX_TEXT = 4096
MAX_DOCUMENT = 1 << 20  # a config file or a status document
# The environment sends a Tick at least every TICK_EVERY steps (and at each join or leave):
# the recorder refuses a tick further ahead than TICK_SLACK steps of where it knows the run is
# (a lost tick is allowed for; a forged far-future one would derail it).
TICK_EVERY = 8
TICK_SLACK = 4 * TICK_EVERY


class MessageError(ValueError):
    """A payload that is not a valid message of the expected kind."""


# -- field kinds ----------------------------------------------------------------------------------


def _int(value, name):
    if isinstance(value, bool) or not isinstance(value, int):
        raise MessageError(f"field {name!r} must be an integer, got {type(value).__name__}")
    if not 0 <= value < MAX_INT:
        raise MessageError(f"field {name!r} out of range: {value}")
    return value


def _ints(value, name):
    if not isinstance(value, (list, tuple)) or len(value) > MAX_LIST:
        raise MessageError(f"field {name!r} must be a list of at most {MAX_LIST} integers")
    for v in value:
        if type(v) is not int or not 0 <= v < MAX_INT:
            _int(v, name)  # raises the error that names the fault
    return tuple(value)


_F8 = np.dtype("<f8")
_isfinite, _count_nonzero = np.isfinite, np.count_nonzero


def _check_f8_bytes(value, name) -> None:
    if type(value) is not bytes or len(value) % 8 or len(value) > MAX_BYTES:
        raise MessageError(f"field {name!r} must be float64 bytes")


def _finite_array(buf: bytes, name) -> np.ndarray:
    arr = np.frombuffer(buf, dtype=_F8)
    if _count_nonzero(_isfinite(arr)) != arr.size:
        raise MessageError(f"field {name!r} holds a NaN or an infinity")
    return arr


def _vector(value, name):
    _check_f8_bytes(value, name)
    return _finite_array(value, name)


def _vector_list(value, name):
    """A list of float64 vectors, checked as one array (a batch of weights rows is dozens)."""
    if not isinstance(value, (list, tuple)) or len(value) > MAX_LIST:
        raise MessageError(f"field {name!r} must be a list of float64 vectors")
    for v in value:
        _check_f8_bytes(v, name)
    flat = _finite_array(b"".join(value), name)
    out, start = [], 0
    for v in value:
        end = start + (len(v) >> 3)
        out.append(flat[start:end])
        start = end
    return tuple(out)


def _ints_list(value, name):
    if not isinstance(value, (list, tuple)) or len(value) > MAX_LIST:
        raise MessageError(f"field {name!r} must be a list of integer lists")
    if sum(len(v) for v in value if isinstance(v, (list, tuple))) > MAX_LIST:
        raise MessageError(f"field {name!r} holds more than {MAX_LIST} integers in all")
    return tuple(_ints(v, name) for v in value)


# Scalar field kinds: checked inline by each kind's compiled decoder (below).
_FLOAT, _BOOL, _TEXT, _DOCUMENT = "float", "bool", "text", "document"


def _bad(name, value, what):
    raise MessageError(f"field {name!r} must be {what}, got {type(value).__name__}")


class optional:  # noqa: N801 - reads as a field kind in the schemas below
    """A field that may also be None (msgpack nil)."""

    def __init__(self, inner):
        self.inner = inner


def _f8(v) -> bytes:
    return np.ascontiguousarray(v, dtype="<f8").tobytes()


# Each field kind as inline source: the decoder and encoder of every message kind are compiled
# from its schema once, so that a message costs a few type tests, not a call per field (the
# codec was a third of a role's CPU before).
_CHECK_SRC = {
    _int: "if type({v}) is not int or not 0 <= {v} < MAX_INT: _bad({n!r}, {v}, "
          "'an integer in [0, 2**53)')",
    _BOOL: "if type({v}) is not bool: _bad({n!r}, {v}, 'a boolean')",
    _TEXT: "if type({v}) is not str or len({v}) > MAX_TEXT: _bad({n!r}, {v}, "
           "'a string of at most %d characters')" % MAX_TEXT,
    _DOCUMENT: "if type({v}) is not str or len({v}) > MAX_DOCUMENT: _bad({n!r}, {v}, "
               "'a string of at most %d characters')" % MAX_DOCUMENT,
    _FLOAT: "if type({v}) is float:\n    if not isfinite({v}): _bad({n!r}, {v}, 'finite')\n"
            "elif type({v}) is int: {v} = float({v})\nelse: _bad({n!r}, {v}, 'a number')",
    _ints: "{v} = _ints({v}, {n!r})",
    _vector: "{v} = _vector({v}, {n!r})",
    _vector_list: "{v} = _vector_list({v}, {n!r})",
    _ints_list: "{v} = _ints_list({v}, {n!r})",
}
_ENCODE_SRC = {
    _int: "int({x})",
    _FLOAT: "float({x})",
    _vector: "_f8({x})",
    _vector_list: "[_f8(a) for a in {x}]",
    _ints: "[int(i) for i in {x}]",
    _ints_list: "[[int(i) for i in r] for r in {x}]",
}


def _compile(kind: str, schema: list[tuple[str, object]]):
    """(decode_fields(values) -> args, encode_body(msg) -> list) for one message kind."""
    names = [f"v{i}" for i in range(len(schema))]
    lines = ["def decode_fields(values):", f"    {', '.join(names)}, = values"]
    enc = []
    for v, (name, check) in zip(names, schema):
        inner = check.inner if isinstance(check, optional) else None
        src = _CHECK_SRC[inner or check].format(v=v, n=name)
        body = src.replace("\n", "\n" + "    " * (2 if inner else 1))
        lines.append(f"    if {v} is not None:\n        {body}" if inner else f"    {body}")
        x = f"m.{name}"
        e = _ENCODE_SRC.get(inner or check, "{x}").format(x=x)
        enc.append(f"(None if {x} is None else {e})" if inner else e)
    lines.append(f"    return ({', '.join(names)},)")
    lines.append("def encode_body(m):")
    lines.append(f"    return [VERSION, {kind!r}, {', '.join(enc)}]")
    scope = dict(globals(), isfinite=math.isfinite)
    exec("\n".join(lines), scope)  # noqa: S102 - source built above from our own schema
    return scope["decode_fields"], scope["encode_body"]


# -- the messages ---------------------------------------------------------------------------------


class Message:
    """Base of all wire messages. Subclasses are dataclasses with a KIND and a FIELDS schema."""

    KIND: ClassVar[str]
    SCHEMA: ClassVar[tuple]

    def encode(self) -> bytes:
        return encode(self)


_REGISTRY: dict[str, type[Message]] = {}


def message(kind: str, **schema):
    """Class decorator: register a dataclass as wire message ``kind`` with per-field checks."""

    def wrap(cls):
        cls = dataclass(frozen=True, slots=True)(cls)
        names = tuple(f.name for f in fields(cls))
        if set(names) != set(schema):
            raise TypeError(f"schema of {kind} does not match its fields")
        cls.KIND = kind
        cls.SCHEMA = tuple((n, schema[n]) for n in names)
        dec, enc = _compile(kind, list(cls.SCHEMA))
        cls._decode_fields, cls._encode_body = staticmethod(dec), staticmethod(enc)
        _REGISTRY[kind] = cls
        return cls

    return wrap


@message(
    "observation",
    round=_int,
    agent=_int,
    members=optional(_ints),
    actions=optional(_ints),
    state=optional(_int),
    cost=optional(_FLOAT),
    constraint_costs=optional(_vector),
)
class Observation(Message):
    """Environment -> agent n, private: everything of the step k-1 -> k that agent n may see.

    ``members``/``actions`` are the joint action a^{k-1} (None on an agent's first observation);
    ``state`` is s^k, ``cost`` c_n^k and ``constraint_costs`` g_n^k. The final observation of a
    run carries a^{k-1} and no state: the agent finishes its last round and sends no action.
    """

    round: int
    agent: int
    members: tuple | None
    actions: tuple | None
    state: int | None
    cost: float | None
    constraint_costs: np.ndarray | None

    @property
    def first(self) -> bool:
        return self.members is None

    @property
    def final(self) -> bool:
        return self.state is None


@message("action", round=_int, agent=_int, action=_int)
class Action(Message):
    """Agent n -> environment: a_n^k, sampled from pi_{theta_n^{k-1}}( . | s^k)."""

    round: int
    agent: int
    action: int


@message("gossip", round=_int, sender=_int, recipient=_int, critic=_vector, multiplier=_vector,
         tracker=_vector)
class Gossip(Message):
    """Agent -> one neighbour: the consensus inputs of round t, w~_n (critic after its TD step),
    lambda_n^t (multiplier before mixing) and y_n^t (its tracking estimate of the network-average
    constraint estimate, agent/dual.py)."""

    round: int
    sender: int
    recipient: int
    critic: np.ndarray
    multiplier: np.ndarray
    tracker: np.ndarray


@message("weights", agent=_int, first_round=_int, ids=_ints_list, weights=_vector_list)
class Weights(Message):
    """Topology -> agent n: row n of Xi^t for rounds first_round, first_round+1, ...

    ``ids[i]`` are the agents with a positive weight in row n of round first_round+i (n
    included, ascending) and ``weights[i]`` those weights.
    """

    agent: int
    first_round: int
    ids: tuple
    weights: tuple


@message("tick", round=_int, members=_ints)
class Tick(Message):
    """Environment -> topology and recorder: the environment is at step k with this market."""

    round: int
    members: tuple


@message(
    "report",
    round=_int,
    agent=_int,
    multiplier=_vector,
    critic=_vector,
    policy=optional(_vector),
    n_states=_int,
    n_actions=_int,
    effective=optional(_vector),
)
class Report(Message):
    """Agent -> recorder: its multiplier and critic after ``round`` completed rounds, at
    evaluation rounds its policy table pi_theta_n(a|s) (flattened n_states x n_actions), and,
    where its dual rule's step 1 uses another multiplier than the gossiped one (the PID's
    lambda_eff), that one (None otherwise)."""

    round: int
    agent: int
    multiplier: np.ndarray
    critic: np.ndarray
    policy: np.ndarray | None
    n_states: int
    n_actions: int
    effective: np.ndarray | None = None

    def policy_table(self) -> np.ndarray | None:
        if self.policy is None:
            return None
        return self.policy.reshape(self.n_states, self.n_actions)


@message("event", round=_int, agent=_int, what=_TEXT, reason=_TEXT)
class Event(Message):
    """Membership event (``join`` or ``leave``) as the topology service or environment saw it."""

    round: int
    agent: int
    what: str
    reason: str


@message("restart", role=_TEXT, round=_int, reason=_TEXT)
class Restart(Message):
    """A role resumed from its checkpoint -> recorder: which role, at which step, and why it
    had to (its supervisor's word, when it has one)."""

    role: str
    round: int
    reason: str


@message("stop", reason=_TEXT)
class Stop(Message):
    """Ends every role's loop."""

    reason: str


@message("join_request", agent=optional(_int))
class JoinRequest(Message):
    """A starting agent asks the topology service for an id (None: any free id)."""

    agent: int | None


# The start of a refusal that is not final: the id's previous process lost its token less than
# token_grace ago, and counts as live until then (a client restarted at once); ask again.
JOIN_AGAIN = "ask again"


@message("join_reply", agent=_int, accepted=_BOOL, reason=_TEXT, round=_int)
class JoinReply(Message):
    """The id granted (or the refusal) and the first round whose consensus weights list it
    (before that round the joiner mixes with nobody but itself)."""

    agent: int
    accepted: bool
    reason: str
    round: int


@message("document", what=_TEXT, body=_DOCUMENT)
class Document(Message):
    """A text document: the run's resolved config (TOML) or a status snapshot (JSON)."""

    what: str
    body: str


# -- codec ----------------------------------------------------------------------------------------


def encode(msg: Message) -> bytes:
    return msgpack.packb(msg._encode_body(msg), use_bin_type=True)


def decode(payload: bytes, expected: type[Message] | tuple[type[Message], ...] | None = None):
    """Bytes -> validated message. Raises MessageError on anything else, never another error."""
    if type(payload) is not bytes:
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise MessageError("payload is not bytes")
        payload = bytes(payload)
    if len(payload) > MAX_BYTES:
        raise MessageError("payload too large")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True,
                               max_bin_len=MAX_BYTES, max_str_len=MAX_DOCUMENT,
                               max_array_len=MAX_LIST, max_map_len=64, max_ext_len=0)
    except Exception as exc:  # msgpack raises several types on garbage; all mean the same here
        raise MessageError(f"not msgpack: {type(exc).__name__}") from None
    if type(body) is not list or len(body) < 2:
        raise MessageError("not a cmarl message")
    version, kind = body[0], body[1]
    if type(version) is not int or version != VERSION:
        raise MessageError(f"unsupported message version {version!r} (this build speaks {VERSION})")
    cls = _REGISTRY.get(kind) if type(kind) is str else None
    if cls is None:
        raise MessageError(f"unknown message kind {kind!r}")
    if expected is not None and cls is not expected and (
            type(expected) is not tuple or cls not in expected):
        raise MessageError(f"unexpected message kind {kind!r}")
    values = body[2:]
    if len(values) != len(cls.SCHEMA):
        raise MessageError(f"{kind}: expected {len(cls.SCHEMA)} fields, got {len(values)}")
    try:
        args = cls._decode_fields(values)
    except MessageError as exc:
        raise MessageError(f"{kind}: {exc}") from None
    msg = cls(*args)
    check = _CONSISTENCY.get(cls)
    if check is not None:
        check(msg)
    return msg


# -- cross-field checks that hold for every receiver, one function per kind that has any ---------


def _check_observation(msg: Observation) -> None:
    if (msg.members is None) != (msg.actions is None):
        raise MessageError("observation: members and actions go together")
    if msg.members is not None:
        if len(msg.members) != len(msg.actions) or not msg.members:
            raise MessageError("observation: members and actions differ in length")
        if list(msg.members) != sorted(set(msg.members)):
            raise MessageError("observation: members must be ascending and distinct")
        if msg.agent not in msg.members:
            raise MessageError("observation: the joint action does not include its recipient")
    if (msg.cost is None) != (msg.constraint_costs is None):
        raise MessageError("observation: cost and constraint costs go together")
    if msg.cost is not None and (msg.state is None or msg.members is None):
        raise MessageError("observation: costs come with a state and a joint action")
    if msg.members is not None and msg.state is not None and msg.cost is None:
        raise MessageError("observation: a step with a state must carry its costs")
    if msg.members is None and msg.state is None:
        raise MessageError("observation: neither a joint action nor a state")


def _check_weights(msg: Weights) -> None:
    if len(msg.ids) != len(msg.weights) or not msg.ids:
        raise MessageError("weights: ids and weights differ in length")
    for ids, w in zip(msg.ids, msg.weights):
        if len(ids) != len(w) or msg.agent not in ids or any(
                b <= a for a, b in zip(ids, ids[1:])):
            raise MessageError("weights: a row must list distinct ascending ids incl. its agent")
    # every row is non-empty (it lists its agent); each row's sum as a sum of that row alone,
    # so that a row at the tolerance's edge is judged the same however the batch is cut
    if (np.concatenate(msg.weights) < 0).any() or any(
            abs(float(w.sum()) - 1.0) > 1e-9 for w in msg.weights):
        raise MessageError("weights: a row must be nonnegative and sum to 1")


def _check_tick(msg: Tick) -> None:
    if list(msg.members) != sorted(set(msg.members)):
        raise MessageError("tick: members must be ascending and distinct")


def _check_report(msg: Report) -> None:
    if msg.policy is not None:
        if msg.policy.size != msg.n_states * msg.n_actions or msg.policy.size == 0:
            raise MessageError("report: policy size does not match its shape")
        table = msg.policy.reshape(msg.n_states, msg.n_actions)
        if np.any(table < 0) or np.any(np.abs(table.sum(axis=1) - 1.0) > 1e-6):
            raise MessageError("report: policy rows must be distributions")


def _check_gossip(msg: Gossip) -> None:
    if msg.sender == msg.recipient:
        raise MessageError("gossip: sender and recipient are the same agent")
    if msg.tracker.shape != msg.multiplier.shape:
        raise MessageError("gossip: tracker and multiplier must have one entry per constraint")


def _check_event(msg: Event) -> None:
    if msg.what not in ("join", "leave"):
        raise MessageError("event: what must be 'join' or 'leave'")


_CONSISTENCY = {Observation: _check_observation, Weights: _check_weights, Tick: _check_tick,
                Report: _check_report, Gossip: _check_gossip, Event: _check_event}


ALL_MESSAGES = tuple(_REGISTRY.values())
