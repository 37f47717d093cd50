"""The `monitor` and `dashboard` sections of a session config: defaults for `fsd monitor` and
`fsd dashboard` when they run with `--config` (a flag on the command line still wins)."""

from __future__ import annotations

from fsd_common.config import Field, Section, in_range

MONITOR = Section(
    {
        "rate_hz": Field(float, default=5.0, check=in_range(0.5, 60),
                         doc="redraws per second of `fsd monitor` (its --rate)"),
        "wait_s": Field(float, default=2.0, check=in_range(0, 60),
                        doc="`fsd monitor --once`: seconds to gather before printing (its --wait)"),
        "color": Field(bool, default=True, doc="ANSI colours in the terminal view (false = --no-color)"),
    }
)

DASHBOARD = Section(
    {
        "host": Field(str, default="127.0.0.1", doc="address to bind (0.0.0.0 = every interface; its --host)"),
        "port": Field(int, default=8080, check=in_range(1, 65535), doc="HTTP port (its --port)"),
        "push_hz": Field(float, default=20.0, check=in_range(10, 200),
                         doc="plot updates per second pushed to browsers (its --push-hz)"),
    }
)
