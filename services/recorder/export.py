"""`fsd export`: a trial as tables — one per stream, plus every data stream resampled onto the drill's.

Every table starts with the sample's acquisition time (`fsd_common.timebase`): `t` (s since the
trial's start) and `acq_time` (ns since the Unix epoch, recorder clock); `stamp` (what the sender
wrote), `log_time` (recorder receive) and `publish_time` (the sender's Zenoh time) follow for whoever
needs them. Vectors become named components: `force_x, force_y, force_z` (also torque, tip_force),
`wrench_fx … wrench_tz` (also tool_weight, hand_force, leakage), joint lists `position_<joint>`.

Units and clocks travel with the data: parquet files carry each column's unit and description in
the field metadata (and all of them as JSON under the schema key `fsd`); `.mat` files a `units`
and a `columns` struct next to the tables; csv exports a `<trial>.columns.csv` beside the tables.

The table `resampled` is on the drill rows' acquisition times. Other data streams are interpolated
there only where the quantity is continuous (floats: forces, positions); counters, status words,
flags and booleans take the value of the nearest earlier row (`<stream>.seq` too, for lookup);
text columns are left out. NaN (floats) or -1 (integers) outside a stream's span.

Nothing is made up across a dropout: a drill row whose neighbours in another stream are farther
apart than `max_gap_ns` (GAP_PERIODS periods of the slower of the two streams, the period being the
median interval of each stream's acquisition times) is in that stream's gap: its floats are NaN,
its integers -1, its booleans False, and the column `<stream>_gap` (bool, one per resampled stream)
is True there. A file cut short (a `.part` read up to its damaged tail) exports what could be read,
with a warning; one with no readable message is refused.

`--format rosbag2` is not tables but a ROS 2 bag directory (services/recorder/rosbag.py), under the same
rules for a cut file.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fsd_common.errors import FsdError
from fsd_common.keys import Topics
from fsd_common.trialfile import Trial

FORMATS = ("csv", "parquet", "mat", "rosbag2")
_XYZ = ("x", "y", "z")
_WRENCH = ("fx", "fy", "fz", "tx", "ty", "tz")
_WRENCH_FIELDS = {"wrench", "tool_weight", "hand_force", "leakage", "offset"}
_PAIRS = {"rezero_pose": ("roll", "tilt")}  # two-element fields and their components' names
_TORQUE_FIELDS = {"torque"}
_TIME_COLUMNS = ("t", "acq_time", "stamp", "log_time", "publish_time")
MATLAB_NAME_MAX = 63  # namelengthmax
DIMENSIONLESS = {"in_domain"}  # float columns that are shares, not quantities with a unit
GAP_PERIODS = 2.0  # a hole longer than this many periods of the slower stream is a gap, not interpolated


def table_name(topic: str) -> str:
    """/drill/measured_cf -> drill_measured_cf (a file and MATLAB-safe name)."""
    return matlab_name(topic.strip("/"))


def matlab_name(text: str) -> str:
    """A valid MATLAB identifier: letters, digits and _, starting with a letter, at most 63 long."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", text).strip("_") or "x"
    if not name[0].isalpha():
        name = f"x{name}"
    return name[:MATLAB_NAME_MAX]


def column_unit(column: str) -> str:
    """The SI unit of an exported column ("" for counts, flags, text)."""
    name = column.rpartition(".")[2]  # resampled columns are `<stream>.<column>`
    base, _, comp = name.partition("_")
    if name in _TIME_COLUMNS[1:] or name.endswith(("_ns", "_at", "_stamp")) or re.fullmatch(r"t\d", name):
        return "ns"  # times are integer ns since the Unix epoch (loaded_at, rezero_stamp, a clock exchange's t0..t3)
    if name == "t" or name.endswith("_s"):
        return "s"
    if name.endswith("_hz"):
        return "Hz"
    if name.endswith("_mb"):
        return "MB"
    for f in sorted(_WRENCH_FIELDS, key=len, reverse=True):
        if name.startswith(f + "_"):
            return "N" if name[len(f) + 1:].startswith("f") else "N·m"
    if name.startswith(("force_", "tip_force_")) or name in ("magnitude", "warn_level", "limit_level"):
        return "N"
    if name.startswith("torque_"):
        return "N·m"
    if base in ("position", "velocity"):
        linear = comp in _XYZ
        return ("m" if linear else "rad") + ("" if base == "position" else "/s")
    if name.startswith("rezero_pose_"):
        return "rad"
    return ""


def stream_frame(trial: Trial, topic: str) -> pd.DataFrame:
    """One stream as a flat DataFrame: times first, then the fields (numbers float64/int64, text str)."""
    arrays = trial.arrays(topic)
    cols: dict[str, Any] = {c: arrays[c] for c in ("t", "acq_time")}
    names = arrays.get("name")
    joint_names: list[str] | None = None
    if names is not None and names.ndim == 2 and len(names) and (names == names[0]).all():
        joint_names = [str(x) for x in names[0]]
    for k, v in arrays.items():
        if k in ("t", "acq_time"):
            continue
        if v.ndim == 2:
            if k == "name":
                continue
            n = v.shape[1]
            if joint_names is not None and n == len(joint_names):
                labels = joint_names
            elif n == 3:
                labels = list(_XYZ)
            elif n == 6 and k in _WRENCH_FIELDS:
                labels = list(_WRENCH)
            elif k in _PAIRS and n == len(_PAIRS[k]):
                labels = list(_PAIRS[k])
            else:
                labels = [str(i) for i in range(n)]
            for i, lab in enumerate(labels):
                cols[f"{k}_{lab}"] = v[:, i]
        elif v.dtype == object:
            cols[k] = [_text(x) for x in v]
        else:
            cols[k] = v
    return pd.DataFrame(cols)


def _text(x: Any) -> Any:
    """Object cells as text: lists joined by spaces, maps as JSON (csv, parquet and mat all take it)."""
    if isinstance(x, (list, tuple, np.ndarray)):
        return " ".join(map(str, x))
    if isinstance(x, dict):
        return json.dumps(x, sort_keys=True)
    return x


def resampled_frame(frames: dict[str, pd.DataFrame], base: str) -> pd.DataFrame:
    """Every stream on the acquisition times of stream `base`: floats interpolated, integers and
    booleans from the nearest earlier row, text left out (see the module doc)."""
    b = frames[base]
    t = b["acq_time"].to_numpy(dtype=np.int64)
    out: dict[str, Any] = {"t": b["t"].to_numpy(), "acq_time": t}
    for c in b.columns:
        if c not in ("t", "acq_time") and b[c].dtype != object:
            out[f"{base}.{c}"] = b[c].to_numpy()
    for name, f in frames.items():
        if name == base or "acq_time" not in f or len(f) == 0:
            continue
        order = np.argsort(f["acq_time"].to_numpy(dtype=np.int64), kind="stable")
        ts = f["acq_time"].to_numpy(dtype=np.int64)[order]
        rel_t = (t - t[0]).astype(np.float64) if len(t) else t.astype(np.float64)
        rel_s = (ts - t[0]).astype(np.float64) if len(t) else ts.astype(np.float64)
        prev = np.searchsorted(ts, t, side="right") - 1
        before = prev < 0
        prev = np.clip(prev, 0, None)
        gap = in_gap(t, ts, max_gap_ns(t, ts))
        out[f"{name}_gap"] = gap
        for c in f.columns:
            if c in ("t", "log_time", "publish_time"):
                continue
            col = f[c].to_numpy()[order]
            if col.dtype.kind == "f":
                out[f"{name}.{c}"] = np.where(gap, np.nan, np.interp(rel_t, rel_s, col, left=np.nan, right=np.nan))
            elif col.dtype.kind in "iu":
                out[f"{name}.{c}"] = np.where(before | gap, -1, col[prev]).astype(np.int64)
            elif col.dtype.kind == "b":
                out[f"{name}.{c}"] = np.where(before | gap, False, col[prev])
    return pd.DataFrame(out)


def _period_ns(ts: np.ndarray) -> float:
    """A stream's sample period: the median interval of its (sorted) times; 0 for fewer than two."""
    return float(np.median(np.diff(ts))) if ts.size > 1 else 0.0


def max_gap_ns(base: np.ndarray, other: np.ndarray) -> float:
    """The longest hole of `other` that the base's rows may be interpolated across (module doc)."""
    return GAP_PERIODS * max(_period_ns(np.sort(base)), _period_ns(other))


def in_gap(t: np.ndarray, ts: np.ndarray, max_gap: float) -> np.ndarray:
    """For each time of `t`: whether the samples `ts` (sorted) around it are more than `max_gap` apart
    (a time on a sample is never in a gap; outside the span is not a gap but out of range)."""
    nxt = np.searchsorted(ts, t, side="left")
    inside = (nxt > 0) & (nxt < ts.size)
    nxt_c = np.clip(nxt, 0, max(ts.size - 1, 0))
    prv_c = np.clip(nxt - 1, 0, max(ts.size - 1, 0))
    on_sample = (nxt < ts.size) & (ts[nxt_c] == t)
    return inside & ~on_sample & ((ts[nxt_c] - ts[prv_c]) > max_gap)


def _is_data_stream(topic: str) -> bool:
    return not (topic.startswith((Topics.HEALTH, Topics.RECORDER, Topics.TRIAL))
                or topic.endswith(("/status", "/alarm")))


def column_docs(trial: Trial, topic: str | None, frame: pd.DataFrame) -> dict[str, dict[str, str]]:
    """Per column: its unit and, for the time columns, which clock it is."""
    docs: dict[str, dict[str, str]] = {}
    clocks: dict[str, str] = {}
    if topic is not None:
        acq = trial.acquisition_time(topic)
        meta = trial.channel_metadata.get(topic, {})
        clocks = {
            "t": f"s since the trial's start (start_ns, recorder clock); from acq_time ({acq.method})",
            "acq_time": f"acquisition time, ns since the Unix epoch: {acq.clock}",
            "stamp": "the sender's stamp, ns since the Unix epoch"
                     + (f" ({meta['stamp']}; clock of {meta.get('stamp_clock') or 'the recorder'})"
                        if meta.get("stamp") else ""),
            "log_time": "recorder receive time, ns since the Unix epoch (recorder clock)",
            "publish_time": "the sender's Zenoh timestamp (its clock), ns since the Unix epoch",
        }
    else:
        clocks = {"t": "s since the trial's start, of the base stream's acquisition times",
                  "acq_time": "acquisition time of the base stream's rows, ns since the Unix epoch (recorder clock)"}
    for c in frame.columns:
        unit = column_unit(c)
        kind = frame[c].dtype.kind
        if not unit and (kind in "iub" or (kind == "f" and c.rpartition(".")[2] in DIMENSIONLESS)):
            unit = "1"  # a count, a sequence number, a status word, a flag, a share: dimensionless
        d = {"unit": unit}
        leaf = c.rpartition(".")[2]
        if c in clocks:
            d["description"] = clocks[c]
        elif "." in c and leaf in clocks:
            d["description"] = f"{c.partition('.')[0]}: " + clocks.get(leaf, "")
        docs[c] = d
    return docs


def export_trial(trial: Trial, fmt: str, out_dir: Path, *, base_topic: str = Topics.measured_cf("drill")) -> list[Path]:
    """Write the trial's tables into `out_dir` (for `rosbag2`: make `out_dir` a ROS 2 bag, which must
    be a new or empty directory); returns the files written."""
    if fmt not in FORMATS:
        raise FsdError(f"--format must be one of {', '.join(FORMATS)}")
    if not trial.complete and not any(trial.counts.values()):
        raise FsdError(f"{trial.path}: cut short ({trial.error}) before any readable message: nothing to export")
    if fmt == "rosbag2":  # out_dir becomes the bag: services/recorder/rosbag.py
        from services.recorder.rosbag import export_rosbag2

        return export_rosbag2(trial, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frames: dict[str, pd.DataFrame] = {}
    topic_of: dict[str, str | None] = {}
    for topic in trial.fsd_topics:  # foreign copies (the foxglove.Log of the events) are not tables
        try:
            frames[table_name(topic)] = stream_frame(trial, topic)
        except Exception as exc:
            raise FsdError(f"{trial.path}: {topic}: cannot export: {exc}") from None
        topic_of[table_name(topic)] = topic
    base = table_name(base_topic)
    if base not in frames:
        candidates = [n for n, f in frames.items() if n.endswith("measured_cf") and len(f)]
        base = candidates[0] if candidates else ""
    if base:
        # the data streams only: health, status, events and clock samples make no sense resampled
        data = {table_name(t): frames[table_name(t)] for t in trial.fsd_topics if _is_data_stream(t)}
        data[base] = frames[base]
        frames["resampled"] = resampled_frame(data, base)
        topic_of["resampled"] = None
    docs = {name: column_docs(trial, topic_of[name], f) for name, f in frames.items()}
    stem = trial.path.name.removesuffix(".part").removesuffix(".mcap")
    written: list[Path] = []
    if fmt == "csv":
        for name, f in frames.items():
            p = out_dir / f"{stem}.{name}.csv"
            f.to_csv(p, index=False)
            written.append(p)
        rows = [{"table": n, "column": c, **{"unit": "", "description": ""}, **d}
                for n, cols in docs.items() for c, d in cols.items()]
        p = out_dir / f"{stem}.columns.csv"
        pd.DataFrame(rows, columns=["table", "column", "unit", "description"]).to_csv(p, index=False)
        written.append(p)
    elif fmt == "parquet":
        for name, f in frames.items():
            p = out_dir / f"{stem}.{name}.parquet"
            _write_parquet(f, p, docs[name], {"trial": trial.trial_id, "table": name,
                                             "topic": topic_of[name] or "", "start_ns": str(trial.start_ns)})
            written.append(p)
    else:
        p = out_dir / f"{stem}.mat"
        _write_mat(trial, frames, docs, p)
        written.append(p)
    return written


def _write_parquet(frame: pd.DataFrame, path: Path, docs: dict[str, dict[str, str]], about: dict[str, str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(frame, preserve_index=False)
    fields = [f.with_metadata({k.encode(): v.encode() for k, v in docs.get(f.name, {}).items()})
              for f in table.schema]
    meta = dict(table.schema.metadata or {})
    meta[b"fsd"] = json.dumps({**about, "columns": docs}, ensure_ascii=False).encode()
    pq.write_table(table.cast(pa.schema(fields, metadata=meta)), path)


def _write_mat(trial: Trial, frames: dict[str, pd.DataFrame], docs: dict[str, dict[str, dict[str, str]]],
               path: Path) -> None:
    from scipy.io import savemat

    doc: dict[str, Any] = {}
    units: dict[str, Any] = {}
    described: dict[str, Any] = {}
    for name, f in frames.items():
        names = _unique_names(list(f.columns))
        doc[name] = {names[c]: _mat_col(f[c]) for c in f.columns}
        units[name] = {names[c]: docs[name][c]["unit"] for c in f.columns}
        described[name] = {names[c]: docs[name][c].get("description", "") for c in f.columns}
    doc["units"] = units
    doc["columns"] = described
    doc["metadata"] = _mat_value(trial.metadata)
    savemat(path, doc, long_field_names=True, do_compression=True)


def _unique_names(columns: list[str]) -> dict[str, str]:
    """Column -> MATLAB field name (`wrist_measured_cf.force_z` -> `wrist_measured_cf__force_z`)."""
    out: dict[str, str] = {}
    used: set[str] = set()
    for c in columns:
        base = matlab_name(c.replace(".", "__"))
        name, i = base, 1
        while name in used:
            i += 1
            name = f"{base[: MATLAB_NAME_MAX - len(str(i)) - 1]}_{i}"
        used.add(name)
        out[c] = name
    return out


def _mat_value(v: Any) -> Any:
    """Metadata as MATLAB structs: JSON strings parsed, keys made valid names, None as []."""
    if isinstance(v, str):
        s = v.strip()
        if s[:1] in ("{", "["):
            try:
                return _mat_value(json.loads(s))
            except ValueError:
                return v
        return v
    if isinstance(v, dict):
        names = _unique_names([str(k) for k in v])
        return {names[str(k)]: _mat_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        items = [_mat_value(x) for x in v]
        if items and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in items):
            return np.asarray(items, dtype=float)
        arr = np.empty(len(items), dtype=object)
        for i, x in enumerate(items):
            arr[i] = x
        return arr
    if v is None:
        return np.zeros(0)
    return v


def _mat_col(s: pd.Series) -> Any:
    if s.dtype == object:
        return np.array([str(x) for x in s], dtype=object)
    return s.to_numpy()


def read_export(path: Path) -> pd.DataFrame:
    """Read one exported csv/parquet table back (for tests and notebooks)."""
    if path.suffix == ".parquet":
        return pd.read_parquet(path)
    return pd.read_csv(path)
