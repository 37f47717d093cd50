"""Payloads of wire messages as numpy columns, for a service computing on arrays at kHz rates.

`Message.decode_many` makes a checked Python object per message, and the compensator then took
each one apart again into the arrays it computes with. Here a payload (one message, or a
`pack_batch` array of them) is decoded straight into one array per field:

- `ColumnDecoder(cls).decode(payload)`: msgspec checks every type and the int64 range in C (a
  strict Struct mirroring `cls`: no unknown or missing field), then every float is checked to be
  finite. Whatever that refuses goes through `cls.decode_many`, which names the problem (CodecError)
  or, where msgspec is stricter than the field checks, accepts it: the columns then come from its
  messages. So both accept and refuse exactly the same payloads (tests/test_columns.py).

The way back needs no columns: msgspec encodes `messages.wire` structs at ~0.5 µs a message, less
than a numpy template encoder costs below a few hundred messages a payload (measured, issue 17).
"""

from __future__ import annotations

import math
import operator
import typing
from collections.abc import Sequence
from typing import Annotated, Any

import msgspec
import numpy as np

from fsd_common.errors import CodecError
from fsd_common.messages import INT_MAX, INT_MIN, Message, _array_len, _is_floaty

_Int64 = Annotated[int, msgspec.Meta(ge=INT_MIN, le=INT_MAX)]


def _field_kinds(cls: type[Message]) -> list[tuple[str, Any, int]]:
    """(name, type, width) per field: width 0 for an int or float, k for a k-tuple of floats, -1 for
    anything else (an object field)."""
    hints = typing.get_type_hints(cls)
    out = []
    for name, _ in cls._fields:
        tp = hints[name]
        args = typing.get_args(tp)
        if tp in (int, float):
            out.append((name, tp, 0))
        elif typing.get_origin(tp) is tuple and args and Ellipsis not in args and all(a is float for a in args):
            out.append((name, tp, len(args)))
        else:
            out.append((name, tp, -1))
    return out


class ColumnDecoder:
    """Payloads of one message type -> a dict of columns: int and float fields as (n,) arrays,
    k-tuples of floats as (n, k) float64 arrays, other fields as lists. Every field is checked;
    `fields` (default: all) are the ones made into columns."""

    def __init__(self, cls: type[Message], fields: Sequence[str] | None = None) -> None:
        if cls._check_nested:
            raise TypeError(f"{cls.__name__} has map fields: not decodable into columns")
        self.cls = cls
        kinds = _field_kinds(cls)
        row = msgspec.defstruct(f"{cls.__name__}Row", [(name, _Int64 if tp is int else tp) for name, tp, _ in kinds],
                                forbid_unknown_fields=True)
        self._one = msgspec.msgpack.Decoder(row)
        self._many = msgspec.msgpack.Decoder(list[row])  # type: ignore[valid-type]
        self.kinds = [k for k in kinds if fields is None or k[0] in fields]
        # every float, wanted or not, must be finite (as `decode` demands): those in array columns are
        # checked on the arrays, the others (not wanted, or in lists) by a sum per row
        wanted = {k[0] for k in self.kinds}
        self._array_floats = [name for name, tp, width in kinds if (tp is float or width > 0) and name in wanted]
        others = [name for name, tp, _ in kinds if _is_floaty(tp) and name not in self._array_floats]
        get = operator.attrgetter(*others) if others else None
        self._other_floats = None if get is None else (lambda r: (get(r),)) if len(others) == 1 else get

    def decode(self, payload: bytes | bytearray | memoryview) -> dict[str, Any]:
        data = bytes(payload)
        try:
            rows = self._many.decode(data) if _array_len(data) >= 0 else [self._one.decode(data)]
        except (msgspec.ValidationError, msgspec.DecodeError):
            return self._checked(data)
        if not rows:
            raise CodecError(f"{self.cls.__name__}: an empty batch")
        cols = self._columns(rows)
        finite = all(np.isfinite(cols[name]).all() for name in self._array_floats)
        if finite and self._other_floats is not None:  # NaN and ±inf survive a sum
            finite = math.isfinite(sum(map(_row_sum, map(self._other_floats, rows))))
        return cols if finite else self._checked(data)  # the message checks name the field

    def _checked(self, data: bytes) -> dict[str, Any]:
        """The message checks' verdict: their CodecError, or their messages as columns."""
        return self._columns(self.cls.decode_many(data))

    def _columns(self, rows: Sequence[Any]) -> dict[str, Any]:
        cols: dict[str, Any] = {}
        for name, tp, width in self.kinds:
            values = [getattr(r, name) for r in rows]
            if width > 0:
                cols[name] = np.array(values, dtype=np.float64).reshape(len(rows), width)
            elif tp is float:
                cols[name] = np.array(values, dtype=np.float64)
            elif tp is int:
                cols[name] = np.array(values, dtype=np.int64)
            else:
                cols[name] = [tuple(v) if isinstance(v, list) else v for v in values]
        return cols


def _row_sum(values: tuple[Any, ...]) -> float:
    return sum(sum(v) if type(v) in (tuple, list) else v for v in values)


def finite_rows(*arrays: np.ndarray) -> np.ndarray:
    """Per row, every value of every (n,) or (n, k) array is finite."""
    ok = np.ones(len(arrays[0]), dtype=bool)
    for a in arrays:
        a = np.asarray(a)
        ok &= np.isfinite(a).all(axis=1) if a.ndim == 2 else np.isfinite(a)
    return ok
