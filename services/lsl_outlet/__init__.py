"""`lsl-outlet` service: the session's sensors and tip force as Lab Streaming Layer streams (docs/lsl.md).

Reads `<sensor>/measured_cf` (fsd.WrenchSample) of each sensor and `tip/measured_cf` (fsd.TipForce)
and serves each as one LSL stream (pylsl: the optional extra `fsd[lsl]`), so LabRecorder puts the
drill beside EEG, EMG or eye tracking in one XDF file, on one clock. Each stream has the session's
rate as `nominal_srate`, its channels' labels, units and types in the description, and every sample
is stamped with its *acquisition* time (not its receive time) mapped to LSL's `local_clock()`.

    fsd run lsl-outlet

Parts: `config.py` (the `lsl:` section), `streams.py` (channels, StreamInfo, the clock map),
`outlet.py` (inputs, dating, pushing, health).
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from fsd_common.config import SessionConfig
from fsd_common.errors import ConfigError
from fsd_common.service import ServiceRuntime
from services.lsl_outlet.config import settings
from services.lsl_outlet.outlet import LslOutlet

log = logging.getLogger(__name__)

SERVICE = "lsl-outlet"
INSTALL_HINT = "pip install 'fsd[lsl]'"


def load_pylsl(cfg: SessionConfig) -> Any:
    """pylsl, or a ConfigError (exit 2: `fsd up` does not keep restarting it) saying what to install."""
    try:
        import pylsl
    except ImportError as exc:
        raise ConfigError(cfg.path, "lsl", f"pylsl is not installed ({INSTALL_HINT}; its wheels bundle "
                                           f"liblsl): {exc}") from None
    except (OSError, RuntimeError) as exc:  # pylsl without a loadable liblsl raises on import
        raise ConfigError(cfg.path, "lsl", f"pylsl cannot load liblsl ({INSTALL_HINT} installs a wheel "
                                           f"that bundles it): {exc}") from None
    return pylsl


def run(cfg: SessionConfig, name: str, stop: threading.Event | None = None) -> None:
    stop = stop or threading.Event()
    s = settings(cfg)
    lsl = load_pylsl(cfg)  # before anything starts
    with ServiceRuntime(cfg, SERVICE, name, stop) as rt:
        out = LslOutlet(rt, s, lsl)
        try:
            out.open()
            rt.start_health(out.health)
            log.info("lsl-outlet: %s", ", ".join(
                f"{s.stream_name(src)} ({src.rate_hz:g} Hz, source_id {s.stream_source_id(src)})" for src in s.sources))
            out.serve()
        finally:
            out.close()
