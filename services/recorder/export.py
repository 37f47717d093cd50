"""`fsd export`: a trial as tables — one per stream, plus every stream resampled onto the drill timeline.

Columns are flattened: vectors become `force_x, force_y, force_z` (3-vectors), `wrench_0..5`
(other fixed tuples), joint lists `position_<joint name>` when the names are constant; every table
has `log_time` and `publish_time` (ns). The resampled table `resampled` has the drill rows' `stamp`
and, per other stream, its numeric columns linearly interpolated at those stamps (prefixed with the
stream name, e.g. `wrist.force_x`; NaN outside a stream's span) and the nearest earlier row's
`<stream>.seq` for lookup.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fsd_common.errors import FsdError
from fsd_common.trialfile import Trial

FORMATS = ("csv", "parquet", "mat")
_XYZ = ("x", "y", "z")


def table_name(topic: str) -> str:
    """/drill/measured_cf -> drill_measured_cf (a file and MATLAB-safe name)."""
    name = topic.strip("/").replace("/", "_").replace("-", "_")
    return name if name and not name[0].isdigit() else f"t_{name}"


def stream_frame(trial: Trial, topic: str) -> pd.DataFrame:
    """One stream as a flat DataFrame (numeric columns float64/int64, text as str)."""
    arrays = trial.arrays(topic)
    cols: dict[str, Any] = {}
    names = arrays.get("name")
    joint_names: list[str] | None = None
    if names is not None and names.ndim == 2 and len(names) and (names == names[0]).all():
        joint_names = [str(x) for x in names[0]]
    for k, v in arrays.items():
        if v.ndim == 2:
            if k == "name":
                continue
            n = v.shape[1]
            if joint_names is not None and n == len(joint_names):
                labels = joint_names
            elif n == 3:
                labels = list(_XYZ)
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
    """Every stream's numeric columns interpolated onto the `stamp` of stream `base`."""
    b = frames[base]
    t = b["stamp"].to_numpy(dtype=np.int64)
    out: dict[str, Any] = {"stamp": t}
    for c in b.columns:
        if c != "stamp":
            out[f"{base}.{c}"] = b[c].to_numpy()
    for name, f in frames.items():
        if name == base or "stamp" not in f or len(f) == 0:
            continue
        order = np.argsort(f["stamp"].to_numpy(dtype=np.int64), kind="stable")
        ts = f["stamp"].to_numpy(dtype=np.int64)[order]
        rel_t = (t - t[0]).astype(np.float64) if len(t) else t.astype(np.float64)
        rel_s = (ts - t[0]).astype(np.float64) if len(t) else ts.astype(np.float64)
        for c in f.columns:
            if c in ("stamp", "log_time", "publish_time"):
                continue
            col = f[c].to_numpy()[order]
            if col.dtype.kind in "fiub" and c != "seq":
                y = col.astype(np.float64)
                out[f"{name}.{c}"] = np.interp(rel_t, rel_s, y, left=np.nan, right=np.nan) if len(ts) else np.nan
        if "seq" in f.columns and len(ts):
            idx = np.searchsorted(ts, t, side="right") - 1
            seq = f["seq"].to_numpy()[order]
            out[f"{name}.seq"] = np.where(idx >= 0, seq[np.clip(idx, 0, None)], -1)
    return pd.DataFrame(out)


def _is_data_stream(topic: str) -> bool:
    return not (topic.startswith(("/health/", "/recorder/", "/trial/")) or topic.endswith(("/status", "/alarm")))


def export_trial(trial: Trial, fmt: str, out_dir: Path, *, base_topic: str = "/drill/measured_cf") -> list[Path]:
    """Write the trial's tables into `out_dir`; returns the files written."""
    if fmt not in FORMATS:
        raise FsdError(f"--format must be one of {', '.join(FORMATS)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    frames: dict[str, pd.DataFrame] = {}
    for topic in trial.topics:
        try:
            frames[table_name(topic)] = stream_frame(trial, topic)
        except Exception as exc:  # an unknown schema: skip that stream, say so
            raise FsdError(f"{topic}: cannot export: {exc}") from None
    base = table_name(base_topic)
    if base not in frames:
        candidates = [n for n, f in frames.items() if n.endswith("measured_cf") and len(f)]
        base = candidates[0] if candidates else ""
    if base:
        # the data streams only: health, status, events and clock samples make no sense interpolated
        data = {table_name(t): frames[table_name(t)] for t in trial.topics if _is_data_stream(t)}
        data[base] = frames[base]
        frames["resampled"] = resampled_frame(data, base)
    stem = trial.path.name.removesuffix(".part").removesuffix(".mcap")
    written: list[Path] = []
    if fmt == "csv":
        for name, f in frames.items():
            p = out_dir / f"{stem}.{name}.csv"
            f.to_csv(p, index=False)
            written.append(p)
    elif fmt == "parquet":
        for name, f in frames.items():
            p = out_dir / f"{stem}.{name}.parquet"
            f.to_parquet(p, index=False)
            written.append(p)
    else:
        from scipy.io import savemat

        doc: dict[str, Any] = {}
        for name, f in frames.items():
            doc[name.replace(".", "_")] = {c.replace(".", "__"): _mat_col(f[c]) for c in f.columns}
        doc["metadata"] = {k.replace(".", "_"): {kk.replace(".", "_"): vv for kk, vv in v.items()}
                           for k, v in trial.metadata.items()}
        p = out_dir / f"{stem}.mat"
        savemat(p, doc, long_field_names=True, do_compression=True)
        written.append(p)
    return written


def _mat_col(s: pd.Series) -> Any:
    if s.dtype == object:
        return np.array([str(x) for x in s], dtype=object)
    return s.to_numpy()


def read_export(path: Path) -> pd.DataFrame:
    """Read one exported csv/parquet table back (for tests and notebooks)."""
    if path.suffix == ".parquet":
        return pd.read_parquet(path)
    return pd.read_csv(path)
