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

import contextlib
import functools
import json
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fsd_common.errors import FsdError
from fsd_common.keys import Topics
from fsd_common.trialfile import Trial

if TYPE_CHECKING:
    import pandas as pd

# A table: column name -> 1-D array of one length, in column order (numbers int64/float64/bool, text
# an object array of str). Only csv goes through pandas: parquet is written by pyarrow and .mat by
# scipy straight from these, so neither pays for importing pandas (docs/recorder.md, issue 29).
Table = dict[str, np.ndarray]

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


def stream_frame(trial: Trial, topic: str) -> Table:
    """One stream as a flat table: times first, then the fields (numbers float64/int64, text str)."""
    arrays = trial.arrays(topic)
    cols: Table = {c: arrays[c] for c in ("t", "acq_time")}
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
            cols[k] = _object_array([_text(x) for x in v])
        else:
            cols[k] = v
    return cols


def _object_array(items: list[Any]) -> np.ndarray:
    out = np.empty(len(items), dtype=object)
    out[:] = items
    return out


def _rows(table: Table) -> int:
    return len(next(iter(table.values()))) if table else 0


def _text(x: Any) -> Any:
    """Object cells as text: lists joined by spaces, maps as JSON (csv, parquet and mat all take it)."""
    if isinstance(x, (list, tuple, np.ndarray)):
        return " ".join(map(str, x))
    if isinstance(x, dict):
        return json.dumps(x, sort_keys=True)
    return x


def resampled_frame(frames: dict[str, Table], base: str) -> Table:
    """Every stream on the acquisition times of stream `base`: floats interpolated, integers and
    booleans from the nearest earlier row, text left out (see the module doc)."""
    b = frames[base]
    t = np.asarray(b["acq_time"], dtype=np.int64)
    out: Table = {"t": b["t"], "acq_time": t}
    for c, v in b.items():
        # the base's own columns all come along (text too: what the pandas-based export wrote under
        # pandas 3, whose text dtype is not `object`; kept so exports stay as they were)
        if c not in ("t", "acq_time"):
            out[f"{base}.{c}"] = v
    for name, f in frames.items():
        if name == base or "acq_time" not in f or _rows(f) == 0:
            continue
        acq = np.asarray(f["acq_time"], dtype=np.int64)
        order = np.argsort(acq, kind="stable")
        ts = acq[order]
        rel_t = (t - t[0]).astype(np.float64) if len(t) else t.astype(np.float64)
        rel_s = (ts - t[0]).astype(np.float64) if len(t) else ts.astype(np.float64)
        prev = np.searchsorted(ts, t, side="right") - 1
        before = prev < 0
        prev = np.clip(prev, 0, None)
        gap = in_gap(t, ts, max_gap_ns(t, ts))
        out[f"{name}_gap"] = gap
        for c, v in f.items():
            if c in ("t", "log_time", "publish_time"):
                continue
            col = v[order]
            if col.dtype.kind == "f":
                out[f"{name}.{c}"] = np.where(gap, np.nan, np.interp(rel_t, rel_s, col, left=np.nan, right=np.nan))
            elif col.dtype.kind in "iu":
                out[f"{name}.{c}"] = np.where(before | gap, -1, col[prev]).astype(np.int64)
            elif col.dtype.kind == "b":
                out[f"{name}.{c}"] = np.where(before | gap, False, col[prev])
    return out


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


def column_docs(trial: Trial, topic: str | None, frame: Table) -> dict[str, dict[str, str]]:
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
    for c, v in frame.items():
        unit = column_unit(c)
        kind = v.dtype.kind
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


class ExportInterrupted(KeyboardInterrupt):
    """Ctrl-C during an export: the files written whole so far (never a half-written one). A
    KeyboardInterrupt, so the CLI's exit 130 still follows; `fsd export` says what was left."""

    def __init__(self, written: list[Path], total: int) -> None:
        super().__init__(f"interrupted after {len(written)} of {total} file(s)")
        self.written, self.total = written, total


def export_trial(trial: Trial, fmt: str, out_dir: Path, *, base_topic: str = Topics.measured_cf("drill"),
                 progress: bool = True) -> list[Path]:
    """Write the trial's tables into `out_dir` (for `rosbag2`: make `out_dir` a ROS 2 bag, which must
    be a new or empty directory); returns the files written.

    Each file is written under a temporary name and renamed when whole. A progress line on stderr
    names the table being written when the export takes more than a second (`progress=False`:
    none). Ctrl-C raises ExportInterrupted with the files already written."""
    if fmt not in FORMATS:
        raise FsdError(f"--format must be one of {', '.join(FORMATS)}")
    if not trial.complete and not any(trial.counts.values()):
        raise FsdError(f"{trial.path}: cut short ({trial.error}) before any readable message: nothing to export")
    if fmt == "rosbag2":  # out_dir becomes the bag: services/recorder/rosbag.py
        from services.recorder.rosbag import export_rosbag2

        return export_rosbag2(trial, out_dir)
    from fsd_common.progress import Progress

    out_dir.mkdir(parents=True, exist_ok=True)
    topics = list(trial.fsd_topics)  # foreign copies (the foxglove.Log of the events) are not tables
    n_files = {"csv": len(topics) + 2, "parquet": len(topics) + 1, "mat": 1}[fmt]
    written: list[Path] = []
    line = Progress(f"exporting {trial.path.name} as {fmt}", total=len(topics) + n_files, delay_s=1.0,
                    show=progress)
    try:
        frames: dict[str, Table] = {}
        topic_of: dict[str, str | None] = {}
        for topic in topics:
            line.step(f"reading {topic}")
            try:
                frames[table_name(topic)] = stream_frame(trial, topic)
            except Exception as exc:
                raise FsdError(f"{trial.path}: {topic}: cannot export: {exc}") from None
            topic_of[table_name(topic)] = topic
        base = table_name(base_topic)
        if base not in frames:
            candidates = [n for n, f in frames.items() if n.endswith("measured_cf") and _rows(f)]
            base = candidates[0] if candidates else ""
        if base:
            # the data streams only: health, status, events and clock samples make no sense resampled
            data = {table_name(t): frames[table_name(t)] for t in topics if _is_data_stream(t)}
            data[base] = frames[base]
            line.update(detail="resampling onto the drill's times")
            frames["resampled"] = resampled_frame(data, base)
            topic_of["resampled"] = None
        docs = {name: column_docs(trial, topic_of[name], f) for name, f in frames.items()}
        stem = trial.path.name.removesuffix(".part").removesuffix(".mcap")

        def write(path: Path, how: Callable[[Path], None]) -> None:
            line.step(f"writing {path.name}")
            _atomic(path, how)
            written.append(path)

        if fmt == "csv":
            for name, f in frames.items():
                write(out_dir / f"{stem}.{name}.csv", functools.partial(_write_csv, f))
            rows = [{"table": n, "column": c, **{"unit": "", "description": ""}, **d}
                    for n, cols in docs.items() for c, d in cols.items()]
            write(out_dir / f"{stem}.columns.csv", functools.partial(_csv_rows, rows))
        elif fmt == "parquet":
            for name, f in frames.items():
                about = {"trial": trial.trial_id, "table": name, "topic": topic_of[name] or "",
                         "start_ns": str(trial.start_ns)}
                write(out_dir / f"{stem}.{name}.parquet",
                      functools.partial(_parquet_to, f, docs[name], about))
        else:
            write(out_dir / f"{stem}.mat", functools.partial(_write_mat, trial, frames, docs))
    except KeyboardInterrupt:
        line.close("interrupted")
        raise ExportInterrupted(written, n_files) from None
    line.close()
    return written


def _atomic(path: Path, how: Callable[[Path], None]) -> None:
    """`how(tmp)`, then rename tmp to `path`: an interrupt or a failure leaves no half-written file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        how(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _write_csv(table: Table, path: Path) -> None:
    import pandas as pd

    pd.DataFrame(table).to_csv(path, index=False)


def _parquet_to(frame: Table, docs: dict[str, dict[str, str]], about: dict[str, str], path: Path) -> None:
    _write_parquet(frame, path, docs, about)


def _csv_rows(rows: list[dict[str, str]], path: Path) -> None:
    import pandas as pd

    pd.DataFrame(rows, columns=["table", "column", "unit", "description"]).to_csv(path, index=False)


def _arrow_column(v: np.ndarray) -> Any:
    """A column as pyarrow stored it from pandas (text as large_string, NaN and None as null), built
    from its buffers: `pa.array` of a numpy array imports pandas to ask whether it is a pandas
    object (0.5 s, more than writing a 10 s trial's tables)."""
    import pyarrow as pa

    n = len(v)
    if v.dtype == object:
        enc = [x.encode() if isinstance(x, str) else None for x in v]
        valid = np.fromiter((e is not None for e in enc), dtype=bool, count=n)
        offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.fromiter((len(e) if e is not None else 0 for e in enc), dtype=np.int64, count=n), out=offsets[1:])
        data = b"".join(e for e in enc if e is not None)
        return pa.Array.from_buffers(pa.large_string(), n, [_validity(valid), pa.py_buffer(offsets), pa.py_buffer(data)],
                                     null_count=int(n - valid.sum()))
    if v.dtype.kind == "b":
        return pa.Array.from_buffers(pa.bool_(), n, [None, pa.py_buffer(np.packbits(v, bitorder="little"))])
    if v.dtype.kind not in "iuf":
        raise TypeError(f"cannot write a {v.dtype} column to parquet")
    values = np.ascontiguousarray(v)
    valid = ~np.isnan(values) if v.dtype.kind == "f" else np.ones(n, dtype=bool)
    return pa.Array.from_buffers(pa.from_numpy_dtype(values.dtype), n, [_validity(valid), pa.py_buffer(values)],
                                 null_count=int(n - valid.sum()))


def _validity(valid: np.ndarray) -> Any:
    """Arrow's validity bitmap (least significant bit first), or None when nothing is null."""
    import pyarrow as pa

    return None if valid.all() else pa.py_buffer(np.packbits(valid, bitorder="little"))


def _write_parquet(frame: Table, path: Path, docs: dict[str, dict[str, str]], about: dict[str, str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns = [_arrow_column(v) for v in frame.values()]
    fields = [pa.field(c, col.type, metadata={k.encode(): x.encode() for k, x in docs.get(c, {}).items()})
              for c, col in zip(frame, columns, strict=True)]
    meta = {b"fsd": json.dumps({**about, "columns": docs}, ensure_ascii=False).encode()}
    table = pa.Table.from_arrays(columns, schema=pa.schema(fields, metadata=meta))
    pq.write_table(table, path)


def _write_mat(trial: Trial, frames: dict[str, Table], docs: dict[str, dict[str, dict[str, str]]],
               path: Path) -> None:
    doc: dict[str, Any] = {}
    units: dict[str, Any] = {}
    described: dict[str, Any] = {}
    for name, f in frames.items():
        names = _unique_names(list(f))
        doc[name] = {names[c]: _mat_col(v) for c, v in f.items()}
        units[name] = {names[c]: docs[name][c]["unit"] for c in f}
        described[name] = {names[c]: docs[name][c].get("description", "") for c in f}
    doc["units"] = units
    doc["columns"] = described
    doc["metadata"] = _mat_value(trial.metadata)
    with open(path, "wb") as fh:
        _savemat(fh, doc)


def _savemat(stream: Any, doc: dict[str, Any]) -> None:
    """`scipy.io.savemat(stream, doc, long_field_names=True, do_compression=True)`, with the same
    bytes, but each distinct string of a cell array encoded once: a 10 s trial's text columns
    (frame, flags, state, ...) are ~12 000 cells of a handful of values, and scipy encodes every
    cell anew (3 of the 4 s of a .mat export). Uses scipy's MAT 5 writer classes; if they are not
    as expected (another scipy), plain savemat. tests/test_recorder_files.py compares the bytes."""
    from scipy.io import savemat

    writer = _cached_cell_writer()
    if writer is None:
        savemat(stream, doc, long_field_names=True, do_compression=True)
        return
    writer(stream, doc)


@functools.cache  # the class and the scipy imports once per process; each export gets its own cell cache
def _cached_cell_writer() -> Callable[[Any, dict[str, Any]], None] | None:
    try:
        import zlib
        from io import BytesIO

        from scipy.io.matlab._mio5 import (
            NDT_TAG_FULL,
            MatFile5Writer,
            VarWriter5,
            matdims,
            miCOMPRESSED,
            mxCELL_CLASS,
        )
    except ImportError:
        return None
    if not all(hasattr(VarWriter5, a) for a in ("write", "write_header", "write_cells", "write_top")):
        return None

    class CachedCells(VarWriter5):
        def __init__(self, file_writer: Any) -> None:
            super().__init__(file_writer)
            self.encoded: dict[str, bytes] = {}

        def write_cells(self, arr: Any) -> None:  # VarWriter5.write_cells, strings from the cache
            self.write_header(matdims(arr, self.oned_as), mxCELL_CLASS)
            for el in np.atleast_2d(arr).flatten("F"):
                if type(el) is not str:
                    self.write(el)
                    continue
                done = self.encoded.get(el)
                if done is None:  # a cell element carries no name and is 8-byte padded: its bytes
                    start = self.file_stream.tell()  # do not depend on where it is written
                    self.write(el)
                    end = self.file_stream.tell()
                    self.file_stream.seek(start)
                    self.encoded[el] = self.file_stream.read(end - start)
                    self.file_stream.seek(end)
                else:
                    self.file_stream.write(done)

    def write(stream: Any, doc: dict[str, Any]) -> None:  # MatFile5Writer.put_variables, compressed
        mfw = MatFile5Writer(stream, do_compression=True, unicode_strings=True, long_field_names=True, oned_as="row")
        mfw.write_file_header()
        vw = CachedCells(mfw)
        for name, var in doc.items():
            buf = BytesIO()
            vw.file_stream = buf
            vw.write_top(var, name.encode("latin1"), False)
            out = zlib.compress(buf.getvalue())
            tag = np.empty((), NDT_TAG_FULL)
            tag["mdtype"] = miCOMPRESSED
            tag["byte_count"] = len(out)
            stream.write(tag.tobytes())
            stream.write(out)

    return write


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


def _mat_col(v: np.ndarray) -> Any:
    if v.dtype == object:  # text as the pandas-based export gave it: str, a missing one NaN
        return _object_array([x if isinstance(x, str) else np.nan for x in v])
    return v


def read_export(path: Path) -> pd.DataFrame:
    """Read one exported csv/parquet table back (for tests and notebooks)."""
    import pandas as pd

    if path.suffix == ".parquet":
        return pd.read_parquet(path)
    return pd.read_csv(path)
