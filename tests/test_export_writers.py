"""Issue 29 item 10: the faster export writers write what the pandas/savemat ones wrote.

`.mat`: scipy's savemat with each distinct string of a cell array encoded once, byte for byte the
same file after the header (whose text carries the creation time). Parquet: pyarrow straight from
the column arrays, the same schema (types, field metadata), values and pandas frame as
`pa.Table.from_pandas` of a DataFrame, without pandas' own schema key."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.io import savemat

from services.recorder import export


def _table(n: int = 500) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    flags = np.empty(n, dtype=object)
    flags[:] = [["", "stale", "stale moving", "ø unicode"][i % 4] for i in range(n)]
    frame = np.empty(n, dtype=object)
    frame[:] = ["drill"] * n
    text = np.empty(n, dtype=object)
    text[:] = [None if i % 7 == 0 else f"row {i}" for i in range(n)]
    force = rng.normal(size=n)
    force[::11] = np.nan
    return {"t": np.arange(n) * 0.01, "acq_time": np.arange(n, dtype=np.int64) * 10_000_000 + 1_800_000_000_000_000_000,
            "seq": np.arange(n, dtype=np.int64), "force_z": force, "enabled": np.arange(n) % 3 == 0,
            "flags": flags, "frame": frame, "text": text}


def test_the_mat_writer_writes_savemats_bytes():
    t = _table()
    doc = {"drill_measured_cf": {k: export._mat_col(v) for k, v in t.items()},
           "units": {"drill_measured_cf": {k: ("s" if k == "t" else "") for k in t}},
           "metadata": export._mat_value({"trial": '{"label": "egg-point", "n": [1, 2, 3], "none": null}',
                                          "list": ["a", "b", "a"]})}
    ours, theirs = io.BytesIO(), io.BytesIO()
    export._savemat(ours, doc)
    savemat(theirs, doc, long_field_names=True, do_compression=True)
    assert export._cached_cell_writer() is not None, "scipy's MAT 5 writer changed: the fast path is off"
    assert ours.getvalue()[128:] == theirs.getvalue()[128:]  # the header's text has the time of writing


def test_the_parquet_writer_writes_what_from_pandas_wrote(tmp_path):
    t = _table()
    docs = {c: {"unit": "1"} for c in t}
    about = {"trial": "x", "table": "drill_measured_cf", "topic": "/drill/measured_cf", "start_ns": "0"}
    ours = tmp_path / "ours.parquet"
    export._write_parquet(t, ours, docs, about)
    frame = pd.DataFrame(t)  # what the export did before: pandas, then pyarrow
    old = pa.Table.from_pandas(frame, preserve_index=False)
    a, b = pq.read_table(ours), old
    assert [(f.name, f.type) for f in a.schema] == [(f.name, f.type) for f in b.schema]
    assert a.equals(b.replace_schema_metadata(a.schema.metadata)), "values or nulls differ"
    assert a.schema.field("force_z").metadata == {b"unit": b"1"}
    pd.testing.assert_frame_equal(pd.read_parquet(ours), frame)
