"""The one table of fsd's services and tools: what `fsd run` can start and in which order `fsd up`
starts it, which session section each reads (and its spec), which message types the services add
and which modules add `fsd` commands.

The CLI (`services.main`), the config loader, the message registry and the launcher all read this
table; `fsd_common` receives it as a parameter (or through the `fsd.registry` entry point declared
in pyproject.toml), never by importing `services`. Adding a service means one row here.
"""

from __future__ import annotations

from fsd_common.config import SessionConfig
from fsd_common.registry import Registry, ServiceEntry, one_instance
from services.audio_feedback.config import SECTION as AUDIO_FEEDBACK_SECTION
from services.compensator.config import SECTION as COMPENSATOR_SECTION
from services.compensator.messages import CompensatorStatus
from services.lsl_outlet.config import SECTION as LSL_SECTION
from services.monitor.config import DASHBOARD, MONITOR
from services.recorder.config import SECTION as RECORDER_SECTION
from services.recorder.messages import ClockSample, RecorderStatus
from services.simulator.config import SECTION as SIMULATOR_SECTION
from services.simulator.messages import SimStatus


def _router(cfg: SessionConfig) -> list[str]:
    return ["router"]


def _bridges(cfg: SessionConfig) -> list[str]:
    return list(cfg.sensors)


def _robot_bridge(cfg: SessionConfig) -> list[str]:
    return ["robot-bridge"] if cfg.robot is not None else []


def _audio_feedback(cfg: SessionConfig) -> list[str]:
    return ["audio-feedback"] if cfg.section("audio_feedback") is not None else []


def _lsl_outlet(cfg: SessionConfig) -> list[str]:
    return ["lsl-outlet"] if cfg.section("lsl") is not None else []


REGISTRY = Registry(
    # start order of `fsd up`: the router first, the simulated boxes before the bridges reading them
    services=(
        ServiceEntry("router", "services.router", _router),
        ServiceEntry("simulator", "services.simulator", one_instance("simulator")),
        ServiceEntry("netft-bridge", "services.netft_bridge", _bridges),
        ServiceEntry("robot-bridge", "services.robot_bridge", _robot_bridge),
        ServiceEntry("compensator", "services.compensator", one_instance("compensator")),
        # the tip force as sound (docs/audio.md): after the compensator it listens to
        ServiceEntry("audio-feedback", "services.audio_feedback", _audio_feedback),
        # the sensors and the tip as LSL streams for LabRecorder (docs/lsl.md): after the compensator too
        ServiceEntry("lsl-outlet", "services.lsl_outlet", _lsl_outlet),
        ServiceEntry("recorder", "services.recorder", one_instance("recorder")),
    ),
    sections={
        "simulator": SIMULATOR_SECTION,
        "recorder": RECORDER_SECTION,
        "compensator": COMPENSATOR_SECTION,
        "audio_feedback": AUDIO_FEEDBACK_SECTION,
        "lsl": LSL_SECTION,
        "monitor": MONITOR,
        "dashboard": DASHBOARD,
    },
    messages=(CompensatorStatus, RecorderStatus, ClockSample, SimStatus),
    command_modules=(
        "services.analysis.cli",
        "services.calibration.cli",
        "services.compensator.cli",
        "services.launcher.cli",
        "services.monitor.cli",
        "services.recorder.cli",
        "services.simulator.cli",
    ),
)
