"""The `udp` robot-state protocol: a small datagram format for a robot controller (docs/robot.md).

Like RDT, the client asks and the controller streams to whoever asked:

    request  (client -> controller), 8 bytes  ">4sHH":  b"FSDQ", version 1, command (1 start, 0 stop)
    state    (controller -> client)  ">4sHHIqB" + n*d + n*d:
             b"FSDJ", version 1, n joints, seq u32, stamp i64 (controller CLOCK_REALTIME ns),
             enabled u8, n positions (m, rad), n velocities (m/s, rad/s)

The joint order is fixed: x, y, z, roll, tilt (JOINT_NAMES). The controller keeps streaming while
it hears a start at least every KEEPALIVE_TIMEOUT_S, so a client that dies does not leave it
streaming forever; the client re-sends start once a second.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from fsd_common.errors import ProtocolError

MAGIC_REQUEST = b"FSDQ"
MAGIC_STATE = b"FSDJ"
VERSION = 1
CMD_STOP = 0
CMD_START = 1
KEEPALIVE_S = 1.0
KEEPALIVE_TIMEOUT_S = 3.0
JOINT_NAMES = ("x", "y", "z", "roll", "tilt")

_REQ = struct.Struct(">4sHH")
_HEAD = struct.Struct(">4sHHIqB")


@dataclass(frozen=True, slots=True)
class RobotState:
    seq: int
    stamp: int
    enabled: bool
    position: tuple[float, ...]
    velocity: tuple[float, ...]


def encode_request(command: int) -> bytes:
    return _REQ.pack(MAGIC_REQUEST, VERSION, command)


def decode_request(data: bytes) -> int:
    if len(data) != _REQ.size:
        raise ProtocolError(f"robot request must be {_REQ.size} bytes, got {len(data)}")
    magic, version, command = _REQ.unpack(data)
    if magic != MAGIC_REQUEST or version != VERSION or command not in (CMD_START, CMD_STOP):
        raise ProtocolError("not an fsd robot request")
    return command


def encode_state(s: RobotState) -> bytes:
    n = len(s.position)
    if len(s.velocity) != n:
        raise ValueError("position and velocity lengths differ")
    return _HEAD.pack(MAGIC_STATE, VERSION, n, s.seq & 0xFFFFFFFF, s.stamp, int(s.enabled)) + struct.pack(
        f">{2 * n}d", *s.position, *s.velocity
    )


def decode_state(data: bytes) -> RobotState:
    if len(data) < _HEAD.size:
        raise ProtocolError(f"robot state datagram too short ({len(data)} bytes)")
    magic, version, n, seq, stamp, enabled = _HEAD.unpack_from(data)
    if magic != MAGIC_STATE or version != VERSION:
        raise ProtocolError("not an fsd robot state datagram")
    if len(data) != _HEAD.size + 16 * n:
        raise ProtocolError(f"robot state with {n} joints must be {_HEAD.size + 16 * n} bytes, got {len(data)}")
    vals = struct.unpack_from(f">{2 * n}d", data, _HEAD.size)
    if any(v != v or v in (float("inf"), float("-inf")) for v in vals):
        raise ProtocolError("robot state holds a non-finite number")
    return RobotState(seq, stamp, bool(enabled), tuple(vals[:n]), tuple(vals[n:]))
