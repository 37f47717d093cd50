"""The `lsl:` section of a session config, and the typed settings the service runs with.

Which sources become LSL streams, what the streams are called and their `source_id`. The rates are
not set here: each stream's `nominal_srate` is its sensor's `rate_hz` (the tip: the drill sensor's,
one tip per drill record), so LabRecorder and the XDF file carry the session's own rates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from fsd_common.config import Field, Section, SessionConfig, in_range, validate
from fsd_common.errors import ConfigError
from fsd_common.keys import check_name

TIP = "tip"  # the compensator's tip force, beside the session's sensors


def _sources(v: list[Any]) -> str | None:
    if not v:
        return "must name at least one source (a sensor of the session, or tip)"
    for name in v:
        if not isinstance(name, str):
            return f"must be a list of names (sensors, or tip), got {type(name).__name__} {name!r}"
        try:
            check_name("source", name)
        except ValueError as exc:
            return str(exc)
    if len(set(v)) != len(v):
        return f"names a source twice: {v}"
    return None


def _label(v: str) -> str | None:
    return None if v.strip() == v and "\n" not in v else "must not start or end with spaces or hold a newline"


SECTION = Section(
    {
        "sources": Field(list, check=_sources,
                         doc="which streams to serve: sensor names of the session and/or tip (default: every "
                             "sensor, and tip when the session has a compensator)"),
        "name_prefix": Field(str, default="fsd-", check=_label,
                             doc="LSL stream name = prefix + source (fsd-drill, fsd-tip, ...)"),
        "source_id": Field(str, default="", check=_label,
                           doc="LSL source_id = this + '/' + source (default 'fsd/<session>'): keep it "
                               "stable, an inlet (LabRecorder) reconnects to the stream of the same source_id "
                               "after a restart"),
        "queue_max": Field(int, default=20_000, check=in_range(100, 1_000_000),
                           doc="payloads waiting for the worker; beyond this they are dropped and counted "
                               "(overflow)"),
    },
)


@dataclass(frozen=True)
class Source:
    """One LSL stream: what it carries and at which rate."""

    name: str  # a sensor of the session, or TIP
    rate_hz: float  # nominal_srate (0: irregular, a tip without a drill sensor to take the rate from)
    frame: str  # the sensor frame of its values

    @property
    def is_tip(self) -> bool:
        return self.name == TIP


@dataclass(frozen=True)
class Settings:
    """What the service runs with (the section with its defaults, resolved against the session)."""

    session: str
    sources: tuple[Source, ...]
    name_prefix: str
    source_id: str
    queue_max: int
    drill_sensor: str  # the sensor the tip force is computed from: its records date the tips

    def stream_name(self, src: Source) -> str:
        return self.name_prefix + src.name

    def stream_source_id(self, src: Source) -> str:
        return f"{self.source_id}/{src.name}"


def settings(cfg: SessionConfig) -> Settings:
    """The settings of `cfg` (its `lsl:` section, or the defaults when it has none). A source that is
    neither a sensor of the session nor `tip` is a ConfigError naming `lsl.sources`."""
    sec = cfg.section("lsl")
    if sec is None:
        sec = validate(SECTION, {}, cfg.path, "lsl")
    comp = cfg.section("compensator")
    drill = str(comp.get("drill_sensor", "drill")) if comp is not None else "drill"
    names = sec.get("sources")
    if names is None:
        names = [*cfg.sensors, *([TIP] if comp is not None else [])]
    unknown = [n for n in names if n != TIP and n not in cfg.sensors]
    if unknown:
        known = ", ".join([*cfg.sensors, TIP])
        raise ConfigError(cfg.path, "lsl.sources", f"no sensor {unknown[0]!r} in this session (known: {known})")
    sources = []
    for n in names:
        if n == TIP:
            d = cfg.sensors.get(drill)
            sources.append(Source(TIP, d.rate_hz if d is not None else 0.0, d.frame if d is not None else drill))
        else:
            s = cfg.sensors[n]
            sources.append(Source(n, s.rate_hz, s.frame))
    return Settings(
        session=cfg.session, sources=tuple(sources), name_prefix=sec["name_prefix"],
        source_id=sec["source_id"] or f"fsd/{cfg.session}", queue_max=int(sec["queue_max"]),
        drill_sensor=drill,
    )
