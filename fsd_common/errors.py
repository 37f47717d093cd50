"""One error tree for fsd, so callers can catch what they can act on.

    FsdError
    ├── ConfigError        bad session config (file, key, reason); CLI exit status 2
    ├── CodecError         a payload that does not decode or validate (counted and dropped)
    ├── ProtocolError      a malformed datagram from hardware (counted and dropped)
    ├── CalibrationError   an artifact that is malformed, truncated, tampered or of the wrong version
    └── ControlError       a control request refused by a service, or no service answered
"""

from __future__ import annotations


class FsdError(Exception):
    """Root of every error fsd raises on purpose."""


class ConfigError(FsdError):
    """A session config that cannot be used; names the file, the key and the problem."""

    def __init__(self, file: str, key: str, reason: str) -> None:
        self.file = file
        self.key = key
        self.reason = reason
        where = f"{file}: {key}" if key else file
        super().__init__(f"{where}: {reason}")


class CodecError(FsdError):
    """A message payload that does not decode or does not match its schema."""


class ProtocolError(FsdError):
    """A datagram or frame that does not follow the hardware protocol."""


class CalibrationError(FsdError):
    """A calibration artifact that cannot be loaded or used."""


class ControlError(FsdError):
    """A control request that was refused, or that no service answered."""
