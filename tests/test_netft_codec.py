"""RDT codec, netftapi2.xml and unit conversion: pure functions, property-tested."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from fsd_common import netft
from fsd_common.errors import ProtocolError

u32 = st.integers(0, 2**32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)


@given(u32, u32, u32, st.tuples(i32, i32, i32, i32, i32, i32))
def test_record_round_trip(rdt, ft, status, counts):
    data = netft.encode_record(rdt, ft, status, counts)
    assert len(data) == 36
    (rec,) = netft.decode_records(data)
    assert (rec.rdt_sequence, rec.ft_sequence, rec.status, rec.counts) == (rdt, ft, status, counts)


def test_record_layout_is_big_endian_per_the_manual():
    data = netft.encode_record(1, 2, 0x80000000, (1, -1, 0, 0, 0, 0))
    assert data[:12] == bytes.fromhex("00000001" "00000002" "80000000")
    assert data[12:20] == bytes.fromhex("00000001" "ffffffff")


@given(st.integers(1, 40))
def test_buffered_datagram_holds_k_records(k):
    data = b"".join(netft.encode_record(i + 1, i, 0, (i, 0, 0, 0, 0, 0)) for i in range(k))
    assert [r.rdt_sequence for r in netft.decode_records(data)] == list(range(1, k + 1))


@given(st.binary(max_size=200).filter(lambda b: len(b) % 36 != 0 or len(b) == 0))
def test_junk_is_refused(data):
    with pytest.raises(ProtocolError):
        netft.decode_records(data)


def test_request_round_trip_and_header_check():
    assert netft.decode_request(netft.encode_request(netft.CMD_START_REALTIME, 0)) == (2, 0)
    assert netft.encode_request(netft.CMD_START_REALTIME, 10) == bytes.fromhex("1234" "0002" "0000000a")
    with pytest.raises(ProtocolError):
        netft.decode_request(bytes.fromhex("4321000200000000"))


@pytest.mark.parametrize(
    ("force_unit", "torque_unit", "f_si", "t_si"),
    [("N", "Nm", 1.0, 1.0), ("N", "Nmm", 1.0, 0.001), ("N", "N-mm", 1.0, 0.001),
     ("lbf", "lbf-in", 4.4482216152605, 0.112984829027617), ("kN", "kN-m", 1000.0, 1000.0)],
)
def test_units_convert_to_si(force_unit, torque_unit, f_si, t_si):
    cal = netft.Calibration(1_000_000, 1_000, force_unit, torque_unit)
    force, torque = cal.to_si((1_000_000, 0, -2_000_000, 1_000, 0, -500))
    assert force[0] == pytest.approx(f_si) and force[2] == pytest.approx(-2 * f_si)
    assert torque[0] == pytest.approx(t_si) and torque[2] == pytest.approx(-0.5 * t_si)


@given(st.lists(st.floats(-17.0, 17.0), min_size=3, max_size=3), st.lists(st.floats(-0.25, 0.25), min_size=3, max_size=3))
def test_counts_round_trip_within_one_count(force, torque):
    cal = netft.Calibration(1_000_000, 1_000, "N", "Nmm")
    f2, t2 = cal.to_si(netft.si_to_counts(cal, force, torque))
    assert all(math.isclose(a, b, abs_tol=0.5e-6 + 1e-12) for a, b in zip(force, f2, strict=True))
    assert all(math.isclose(a, b, abs_tol=0.5e-6 + 1e-12) for a, b in zip(torque, t2, strict=True))


def test_unknown_unit_is_a_clear_error():
    with pytest.raises(ProtocolError, match="unknown torque unit"):
        netft.Calibration(1, 1, "N", "furlong")


def test_netftapi2_round_trip():
    cal = netft.Calibration(1_000_000, 1_000, "N", "Nmm", product="Nano43")
    parsed, rate = netft.parse_netftapi2(netft.netftapi2_xml("Nano43", cal, 100))
    assert (parsed.counts_per_force, parsed.counts_per_torque, parsed.force_unit, parsed.torque_unit) == (
        1_000_000, 1_000, "N", "Nmm")
    assert parsed.product == "Nano43" and rate == 100
    with pytest.raises(ProtocolError, match="cfgcpt"):
        netft.parse_netftapi2("<netft><cfgcpf>1</cfgcpf></netft>")


def test_cfgmr_gives_the_rated_range_in_si():
    cal = netft.Calibration(1_000_000, 1_000, "N", "Nmm", product="Nano43", rated=(36.0, 36.0, 36.0, 0.5, 0.5, 0.5))
    text = netft.netftapi2_xml("Nano43", cal, 100)
    assert "<cfgmr>36;36;36;500;500;500</cfgmr>" in text  # in the configured units, like a box
    parsed, _ = netft.parse_netftapi2(text)
    assert parsed.rated == pytest.approx(cal.rated)
    lim = netft.limit_counts(parsed, parsed.rated)
    assert lim == pytest.approx((54e6,) * 3 + (750e3,) * 3)  # 1.5 x range, in counts


@pytest.mark.parametrize("page, problem", [
    ("<netft><cfgcpf>inf</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu><prodname>x</prodname>"
     "<comrdtrate>100</comrdtrate></netft>", "finite"),
    ("<netft><cfgcpf>1</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu><prodname>x</prodname>"
     "<comrdtrate>1e300</comrdtrate></netft>", "comrdtrate|bad number"),
    ("<netft><cfgcpf>1</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu><prodname>x</prodname>"
     "<cfgmr>1;2;3</cfgmr><comrdtrate>100</comrdtrate></netft>", "cfgmr"),
    ("<netft><cfgcpf>1e-320</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu><prodname>x</prodname>"
     "<comrdtrate>100</comrdtrate></netft>", "too small"),
    ("<netft><cfgcpf>1</cfgcpf><cfgcpt>1e-305</cfgcpt><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu><prodname>x</prodname>"
     "<comrdtrate>100</comrdtrate></netft>", "too small"),
])
def test_a_calibration_page_that_cannot_be_physical_is_refused(page, problem):
    with pytest.raises(ProtocolError, match=problem):
        netft.parse_netftapi2(page)


def test_real_time_datagrams_are_exactly_one_record():
    rec = netft.encode_record(5, 70, 0, (1, 2, 3, 4, 5, 6))
    assert netft.decode_record(rec).rdt_sequence == 5
    for bad in (b"", rec[:35], rec + b"\0", rec + rec):
        with pytest.raises(ProtocolError, match="real-time mode"):
            netft.decode_record(bad)
