"""The hook through which the shared library learns what the services package provides.

`fsd_common` sits below `services` and never imports it: the CLI, the config loader and the message
registry take a `Registry` instead, which says which services and tools exist, which session section
each one reads (with its spec), which message types they add and which modules add `fsd` commands.
The one table filling it is `services/registry.py`; its entry points (`services.main:main`, the
launcher) pass it in explicitly.

A caller that passes none — a library user calling `load_config(path)`, `python -m fsd_common.cli`,
a reader of trial files — gets the registry the installed distribution declares under the
`fsd.registry` entry-point group (pyproject.toml), looked up by name, so the dependency still points
from services to this module and not the other way.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from fsd_common.errors import FsdError

if TYPE_CHECKING:  # only for annotations: config and messages import this module at run time
    from fsd_common.config import Section, SessionConfig
    from fsd_common.messages import Message

ENTRY_POINT_GROUP = "fsd.registry"


def one_instance(name: str) -> Callable[[SessionConfig], list[str]]:
    """`instances` of a service that runs once, named `name`, whenever the session has its section."""

    def instances(cfg: SessionConfig) -> list[str]:
        return [name] if cfg.section(name) is not None else []

    return instances


@dataclass(frozen=True)
class ServiceEntry:
    """One service `fsd run NAME` can start.

    `module` has `run(cfg, name, stop)`; `instances(cfg)` names the processes of this service a
    session needs (`fsd up` starts them in the order of the registry's services)."""

    name: str
    module: str
    instances: Callable[[SessionConfig], list[str]]


@dataclass(frozen=True)
class Registry:
    """What the services package provides, as data handed down to the shared library."""

    services: tuple[ServiceEntry, ...]
    sections: Mapping[str, Section]  # session section (a service's or tool's) -> its spec
    messages: tuple[type[Message], ...] = ()  # message types beyond fsd_common.messages
    command_modules: tuple[str, ...] = ()  # modules with `register(subparsers)` adding fsd commands
    _by_name: dict[str, ServiceEntry] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_name: dict[str, ServiceEntry] = {}
        for entry in self.services:
            if entry.name in by_name:
                raise ValueError(f"service {entry.name!r} registered twice")
            by_name[entry.name] = entry
        object.__setattr__(self, "_by_name", by_name)

    def service(self, name: str) -> ServiceEntry:
        try:
            return self._by_name[name]
        except KeyError:
            raise FsdError(f"unknown service {name!r} (known: {', '.join(self._by_name)})") from None

    def service_names(self) -> list[str]:
        return [e.name for e in self.services]

    def run_function(self, name: str) -> Callable[..., Any]:
        """The `run(cfg, name, stop)` of service `name` (its module is imported only now: `fsd info`
        need not load zenoh services)."""
        module = importlib.import_module(self.service(name).module)
        run: Callable[..., Any] = module.run
        return run

    def registrars(self) -> list[Callable[[Any], None]]:
        """Every command module's `register(subparsers)`, in the registry's order."""
        return [importlib.import_module(m).register for m in self.command_modules]


@functools.cache  # installed metadata does not change while a process runs; readers ask per file
def installed() -> Registry:
    """The registry the installed fsd declares (entry-point group `fsd.registry`)."""
    import importlib.metadata  # here: ~10 ms that only readers without a registry pay

    eps = list(importlib.metadata.entry_points(group=ENTRY_POINT_GROUP))
    if not eps:
        raise FsdError(f"no {ENTRY_POINT_GROUP!r} entry point is installed: install fsd "
                       "(pip install -e .) or pass a registry (services.registry.REGISTRY)")
    if len(eps) > 1:
        where = ", ".join(f"{ep.name} = {ep.value}" for ep in eps)
        raise FsdError(f"more than one {ENTRY_POINT_GROUP!r} entry point is installed ({where}): "
                       "uninstall the stale distribution")
    reg = eps[0].load()
    if not isinstance(reg, Registry):
        raise FsdError(f"entry point {eps[0].value} is a {type(reg).__name__}, not an fsd_common.registry.Registry")
    return reg
