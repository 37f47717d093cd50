"""`fsd export --format rosbag2`: a trial as a ROS 2 bag directory (MCAP storage, CDR messages).

rosbags (pure Python, maintained) writes the bag, `metadata.yaml` included, and serializes the
messages; the ROS 2 types come from its typestore (`DISTRO`), fsd's own from `fsd_msgs`, whose
definitions are `fsd_common.schemagen.ros_msg_text` (shipped as schemas/fsd_msgs/msg/*.msg).

Each fsd topic becomes (topics keep their names; a character ROS 2 refuses in a name, such as the
`-` of `/health/netft-bridge/drill`, becomes `_`):

- `/<sensor>/measured_cf` (fsd.WrenchSample): `geometry_msgs/msg/WrenchStamped`, frame_id the sample's `frame`;
- `/tip/measured_cf` (fsd.TipForce): `geometry_msgs/msg/WrenchStamped`, the tip force as a point force at the
  tip (torque 0), drill sensor axes, frame_id `drill`;
- `/robot/measured_js` (fsd.JointState): `sensor_msgs/msg/JointState` (names, positions, velocities);
- `/health/<service>/<name>` (fsd.Health): `diagnostic_msgs/msg/DiagnosticArray`, one status (level from
  `state`; values `state`, `rate_hz` and the counters);
- `/trial/event` (fsd.TrialEvent): `rcl_interfaces/msg/Log` (ROS 2's log type; the text of `/trial/log`);
- each of these also on `<topic>/fsd` as `fsd_msgs/msg/<Name>`: the whole record;
- any other fsd topic (`/sim/truth`, `/tip/alarm`, `/recorder/clock`, `/<service>/status`): only
  `fsd_msgs/msg/<Name>`, on the topic itself.

Times: every message's log time and `header.stamp` (or `stamp` of a Log) is its acquisition time
(`Trial.acquisition_time`: ns, recorder clock), so `ros2 bag play` replays in sensor time; the
`stamp` field of the fsd_msgs record keeps what the sender wrote. Messages go into the bag in
acquisition-time order. Topics with a schema fsd does not define (the `foxglove.Log` copy of the
events, `/trial/log`) are left out and named in the bag's custom data (`fsd.skipped`); the trial's
metadata records go there too, as JSON (`fsd.metadata.<name>`). A file recorded by an older fsd,
whose records lack a field today's type has, exports with that field empty, named in
`fsd.defaulted` (`stored_messages`).
"""

from __future__ import annotations

import json
import re
import shutil
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fsd_common.errors import CodecError, FsdError
from fsd_common.messages import Health, JointState, Message, TipForce, TrialEvent, WrenchSample
from fsd_common.schemagen import RosField, has_header, ros_fields, ros_msg_text, ros_type_name
from fsd_common.trialfile import Trial
from services.recorder.conventions import WARNING, foxglove_log

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

DISTRO = "ros2_jazzy"  # the typestore of the standard types (rosbags.typesys.Stores): the current LTS
BAG_VERSION: typing.Literal[8] = 8  # rosbag2 metadata version 8: Jazzy's
COMPANION = "/fsd"  # `<topic>/fsd`: the whole record beside a standard type
TIP_FRAME = "drill"  # TipForce.force is in the drill sensor's frame
_NS = 1_000_000_000
_TOKEN_BAD = re.compile(r"[^A-Za-z0-9_]")
_HEALTH_LEVELS = {"ok": 0, "degraded": 1, "error": 2}  # DiagnosticStatus OK, WARN, ERROR; else STALE (3)
_LOG_INFO, _LOG_WARN = 20, 30  # rcl_interfaces/msg/Log levels

Make = Callable[[Message, int], object]


def ros_topic(topic: str) -> str:
    """A trial topic as a valid ROS 2 topic name: every character but letters, digits and `_` of
    a name token becomes `_`; a token that starts with a digit gets a leading `_`."""
    tokens = [_TOKEN_BAD.sub("_", t) for t in topic.strip("/").split("/") if t]
    return "/" + "/".join(f"_{t}" if t[0].isdigit() else t for t in tokens)


def typestore() -> Typestore:
    """The ROS 2 types (`DISTRO`'s) plus every fsd_msgs type."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from fsd_common.messages import all_message_types

    store = get_typestore(Stores(DISTRO))
    for cls in all_message_types().values():
        store.register(get_types_from_msg(ros_msg_text(cls), ros_type_name(cls)))
    return store


@dataclass(frozen=True, slots=True)
class View:
    """One bag topic made from a trial topic: its name, ROS type and the maker of each message."""

    topic: str
    msgtype: str
    make: Make


class _Builders:
    """Makers of ROS messages (instances of the typestore's classes) from fsd messages."""

    def __init__(self, store: Typestore) -> None:
        self.store = store
        t = store.types
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.Vector3, self.Wrench = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Wrench"]

    def header(self, acq_ns: int, frame_id: str) -> Any:
        return self.Header(stamp=self.Time(sec=acq_ns // _NS, nanosec=acq_ns % _NS), frame_id=frame_id)

    def views(self, cls: type[Message], topic: str) -> list[View]:
        """The bag topics of one trial topic: its standard type (if one fits) and the fsd_msgs record."""
        base = ros_topic(topic)
        std = self.standard(cls)
        full = View(base + COMPANION if std else base, ros_type_name(cls), self.record(cls))
        return [View(base, std[0], std[1]), full] if std else [full]

    def standard(self, cls: type[Message]) -> tuple[str, Make] | None:
        t = self.store.types
        if cls is WrenchSample or cls is TipForce:
            ws = t["geometry_msgs/msg/WrenchStamped"]
            zero = self.Vector3(x=0.0, y=0.0, z=0.0)

            def wrench(m: Any, acq: int) -> object:
                f = m.force
                torque = self.Vector3(x=m.torque[0], y=m.torque[1], z=m.torque[2]) if cls is WrenchSample else zero
                return ws(header=self.header(acq, _frame_id(cls, m)),
                          wrench=self.Wrench(force=self.Vector3(x=f[0], y=f[1], z=f[2]), torque=torque))

            return "geometry_msgs/msg/WrenchStamped", wrench
        if cls is JointState:
            js = t["sensor_msgs/msg/JointState"]
            empty = np.zeros(0, dtype=np.float64)

            def joints(m: Any, acq: int) -> object:
                return js(header=self.header(acq, ""), name=list(m.name),
                          position=np.asarray(m.position, dtype=np.float64),
                          velocity=np.asarray(m.velocity, dtype=np.float64), effort=empty)

            return "sensor_msgs/msg/JointState", joints
        if cls is Health:
            arr, status, kv = (t["diagnostic_msgs/msg/DiagnosticArray"], t["diagnostic_msgs/msg/DiagnosticStatus"],
                               t["diagnostic_msgs/msg/KeyValue"])

            def diagnostics(m: Any, acq: int) -> object:
                values = [kv(key="state", value=m.state), kv(key="rate_hz", value=repr(m.rate_hz))]
                values += [kv(key=k, value=str(v)) for k, v in m.counters.items()]
                return arr(header=self.header(acq, ""), status=[status(
                    level=_HEALTH_LEVELS.get(m.state, 3), name=f"{m.service}/{m.name}",
                    message=m.last_error or m.state, hardware_id="", values=values)])

            return "diagnostic_msgs/msg/DiagnosticArray", diagnostics
        if cls is TrialEvent:
            log = t["rcl_interfaces/msg/Log"]

            def event(m: Any, acq: int) -> object:
                fox = foxglove_log(m)
                return log(stamp=self.Time(sec=acq // _NS, nanosec=acq % _NS),
                           level=_LOG_WARN if fox["level"] == WARNING else _LOG_INFO,
                           name=fox["name"], msg=fox["message"], file="", function="", line=0)

            return "rcl_interfaces/msg/Log", event
        return None

    def record(self, cls: type[Message]) -> Make:
        """The fsd_msgs/msg/<Name> maker of `cls`: every field (`ros_fields`), header first."""
        typ = self.store.types[ros_type_name(cls)]
        convs = [(r.name, r.source, _converter(r)) for r in ros_fields(cls)]
        header = has_header(cls)

        def make(m: Message, acq: int) -> object:
            kw = {name: conv(getattr(m, source)) for name, source, conv in convs}
            if header:
                kw["header"] = self.header(acq, _frame_id(cls, m))
            return typ(**kw)

        return make


def _frame_id(cls: type[Message], m: Any) -> str:
    if cls is WrenchSample:
        return str(m.frame)
    return TIP_FRAME if cls is TipForce else ""


_ARRAY_DTYPES = {"float64": np.float64, "int64": np.int64, "bool": np.bool_, "uint8": np.uint8}


def _converter(r: RosField) -> Callable[[Any], Any]:
    """A field's value as rosbags takes it: numbers and text as they are, numeric arrays as numpy
    arrays, string arrays as lists, a free-form map as JSON text (`ros_fields` says which)."""
    if r.part == "json":
        return lambda v: json.dumps(v, sort_keys=True, ensure_ascii=False)
    element, bracket, _ = r.ros_type.partition("[")
    pick: Callable[[Any], Any] = {"keys": lambda v: list(v), "values": lambda v: list(v.values())}.get(
        r.part, lambda v: v)
    if not bracket:
        return pick
    if element == "string":
        return lambda v: list(pick(v))
    dtype = _ARRAY_DTYPES[element]
    if element == "uint8":
        return lambda v: np.frombuffer(bytes(v), dtype=np.uint8).copy()
    return lambda v: np.asarray(pick(v), dtype=dtype)


def check_out_dir(out: Path) -> None:
    """A bag directory must be new (or empty): FsdError naming it otherwise."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        what = "is not a directory" if not out.is_dir() else "exists and is not empty"
        raise FsdError(f"{out}: {what}: --format rosbag2 writes a new bag directory, give an --out that does not "
                       "exist yet")


def export_rosbag2(trial: Trial, out: Path) -> list[Path]:
    """Write the trial as a ROS 2 bag into the new directory `out` (module doc); returns its
    metadata.yaml and MCAP file. A failed export leaves no half-written bag behind."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    check_out_dir(out)
    store = typestore()
    builders = _Builders(store)
    topics: list[tuple[list[View], list[Message], np.ndarray]] = []  # per trial topic
    names: list[str] = []
    defaulted: dict[str, list[str]] = {}
    for topic in trial.fsd_topics:
        try:
            msgs, missing = stored_messages(trial, topic)
            if missing:
                defaulted[topic] = missing
            acq = trial.acquisition_time(topic).ns.astype(np.int64)
            views = builders.views(trial.message_class(topic), topic)
        except Exception as exc:
            raise FsdError(f"{trial.path}: {topic}: cannot export: {exc}") from None
        if len(acq) != len(msgs):
            raise FsdError(f"{trial.path}: {topic}: {len(msgs)} messages but {len(acq)} acquisition times")
        if len(acq) and acq.min() < 0:
            raise FsdError(f"{trial.path}: {topic}: an acquisition time before 1970: not a bag timestamp")
        topics.append((views, msgs, acq))
        names.append(topic)
    bag_topics = [v.topic for views, _, _ in topics for v in views]
    clash = sorted({n for n in bag_topics if bag_topics.count(n) > 1})
    if clash:
        raise FsdError(f"{trial.path}: topics {', '.join(clash)} would be the same ROS 2 topic (ROS names take "
                       "only letters, digits and _)")

    given_empty = out.exists()
    if given_empty:
        out.rmdir()  # empty (check_out_dir): the writer makes it
    writer = Writer(out, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)  # zstd MCAP chunks, as ROS 2 writes
    # what a sensor publisher offers: reliable, volatile, keep last 10 (`ros2 bag play` offers it again)
    never = QosTime(0, 0)
    qos = [Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, never, never,
               QosLiveliness.AUTOMATIC, never, False)]
    opened = False
    try:
        writer.open()
        opened = True  # the directory is the writer's own from here: removed again if anything fails
        conns = [[writer.add_connection(v.topic, v.msgtype, typestore=store, offered_qos_profiles=qos)
                  for v in views] for views, _, _ in topics]
        for key, value in _custom_data(trial, defaulted).items():
            writer.set_custom_data(key, value)
        none = np.zeros(0, np.int64)
        sizes = [len(acq) for _, _, acq in topics]
        times = np.concatenate([acq for _, _, acq in topics] or [none])
        which = np.repeat(np.arange(len(topics)), sizes)
        index = np.concatenate([np.arange(n) for n in sizes] or [none])
        serialize = store.serialize_cdr
        for k in np.lexsort((index, which, times)):  # acquisition-time order, ties in topic and file order
            i, j, t = int(which[k]), int(index[k]), int(times[k])
            views, msgs, _ = topics[i]
            m = msgs[j]
            for v, conn in zip(views, conns[i], strict=True):
                try:
                    data = serialize(v.make(m, t), v.msgtype)
                except Exception as exc:
                    raise FsdError(f"{trial.path}: {names[i]}: message {j + 1} cannot be written as {v.msgtype}: "
                                   f"{type(exc).__name__}: {exc}") from None
                writer.write(conn, t, data)
        writer.close()
    except BaseException as exc:
        writer.abort()
        if opened:
            shutil.rmtree(out, ignore_errors=True)
        if given_empty and not out.exists():
            out.mkdir()  # as it was given
        if isinstance(exc, Exception) and not isinstance(exc, (FsdError, OSError)):
            raise FsdError(f"{trial.path}: cannot write the ROS 2 bag {out}: {type(exc).__name__}: {exc}") from exc
        raise
    return [out / "metadata.yaml", *sorted(out.glob("*.mcap"))]


def stored_messages(trial: Trial, topic: str) -> tuple[list[Message], list[str]]:
    """The messages of `topic` as today's classes, and the fields a record lacked: a file recorded by
    an older fsd (a status with fewer fields) gets those fields' empty values (0, "", empty arrays
    and maps), fields today's class no longer has are left out, and the bag says so
    (`fsd.defaulted`). A value of the wrong type is still refused (CodecError)."""
    try:
        return trial.messages(topic), []
    except CodecError:
        pass
    cls = trial.message_class(topic)
    hints = typing.get_type_hints(cls)
    empty = {name: _empty(tp) for name, tp in hints.items() if name in {n for n, _ in cls._fields}}
    missing: dict[str, None] = {}
    out = []
    for raw in trial.raw(topic):
        d = trial.wire_fields(raw)
        for name in empty:
            if name not in d:
                missing[name] = None
        out.append(cls.from_dict({name: d.get(name, value) for name, value in empty.items()}))
    return out, list(missing)


def _empty(tp: Any) -> Any:
    """The empty value of a message field type (what a field missing from an old record becomes)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        return tuple(_empty(a) for a in args)
    if origin is list:
        return ()
    if origin is dict:
        return {}
    return {int: 0, float: 0.0, str: "", bool: False, bytes: b""}[tp]


def _custom_data(trial: Trial, defaulted: dict[str, list[str]]) -> dict[str, str]:
    """What the bag's metadata.yaml says about its trial: where it came from, which time is which,
    what was left out or filled in, and the trial's metadata records (JSON)."""
    skipped = [t for t in trial.topics if t not in trial.fsd_topics]
    data = {
        "fsd.trial": trial.trial_id,
        "fsd.label": trial.label,
        "fsd.source": trial.path.name,
        "fsd.start_ns": str(trial.start_ns),
        "fsd.complete": "true" if trial.complete else f"false: cut short ({trial.error})",
        "fsd.time": "log time and header.stamp: acquisition time, ns since the Unix epoch (recorder clock); "
                    "the fsd_msgs field stamp: the sender's stamp",
        "fsd.skipped": ", ".join(skipped),
        "fsd.defaulted": "; ".join(f"{t}: {', '.join(f)} (not in the recorded messages: empty)"
                                   for t, f in defaulted.items()),
    }
    for name, record in sorted(trial.metadata.items()):
        data[f"fsd.metadata.{name}"] = json.dumps(record, sort_keys=True, ensure_ascii=False)
    return data
