"""`router` service: the session's Zenoh router, in Python, bound to `zenoh.router` (plus `zenoh.listen`).

Every service and tool is a client of it, so it is the single way into a session from another
machine and the one place where authentication and access control hold
(`zenoh.router_config`: a zenoh JSON5 file, see deploy/router/).
"""

from __future__ import annotations

import logging
import threading

from fsd_common.config import SessionConfig
from fsd_common.service import HealthSnapshot, ServiceRuntime
from fsd_common.zsession import open_session

log = logging.getLogger(__name__)


def run(cfg: SessionConfig, name: str = "router", stop: threading.Event | None = None) -> None:
    stop = stop or threading.Event()
    session = open_session(cfg, mode="router")
    try:
        log.info("router for session %r listening on %s", cfg.session,
                 ", ".join([cfg.router, *(cfg.zenoh.get("listen") or [])]))
        with ServiceRuntime(cfg, "router", name, stop, session=session) as rt:
            rt.start_health(lambda: HealthSnapshot(state="ok"))
            stop.wait()
    finally:
        session.close()
