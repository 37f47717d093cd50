"""The `udp` robot-state protocol: a small datagram format for a robot controller (docs/robot.md).

Like RDT, the client asks and the controller streams to whoever asked:

    request  (client -> controller), 8 bytes  ">4sHH":  b"FSDQ", version 1, command (1 start, 0 stop)
    state    (controller -> client)  ">4sHHIqB" + n*d + n*d:
             b"FSDJ", version 1, n joints, seq u32, stamp i64 (controller CLOCK_REALTIME ns),
             enabled u8, n positions (m, rad), n velocities (m/s, rad/s)

    feedback (compensator -> controller) ">4sHBBIqq6d", 76 bytes:
             b"FSDF", version 1, state u8 (0 ok, 1 warn, 2 limit, 3 stale), kind u8 (0 tip, 1 keepalive),
             seq u32, stamp i64 (the drill sample's time, host clock ns), sent i64 (host clock ns),
             force x, y, z (N, drill frame), magnitude (N), warn_n, limit_n (N)

The joint order is fixed: x, y, z, roll, tilt (JOINT_NAMES). The controller keeps streaming while
it hears a start at least every KEEPALIVE_TIMEOUT_S, so a client that dies does not leave it
streaming forever; the client re-sends start once a second. The feedback datagram goes to the same
controller address from the compensator (its own socket), one per tip and a keepalive at the alarm
rate while no tip comes, so a controller can tell silence from "no force" (docs/robot.md §2).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from fsd_common.errors import ProtocolError

MAGIC_REQUEST = b"FSDQ"
MAGIC_STATE = b"FSDJ"
MAGIC_FEEDBACK = b"FSDF"
VERSION = 1
CMD_STOP = 0
CMD_START = 1
KEEPALIVE_S = 1.0
KEEPALIVE_TIMEOUT_S = 3.0
JOINT_NAMES = ("x", "y", "z", "roll", "tilt")

_REQ = struct.Struct(">4sHH")
_HEAD = struct.Struct(">4sHHIqB")
_FEEDBACK = struct.Struct(">4sHBBIqq6d")
FEEDBACK_SIZE = _FEEDBACK.size  # 76

# the alarm states (services/compensator/alarm.py) as the feedback datagram's state code
FEEDBACK_STATES = ("ok", "warn", "limit", "stale")
KIND_TIP = 0        # a new tip sample
KIND_KEEPALIVE = 1  # no new tip since the last datagram: the newest state again, at the alarm rate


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


@dataclass(frozen=True, slots=True)
class Feedback:
    """The tip force and its alarm state, compensator -> robot controller (docs/robot.md §2)."""

    seq: int
    stamp: int                  # the drill sample's time (host clock, ns); 0 = no tip yet
    sent: int                   # when the compensator sent it (host clock, ns)
    state: str                  # ok / warn / limit / stale
    force: tuple[float, float, float]
    magnitude: float
    warn_n: float
    limit_n: float
    keepalive: bool = False     # no new tip since the previous datagram


def encode_feedback(f: Feedback) -> bytes:
    return _FEEDBACK.pack(MAGIC_FEEDBACK, VERSION, FEEDBACK_STATES.index(f.state),
                          KIND_KEEPALIVE if f.keepalive else KIND_TIP, f.seq & 0xFFFFFFFF, f.stamp, f.sent,
                          *f.force, f.magnitude, f.warn_n, f.limit_n)


def is_feedback(data: bytes) -> bool:
    """The datagram says it is feedback (its magic); decode_feedback checks the rest."""
    return data[:4] == MAGIC_FEEDBACK


def decode_feedback(data: bytes) -> Feedback:
    if len(data) != _FEEDBACK.size:
        raise ProtocolError(f"robot feedback must be {_FEEDBACK.size} bytes, got {len(data)}")
    magic, version, state, kind, seq, stamp, sent, fx, fy, fz, mag, warn, limit = _FEEDBACK.unpack(data)
    if magic != MAGIC_FEEDBACK or version != VERSION:
        raise ProtocolError("not an fsd robot feedback datagram")
    if state >= len(FEEDBACK_STATES):
        raise ProtocolError(f"robot feedback with unknown state code {state}")
    if kind not in (KIND_TIP, KIND_KEEPALIVE):
        raise ProtocolError(f"robot feedback with unknown kind {kind}")
    if not all(math.isfinite(v) for v in (fx, fy, fz, mag, warn, limit)):
        raise ProtocolError("robot feedback holds a non-finite number")
    if mag < 0 or not 0 < warn <= limit:
        raise ProtocolError(f"robot feedback: magnitude {mag:g} N, warn {warn:g} N, limit {limit:g} N "
                            "(need magnitude >= 0 and 0 < warn <= limit)")
    return Feedback(seq, stamp, sent, FEEDBACK_STATES[state], (fx, fy, fz), mag, warn, limit,
                    keepalive=kind == KIND_KEEPALIVE)
