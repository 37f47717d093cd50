"""Client side of the `.../control` queryables: one request, one typed reply, errors a user can act on."""

from __future__ import annotations

from typing import Any

import zenoh

from fsd_common.errors import CodecError, ControlError
from fsd_common.keys import Keys
from fsd_common.messages import ControlReply, ControlRequest


def call(
    session: zenoh.Session,
    keys: Keys,
    service: str,
    command: str,
    args: dict[str, Any] | None = None,
    *,
    data: bytes = b"",
    timeout_s: float = 5.0,
) -> dict[str, Any]:
    """Send `command` to `fsd/<session>/<service>/control`; return its result or raise ControlError.

    A get with no queryable (service not running, or denied by access control) returns no reply
    rather than raising, so "no reply" is turned into an error here.
    """
    req = ControlRequest(command=command, args=dict(args or {}), data=data)
    key = keys.control(service)
    replies = session.get(key, payload=req.encode(), timeout=timeout_s)
    for r in replies:
        if r.ok is None:
            err = r.err.payload.to_string() if r.err is not None else "error reply"
            raise ControlError(f"{service}: {err}")
        try:
            reply = ControlReply.decode(r.ok.payload.to_bytes())
        except CodecError as exc:
            raise ControlError(f"{service} sent a reply fsd cannot read: {exc}") from None
        if not reply.ok:
            raise ControlError(f"{service} refused {command!r}: {reply.error}")
        return reply.result
    raise ControlError(
        f"no reply from {key} within {timeout_s:g} s: is the {service} running in session "
        f"{keys.session!r}, and may this user use control keys?"
    )
