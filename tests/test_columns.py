"""fsd_common.columns: a payload decoded into arrays accepts and refuses exactly what the checked
message decode does, and gives the same numbers. The reference is independent of both fast paths:
msgpack's own unpacker plus the field checks (`Message.from_dict`)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fsd_common.columns import ColumnDecoder, finite_rows
from fsd_common.errors import CodecError
from fsd_common.messages import JointState, WrenchSample, pack_batch

_scalars = st.one_of(st.none(), st.booleans(), st.integers(min_value=-(2**63) - 1, max_value=2**64 - 1),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=3), st.binary(max_size=3))
_values = st.one_of(_scalars, st.lists(_scalars, max_size=4),
                    st.sampled_from([math.nan, -math.inf, [0.0, math.nan, 0.0], [1, 2, 3], [1e308, 1e308, 1e308],
                                     [0.5, -math.inf], 2**63, -(2**63) - 1]))


def _wrench(i: int) -> dict:
    return msgpack.unpackb(WrenchSample(stamp=1_700_000_000_000_000_000 + i, seq=i + 1, rdt_seq=i, ft_seq=7 * i,
                                        status=0, force=(0.1 * i, 0.0, -1.0), torque=(0.0, 0.001, 0.0),
                                        frame="drill").encode())


def _joints(i: int) -> dict:
    return msgpack.unpackb(JointState(stamp=5 + i, seq=i, name=("roll", "tilt"), position=(0.1 * i, 0.2),
                                      velocity=(0.0, -0.5), enabled=True).encode())


def _reference(cls, items: list[bytes]):
    """Every message through msgpack + the field checks; a batch is refused when any one is."""
    try:
        return [cls.from_dict(msgpack.unpackb(p, raw=False, strict_map_key=True)) for p in items]
    except Exception:
        return CodecError


@settings(max_examples=500, deadline=None)
@given(cls=st.sampled_from([WrenchSample, JointState]), n=st.integers(1, 5), batch=st.booleans(), data=st.data())
def test_columns_accept_and_refuse_what_the_message_checks_do(cls, n, batch, data):
    """Valid messages, then fields dropped, replaced or added with arbitrary msgpack values (bools
    for ints, ints beyond int64, NaN, ±inf, sums that overflow, wrong lengths, strings)."""
    n = n if batch else 1
    make = _wrench if cls is WrenchSample else _joints
    maps = [make(i) for i in range(n)]
    for _ in range(data.draw(st.integers(0, 3))):
        m = maps[data.draw(st.integers(0, n - 1))]
        op = data.draw(st.sampled_from(["drop", "set", "add"]))
        if op == "drop" and m:
            m.pop(data.draw(st.sampled_from(sorted(m))))
        elif op == "set":
            m[data.draw(st.sampled_from(sorted(make(0))))] = data.draw(_values)
        else:
            m[data.draw(st.text(min_size=1, max_size=3))] = data.draw(_values)
    try:
        items = [msgpack.packb(m, use_bin_type=True) for m in maps]
    except (OverflowError, ValueError):  # an int msgpack cannot write at all
        return
    payload = pack_batch(items) if batch else items[0]
    want = _reference(cls, items)
    dec = ColumnDecoder(cls)
    if want is CodecError:
        with pytest.raises(CodecError):
            dec.decode(payload)
        return
    got = dec.decode(payload)
    if cls is JointState:
        for f in ("name", "position", "velocity", "enabled"):
            assert got[f] == [getattr(m, f) for m in want]
        assert got["stamp"].tolist() == [m.stamp for m in want]
        return
    assert got["stamp"].tolist() == [w.stamp for w in want]
    assert got["seq"].tolist() == [w.seq for w in want]
    assert got["status"].tolist() == [w.status for w in want]
    assert got["force"].tolist() == [list(w.force) for w in want]
    assert got["torque"].tolist() == [list(w.torque) for w in want]
    assert got["frame"] == [w.frame for w in want]
    assert got["stamp"].dtype == np.int64 and got["force"].shape == (n, 3)


def test_only_the_wanted_columns_but_every_field_checked():
    dec = ColumnDecoder(WrenchSample, ("stamp", "force"))
    good = [msgpack.packb(_wrench(i)) for i in range(3)]
    assert sorted(dec.decode(pack_batch(good))) == ["force", "stamp"]
    bad = _wrench(1)
    bad["torque"] = [0.0, math.nan, 0.0]  # a field not asked for: still checked
    with pytest.raises(CodecError, match="torque"):
        dec.decode(pack_batch([good[0], msgpack.packb(bad), good[2]]))
    with pytest.raises(CodecError):
        dec.decode(b"\x90")  # an empty batch
    with pytest.raises(CodecError):
        dec.decode(b"\xc1junk")


def test_list_fields_come_back_as_tuples_as_the_messages_have_them():
    js = [JointState(stamp=5 + i, seq=i, name=("roll", "tilt"), position=(0.1 * i, 0.2), velocity=(), enabled=True)
          for i in range(3)]
    cols = ColumnDecoder(JointState).decode(pack_batch([m.encode() for m in js]))
    assert cols["name"] == [m.name for m in js] and cols["position"] == [m.position for m in js]
    assert cols["enabled"] == [True] * 3 and cols["stamp"].tolist() == [5, 6, 7]


def test_finite_rows():
    a = np.array([[0.0, 1.0], [math.nan, 0.0], [0.0, 0.0]])
    b = np.array([1.0, 1.0, math.inf])
    assert finite_rows(a, b).tolist() == [True, False, False]


@pytest.mark.parametrize("cls, field, value", [
    (WrenchSample, "force", [0.0, math.nan, 0.0]), (WrenchSample, "torque", [math.inf, 0.0, 0.0]),
    (WrenchSample, "force", [1e308, 1e308, 1e308]),  # finite, but its sum is not: accepted
    (WrenchSample, "stamp", True), (WrenchSample, "seq", 2**63),
    (JointState, "position", [math.nan, 0.2]), (JointState, "velocity", [0.0, -math.inf]),
    (JointState, "position", [1e308, 1e308])])
@pytest.mark.parametrize("where", [0, 2])
def test_each_bad_value_in_any_message_of_a_batch(cls, field, value, where):
    make = _wrench if cls is WrenchSample else _joints
    maps = [make(i) for i in range(3)]
    maps[where][field] = value
    items = [msgpack.packb(m) for m in maps]
    want = _reference(cls, items)
    for payload in (pack_batch(items), items[where]):
        if want is CodecError:
            with pytest.raises(CodecError, match=field):
                ColumnDecoder(cls).decode(payload)
        else:
            assert len(ColumnDecoder(cls).decode(payload)["stamp"]) == (3 if payload[0] == 0x93 else 1)
