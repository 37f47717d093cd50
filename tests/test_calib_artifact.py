"""The .fsdcal artifact: round trip, every refusal path, the compensator's API."""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path

import numpy as np
import pytest

from fsd_common.calibration.artifact import (
    _HEAD,
    FORMAT_VERSION,
    MAGIC,
    Artifact,
    encode,
    load_artifact,
    save_artifact,
)
from fsd_common.calibration.build import ArtifactBuilder
from fsd_common.errors import CalibrationError
from services.calibration.synthetic import toy_artifact
from tests.helpers import run_slices


@pytest.fixture(scope="module")
def toy() -> tuple[Artifact, dict]:
    return toy_artifact(hand="mlp")


def _rehash(raw: bytes, body: bytes, version: int = FORMAT_VERSION) -> bytes:
    v = struct.pack("<H", version)
    return _HEAD.pack(MAGIC, version, len(body), hashlib.sha256(v + body).digest()) + body


def _manifest(raw: bytes) -> tuple[dict, bytes]:
    body = raw[_HEAD.size:]
    (n,) = struct.unpack_from("<I", body)
    return json.loads(body[4:4 + n]), body[4 + n:]


def _with_manifest(raw: bytes, m: dict) -> bytes:
    _, blob = _manifest(raw)
    text = json.dumps(m, sort_keys=True).encode()
    return _rehash(raw, struct.pack("<I", len(text)) + text + blob)


def test_round_trip_bytes_and_file(toy: tuple[Artifact, dict], tmp_path: Path) -> None:
    art, _ = toy
    p = save_artifact(art, tmp_path / "cal" / "a.fsdcal")
    again = load_artifact(p)
    assert again.raw == art.raw == p.read_bytes()
    assert again.id == art.id and len(art.id) == 16
    assert again.tip_offset_m == pytest.approx(0.125)
    assert again.has_tool_weight("drill") and again.has_tool_weight("wrist") and not again.has_tool_weight("phantom")
    assert again.has_hand_force and again.hand_variant == "wrist-minus-drill"
    assert again.registration is None
    info = again.info()
    assert info["id"] == art.id and info["models"]["hand_force"]["model"] == "mlp"
    assert info["sensors"]["drill"]["product"] == "Nano43"
    json.dumps(info)  # plain JSON for status replies
    for r, t in [(0.1, -0.2), (0.0, 0.0)]:
        a, fa = art.tool_weight("drill", r, t)
        b, fb = again.tool_weight("drill", r, t)
        assert np.array_equal(a, b) and fa is fb is False
    assert not list(tmp_path.glob("cal/*.tmp"))


def test_content_id_changes_with_content(toy: tuple[Artifact, dict]) -> None:
    art, _ = toy
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    reg = art.replace(registration=R, reports={"registration": {"samples": 10}})
    assert reg.id != art.id and reg.meta["derived_from"] == art.id
    assert np.allclose(reg.registration, R) and reg.reports["registration"]["samples"] == 10
    assert load_artifact(reg.raw).id == reg.id
    b = ArtifactBuilder.from_artifact(reg)
    b.set_registration(None)
    back = b.build()
    assert back.registration is None and back.id != reg.id


def test_compensator_api_values(toy: tuple[Artifact, dict]) -> None:
    art, est = toy
    bp = est["bernstein"]
    y, ex = art.tool_weight("drill", 0.2, 0.1)
    assert y.shape == (6,) and not ex
    np.testing.assert_allclose(y, bp.predict([[0.2, 0.1]])[0], atol=1e-9)
    # outside the calibrated range: flagged, continued by the physics model from the edge
    y, ex = art.tool_weight("drill", 1.2, 0.1)
    assert ex
    edge = bp.hi_[0]
    ph = est["physics"]
    expected = bp.predict([[edge, 0.1]])[0] + ph.predict([[1.2, 0.1]])[0] - ph.predict([[edge, 0.1]])[0]
    np.testing.assert_allclose(y, expected, atol=1e-9)
    # hand force, inside the domain: the MLP; far outside: the linear fallback, flagged
    X = est["X"]
    hf = art.hand
    x = X[5]
    base, _ = art.tool_weight("wrist", x[6], x[7])
    dmt = np.zeros(6)
    wrist = x[:6] + base
    pred, ex = art.hand_force(wrist, dmt, x[6], x[7])
    assert not ex
    np.testing.assert_allclose(pred, est["hand"].predict(x[None])[0], atol=1e-9)
    far = wrist + np.array([200.0, 0, 0, 0, 0, 0])
    pred, ex = art.hand_force(far, dmt, x[6], x[7])
    xf = x.copy()
    xf[0] += 200.0
    assert ex
    np.testing.assert_allclose(pred, est["linear"].predict(xf[None])[0], atol=1e-9)
    # wrist-minus-drill: the drill residual carried to the wrist is subtracted first
    d = np.array([0.5, -0.2, 0.3, 0.01, 0.0, -0.01])
    pred_d, _ = art.hand_force(wrist + hf.adjoint @ d, d, x[6], x[7])
    np.testing.assert_allclose(pred_d, est["hand"].predict(x[None])[0], atol=1e-9)
    # batch form agrees with the per-sample form
    Y, flags = art.hand_force_many(np.vstack([wrist, far]), np.zeros((2, 6)), np.full(2, x[6]), np.full(2, x[7]))
    assert list(flags) == [False, True]
    np.testing.assert_allclose(Y[1], art.hand_force(far, dmt, x[6], x[7])[0], atol=1e-12)


def test_refuses_truncated(toy: tuple[Artifact, dict]) -> None:
    raw = toy[0].raw
    for n in (0, 5, _HEAD.size - 1, _HEAD.size + 3, len(raw) - 1):
        with pytest.raises(CalibrationError, match="truncated"):
            load_artifact(raw[:n])


def test_refuses_bad_magic_and_wrong_version(toy: tuple[Artifact, dict]) -> None:
    raw = toy[0].raw
    with pytest.raises(CalibrationError, match="bad magic"):
        load_artifact(b"PK\x03\x04" + raw[4:])
    with pytest.raises(CalibrationError, match="bad magic"):
        load_artifact(b"\x80\x04\x95" + raw[3:])  # a pickle is not an artifact
    body = raw[_HEAD.size:]
    with pytest.raises(CalibrationError, match="unsupported format version 2"):
        load_artifact(_rehash(raw, body, version=2))


def test_refuses_tampered(toy: tuple[Artifact, dict]) -> None:
    raw = bytearray(toy[0].raw)
    for pos in (_HEAD.size + 10, len(raw) - 3, 12):
        bad = bytearray(raw)
        bad[pos] ^= 0x01
        with pytest.raises(CalibrationError, match="tampered|truncated|trailing"):
            load_artifact(bytes(bad))
    with pytest.raises(CalibrationError, match="trailing"):
        load_artifact(bytes(raw) + b"\0")


def test_refuses_malformed_manifests(toy: tuple[Artifact, dict]) -> None:
    raw = toy[0].raw
    m, blob = _manifest(raw)

    def refused(mod, match: str) -> None:
        mm = json.loads(json.dumps(m))
        mod(mm)
        with pytest.raises(CalibrationError, match=match):
            load_artifact(_with_manifest(raw, mm))

    refused(lambda d: d.pop("tip_offset_m"), "tip_offset_m missing")
    refused(lambda d: d.update(tip_offset_m="far"), "wrong type")
    refused(lambda d: d.update(tip_offset_m=-0.1), "tip_offset_m")
    refused(lambda d: d.update(format="npz"), "format")
    refused(lambda d: d["tool_weight"]["drill"].update(kind="spline"), "kind")
    refused(lambda d: d["tool_weight"]["drill"].update(degree=7), "shape")
    refused(lambda d: d["tool_weight"]["drill"].update(lo=[0.0]), "two finite numbers")
    refused(lambda d: d["tool_weight"]["drill"].update(coef="nope"), "not in the file")
    refused(lambda d: d["arrays"]["tw.drill.coef"].update(dtype="|O"), "not allowed")
    refused(lambda d: d["arrays"]["tw.drill.coef"].update(offset=10**9), "beyond the end")
    refused(lambda d: d["arrays"]["tw.drill.coef"].update(shape=[3]), "do not match")
    refused(lambda d: d["hand_force"].update(variant="wrist-plus-drill"), "variant")
    refused(lambda d: d["hand_force"]["domain"].update(threshold=0), "threshold")
    refused(lambda d: d["hand_force"]["fallback"].update(kind="mlp"), "fallback|missing")
    refused(lambda d: d.pop("arrays"), "arrays table")
    refused(lambda d: d["tool_weight"].pop("wrist"), "wrist tool-weight baseline")
    refused(lambda d: d["tool_weight"]["drill"].update(inertia_scale=0.0), "inertia_scale")
    refused(lambda d: d["tool_weight"]["drill"].update(inertia_scale=40.0), "inertia_scale")
    refused(lambda d: d["tool_weight"]["drill"].update(inertia_scale="heavy"), "wrong type|inertia_scale")
    # a valid one scales the d'Alembert load, and nothing else
    mm = json.loads(json.dumps(m))
    mm["tool_weight"]["drill"]["inertia_scale"] = 0.8
    scaled = load_artifact(_with_manifest(raw, mm))
    acc = (0.3, -1.0, 2.0)
    a, b = scaled.inertial_load("drill", 0.1, -0.2, acc), toy[0].inertial_load("drill", 0.1, -0.2, acc)
    assert a is not None and b is not None and np.linalg.norm(b) > 0
    np.testing.assert_allclose(a, 0.8 * np.asarray(b), rtol=1e-12)
    np.testing.assert_array_equal(scaled.tool_weight("drill", 0.1, -0.2)[0], toy[0].tool_weight("drill", 0.1, -0.2)[0])
    # the rigid tool's own centre of mass (tool and cable apart): the inertial torque is about it
    refused(lambda d: d["tool_weight"]["drill"].update(inertia_com=[0.0, 0.0]), "inertia_com")
    refused(lambda d: d["tool_weight"]["drill"].update(inertia_com=[0.0, 0.0, 3.0]), "inertia_com")
    refused(lambda d: d["tool_weight"]["drill"].update(inertia_com=[0.0, True, 0.0]), "inertia_com")
    mm["tool_weight"]["drill"]["inertia_com"] = [0.01, -0.02, 0.05]
    moved = load_artifact(_with_manifest(raw, mm))
    w = np.asarray(moved.inertial_load("drill", 0.1, -0.2, acc))
    np.testing.assert_allclose(w[:3], 0.8 * np.asarray(b)[:3], rtol=1e-12)  # the same inertial force ...
    np.testing.assert_allclose(w[3:], np.cross([0.01, -0.02, 0.05], w[:3]), atol=1e-15)  # ... at that centre
    np.testing.assert_array_equal(moved.tool_weight("drill", 0.1, -0.2)[0], toy[0].tool_weight("drill", 0.1, -0.2)[0])
    # not JSON at all / not an object
    text = b"[1, 2]"
    with pytest.raises(CalibrationError, match="not a JSON object"):
        load_artifact(_rehash(raw, struct.pack("<I", len(text)) + text))
    text = b"{nope"
    with pytest.raises(CalibrationError, match="malformed manifest"):
        load_artifact(_rehash(raw, struct.pack("<I", len(text)) + text))


def test_refuses_non_finite_and_corrupt_trees() -> None:
    art, _ = toy_artifact(hand="forest")
    m, blob = _manifest(art.raw)
    arrays = art.arrays
    bad = dict(arrays)
    bad["tw.drill.coef"] = arrays["tw.drill.coef"].copy()
    bad["tw.drill.coef"][0, 0] = np.nan
    meta = {k: v for k, v in m.items() if k != "arrays"}
    with pytest.raises(CalibrationError, match="non-finite"):
        load_artifact(encode(meta, bad))
    cyc = dict(arrays)
    left = arrays["hf.model.left"].copy()
    i = int(np.flatnonzero(left >= 0)[3])
    left[i] = i  # a node that is its own child: a walk that never ends
    cyc["hf.model.left"] = left
    with pytest.raises(CalibrationError, match="child index"):
        load_artifact(encode(meta, cyc))
    feat = dict(arrays)
    f = arrays["hf.model.feature"].copy()
    f[np.flatnonzero(f >= 0)[0]] = 99
    feat["hf.model.feature"] = f
    with pytest.raises(CalibrationError, match="feature out of range"):
        load_artifact(encode(meta, feat))


def test_refuses_unreadable_paths(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="cannot read"):
        load_artifact(tmp_path / "missing.fsdcal")
    with pytest.raises(CalibrationError, match="cannot read"):
        load_artifact(tmp_path)


def test_errors_name_the_missing_model(toy: tuple[Artifact, dict]) -> None:
    art, _ = toy
    with pytest.raises(CalibrationError, match="phantom"):
        art.tool_weight("phantom", 0.0, 0.0)
    b = ArtifactBuilder.from_artifact(art)
    b._hand = None
    bare = b.build()
    assert not bare.has_hand_force and bare.hand_variant == ""
    with pytest.raises(CalibrationError, match="no hand-force model"):
        bare.hand_force(np.zeros(6), np.zeros(6), 0.0, 0.0)


def test_load_steps_is_load_artifact_inrun_slices(toy: tuple[Artifact, dict]) -> None:
    """The compensator runs a hot reload one slice after each drill sample: the sliced load must
    give exactly the artifact load_artifact gives, and refuse exactly what it refuses."""
    from fsd_common.calibration.artifact import load_steps

    art, _ = toy
    n, sliced = run_slices(load_steps(art.raw))
    assert n >= 5  # decoding, each model and the self-test are slices of their own
    assert isinstance(sliced, Artifact) and sliced.id == art.id and sliced.raw == art.raw
    for roll, tilt in ((0.0, 0.0), (0.2, -0.3), (1.5, 1.5)):  # inside and outside the range
        y1, e1 = sliced.tool_weight("drill", roll, tilt)
        y2, e2 = art.tool_weight("drill", roll, tilt)
        assert np.array_equal(y1, y2) and e1 == e2
    wrist = np.array([1.0, -2.0, 0.5, 0.01, 0.02, -0.01])
    h1, x1 = sliced.hand_force(wrist, np.zeros(6), 0.1, 0.1)
    h2, x2 = art.hand_force(wrist, np.zeros(6), 0.1, 0.1)
    assert np.array_equal(h1, h2) and x1 == x2
    with pytest.raises(CalibrationError, match="tampered"):
        run_slices(load_steps(art.raw[:-1] + bytes([art.raw[-1] ^ 1])))
    m, _ = _manifest(art.raw)
    m["tip_offset_m"] = 5.0
    with pytest.raises(CalibrationError, match="tip_offset_m"):
        run_slices(load_steps(_with_manifest(art.raw, m)))


@pytest.mark.parametrize("depth", [40, 100_000])
def test_a_deeply_nested_manifest_is_refused_not_a_recursion_error(toy: tuple[Artifact, dict], depth: int) -> None:
    """Seen on c0a5c7e: a deeply nested manifest crashed `fsd calibrate push` with RecursionError."""
    art, _ = toy
    _, blob = _manifest(art.raw)
    text = b'{"arrays":{},"x":' + b"[" * depth + b"]" * depth + b"}"
    raw = _rehash(art.raw, struct.pack("<I", len(text)) + text + blob)
    with pytest.raises(CalibrationError, match="nested"):
        load_artifact(raw)
