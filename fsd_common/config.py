"""Session config: one YAML file per experiment session, checked at load.

A bad file never half-starts a session: unknown keys, wrong types and bad values raise
`ConfigError(file, key, reason)` and the CLI exits with status 2.

The backbone sections (session, data_dir, zenoh, sensors, robot, rig) are specified here. The
sections of services and tools (recorder, compensator, simulator, monitor, dashboard) are specified
with them and handed in as `sections` (the table in services/registry.py); without it, the installed
registry (`fsd_common.registry.installed()`) supplies them.
"""

from __future__ import annotations

import hashlib
import importlib.util
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from fsd_common import rig
from fsd_common.errors import ConfigError
from fsd_common.keys import check_name

# The session a command uses without --config (or `fsd up` without a file): this path, relative to
# the working directory, as in a checkout of the repository; anywhere else, the same file as
# installed with fsd (`packaged_session`). A packaged session keeps a relative data_dir under the
# user's home directory (./fsd-data -> ~/fsd-data), never inside the installation.
DEFAULT_SESSION_FILE = "deploy/sessions/sim.yaml"


def packaged_deploy_dir() -> Path:
    """Where fsd's copy of deploy/ is installed: the package data `services/launcher/deploy`
    (in a checkout, a symlink to deploy/), found without importing the launcher."""
    spec = importlib.util.find_spec("services")
    roots = list(spec.submodule_search_locations or []) if spec is not None else []
    base = Path(roots[0]) if roots else Path(__file__).parent.parent / "services"
    return base / "launcher" / "deploy"


def packaged_session(name: str = "sim") -> Path:
    """A session file that ships with fsd (deploy/sessions/NAME.yaml: sim, lab)."""
    return packaged_deploy_dir() / "sessions" / f"{name}.yaml"


def default_session_file() -> str:
    """DEFAULT_SESSION_FILE when it exists here (the repository root), else the packaged one."""
    if Path(DEFAULT_SESSION_FILE).is_file():
        return DEFAULT_SESSION_FILE
    return str(packaged_session("sim"))


def is_packaged(file: str | os.PathLike[str]) -> bool:
    """Whether `file` is one of the session files installed with fsd (by its path, not its target:
    deploy/sessions/sim.yaml in the checkout itself is not)."""
    if not os.path.isfile(file):
        return False
    where = Path(os.path.abspath(file)).parent
    return where == Path(os.path.abspath(packaged_deploy_dir() / "sessions"))


# --- a small declarative spec --------------------------------------------------------------------

_TYPE_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false",
               dict: "a mapping", list: "a list"}


@dataclass(frozen=True)
class Field:
    """One config value: its type, whether it is required, its default and an extra check."""

    type: type
    required: bool = False
    default: Any = None
    check: Callable[[Any], str | None] | None = None  # returns a reason when the value is bad
    doc: str = ""


@dataclass(frozen=True)
class Section:
    """A mapping with known keys; `each` makes it a mapping of names to sub-sections."""

    fields: Mapping[str, Field | Section] = field(default_factory=dict)
    required: bool = False
    each: Section | None = None
    open: bool = False  # accept keys not listed (free-form settings passed through)
    doc: str = ""
    # cross-field rules, checked at load: each returns (key, reason) when the section is inconsistent
    rules: tuple[Callable[[dict[str, Any]], tuple[str, str] | None], ...] = ()


def validate(spec: Section, value: Any, file: str, path: str) -> dict[str, Any]:
    """Check `value` against `spec` and return it with defaults filled in."""
    if value is None:
        value = {}
    if not isinstance(value, dict):
        raise ConfigError(file, path, f"expected a mapping, got {_describe(value)}")
    if spec.each is not None:
        each = {}
        for name, sub in value.items():
            key = f"{path}.{name}" if path else str(name)
            if not isinstance(name, str):  # YAML `1:` is the integer 1: a topic /1/... nobody meant
                raise ConfigError(file, key, f"a name must be text, got the {_describe(name)}; "
                                             "quote it or give a word (e.g. drill)")
            try:
                check_name("section", str(name))
            except ValueError as exc:
                raise ConfigError(file, key, str(exc)) from None
            each[str(name)] = validate(spec.each, sub, file, key)
        return each
    out: dict[str, Any] = {}
    for name, sub in spec.fields.items():
        key = f"{path}.{name}" if path else name
        if name not in value:
            if sub.required:
                raise ConfigError(file, key, "required key is missing")
            if isinstance(sub, Section):
                if sub.each is None:
                    out[name] = validate(sub, {}, file, key)
                continue
            if sub.default is not None:
                out[name] = sub.default
            continue
        v = value[name]
        if isinstance(sub, Section):
            out[name] = validate(sub, v, file, key)
            continue
        out[name] = _check_field(sub, v, file, key)
    unknown = [k for k in value if k not in spec.fields]
    if unknown and not spec.open:
        key = f"{path}.{unknown[0]}" if path else str(unknown[0])
        known = ", ".join(spec.fields) or "none"
        raise ConfigError(file, key, f"unknown key (known here: {known})")
    for k in unknown:
        out[k] = value[k]
    for rule in spec.rules:
        broken = rule(out)
        if broken is not None:
            key, reason = broken
            raise ConfigError(file, f"{path}.{key}" if path else key, reason)
    return out


def _check_field(f: Field, v: Any, file: str, key: str) -> Any:
    ok = isinstance(v, f.type) and not (f.type in (int, float) and isinstance(v, bool))
    if f.type is float and isinstance(v, int) and not isinstance(v, bool):
        try:
            v, ok = float(v), True
        except OverflowError:  # an integer beyond any float
            raise ConfigError(file, key, f"must be a finite number, got an integer of {len(str(v))} digits") from None
    if not ok:
        raise ConfigError(file, key, f"expected {_TYPE_NAMES.get(f.type, f.type.__name__)}, got {_describe(v)}")
    if f.type is float and not math.isfinite(v):
        raise ConfigError(file, key, f"must be a finite number, got {v}")
    if f.check is not None:
        reason = f.check(v)
        if reason:
            raise ConfigError(file, key, reason)
    return v


def _describe(v: Any) -> str:
    return f"{type(v).__name__} {v!r}" if not isinstance(v, (dict, list)) else type(v).__name__


# --- reusable checks ------------------------------------------------------------------------------


MAX_VALUE = 1e12  # no setting of fsd is meaningfully larger, in any unit it uses


def positive(v: float) -> str | None:
    return None if 0 < v <= MAX_VALUE else f"must be > 0 and <= {MAX_VALUE:g}"


def non_negative(v: float) -> str | None:
    return None if 0 <= v <= MAX_VALUE else f"must be >= 0 and <= {MAX_VALUE:g}"


def in_range(lo: float, hi: float) -> Callable[[float], str | None]:
    return lambda v: None if lo <= v <= hi else f"must be between {lo} and {hi}"


def one_of(*choices: str) -> Callable[[str], str | None]:
    return lambda v: None if v in choices else f"must be one of {', '.join(choices)}"


def host_port(v: str) -> str | None:
    try:
        parse_host_port(v)
    except ValueError as exc:
        return str(exc)
    return None


def parse_host_port(v: str) -> tuple[str, int]:
    host, sep, port = v.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"expected host:port, got {v!r}")
    return host, int(port)


def zenoh_endpoint(v: str) -> str | None:
    proto, sep, rest = v.partition("/")
    if not sep or proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream"):
        return f"expected a zenoh endpoint like tcp/127.0.0.1:7447, got {v!r}"
    if proto != "unixsock-stream":
        return host_port(rest.split("#")[0])
    return None


def session_name(v: str) -> str | None:
    try:
        check_name("session", v)
    except ValueError as exc:
        return str(exc)
    return None


def _six_positive(v: list[Any]) -> str | None:
    if len(v) != 6 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and 0 < x < math.inf
                              for x in v):
        return "must be six finite numbers > 0 (N, N, N, N·m, N·m, N·m)"
    return None


# --- the backbone spec ----------------------------------------------------------------------------

SENSOR = Section(
    {
        "address": Field(str, required=True, check=host_port, doc="host:port of the box's RDT UDP port"),
        "http_port": Field(int, default=80, check=in_range(1, 65535), doc="port of netftapi2.xml"),
        "counts_per_force": Field(float, check=in_range(1e-3, 1e12),
                                  doc="counts per N; with counts_per_torque, no HTTP"),
        "counts_per_torque": Field(float, check=in_range(1e-3, 1e12), doc="counts per N·m"),
        "rate_hz": Field(float, default=100.0, check=in_range(1, 7000),
                         doc="the box's RDT rate (1..7000 Hz), for health and the plausibility window"),
        "rdt_buffer_size": Field(int, default=1, check=in_range(1, 40),
                                 doc="1: RDT real-time mode (a datagram per record); k > 1: buffered mode, "
                                     "k records per datagram (set the same on the box's web page)"),
        "frame": Field(str, doc="sensor frame name (default: the sensor name)"),
        "stall_timeout_s": Field(float, default=0.25, check=in_range(0.01, 60.0),
                                 doc="silence after which the bridge re-sends the start request"),
        "rated_range": Field(list, check=_six_positive,
                             doc="calibrated range [Fx, Fy, Fz, Tx, Ty, Tz] in N and N·m, for boxes whose "
                                 "netftapi2.xml has no cfgmr (overrides it)"),
    }
)


ROBOT = Section(
    {
        "adapter": Field(str, default="udp", check=one_of("udp", "rosbridge")),
        "address": Field(str, check=host_port, doc="udp: host:port of the robot controller"),
        "rate_hz": Field(float, default=100.0, check=in_range(1, 10_000), doc="expected rate, for health"),
        "host": Field(str, default="127.0.0.1", doc="rosbridge: host"),
        "port": Field(int, default=9090, check=in_range(1, 65535), doc="rosbridge: port"),
        "namespace": Field(str, default="/REMS/Research", doc="rosbridge: CRTK namespace"),
        "measured_cp": Field(str, default="measured_cp", check=lambda v: None if v else "must not be empty",
                             doc="rosbridge: pose topic (relative)"),
        "measured_js": Field(str, default="measured_js", doc="rosbridge: joint topic (relative), '' = none"),
        "operating_state": Field(str, default="operating_state", doc="rosbridge: state topic (relative)"),
        "position_scale": Field(float, default=0.001, check=positive, doc="rosbridge: m per pose unit (mm)"),
        "send_tip": Field(bool, default=False, doc="compensator sends the tip wrench to the robot"),
        "stale_after_s": Field(float, default=0.5, check=positive, doc="no state for this long: health error"),
    }
)

ZENOH = Section(
    {
        "router": Field(str, required=True, check=zenoh_endpoint, doc="endpoint of the session's router"),
        "config": Field(dict, default={}, doc="further zenoh settings, inserted as JSON5 paths"),
        "credentials": Field(str, doc="file with `user:` and `password:` (never the session file itself)"),
        "listen": Field(list, doc="router: extra endpoints to listen on (e.g. the lab network)"),
        "lease_ms": Field(int, default=3000, check=in_range(100, 600_000),
                          doc="transport lease (link-loss detection)"),
        "router_config": Field(str, doc="router: a zenoh JSON5 config file (ACL, auth, TLS)"),
    },
    required=True,
)

# the rig's geometry as the lab knows it (fsd_common/rig.py): recorded into every trial
def _rig_triple(v: Any) -> str | None:
    if not isinstance(v, list) or len(v) != 3:
        return "must be a list of 3 numbers"
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        return "must be a list of 3 finite numbers"
    return None


def _small_offset(v: Any) -> str | None:
    bad = _rig_triple(v)
    if bad is None and any(abs(x) > 2.0 for x in v):
        return "must be within ±2 m (a drill sensor sits centimetres from the wrist sensor)"
    return bad


def _angles(v: Any) -> str | None:
    bad = _rig_triple(v)
    if bad is None and any(abs(x) > 360.0 for x in v):
        return "must be degrees within ±360"
    return bad


def _tip_offset(v: Any) -> str | None:
    return None if 0.0 < v <= 1.0 else "must be in (0, 1] m (drill sensor origin to burr tip)"


def _convention(v: Any) -> str | None:
    return None if v in rig.CONVENTIONS else f"must be one of {', '.join(rig.CONVENTIONS)}"


def _serials(v: Any) -> str | None:
    if not isinstance(v, dict) or not all(isinstance(k, str) and isinstance(x, (str, int)) for k, x in v.items()):
        return "must map sensor names to serial numbers"
    return None


RIG = Section(
    {
        "tip_offset_m": Field(float, check=_tip_offset, doc="drill sensor origin to the burr tip along the tool axis, m"),
        "drill_in_wrist_xyz_m": Field(list, check=_small_offset,
                                      doc="drill sensor origin in the wrist sensor frame [x, y, z], m"),
        "drill_in_wrist_rpy_deg": Field(list, check=_angles,
                                        doc="drill sensor axes in the wrist sensor frame, [roll, pitch, yaw] "
                                            "deg, R = Rz(yaw)·Ry(pitch)·Rx(roll)"),
        "roll_tilt_convention": Field(str, default=rig.DEFAULT_CONVENTION, check=_convention,
                                      doc="how the robot composes roll and tilt: roll-tilt = Rx(roll)·Ry(tilt), "
                                          "tilt-roll = Ry(tilt)·Rx(roll)"),
        "serials": Field(dict, default={}, check=_serials, doc="sensor serial numbers, e.g. {drill: FT12345}"),
        "burr_radius_m": Field(float, default=0.0, check=rig.check_burr_radius,
                               doc="the burr head's radius (half its diameter), m: the tip force's lever arm is "
                                   "tip_offset_m - burr_radius_m, to the burr's centre"),
        "source": Field(str, default="", doc="where the values come from (e.g. CAD rev C, measured 2026-11-02)"),
    },
    rules=(rig.burr_radius_rule,),
)

BACKBONE: dict[str, Field | Section] = {
    "session": Field(str, required=True, check=session_name),
    "data_dir": Field(str, default="./fsd-data"),
    "zenoh": ZENOH,
    "sensors": Section(each=SENSOR),
    "robot": ROBOT,
    "rig": RIG,
}


def session_spec(sections: Mapping[str, Section] | None = None) -> Section:
    """The spec of a whole session file: the backbone plus the given service and tool sections
    (default: those of the installed registry)."""
    if sections is None:
        from fsd_common.registry import installed

        sections = installed().sections
    clash = sorted(set(sections) & set(BACKBONE))
    if clash:
        raise ValueError(f"service sections {clash} would replace backbone sections")
    return Section({**BACKBONE, **sections})


# --- the loaded config ----------------------------------------------------------------------------


@dataclass(frozen=True)
class SensorConfig:
    name: str
    host: str
    port: int
    http_port: int
    counts_per_force: float | None
    counts_per_torque: float | None
    rate_hz: float
    frame: str
    stall_timeout_s: float
    rated_range: tuple[float, ...] | None = None
    rdt_buffer_size: int = 1

    @property
    def payload_rate_hz(self) -> float:
        """Payloads a second on this sensor's stream: one per record, one per datagram in buffered mode."""
        return self.rate_hz / self.rdt_buffer_size


@dataclass(frozen=True)
class SessionConfig:
    """A checked session config. `raw` holds every section with defaults filled in."""

    path: str
    text: str
    session: str
    router: str
    data_dir: Path
    sensors: dict[str, SensorConfig]
    raw: dict[str, Any]

    @property
    def zenoh(self) -> dict[str, Any]:
        return self.raw["zenoh"]

    @property
    def robot(self) -> dict[str, Any] | None:
        return self.raw.get("robot") if "robot" in self.present else None

    @property
    def present(self) -> frozenset[str]:
        return frozenset(self.raw.get("_present", ()))

    @property
    def rig(self) -> dict[str, Any] | None:
        """The `rig:` section (geometry as the lab knows it, fsd_common/rig.py), None when absent."""
        return self.raw.get("rig") if "rig" in self.present else None

    def section(self, name: str) -> dict[str, Any] | None:
        """A service's section with defaults, or None when the session has none."""
        return self.raw.get(name) if name in self.present else None

    @property
    def config_hash(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]

    def session_dir(self) -> Path:
        return self.data_dir / self.session


def load_config(path: str | os.PathLike[str], sections: Mapping[str, Section] | None = None) -> SessionConfig:
    """Load and check a session YAML; raises ConfigError naming file, key and problem.

    `sections`: the specs of the service and tool sections (services.registry.REGISTRY.sections);
    default: the installed registry's."""
    if str(path) == DEFAULT_SESSION_FILE:
        path = default_session_file()
    file = str(path)
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(file, "", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(file, "", f"not UTF-8 text (byte {exc.start}): save the file as UTF-8") from None
    return parse_config(text, file, sections)


class _UniqueKeyLoader(yaml.SafeLoader):
    """safe_load that refuses a key given twice in one mapping (YAML would keep the last silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice (first on line {seen[key] + 1})", key_node.start_mark)
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def load_yaml(text: str) -> Any:
    """YAML as fsd reads every file it is given: safe types only, no duplicate keys."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass


def parse_config(text: str, file: str = "<string>", sections: Mapping[str, Section] | None = None) -> SessionConfig:
    try:
        doc = load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark else ""
        raise ConfigError(file, where, f"not valid YAML: {getattr(exc, 'problem', exc)}") from None
    except (ValueError, RecursionError) as exc:  # an integer of > 4300 digits; thousands of nested [
        raise ConfigError(file, "", f"not a session file: {exc}") from None
    if not isinstance(doc, dict):
        raise ConfigError(file, "", "expected a mapping at the top level")
    spec = session_spec(sections)
    fields = spec.fields
    raw = validate(spec, doc, file, "")
    raw["_present"] = sorted(k for k in doc if k in fields)
    sensors = {}
    for name, s in raw.get("sensors", {}).items():
        host, port = parse_host_port(s["address"])
        if ("counts_per_force" in s) != ("counts_per_torque" in s):
            raise ConfigError(file, f"sensors.{name}", "give both counts_per_force and counts_per_torque, or neither")
        sensors[name] = SensorConfig(
            name=name, host=host, port=port, http_port=s["http_port"],
            counts_per_force=s.get("counts_per_force"), counts_per_torque=s.get("counts_per_torque"),
            rate_hz=s["rate_hz"], frame=s.get("frame", name), stall_timeout_s=s["stall_timeout_s"],
            rated_range=tuple(float(x) for x in s["rated_range"]) if "rated_range" in s else None,
            rdt_buffer_size=s["rdt_buffer_size"],
        )
    if "robot" in doc and raw["robot"]["adapter"] == "udp" and "address" not in raw["robot"]:
        raise ConfigError(file, "robot.address", "required for adapter udp")
    if "rig" in doc and sensors:  # a serial for a sensor the session does not have: a typo, or a stale copy
        for name in raw["rig"].get("serials", {}):
            if name not in sensors:
                raise ConfigError(file, f"rig.serials.{name}", f"no sensor {name!r} in sensors "
                                                                f"(they are: {', '.join(sensors)})")
    return SessionConfig(
        path=file, text=text, session=raw["session"], router=raw["zenoh"]["router"],
        data_dir=_data_dir(raw["data_dir"], file), sensors=sensors, raw=raw,
    )


def _data_dir(value: str, file: str) -> Path:
    """data_dir as given (relative: to the working directory), except that a packaged session's
    relative data_dir is taken relative to the home directory (not to site-packages or wherever
    `fsd up` happens to be run)."""
    path = Path(value).expanduser()
    if not path.is_absolute() and is_packaged(file):
        return Path.home() / path
    return path


def redacted_text(cfg: SessionConfig) -> str:
    """The session file with anything that looks like a credential blanked (for recorded files)."""
    doc = yaml.safe_load(cfg.text)

    def scrub(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: ("<redacted>" if _secretish(k) else scrub(x)) for k, x in v.items()}
        if isinstance(v, list):
            return [scrub(x) for x in v]
        return v

    return yaml.safe_dump(scrub(doc), sort_keys=False)


def _secretish(key: Any) -> bool:
    k = str(key).lower()
    return any(w in k for w in ("password", "secret", "token", "private_key", "credential"))
