"""Property-based tests over every bus decoder (``cosim.core.bus.decode`` for Observation and Command).

The contract: whatever bytes arrive, ``decode`` returns a valid message (right type, current schema
version, step >= 0, every number finite) or raises ``BadMessage`` with a reason from a fixed set. Any
other exception is a crash of the simulator's (or a controller's) receive loop.
"""

import math

import msgspec
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from cosim.core import bus
from cosim.core.errors import BadMessage

REASONS = {"malformed", "version", "non_finite", "bad_step"}
KINDS = [bus.Observation, bus.Command]
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
ident = st.text(max_size=12)


def _vehicle():
    return st.builds(bus.Vehicle, ident, st.sampled_from(["human", "parked", "av"]), *[finite] * 7)


def _spec():
    return st.builds(bus.VehicleSpec, *[finite] * 7)


def _place():
    pts = st.lists(st.tuples(finite, finite), max_size=5).map(tuple)
    return st.builds(bus.Place, pts, st.lists(st.tuples(finite, finite), min_size=2, max_size=2).map(tuple),
                     finite, pts, st.lists(pts, max_size=2).map(tuple), st.sampled_from(bus.DIRECTIONS))


def valid_observation():
    return st.builds(
        bus.Observation,
        version=st.just(bus.SCHEMA_VERSION),
        run=ident,
        step=st.integers(0, 2**63 - 1),
        t=finite,
        dt=finite,
        av=ident,
        ego=st.tuples(*[finite] * 5),
        goal=st.tuples(*[finite] * 3),
        goal_kind=st.sampled_from(["spot", "exit"]),
        boundary=st.lists(st.tuples(finite, finite), max_size=8).map(tuple),
        others=st.lists(_vehicle(), max_size=4).map(tuple),
        vehicle=_spec(),
        segment=st.integers(0, 1000),
        place=_place(),
    )


_HAS_EVENTS = "events" in bus.Command.__struct_fields__


def valid_command():
    return st.builds(
        bus.Command,
        version=st.just(bus.SCHEMA_VERSION),
        run=ident,
        step=st.integers(0, 2**63 - 1),
        t=finite,
        av=ident,
        throttle=finite,
        steer=finite,
        compute_ms=finite,
        token=ident,
        **({"events": st.lists(st.text(max_size=40), max_size=3).map(tuple)} if _HAS_EVENTS else {}),
    )


VALID = {bus.Observation: valid_observation(), bus.Command: valid_command()}

# Any msgpack value: nil, bool, int in msgpack's range, float (NaN/inf too), str, bin, array, map.
msgpack_leaf = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=20)
)
msgpack_value = st.recursive(
    msgpack_leaf,
    lambda kids: (
        st.lists(kids, max_size=6) | st.dictionaries(st.text(max_size=8) | st.integers(0, 9), kids, max_size=6)
    ),
    max_leaves=30,
)

# Replacement values for one field of an otherwise valid message.
bad_value = (
    msgpack_value
    | st.sampled_from([math.nan, math.inf, -math.inf, -1, -(2**63), 2**64 - 1, bus.SCHEMA_VERSION + 1, 0])
    | st.just("x" * 100_000)
    | st.just([0.0] * 10_000)
    | st.just([[0.0, 0.0]] * 5_000)
)


def _numbers(obj):
    """Every int/float inside a decoded message (structs, tuples)."""
    if isinstance(obj, bool | str):
        return
    if isinstance(obj, int | float):
        yield obj
    elif isinstance(obj, tuple | list):
        for v in obj:
            yield from _numbers(v)
    elif isinstance(obj, msgspec.Struct):
        for f in obj.__struct_fields__:
            yield from _numbers(getattr(obj, f))


def check(data: bytes, kind):
    """The decoder's contract for one payload; returns the message or None if it was rejected."""
    try:
        msg = bus.decode(data, kind)
    except BadMessage as e:
        assert e.reason in REASONS, e.reason
        return None
    # Anything else propagates and fails the test.
    assert type(msg) is kind
    assert msg.version == bus.SCHEMA_VERSION
    assert msg.step >= 0
    assert all(math.isfinite(v) for v in _numbers(msg)), msg
    return msg


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
@FUZZ
@given(data=st.binary(max_size=512))
@example(data=b"")
@example(data=b"\xc1")  # never-used msgpack byte
@example(data=b"\xdd\xff\xff\xff\xff")  # array32 claiming 4 G elements, then nothing
@example(data=b"\xdf\xff\xff\xff\xff")  # map32 likewise
@example(data=b"\x91" * 100_000)  # 100 000 nested arrays
@example(data=b"\x81\xa4type" * 50_000)  # 50 000 nested maps
def test_arbitrary_bytes(kind, data):
    check(data, kind)


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
@FUZZ
@given(value=msgpack_value)
def test_arbitrary_msgpack(kind, value):
    check(msgspec.msgpack.encode(value), kind)


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
@FUZZ
@given(data=st.data())
def test_valid_messages_round_trip(kind, data):
    msg = data.draw(VALID[kind])
    assert check(bus.encode(msg), kind) == msg


def _paths(obj, prefix=()):
    """Every path (tuple of keys/indices) into a builtins tree, containers included."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, (*prefix, i))


def _set(tree, path, value):
    for p in path[:-1]:
        tree = tree[p]
    tree[path[-1]] = value


def _delete(tree, path):
    for p in path[:-1]:
        tree = tree[p]
    del tree[path[-1]]


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
@FUZZ
@given(data=st.data())
def test_one_field_mutated(kind, data):
    """A valid message with one field (at any depth) replaced, deleted, or the type tag changed."""
    tree = msgspec.to_builtins(data.draw(VALID[kind]))
    paths = [p for p in _paths(tree) if p]
    path = data.draw(st.sampled_from(paths))
    if data.draw(st.booleans(), label="delete") and path:
        _delete(tree, path)
    else:
        _set(tree, path, data.draw(bad_value, label="value"))
    check(msgspec.msgpack.encode(tree), kind)


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
@FUZZ
@given(data=st.data())
def test_any_float_made_non_finite_is_rejected(kind, data):
    """Every float field, at any depth (ego, goal, boundary, others, vehicle), is checked."""
    tree = msgspec.to_builtins(data.draw(VALID[kind]))
    paths = [p for p in _paths(tree) if isinstance(_get(tree, p), float)]
    if not paths:
        return
    _set(tree, data.draw(st.sampled_from(paths)), data.draw(st.sampled_from([math.nan, math.inf, -math.inf])))
    with pytest.raises(BadMessage) as e:
        bus.decode(msgspec.msgpack.encode(tree), kind)
    assert e.value.reason == "non_finite"


def _get(tree, path):
    for p in path:
        tree = tree[p]
    return tree


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
@FUZZ
@given(data=st.data())
def test_truncated_and_bit_flipped(kind, data):
    raw = bytearray(bus.encode(data.draw(VALID[kind])))
    cut = data.draw(st.integers(0, len(raw)))
    check(bytes(raw[:cut]), kind)
    for i in data.draw(st.lists(st.integers(0, len(raw) - 1), min_size=1, max_size=4)):
        raw[i] ^= 1 << data.draw(st.integers(0, 7))
    check(bytes(raw), kind)


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda o: o.update(version=bus.SCHEMA_VERSION + 1), "version"),
        (lambda o: o.update(step=-1), "bad_step"),
        (lambda o: o["vehicle"].__setitem__(0, math.nan), "non_finite"),
        (lambda o: o["vehicle"].__setitem__(3, math.inf), "non_finite"),
        (lambda o: o["others"][0].__setitem__(2, -math.inf), "non_finite"),
        (lambda o: o.update(type="cmd"), "malformed"),
        (lambda o: o.update(ego=[0.0] * 6), "malformed"),
        (lambda o: o.update(step=1.5), "malformed"),
        (lambda o: o.update(run=None), "malformed"),
    ],
)
def test_observation_mutations_have_stable_reasons(mutate, reason):
    from test_bus import make_obs

    tree = msgspec.to_builtins(make_obs())
    mutate(tree)
    with pytest.raises(BadMessage) as e:
        bus.decode(msgspec.msgpack.encode(tree), bus.Observation)
    assert e.value.reason == reason
