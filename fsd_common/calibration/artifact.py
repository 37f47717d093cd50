"""The `.fsdcal` calibration artifact: one file with every model the compensator needs.

Layout (all integers little-endian)::

    magic    7 bytes   b"FSDCAL\\n"
    version  u16       FORMAT_VERSION
    length   u64       length of the body in bytes
    digest   32 bytes  sha256(version bytes + body)
    body     u32 manifest length, manifest (UTF-8 JSON), then the array blob

The manifest (JSON, sorted keys) describes the calibration and names every array it uses; each array
entry gives dtype (one of <f8, <f4, <i4, <i8), shape, offset and nbytes inside the blob. Loading
never executes code (no pickle, no joblib): it parses bytes, checks the digest, the JSON structure,
every array's bounds and finiteness, builds the numpy evaluators (which check shapes and tree
structure) and evaluates every model once. A malformed, truncated, wrong-version or tampered file
raises `CalibrationError` naming the reason. The id is the first 16 hex digits of the digest, so
any change of content gives a new id. (The digest detects corruption and edits that did not also
recompute it; it is not a signature.)

Manifest keys::

    format "fsdcal", version, created (ISO 8601 UTC), created_ns, sensors {name: {serial, product}},
    source_trials [ids], tip_offset_m, burr_radius_m (optional, default 0: the tip force's lever arm
    is tip_offset_m - burr_radius_m, the burr's centre), tool_weight {sensor: model}, hand_force (null | {...}),
    registration (null | array name of a 3x3 phantom->drill rotation), reports {...}, derived_from,
    pose_latency_s (optional, default 0: how late the robot's pose reaches the PC, estimated on the
    tool-weight sweeps; the compensator pairs poses on stamp minus it)

    A tool-weight model may carry inertia_scale (optional, default 1, in (0, 3]): the tool's inertial
    mass over the static fit's, identified on the sweeps' moving samples; the d'Alembert load is the
    rigid-body model's times it. And inertia_com (optional, [x, y, z] m, default the static fit's c):
    the rigid tool's own centre of mass, apart from the cable that hangs from it (the static fit's
    c is the centre of everything the sensor carries, the cable's pull included).

Model entries (values that are strings are array names)::

    tool weight, bernstein: {kind, degree, coef ((n+1)^2, 6), lo [r, t], hi [r, t],
                             axis_degrees [6], physics {A, c, bias}}
    tool weight, physics:   {kind, lo, hi, physics {A, c, bias}}
    hand force: {variant, orientation_features, features [names], drill_to_wrist (6x6 array),
                 model {kind linear|mlp|forest, ...; mlp: weights, biases, activation, x_mean,
                 x_scale, y_mean, y_scale, optional linear_W, linear_b (a linear part added to
                 the output, in standardised units)}, fallback {kind linear, W, b},
                 domain {lo, hi, mean, precision, threshold, optional halfspace_A (K, F),
                 halfspace_c (K,): inside also needs A x <= c (artifacts without them: the box
                 and the distance alone)}}
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import struct
import time
from collections.abc import Generator, Mapping
from datetime import UTC, datetime
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from fsd_common.calibration.fused import FusedBatch
from fsd_common.calibration.runtime import (
    BernsteinEval,
    Domain,
    ForestEval,
    LinearEval,
    MLPEval,
    PhysicsEval,
    ToolWeightEval,
)
from fsd_common.errors import CalibrationError
from fsd_common.files import write_atomic
from fsd_common.rig import (
    CONVENTIONS,
    DEFAULT_CONVENTION,
    check_burr_radius,
    lever_arm_m,
    rotation_in_world,
    world_to_ee,
)
from fsd_common.steps import drive

MAGIC = b"FSDCAL\n"
FORMAT_VERSION = 1
# a pose later than this is not latency but a broken link (the compensator marks it stale at 50 ms)
POSE_LATENCY_MAX_S = 0.2
INERTIA_SCALE_MAX = 3.0  # inertial over static mass: above this the file is not a tool we know
INERTIA_COM_MAX_M = 0.5  # the rigid tool's centre of mass further than this from the sensor: not a drill
SUFFIX = ".fsdcal"
HAND_VARIANTS = ("wrist-change", "wrist-minus-drill")
_HEAD = struct.Struct("<7sHQ32s")
_DTYPES = MappingProxyType({"<f8": np.float64, "<f4": np.float32, "<i4": np.int32, "<i8": np.int64})
MAX_BYTES = 512 * 1024 * 1024  # larger files are refused unread


# --- encoding ---------------------------------------------------------------------------------------


def encode(meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> bytes:
    """Bytes of an artifact from a manifest (without the `arrays` table) and named arrays.

    Does not validate the content; `load_artifact(encode(...))` does (and `build_artifact` calls it).
    """
    blob = bytearray()
    table: dict[str, dict[str, Any]] = {}
    for name in sorted(arrays):
        a = np.asarray(arrays[name])
        if a.dtype.kind == "f":
            a = a.astype("<f4" if a.dtype == np.float32 else "<f8")
        elif a.dtype.kind in "iu":
            a = a.astype("<i4" if a.dtype.itemsize <= 4 else "<i8")
        else:
            raise CalibrationError(f"array {name!r}: unsupported dtype {a.dtype}")
        data = np.ascontiguousarray(a).tobytes()
        blob += b"\0" * (-len(blob) % 8)
        table[name] = {"dtype": a.dtype.str, "shape": list(a.shape), "offset": len(blob), "nbytes": len(data)}
        blob += data
    manifest = dict(meta)
    manifest["arrays"] = table
    try:
        text = json.dumps(manifest, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"manifest not JSON-serialisable: {exc}") from None
    body = struct.pack("<I", len(text)) + text + bytes(blob)
    version = struct.pack("<H", FORMAT_VERSION)
    digest = hashlib.sha256(version + body).digest()
    return _HEAD.pack(MAGIC, FORMAT_VERSION, len(body), digest) + body


def _decode(raw: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray], str]:
    return drive(_decode_steps(raw))


def _decode_steps(raw: bytes) -> Generator[None, None, tuple[dict[str, Any], dict[str, np.ndarray], str]]:
    """_decode with a yield after the manifest and after every 8 arrays (`load_steps`)."""
    if len(raw) < _HEAD.size:
        raise CalibrationError(f"truncated: {len(raw)} bytes, shorter than the {_HEAD.size}-byte header")
    magic, version, length, digest = _HEAD.unpack_from(raw)
    if magic != MAGIC:
        raise CalibrationError("not an fsd calibration artifact (bad magic)")
    if version != FORMAT_VERSION:
        raise CalibrationError(f"unsupported format version {version} (this fsd reads version {FORMAT_VERSION})")
    body = raw[_HEAD.size:]
    if len(body) < length:
        raise CalibrationError(f"truncated: body has {len(body)} of {length} bytes")
    if len(body) > length:
        raise CalibrationError(f"malformed: {len(body) - length} trailing bytes after the body")
    actual = hashlib.sha256(struct.pack("<H", version) + body).digest()
    if actual != digest:
        raise CalibrationError("tampered or corrupted: content hash does not match")
    if len(body) < 4:
        raise CalibrationError("malformed: no manifest")
    (mlen,) = struct.unpack_from("<I", body)
    if 4 + mlen > len(body):
        raise CalibrationError("malformed: manifest length beyond the body")
    text = body[4:4 + mlen]
    depth = _nesting(text)
    if depth > MAX_NESTING:  # before parsing: json.loads would recurse once per level
        raise CalibrationError(f"malformed manifest: nested {depth} levels deep (at most {MAX_NESTING})")
    try:
        manifest = json.loads(text.decode("utf-8"), parse_constant=_no_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError, RecursionError) as exc:
        raise CalibrationError(f"malformed manifest: {exc}") from None
    if not isinstance(manifest, dict):
        raise CalibrationError("malformed manifest: not a JSON object")
    blob = body[4 + mlen:]
    table = manifest.pop("arrays", None)
    if not isinstance(table, dict):
        raise CalibrationError("malformed manifest: no arrays table")
    arrays = {}
    for i, (name, spec) in enumerate(table.items()):
        if i % 8 == 0:
            yield
        arrays[name] = _array(name, spec, blob)
    return manifest, arrays, digest.hex()[:16]


MAX_NESTING = 32  # a manifest is a few levels deep; anything deeper is not one of ours


_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"')
_BRACKETS = re.compile(rb"[\[\]{}]")


def _nesting(text: bytes) -> int:
    """The deepest bracket nesting of JSON text, counted without parsing (strings removed first)."""
    depth = deepest = 0
    for b in _BRACKETS.findall(_JSON_STRING.sub(b"", text)):
        if b in (b"[", b"{"):
            depth += 1
            deepest = max(deepest, depth)
        else:
            depth -= 1
    return deepest


def _no_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name} in manifest")


def _array(name: str, spec: Any, blob: bytes) -> np.ndarray:
    if not isinstance(spec, dict):
        raise CalibrationError(f"array {name!r}: entry is not an object")
    dtype, shape, offset, nbytes = (spec.get(k) for k in ("dtype", "shape", "offset", "nbytes"))
    if dtype not in _DTYPES:
        raise CalibrationError(f"array {name!r}: dtype {dtype!r} not allowed")
    if not (isinstance(shape, list) and all(type(s) is int and s >= 0 for s in shape) and len(shape) <= 4):
        raise CalibrationError(f"array {name!r}: bad shape {shape!r}")
    if type(offset) is not int or type(nbytes) is not int or offset < 0 or nbytes < 0:
        raise CalibrationError(f"array {name!r}: bad offset/nbytes")
    itemsize = np.dtype(dtype).itemsize
    if math.prod(shape) * itemsize != nbytes:
        raise CalibrationError(f"array {name!r}: {nbytes} bytes do not match shape {shape} of {dtype}")
    if offset + nbytes > len(blob):
        raise CalibrationError(f"array {name!r}: extends beyond the end of the data")
    a = np.frombuffer(blob, dtype=dtype, count=math.prod(shape), offset=offset).reshape(shape)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise CalibrationError(f"array {name!r}: non-finite values")
    return a.astype(_DTYPES[str(dtype)])  # native-endian copy, detached from the file bytes


# --- manifest checks --------------------------------------------------------------------------------


def _get(d: Any, key: str, types: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise CalibrationError(f"malformed manifest: {where}.{key} missing")
    v = d[key]
    if isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise CalibrationError(f"malformed manifest: {where}.{key} has the wrong type")
    if not isinstance(v, types):
        raise CalibrationError(f"malformed manifest: {where}.{key} has the wrong type")
    return v


def _num(d: Any, key: str, where: str) -> float:
    v = _get(d, key, (int, float), where)
    if not math.isfinite(v):
        raise CalibrationError(f"malformed manifest: {where}.{key} not finite")
    return float(v)


def _pair(d: Any, key: str, where: str) -> list[float]:
    v = _get(d, key, list, where)
    if len(v) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                              for x in v):
        raise CalibrationError(f"malformed manifest: {where}.{key} must be two finite numbers")
    return [float(x) for x in v]


def _arr(arrays: Mapping[str, np.ndarray], d: Any, key: str, where: str) -> np.ndarray:
    name = _get(d, key, str, where)
    if name not in arrays:
        raise CalibrationError(f"malformed manifest: {where}.{key} names array {name!r} that is not in the file")
    return arrays[name]


def _physics(arrays: Mapping[str, np.ndarray], spec: Any, where: str) -> PhysicsEval:
    convention = spec.get("convention", DEFAULT_CONVENTION)  # artifacts before it was stored: roll-tilt
    if convention not in CONVENTIONS:
        raise CalibrationError(f"malformed manifest: {where}.convention {convention!r} is not one of "
                               f"{', '.join(CONVENTIONS)}")
    return PhysicsEval(_arr(arrays, spec, "A", where), _arr(arrays, spec, "c", where),
                       _arr(arrays, spec, "bias", where), convention)


def _tool_weight(arrays: Mapping[str, np.ndarray], spec: Any, where: str) -> ToolWeightEval:
    kind = _get(spec, "kind", str, where)
    lo, hi = _pair(spec, "lo", where), _pair(spec, "hi", where)
    phys = _physics(arrays, _get(spec, "physics", dict, where), where + ".physics")
    if kind == "physics":
        return ToolWeightEval(phys, lo, hi)
    if kind == "bernstein":
        degree = _get(spec, "degree", int, where)
        return ToolWeightEval(BernsteinEval(_arr(arrays, spec, "coef", where), degree, lo, hi, phys), lo, hi)
    raise CalibrationError(f"malformed manifest: {where}.kind {kind!r} unknown")


def _inertia_com(spec: Any, where: str, static: np.ndarray) -> np.ndarray:
    """The rigid tool's own centre of mass (tool_weight.<sensor>.inertia_com, optional): what the
    robot accelerates, apart from what hangs from the tool; without it the static fit's (cable's
    pull included), as before it was identified."""
    if "inertia_com" not in spec:
        return static
    v = spec["inertia_com"]
    if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                        and math.isfinite(x) for x in v)):
        raise CalibrationError(f"malformed manifest: {where}.inertia_com must be three finite numbers (m)")
    c = np.asarray(v, dtype=np.float64)
    if float(np.linalg.norm(c)) > INERTIA_COM_MAX_M:
        raise CalibrationError(f"malformed manifest: {where}.inertia_com {v} is more than {INERTIA_COM_MAX_M} m "
                               "from the sensor")
    return c


def _inertial_matrix(m: PhysicsEval, spec: Any, where: str) -> list[list[float]]:
    """[sA; [c]x sA] (6, 3): the rigid tool's d'Alembert load per unit of -Rᵀa, with its inertial mass
    (static mass times inertia_scale) and its own centre of mass (inertia_com, else the static fit's)."""
    A = m.A * _inertia_scale(spec, where)
    cx, cy, cz = _inertia_com(spec, where, m.c).tolist()
    skew = np.array([[0.0, -cz, cy], [cz, 0.0, -cx], [-cy, cx, 0.0]])
    return np.vstack([A, skew @ A]).tolist()


def _inertia_scale(spec: Any, where: str) -> float:
    if "inertia_scale" not in spec:
        return 1.0  # written before the scale was identified: the static mass
    v = _num(spec, "inertia_scale", where)
    if not 0.0 < v <= INERTIA_SCALE_MAX:
        raise CalibrationError(f"malformed manifest: {where}.inertia_scale {v} not in (0, {INERTIA_SCALE_MAX}]")
    return v


def _regressor(arrays: Mapping[str, np.ndarray], spec: Any, where: str,
               n_features: int) -> LinearEval | MLPEval | ForestEval:
    kind = _get(spec, "kind", str, where)
    if kind == "linear":
        squares = None
        if "squares_frame" in spec or "squares_W" in spec:  # the stiffening model
            squares = (_arr(arrays, spec, "squares_frame", where), _arr(arrays, spec, "squares_W", where))
        m: LinearEval | MLPEval | ForestEval = LinearEval(_arr(arrays, spec, "W", where), _arr(arrays, spec, "b", where),
                                                          squares)
    elif kind == "mlp":
        names_w = _get(spec, "weights", list, where)
        names_b = _get(spec, "biases", list, where)
        lookup = {"w": names_w, "b": names_b}
        layers = {}
        for key, names in lookup.items():
            for n in names:
                if not isinstance(n, str) or n not in arrays:
                    raise CalibrationError(f"malformed manifest: {where}.{key} names a missing array")
            layers[key] = [arrays[n] for n in names]
        linear = None
        if "linear_W" in spec or "linear_b" in spec:
            linear = (_arr(arrays, spec, "linear_W", where), _arr(arrays, spec, "linear_b", where))
        m = MLPEval(layers["w"], layers["b"], _get(spec, "activation", str, where),
                    _arr(arrays, spec, "x_mean", where), _arr(arrays, spec, "x_scale", where),
                    _arr(arrays, spec, "y_mean", where), _arr(arrays, spec, "y_scale", where), linear=linear)
    elif kind == "forest":
        m = ForestEval(*(_arr(arrays, spec, k, where) for k in  # type: ignore[misc, arg-type]  # eight arrays
                         ("feature", "threshold", "left", "right", "value", "roots", "y_mean", "y_scale")),
                       n_features=n_features)
    else:
        raise CalibrationError(f"malformed manifest: {where}.kind {kind!r} unknown")
    if m.n_features != n_features:
        raise CalibrationError(f"malformed manifest: {where} takes {m.n_features} features, expected {n_features}")
    return m


# --- the artifact -----------------------------------------------------------------------------------


class HandForceEval:
    """Features from the wrist (and drill) wrench, selected model inside its domain, linear outside."""

    def __init__(self, variant: str, orientation: bool, features: list[str], adjoint: np.ndarray,
                 model: LinearEval | MLPEval | ForestEval, fallback: LinearEval, domain: Domain,
                 wrist: ToolWeightEval) -> None:
        self.variant = variant
        self.orientation = orientation
        self.features = features
        self.adjoint = adjoint
        self.model = model
        self.fallback = fallback
        self.domain = domain
        self.wrist = wrist
        self._wrist_fn = wrist.fn
        self._minus = variant == "wrist-minus-drill"
        # the per-sample path: the model gated by its domain (fused with its first layer for an MLP)
        self._gated = (model.gated(domain) if isinstance(model, MLPEval) else None) or self._gate

    def features_of(self, wrist: np.ndarray, drill_minus_tool: np.ndarray, roll: float,
                    tilt: float) -> tuple[np.ndarray, bool]:
        base, outside = self.wrist(roll, tilt)
        x = np.asarray(wrist, dtype=np.float64) - base
        if self._minus:
            x = x - self.adjoint @ np.asarray(drill_minus_tool, dtype=np.float64)
        if self.orientation:
            x = np.concatenate([x, (roll, tilt)])
        return x, outside

    def __call__(self, wrist: Any, drill_minus_tool: Any, roll: float, tilt: float) -> tuple[np.ndarray, bool]:
        # the per-sample path (the compensator's): as few numpy calls as possible
        base, outside = self._wrist_fn(roll, tilt)
        x6 = np.subtract(wrist, base)
        if self._minus:
            x6 -= self.adjoint @ np.asarray(drill_minus_tool, dtype=np.float64)
        if self.orientation:
            x = np.empty(8)
            x[:6] = x6
            x[6] = roll
            x[7] = tilt
        else:
            x = x6
        if not outside:
            y = self._gated(x)
            if y is not None:
                return y, False
        return self.fallback(x), True

    def _gate(self, x: np.ndarray) -> np.ndarray | None:
        return self.model(x) if self.domain.contains(x) else None

    def features_many(self, wrist: np.ndarray, drill_minus_tool: np.ndarray, roll: np.ndarray,
                      tilt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        base, outside = self.wrist.predict(roll, tilt)
        X = np.asarray(wrist, dtype=np.float64) - base
        if self._minus:
            X = X - np.asarray(drill_minus_tool, dtype=np.float64) @ self.adjoint.T
        if self.orientation:
            X = np.column_stack([X, np.ravel(roll), np.ravel(tilt)])
        return X, outside

    def predict(self, wrist: np.ndarray, drill_minus_tool: np.ndarray, roll: np.ndarray,
                tilt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Batch form: (N, 6) leakage and (N,) extrapolated flags."""
        X, outside = self.features_many(wrist, drill_minus_tool, roll, tilt)
        inside = self.domain.contains_many(X) & ~outside
        if inside.all():  # the usual batch: the model everywhere, no fallback to evaluate
            return self.model.predict(X), ~inside
        y = self.fallback.predict(X)
        if inside.any():
            y[inside] = self.model.predict(X[inside])
        return y, ~inside


class Artifact:
    """A loaded, fully validated calibration. Build one with `load_artifact` or `build_artifact`."""

    def __init__(self, raw: bytes, meta: dict[str, Any], arrays: dict[str, np.ndarray], art_id: str) -> None:
        drive(self._build(raw, meta, arrays, art_id))

    def _build(self, raw: bytes, meta: dict[str, Any], arrays: dict[str, np.ndarray],
               art_id: str) -> Generator[None, None, None]:
        """__init__ in slices of a few hundred µs, with a yield after each (`load_steps`)."""
        self.raw = raw
        self.id = art_id
        self._meta = meta
        self._arrays = arrays
        where = "manifest"
        if _get(meta, "format", str, where) != "fsdcal":
            raise CalibrationError("malformed manifest: format is not 'fsdcal'")
        if _get(meta, "version", int, where) != FORMAT_VERSION:
            raise CalibrationError("malformed manifest: version differs from the header's")
        self.created: str = _get(meta, "created", str, where)
        self.created_ns: int = _get(meta, "created_ns", int, where)
        self.sensors: dict[str, Any] = _get(meta, "sensors", dict, where)
        self.source_trials: list[Any] = _get(meta, "source_trials", list, where)
        self.tip_offset_m: float = _num(meta, "tip_offset_m", where)
        if not 0.0 < self.tip_offset_m < 2.0:
            raise CalibrationError(f"malformed manifest: tip_offset_m {self.tip_offset_m} not in (0, 2) m")
        # the burr's radius (optional, default 0: written before it existed, the lever arm to the tip)
        self.burr_radius_m: float = _num(meta, "burr_radius_m", where) if "burr_radius_m" in meta else 0.0
        bad = check_burr_radius(self.burr_radius_m)
        if bad is None and not self.burr_radius_m < self.tip_offset_m:
            bad = f"must be below tip_offset_m {self.tip_offset_m}"
        if bad is not None:
            raise CalibrationError(f"malformed manifest: burr_radius_m {bad}")
        # the tip force's lever arm: the burr's centre (a contact force normal to the sphere passes through it)
        self.lever_arm_m: float = lever_arm_m(self.tip_offset_m, self.burr_radius_m)
        self.reports: dict[str, Any] = _get(meta, "reports", dict, where)
        self.pose_latency_s: float = _num(meta, "pose_latency_s", where) if "pose_latency_s" in meta else 0.0
        if not -POSE_LATENCY_MAX_S <= self.pose_latency_s <= POSE_LATENCY_MAX_S:
            raise CalibrationError(f"malformed manifest: pose_latency_s {self.pose_latency_s} s not within "
                                   f"±{POSE_LATENCY_MAX_S} s")
        tw = _get(meta, "tool_weight", dict, where)
        self._tool: dict[str, ToolWeightEval] = {}
        try:
            for sensor, spec in tw.items():
                yield
                self._tool[sensor] = _tool_weight(arrays, spec, f"tool_weight.{sensor}")
            yield
            self._hand = self._hand_force(meta.get("hand_force"))
            reg = meta.get("registration")
            self.registration: np.ndarray | None = None
            if reg is not None:
                R = _arr(arrays, meta, "registration", where).astype(np.float64)
                if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                    raise CalibrationError("malformed manifest: registration is not a 3x3 rotation")
                self.registration = R
            self._tool_fn = {s: m.fn for s, m in self._tool.items()}
            # the rigid-body part of each tool-weight model, for the inertial load: [A; [c]x A] (6, 3)
            # times the inertial/static mass identified on the sweeps (tool_weight.<sensor>.inertia_scale)
            self._inertia = {s: (_inertial_matrix(m.physics_eval, tw[s], f"tool_weight.{s}"),
                                 m.physics_eval.convention)
                             for s, m in self._tool.items() if m.physics_eval is not None}
            # the compensator's usual batch in a few numpy calls (None where the models are not covered)
            self._fused = {s: FusedBatch.of(self, s) for s in self._tool}
            yield
            self._self_test()
        except ValueError as exc:
            raise CalibrationError(f"malformed model: {exc}") from None

    def _hand_force(self, spec: Any) -> HandForceEval | None:
        if spec is None:
            return None
        where = "hand_force"
        variant = _get(spec, "variant", str, where)
        if variant not in HAND_VARIANTS:
            raise CalibrationError(f"malformed manifest: hand_force.variant {variant!r} not one of {HAND_VARIANTS}")
        if "wrist" not in self._tool:
            raise CalibrationError("malformed manifest: hand_force needs the wrist tool-weight baseline")
        orientation = _get(spec, "orientation_features", bool, where)
        features = _get(spec, "features", list, where)
        n = 8 if orientation else 6
        if len(features) != n or not all(isinstance(f, str) for f in features):
            raise CalibrationError(f"malformed manifest: hand_force.features must name {n} features")
        adjoint = _arr(self._arrays, spec, "drill_to_wrist", where).astype(np.float64)
        if adjoint.shape != (6, 6):
            raise CalibrationError("malformed manifest: hand_force.drill_to_wrist must be 6x6")
        model = _regressor(self._arrays, _get(spec, "model", dict, where), where + ".model", n)
        fallback = _regressor(self._arrays, _get(spec, "fallback", dict, where), where + ".fallback", n)
        if not isinstance(fallback, LinearEval) or fallback.squares is not None:
            # outside the domain only a linear map extrapolates benignly
            raise CalibrationError("malformed manifest: hand_force.fallback must be linear (without squares)")
        dspec = _get(spec, "domain", dict, where)
        halfspaces = None  # an artifact written before the hull's half-spaces: box and distance alone
        if "halfspace_A" in dspec or "halfspace_c" in dspec:
            halfspaces = (_arr(self._arrays, dspec, "halfspace_A", where + ".domain"),
                          _arr(self._arrays, dspec, "halfspace_c", where + ".domain"))
        domain = Domain(*(_arr(self._arrays, dspec, k, where + ".domain") for k in ("lo", "hi", "mean", "precision")),  # type: ignore[misc, arg-type]  # four arrays
                        threshold=_num(dspec, "threshold", where + ".domain"), halfspaces=halfspaces)
        if domain.n_features != n:
            raise CalibrationError("malformed manifest: hand_force.domain has the wrong number of features")
        return HandForceEval(variant, orientation, features, adjoint, model, fallback, domain, self._tool["wrist"])

    def _self_test(self) -> None:
        for sensor, m in self._tool.items():
            mid = (m.lo + m.hi) / 2
            y, _ = m(float(mid[0]), float(mid[1]))
            if y.shape != (6,) or not np.isfinite(y).all():
                raise CalibrationError(f"malformed model: tool_weight.{sensor} does not evaluate")
        if self._hand is not None:
            mid = (self._tool["wrist"].lo + self._tool["wrist"].hi) / 2
            y, _ = self._hand(np.zeros(6), np.zeros(6), float(mid[0]), float(mid[1]))
            if y.shape != (6,) or not np.isfinite(y).all():
                raise CalibrationError("malformed model: hand_force does not evaluate")

    # --- the compensator's API -------------------------------------------------------------------

    def has_tool_weight(self, sensor: str) -> bool:
        return sensor in self._tool

    def tool_weight(self, sensor: str, roll: float, tilt: float) -> tuple[np.ndarray, bool]:
        """(6,) wrench [N, N·m] the sensor reads at (roll, tilt) with no hand and no contact, and
        whether the pose is outside the calibrated range (then the value is extrapolated)."""
        try:
            fn = self._tool_fn[sensor]
        except KeyError:
            raise CalibrationError(f"artifact {self.id} has no tool-weight model for sensor {sensor!r}") from None
        return fn(float(roll), float(tilt))

    def inertial_load(self, sensor: str, roll: float, tilt: float,
                      acc: tuple[float, float, float]) -> tuple[float, float, float, float, float, float] | None:
        """The d'Alembert wrench the tool puts on the sensor when the end effector accelerates by
        `acc` (world axes, m/s²): the rigid-body tool-weight model with gravity g replaced by -a
        (the tool feels g - a), i.e. -[A; [c]x A]·Rᵀa, so it carries the identified mass and centre
        of mass (cables included). None when the model has no rigid-body part."""
        spec = self._inertia.get(sensor)
        if spec is None:
            return None
        M, convention = spec
        x, y, z = world_to_ee(roll, tilt, acc, convention)
        w = [-(r[0] * x + r[1] * y + r[2] * z) for r in M]
        return (w[0], w[1], w[2], w[3], w[4], w[5])

    def inertial_load_many(self, sensor: str, roll: np.ndarray, tilt: np.ndarray, acc: np.ndarray) -> np.ndarray | None:
        """Batch form of `inertial_load`: (N, 6)."""
        spec = self._inertia.get(sensor)
        if spec is None:
            return None
        M, convention = spec
        R = rotation_in_world(roll, tilt, convention)
        a_ee = np.einsum("nji,nj->ni", R, np.asarray(acc, dtype=np.float64).reshape(-1, 3))
        return -(a_ee @ np.asarray(M).T)

    def tool_weight_many(self, sensor: str, roll: np.ndarray, tilt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Batch form of `tool_weight`: (N, 6) and (N,) flags."""
        if sensor not in self._tool:
            raise CalibrationError(f"artifact {self.id} has no tool-weight model for sensor {sensor!r}")
        return self._tool[sensor].predict(roll, tilt)

    @property
    def has_hand_force(self) -> bool:
        return self._hand is not None

    @property
    def hand_variant(self) -> str:
        return self._hand.variant if self._hand is not None else ""

    def hand_force(self, wrist: np.ndarray, drill_minus_tool: np.ndarray, roll: float,
                   tilt: float) -> tuple[np.ndarray, bool]:
        """Predicted hand-force leakage (6,) on the drill sensor, and True when the input is outside
        the model's training domain (or the wrist baseline is extrapolated): then the stored linear
        fallback produced it."""
        if self._hand is None:
            raise CalibrationError(f"artifact {self.id} has no hand-force model")
        return self._hand(wrist, drill_minus_tool, float(roll), float(tilt))

    def hand_force_many(self, wrist: np.ndarray, drill_minus_tool: np.ndarray, roll: np.ndarray,
                        tilt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._hand is None:
            raise CalibrationError(f"artifact {self.id} has no hand-force model")
        return self._hand.predict(wrist, drill_minus_tool, roll, tilt)

    @property
    def hand(self) -> HandForceEval | None:
        return self._hand

    def fused(self, sensor: str) -> FusedBatch | None:
        """The fused batch path of this artifact's models for `sensor` (None: not covered;
        fsd_common.calibration.fused)."""
        return self._fused.get(sensor)

    def tool_range(self, sensor: str) -> tuple[np.ndarray, np.ndarray]:
        m = self._tool[sensor]
        return m.lo.copy(), m.hi.copy()

    @property
    def meta(self) -> dict[str, Any]:
        """A copy of the manifest (without the arrays table)."""
        return json.loads(json.dumps(self._meta))

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._arrays.items()}

    def info(self) -> dict[str, Any]:
        """Summary for `fsd calibrate show` and status replies."""
        tw = {s: {"kind": spec.get("kind"), "degree": spec.get("degree"), "lo": spec.get("lo"), "hi": spec.get("hi")}
              for s, spec in self._meta["tool_weight"].items()}
        hf = None
        if self._hand is not None:
            hf = {"variant": self._hand.variant, "model": self._hand.model.kind,
                  "orientation_features": self._hand.orientation, "fallback": "linear"}
        return {
            "id": self.id, "format_version": FORMAT_VERSION, "created": self.created,
            "sensors": self.sensors, "source_trials": self.source_trials, "tip_offset_m": self.tip_offset_m,
            "burr_radius_m": self.burr_radius_m, "lever_arm_m": self.lever_arm_m,
            "pose_latency_s": self.pose_latency_s,
            "models": {"tool_weight": tw, "hand_force": hf},
            "registration": None if self.registration is None else self.registration.tolist(),
            "derived_from": self._meta.get("derived_from"), "bytes": len(self.raw),
            "reports": _report_summary(self.reports),
        }

    def replace(self, *, registration: np.ndarray | None = None, reports: Mapping[str, Any] | None = None,
                **meta: Any) -> Artifact:
        """A new artifact (new id) with a registration and/or merged reports or manifest fields;
        records this artifact's id in `derived_from`."""
        m = self.meta
        arrays = dict(self._arrays)
        if registration is not None:
            arrays["registration"] = np.asarray(registration, dtype=np.float64)
            m["registration"] = "registration"
        if reports:
            m["reports"] = {**m["reports"], **json.loads(json.dumps(dict(reports)))}
        m.update(meta)
        m["derived_from"] = self.id
        return build_artifact(m, arrays)


def _report_summary(reports: dict[str, Any]) -> dict[str, Any]:
    """The headline figures of the fit reports (the full reports: `Artifact.reports`)."""
    out: dict[str, Any] = {}
    tw = reports.get("tool_weight")
    if isinstance(tw, dict):
        for sensor, r in tw.items():
            if isinstance(r, dict) and "physics" in r and "bernstein" in r:
                out[f"tool_weight.{sensor}"] = {
                    "heldout_rmse_bernstein": r["bernstein"].get("heldout", {}).get("rmse"),
                    "heldout_rmse_physics": r["physics"].get("heldout", {}).get("rmse"),
                    "mass_kg": r["physics"].get("mass_kg"), "trials": r.get("trials"),
                }
    hf = reports.get("hand_force")
    if isinstance(hf, dict) and "selected" in hf:
        sel = hf["selected"]
        row = hf.get("table1", {}).get(sel.get("variant"), {}).get(sel.get("model"), {})
        out["hand_force"] = {"selected": sel, "criterion": hf.get("criterion", {}).get("axes"),
                             "heldout_improvement_pct": row.get("deployed_improvement_pct"),
                             "heldout_trials": hf.get("heldout_trials")}
    for k, v in reports.items():
        if k not in ("tool_weight", "hand_force") and isinstance(v, (str, int, float)):
            out[k] = v
    return out


def build_artifact(meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> Artifact:
    """Encode and fully validate; fills format, version, created/created_ns when missing."""
    m = dict(meta)
    m.setdefault("format", "fsdcal")
    m.setdefault("version", FORMAT_VERSION)
    if "created_ns" not in m:
        m["created_ns"] = time.time_ns()
    m.setdefault("created", datetime.fromtimestamp(m["created_ns"] / 1e9, UTC).isoformat(timespec="seconds"))
    m.setdefault("sensors", {})
    m.setdefault("source_trials", [])
    m.setdefault("reports", {})
    m.setdefault("hand_force", None)
    m.setdefault("registration", None)
    m.setdefault("derived_from", None)
    return load_artifact(encode(m, arrays))


def load_artifact(source: bytes | bytearray | memoryview | str | os.PathLike[str]) -> Artifact:
    """Load and fully validate an artifact from its bytes or a path; raises CalibrationError."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        raw = bytes(source)
    else:
        path = Path(source)
        try:
            size = path.stat().st_size
            if size > MAX_BYTES:
                raise CalibrationError(f"{path}: {size} bytes is too large for a calibration artifact")
            raw = path.read_bytes()
        except OSError as exc:
            raise CalibrationError(f"{path}: cannot read: {exc.strerror or exc}") from None
    meta, arrays, art_id = _decode(raw)
    return Artifact(raw, meta, arrays, art_id)


def load_steps(raw: bytes) -> Generator[None, None, Artifact]:
    """`load_artifact(raw)` in slices: each `next()` does a few hundred µs of the work (decoding, one
    model, the self-test) and the generator returns the artifact (raises CalibrationError alike).

    The compensator runs these slices on its worker thread between drill samples, so a hot reload
    is spread over the idle time of the stream instead of one burst next to it (docs/compensator.md,
    "Hot reload"). A slice is not bounded in time: a large model is built in one."""
    raw = bytes(raw)
    meta, arrays, art_id = yield from _decode_steps(raw)
    art = Artifact.__new__(Artifact)
    yield from art._build(raw, meta, arrays, art_id)
    return art


def save_artifact(art: Artifact, path: str | os.PathLike[str]) -> Path:
    """Write atomically (temporary file in the same directory, fsync, rename). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_atomic(path, art.raw)
