"""Wire messages: typed frozen dataclasses with one codec (msgpack) and a JSON Schema each.

Every message crossing Zenoh is a msgpack map whose keys are the dataclass fields. msgspec does the
packing and the typed unpacking in C (about 7x faster than msgpack plus field checks in Python,
which matters at 7 kHz); msgpack and the field checks here remain the reference and name the
problem whenever msgspec refuses a payload. Units are SI,
times are integer ns since the Unix epoch (CLOCK_REALTIME). A payload that does not decode or does
not match the declared field types raises `CodecError`; receivers count it and drop it.

The field annotations are the contract: `schema_for(cls)` turns them into the JSON Schema found in
`schemas/`, and the recorder writes the same schema into every trial file, so Foxglove shows named
fields. Supported field types: int, float, str, bool, bytes, tuple[float, float, float] (fixed
length), list[float|int|str], dict[str, int|float|str] and dict[str, Any] (free-form, control only).

Services may define their own message types in `services/<name>/messages.py` with `@message`; the
registry lists them (services/registry.py) and `all_message_types(registry)` returns them with these.
"""

from __future__ import annotations

import base64
import dataclasses
import math
import sys
import typing
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import msgpack
import msgspec

from fsd_common.errors import CodecError

if typing.TYPE_CHECKING:
    from fsd_common.registry import Registry

M = TypeVar("M", bound="Message")

_REGISTRY: dict[str, type[Message]] = {}
_ENCODER = msgspec.msgpack.Encoder()
_RAW_ITEMS = msgspec.msgpack.Decoder(list[msgspec.Raw])  # a batch payload's items, undecoded
_JSON_ENCODER = msgspec.json.Encoder()  # the one JSON codec of recorded messages (Message.encode_json)


def _header_len(data: bytes, fix: int, b16: int, b32: int) -> int:
    """Entries of the msgpack map or array `data` starts with (fixmap/fixarray tag `fix`, 16- and
    32-bit tags `b16`, `b32`); -1 when it does not start with one."""
    if not data:
        return -1
    b = data[0]
    if fix <= b <= fix + 0x0F:
        return b & 0x0F
    if b == b16 and len(data) >= 3:
        return int.from_bytes(data[1:3], "big")
    if b == b32 and len(data) >= 5:
        return int.from_bytes(data[1:5], "big")
    return -1


def _array_len(data: bytes) -> int:
    """Items of the msgpack array `data` starts with (-1 when it does not start with an array)."""
    return _header_len(data, 0x90, 0xDC, 0xDD)


def batch_len(payload: bytes) -> int:
    """Messages in a payload without decoding it: an array's length, else 1 (a map, or junk that
    decoding will refuse)."""
    n = _array_len(payload)
    return n if n > 0 else 1


def pack_batch(encoded: list[bytes]) -> bytes:
    """One payload holding several encoded messages of one topic, oldest first: a msgpack array
    of their maps (read back with `decode_many`; any msgpack reader gets a list of maps)."""
    n = len(encoded)
    if n < 16:
        head = bytes((0x90 | n,))
    elif n < 1 << 16:
        head = b"\xdc" + n.to_bytes(2, "big")
    else:
        head = b"\xdd" + n.to_bytes(4, "big")
    return head + b"".join(encoded)


def _finite(v: Any) -> bool:
    """A float, or every float of a vector, is finite. NaN and ±inf survive a sum, so one isfinite
    covers a whole vector; only a sum that overflows (finite values near 1e308) is looked at item by item."""
    if type(v) in (tuple, list):
        return math.isfinite(sum(v)) or all(map(math.isfinite, v))
    return math.isfinite(v)


def _holds_numpy(v: Any) -> bool:
    """A numpy value, or a tuple or list holding one."""
    if type(v) in (tuple, list):
        return any(map(_holds_numpy, v))
    return type(v).__module__ == "numpy"


def finite(*values: Any) -> bool:
    """Every float (or vector of floats) given is finite: the check `encode` makes, for a caller
    that encodes with `packer`. One sum of everything (NaN and ±inf survive it); only when that is
    not finite is each value looked at (an overflowing sum of finite values)."""
    total = 0.0
    for v in values:
        total += sum(v) if type(v) in (tuple, list) else v
    return math.isfinite(total) or all(map(_finite, values))


class Message:
    """Base of every wire message; subclasses are frozen slotted dataclasses made with @message."""

    __slots__ = ()
    SCHEMA_NAME: ClassVar[str]
    _fields: ClassVar[tuple[tuple[str, Callable[[Any], Any]], ...]]
    _float_fields: ClassVar[tuple[str, ...]]  # float or tuple/list-of-float fields, checked on encode
    _check_nested: ClassVar[bool]             # has maps: fall back to the recursive check
    _list_fields: ClassVar[tuple[str, ...]]   # list[...] fields (decoded to tuples)
    _int_fields: ClassVar[tuple[str, ...]]    # int fields, range-checked after msgspec (which allows uint64)
    _fast_decoder: ClassVar[Any]              # msgspec decoder of the class (None for classes with maps)
    _fast_many: ClassVar[Any]                 # ... of a batch (a list of the class)
    _strict: ClassVar[Any]                    # msgspec decoder of the strict mirror (`_strict_struct`)
    _strict_many: ClassVar[Any]               # ... of a batch

    def to_dict(self) -> dict[str, Any]:
        return {name: _plain(getattr(self, name)) for name, _ in self._fields}

    def encode(self) -> bytes:
        """msgpack bytes for the wire; refuses non-finite floats (JSON and Foxglove reject them), and
        a value no msgpack writer takes, naming its field (CodecError either way)."""
        try:
            for name in self._float_fields:
                v = getattr(self, name)
                if not _finite(v):
                    raise CodecError(f"{type(self).__name__}.{name}: non-finite number")
            if self._check_nested:
                d = {name: getattr(self, name) for name, _ in self._fields}  # msgpack packs tuples as arrays
                _check_finite(d, type(self).__name__)
                return msgpack.packb(d, use_bin_type=True)
            return _ENCODER.encode(self)  # the same bytes as packb(d) (tests/test_messages.py), ~7x faster
        except (TypeError, OverflowError, UnicodeEncodeError) as exc:  # a numpy scalar, an object, an int
            raise self._unwritable(exc) from None  # beyond 64 bits, a lone surrogate (JSON can decode one)

    def _unwritable(self, exc: Exception) -> CodecError:
        """The CodecError for a message msgspec or msgpack refused: the field whose value fails its
        check, a numpy value first (msgspec takes no numpy scalar, not even a float64)."""
        bad: list[tuple[str, Any, str]] = []
        for name, check in self._fields:
            v = getattr(self, name)
            try:
                check(v)
            except CodecError as refused:
                bad.append((name, v, str(refused)))
        for name, v, why in bad:
            if _holds_numpy(v):
                return CodecError(f"{type(self).__name__}.{name}: {why} (a numpy value: convert it with float(), "
                                  "int() or str())")
        if bad:
            name, _, why = bad[0]
            return CodecError(f"{type(self).__name__}.{name}: {why}")
        return CodecError(f"{type(self).__name__}: cannot be encoded: {exc}")

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        data = bytes(payload)
        fast = cls._fast_decoder
        # msgspec checks everything in C: the strict mirror (`_strict_struct`) the values and the keys,
        # then the class itself is decoded. Anything the mirror refuses goes the slow way below, which
        # names the field and the problem (or accepts what msgspec is stricter on).
        if fast is not None:
            try:
                cls._strict.decode(data)
                obj = fast.decode(data)
            except (msgspec.ValidationError, msgspec.DecodeError):
                pass
            else:
                for name in cls._list_fields:  # our arrays are tuples (frozen, hashable)
                    object.__setattr__(obj, name, tuple(getattr(obj, name)))
                return obj
        try:
            raw = msgpack.unpackb(data, raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several unrelated types
            raise CodecError(f"{cls.__name__}: not msgpack: {exc}") from None
        return cls.from_dict(raw)

    @classmethod
    def decode_many(cls: type[M], payload: bytes | bytearray | memoryview) -> list[M]:
        """The messages of one payload: a map is one message (`decode`); an array of maps is a batch
        (`pack_batch`: what a Net F/T bridge in buffered mode sends per datagram), oldest first.
        CodecError for anything else, or when any message of the batch is bad."""
        data = bytes(payload)
        if _array_len(data) < 0:
            return [cls.decode(data)]
        if cls._fast_many is not None:  # the whole batch in two C calls, as `decode` does one message
            try:
                cls._strict_many.decode(data)
                objs = cls._fast_many.decode(data)
            except (msgspec.ValidationError, msgspec.DecodeError):
                pass
            else:
                if objs:
                    for name in cls._list_fields:
                        for obj in objs:
                            object.__setattr__(obj, name, tuple(getattr(obj, name)))
                    return objs
        try:  # the items' bytes (msgspec.Raw: no decoding yet), each then checked as one message
            items = _RAW_ITEMS.decode(data)
        except (msgspec.ValidationError, msgspec.DecodeError) as exc:
            raise CodecError(f"{cls.__name__}: not a msgpack array: {exc}") from None
        if not items:
            raise CodecError(f"{cls.__name__}: an empty batch")
        return [cls.decode(r) for r in items]  # decode copies each item's bytes once

    @classmethod
    def decode_views(cls, payload: bytes | bytearray | memoryview) -> list[Any]:
        """`decode_many`'s check, the messages as read-only msgspec Structs with the same fields
        (the strict mirror, `_strict_struct`) instead of dataclasses: for a hot path that only reads
        fields (the compensator's intake), one C call per payload and no dataclass per message. What
        the mirror refuses goes through `decode_many`: its CodecError, or the dataclasses where the
        field checks accept what msgspec is stricter on."""
        if cls._strict_many is not None:
            data = bytes(payload)
            try:
                if _array_len(data) < 0:
                    return [cls._strict.decode(data)]
                views = cls._strict_many.decode(data)
            except (msgspec.ValidationError, msgspec.DecodeError):
                pass
            else:
                if views:
                    return views
        return cls.decode_many(payload)

    @classmethod
    def from_dict(cls: type[M], raw: Any) -> M:
        if type(raw) is not dict:
            raise CodecError(f"{cls.__name__}: expected a map, got {type(raw).__name__}")
        fields = cls._fields
        if len(raw) == len(fields):
            try:  # the hot path: every field present (unique keys, so none extra), each checked once
                return cls(*[check(raw[name]) for name, check in fields])
            except (KeyError, CodecError):
                pass
        # something is wrong: find the first problem and say which field
        for name, check in fields:
            if name not in raw:
                raise CodecError(f"{cls.__name__}: missing field {name!r}")
            try:
                check(raw[name])
            except CodecError as exc:
                raise CodecError(f"{cls.__name__}.{name}: {exc}") from None
        extra = sorted(set(raw) - {name for name, _ in fields}, key=repr)  # keys may be str and bytes
        raise CodecError(f"{cls.__name__}: unknown field(s) {extra}")

    def to_json_dict(self) -> dict[str, Any]:
        """The same fields as JSON-ready values (bytes become base64 text)."""
        return {name: _jsonable(getattr(self, name)) for name, _ in self._fields}

    def encode_json(self, *, checked: bool = False) -> bytes:
        """Compact JSON of the fields, in field order (bytes as base64, tuples as arrays), by
        msgspec in C; a non-finite number is refused (CodecError): JSON has none, and msgspec would
        write null, which Foxglove and the readers would take for data. `checked=True` skips that
        check for a message `decode` just made (it refuses non-finite numbers itself)."""
        if not checked or self._check_nested:  # decode does not look inside free-form maps
            self.check_finite()
        return _JSON_ENCODER.encode(self)

    def check_finite(self) -> None:
        """CodecError naming the first field holding NaN or ±inf (maps are searched too)."""
        for name in self._float_fields:
            v = getattr(self, name)
            if not _finite(v):
                raise CodecError(f"{type(self).__name__}.{name}: non-finite number")
        if self._check_nested:
            _check_finite({name: getattr(self, name) for name, _ in self._fields}, type(self).__name__)


# a type checker sees every @message class as the frozen dataclass it becomes (fields, constructor);
# `doc(...)` is a field specifier that gives no default, so every field stays required
@typing.dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field,))
def message(name: str) -> Callable[[type[M]], type[M]]:
    """Class decorator: make a frozen slotted dataclass, compile its field checks, register it."""

    def wrap(cls: type[M]) -> type[M]:
        dc = dataclasses.dataclass(frozen=True, slots=True)(cls)
        hints = typing.get_type_hints(dc)
        fields = dataclasses.fields(dc)  # type: ignore[arg-type]  # a dataclass since the line above
        dc._fields = tuple((f.name, _checker(hints[f.name])) for f in fields)
        dc._float_fields = tuple(f.name for f in fields if _is_floaty(hints[f.name]))
        dc._check_nested = any(typing.get_origin(hints[f.name]) is dict for f in fields)
        dc._list_fields = tuple(f.name for f in fields if typing.get_origin(hints[f.name]) is list)
        dc._int_fields = tuple(f.name for f in fields if hints[f.name] is int)
        if dc._check_nested:  # free-form maps: msgspec cannot check inside them, the slow path does
            dc._fast_decoder = dc._fast_many = dc._strict = dc._strict_many = None
        else:
            strict = _strict_struct(dc.__name__, [(f.name, hints[f.name]) for f in fields])
            many: Any = list  # list[cls] of a class made at run time (mypy takes dc and strict for variables)
            dc._fast_decoder, dc._fast_many = msgspec.msgpack.Decoder(dc), msgspec.msgpack.Decoder(many[dc])
            dc._strict, dc._strict_many = msgspec.msgpack.Decoder(strict), msgspec.msgpack.Decoder(many[strict])
        dc.SCHEMA_NAME = name
        if name in _REGISTRY and _REGISTRY[name].__qualname__ != dc.__qualname__:
            raise TypeError(f"message name {name!r} registered twice")
        _REGISTRY[name] = dc
        return dc

    return wrap


_WIRES: dict[str, type[msgspec.Struct]] = {}


def wire(cls: type[Message]) -> type[msgspec.Struct]:
    """A msgspec Struct with `cls`'s fields in its order: encoded (`encode_wire`) it gives the bytes
    of `cls(...).encode()`, and a list of them the bytes of `pack_batch` of their encodings, without
    building checked objects (tests/test_messages.py). The caller vouches for the types and that the
    floats are finite."""
    key = cls.__qualname__ + "@" + cls.__module__
    if key not in _WIRES:
        _WIRES[key] = msgspec.defstruct(f"{cls.__name__}Wire", [(name, Any) for name, _ in cls._fields])
    return _WIRES[key]


encode_wire = _ENCODER.encode  # a wire struct, or a list of them (one batch payload)


def packer(cls: type[Message]) -> Callable[..., bytes]:
    """`pack(*values)`: the bytes of `cls(*values).encode()` without building the checked object: one
    `wire` struct encoded (the bridge and the compensator use `wire` itself, to encode a batch once)."""
    w = wire(cls)
    return lambda *values: encode_wire(w(*values))


# --- field checks -------------------------------------------------------------------------------


INT_MIN, INT_MAX = -(2**63), 2**63 - 1  # every integer on the wire fits int64 (SQLite, numpy, MATLAB)


def _check_int(v: Any) -> int:
    if type(v) is not int:
        raise CodecError(f"expected integer, got {type(v).__name__}")
    if not INT_MIN <= v <= INT_MAX:
        raise CodecError(f"integer {v} does not fit in 64 bits")
    return v


def _check_float(v: Any) -> float:
    if type(v) is float:
        if not math.isfinite(v):
            raise CodecError("non-finite number")
        return v
    if type(v) is int:
        return float(v)
    raise CodecError(f"expected number, got {type(v).__name__}")


def _check_str(v: Any) -> str:
    if type(v) is not str:
        raise CodecError(f"expected string, got {type(v).__name__}")
    return v


def _check_bool(v: Any) -> bool:
    if type(v) is not bool:
        raise CodecError(f"expected boolean, got {type(v).__name__}")
    return v


def _check_bytes(v: Any) -> bytes:
    if type(v) is not bytes:
        raise CodecError(f"expected bytes, got {type(v).__name__}")
    return v


def _check_any_map(v: Any) -> dict[str, Any]:
    if not isinstance(v, dict) or not all(type(k) is str for k in v):
        raise CodecError("expected a map with string keys")
    return v


_SCALARS: dict[Any, Callable[[Any], Any]] = {
    int: _check_int,
    float: _check_float,
    str: _check_str,
    bool: _check_bool,
    bytes: _check_bytes,
}


def _checker(tp: Any) -> Callable[[Any], Any]:
    if tp in _SCALARS:
        return _SCALARS[tp]
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple and args and Ellipsis not in args:
        item = _SCALARS[args[0]]
        n = len(args)
        floats = args[0] is float

        def check_tuple(v: Any) -> tuple[Any, ...]:
            if not isinstance(v, (list, tuple)) or len(v) != n:
                raise CodecError(f"expected an array of {n}")
            if floats and all(type(x) is float for x in v) and math.isfinite(sum(v)):
                return tuple(v)  # the common case, without a call per element
            return tuple(item(x) for x in v)

        return check_tuple
    if origin is list:
        item = _SCALARS[args[0]]
        floats = args[0] is float

        def check_list(v: Any) -> tuple[Any, ...]:
            if not isinstance(v, (list, tuple)):
                raise CodecError("expected an array")
            if floats and all(type(x) is float for x in v) and math.isfinite(sum(v)):
                return tuple(v)
            return tuple(item(x) for x in v)

        return check_list
    if origin is dict and args[0] is str:
        if args[1] is Any:
            return _check_any_map
        value = _SCALARS[args[1]]

        def check_map(v: Any) -> dict[str, Any]:
            if not isinstance(v, dict):
                raise CodecError("expected a map")
            return {_check_str(k): value(x) for k, x in v.items()}

        return check_map
    raise TypeError(f"unsupported message field type {tp!r}")


# NaN fails both bounds, ±inf one: a finite float is what passes
_FINITE = typing.Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)]
_INT64 = typing.Annotated[int, msgspec.Meta(ge=INT_MIN, le=INT_MAX)]


def _strict_type(tp: Any) -> Any:
    if tp is float:
        return _FINITE
    if tp is int:
        return _INT64
    if tp in (str, bool, bytes):
        return tp
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple and args and Ellipsis not in args:
        return tuple[tuple(_strict_type(a) for a in args)]  # type: ignore[misc]  # built at run time
    if origin is list:  # decoded as a tuple, as the messages hold their arrays (frozen, hashable)
        return tuple[_strict_type(args[0]), ...]  # type: ignore[misc]
    raise TypeError(f"no strict msgspec type for message field type {tp!r}")


def _strict_struct(name: str, fields: list[tuple[str, Any]]) -> type[msgspec.Struct]:
    """A msgspec Struct mirroring a message's fields that refuses, in C, what the field checks
    refuse: an unknown or missing key, a wrong type, a non-finite float, an integer beyond int64
    (msgspec decoding the dataclass itself ignores unknown keys and lets NaN through). Decoding
    with it first is a check only; it is ~7x cheaper than checking the decoded objects in Python."""
    return msgspec.defstruct(f"{name}Strict", [(n, _strict_type(tp)) for n, tp in fields],
                             forbid_unknown_fields=True, frozen=True, gc=False)


def _is_floaty(tp: Any) -> bool:
    if tp is float:
        return True
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    return origin in (tuple, list) and bool(args) and args[0] is float


def _plain(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def _jsonable(v: Any) -> Any:
    if isinstance(v, bytes):
        return base64.b64encode(v).decode("ascii")
    if isinstance(v, tuple):
        return list(v)
    return v


def _check_finite(v: Any, where: str) -> None:
    if isinstance(v, float):
        if not math.isfinite(v):
            raise CodecError(f"{where}: non-finite number")
    elif isinstance(v, (list, tuple)):
        for x in v:
            _check_finite(x, where)
    elif isinstance(v, dict):
        for x in v.values():
            _check_finite(x, where)


# --- JSON Schema ----------------------------------------------------------------------------------

_JSON_TYPES = {int: "integer", float: "number", str: "string", bool: "boolean"}


def _field_schema(tp: Any) -> dict[str, Any]:
    if tp in _JSON_TYPES:
        return {"type": _JSON_TYPES[tp]}
    if tp is bytes:
        return {"type": "string", "contentEncoding": "base64"}
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        n = len(args)
        return {"type": "array", "items": _field_schema(args[0]), "minItems": n, "maxItems": n}
    if origin is list:
        return {"type": "array", "items": _field_schema(args[0])}
    if origin is dict:
        if args[1] is Any:
            return {"type": "object"}
        return {"type": "object", "additionalProperties": _field_schema(args[1])}
    raise TypeError(f"unsupported message field type {tp!r}")


def schema_for(cls: type[Message]) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a message type, as written to schemas/<name>.json."""
    hints = typing.get_type_hints(cls)
    props: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        s = _field_schema(hints[f.name])
        doc = f.metadata.get("doc")
        if doc:
            s = {"description": doc, **s}
        props[f.name] = s
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"fsd/{cls.SCHEMA_NAME}",
        "title": cls.SCHEMA_NAME,
        "description": (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else "",
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }


def decode_fields(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """A payload's fields as a plain map, before its class is known (CodecError when it is not a
    msgpack map with string keys)."""
    try:
        raw = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise CodecError(f"not msgpack: {exc}") from None
    if type(raw) is not dict:
        raise CodecError(f"expected a map, got {type(raw).__name__}")
    return raw


def all_message_types(registry: Registry | None = None) -> dict[str, type[Message]]:
    """Every message type: these and the services' (`registry.messages`; default: the installed
    registry's), by schema name."""
    if registry is None:
        from fsd_common.registry import installed

        registry = installed()
    out = {name: cls for name, cls in _REGISTRY.items() if cls.__module__ == __name__}
    for cls in registry.messages:
        out[cls.SCHEMA_NAME] = cls
    return dict(sorted(out.items()))


def doc(text: str) -> Any:
    """A dataclass field that carries a description into the JSON Schema (no default: required)."""
    return dataclasses.field(metadata={"doc": text})


# --- the core messages ----------------------------------------------------------------------------


@message("fsd.WrenchSample")
class WrenchSample(Message):
    """One Net F/T record, raw (no tare applied), in SI units, on <sensor>/measured_cf."""

    stamp: int = doc("host receive time (the kernel's, where it stamps datagrams), ns since the Unix epoch "
                     "(CLOCK_REALTIME)")
    seq: int = doc("the bridge's own counter, +1 per published record")
    rdt_seq: int = doc("the box's RDT sequence (restarts at 1 per start request)")
    ft_seq: int = doc("the box's 7000 Hz internal sample counter since power-up")
    status: int = doc("the box's status word (0 = healthy)")
    force: tuple[float, float, float] = doc("[fx, fy, fz] in N, sensor frame")
    torque: tuple[float, float, float] = doc("[tx, ty, tz] in N·m, sensor frame")
    frame: str = doc("name of the sensor frame")


@message("fsd.JointState")
class JointState(Message):
    """Robot joint state on robot/measured_js (CRTK measured_js); names include roll and tilt."""

    stamp: int = doc("acquisition time, ns since the Unix epoch")
    seq: int = doc("the bridge's own counter")
    name: list[str] = doc("joint names, e.g. x, y, z, roll, tilt")
    position: list[float] = doc("joint positions, m or rad")
    velocity: list[float] = doc("joint velocities, m/s or rad/s (may be empty)")
    enabled: bool = doc("actuators enabled")


@message("fsd.Health")
class Health(Message):
    """Service health on health/<service>/<name>, at 1 Hz and on every state change."""

    stamp: int = doc("ns since the Unix epoch")
    service: str = doc("service kind, e.g. netft-bridge")
    name: str = doc("instance name, e.g. drill")
    state: str = doc("ok | degraded | error")
    rate_hz: float = doc("measured output rate over the last second")
    counters: dict[str, int] = doc("monotonic counters, e.g. samples, lost, malformed; and the load figures of "
                                   "the last health period, unit in the name: cpu_permille, lag_n, lag_p50_us, "
                                   "lag_p99_us, lag_max_us, lag_late, stall_max_ms, and stalls since the start "
                                   "(fsd_common/load.py)")
    last_error: str = doc("the most recent problem, or empty")


@message("fsd.ClockReply")
class ClockReply(Message):
    """A host's realtime clock, for NTP-style offset measurement (clock/<service>/<name>)."""

    recv_ns: int = doc("host realtime when the query arrived")
    send_ns: int = doc("host realtime when the reply left")
    host: str = doc("host name")
    service: str = doc("service kind")
    name: str = doc("instance name")


@message("fsd.ControlRequest")
class ControlRequest(Message):
    """A request to a service's .../control queryable."""

    command: str = doc("what to do, e.g. start, stop, push")
    args: dict[str, Any] = doc("command arguments")
    data: bytes = doc("binary payload, e.g. a calibration artifact (may be empty)")


@message("fsd.ControlReply")
class ControlReply(Message):
    """The reply of a .../control queryable."""

    ok: bool = doc("true when the command was carried out")
    error: str = doc("why it was refused, or empty")
    result: dict[str, Any] = doc("command results")


@message("fsd.TrialEvent")
class TrialEvent(Message):
    """A trial event (start, stop, mark, rezero, ...) on trial/event and in the trial file."""

    stamp: int = doc("ns since the Unix epoch")
    session: str = doc("session name")
    trial: str = doc("trial id")
    label: str = doc("trial label, e.g. egg-point")
    event: str = doc("start | stop | mark | rezero | calibration | scenario")
    text: str = doc("free text (mark text, outcome, reason)")


@message("fsd.SimTruth")
class SimTruth(Message):
    """Ground truth of the rig simulator at the drill rate, joined to drill/measured_cf by rdt_seq."""

    stamp: int = doc("simulated acquisition time, ns since the Unix epoch")
    rdt_seq: int = doc("RDT sequence of the drill record this truth belongs to")
    ft_seq: int = doc("ft_sequence of the drill record this truth belongs to")
    tip_force: tuple[float, float, float] = doc("true force at the burr tip, drill sensor frame, N")
    tool_weight: tuple[float, float, float, float, float, float] = doc(
        "true tool-weight wrench on the drill sensor [N, N·m]"
    )
    leakage: tuple[float, float, float, float, float, float] = doc(
        "true hand-force leakage wrench on the drill sensor [N, N·m]"
    )
    hand_force: tuple[float, float, float, float, float, float] = doc(
        "true hand wrench on the sleeve, wrist sensor frame [N, N·m]"
    )
    contact: bool = doc("the burr touches the specimen")
    scenario: str = doc("running scenario")
    step: int = doc("scenario step counter")


@message("fsd.TipForce")
class TipForce(Message):
    """Compensated tip force on tip/measured_cf, one per drill sample."""

    stamp: int = doc("stamp of the drill sample, ns since the Unix epoch")
    seq: int = doc("seq of the drill sample")
    force: tuple[float, float, float] = doc("force at the tip, drill sensor frame, N")
    magnitude: float = doc("norm of force, N")
    wrench: tuple[float, float, float, float, float, float] = doc("compensated drill wrench [N, N·m]")
    tool_weight: tuple[float, float, float, float, float, float] = doc("removed tool weight [N, N·m]")
    hand_force: tuple[float, float, float, float, float, float] = doc("removed hand-force leakage [N, N·m]")
    calibration: str = doc("artifact id that produced this sample, empty when none")
    flags: list[str] = doc("stale, moving, extrapolated, no-calibration, overload, hand-outside-domain")
    latency_ns: int = doc("publish time minus drill stamp")


def tip_disagreement(magnitude: Any, force: Any, wrench: Any = None) -> str:
    """Why a TipForce's redundant fields disagree ("" when they agree or cannot be compared):
    `magnitude` must be |force|, and force_z the compensated wrench's f_z (the tip force's axial
    part is the sensor's: docs/compensator.md). A schema-valid tip of 1e6 N with a zero force is
    some peer's mistake, not a force: receivers count it malformed and drop it (issue 30)."""
    try:
        f = [float(x) for x in force]
        m = float(magnitude)
    except (TypeError, ValueError):
        return ""
    if len(f) != 3 or not all(map(math.isfinite, f + [m])):
        return ""
    norm = math.hypot(*f)
    if abs(m - norm) > 1e-6 * max(1.0, norm):
        return f"magnitude {m:g} N is not |force| {norm:g} N"
    if wrench is not None:
        try:
            fz = float(wrench[2])
        except (TypeError, ValueError, IndexError):
            return ""
        if math.isfinite(fz) and abs(fz - f[2]) > 1e-6 * max(1.0, abs(fz)):
            return f"force_z {f[2]:g} N is not the wrench's f_z {fz:g} N"
    return ""


@message("fsd.TipAlarm")
class TipAlarm(Message):
    """Periodic force-limit state on tip/alarm (>= 50 Hz; silence means failure)."""

    stamp: int = doc("ns since the Unix epoch")
    state: str = doc("ok | warn | limit | stale")
    magnitude: float = doc("latest tip force magnitude, N")
    warn_level: float = doc("warning level, N")
    limit_level: float = doc("limit level, N")
    flags: list[str] = doc("flags of the latest tip sample")
