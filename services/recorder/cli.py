"""`fsd trial ...`, `fsd trials ...`, `fsd export`, `fsd replay` (the recorder's commands)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from fsd_common.catalogdb import STATUSES
from fsd_common.cli import add_session_args, resolve_target
from fsd_common.config import DEFAULT_SESSION_FILE, load_config
from fsd_common.errors import ConfigError, ControlError, FsdError
from services.registry import REGISTRY


def register(sub: Any) -> None:
    t = sub.add_parser("trial", help="start, stop, mark or query a trial on the running recorder")
    ts = t.add_subparsers(dest="trial_command", required=True, metavar="ACTION")
    p = ts.add_parser("start", help="start a trial: fsd trial start LABEL")
    p.add_argument("label", help="trial kind, e.g. egg-point, freehand, calib-tool-weight")
    p.add_argument("--operator", default="", help="who runs the trial (into the file and the catalog)")
    p.add_argument("--specimen", default="", help="what is drilled, e.g. egg-7 or bone-phantom-2")
    p.add_argument("--notes", default="", help="free text, up to 4 KB")
    p.add_argument("--force", action="store_true", help="start even if the pre-flight check fails")
    p.add_argument("--include-replay", action="store_true", help="record messages `fsd replay` publishes")
    add_session_args(p)
    p.set_defaults(func=cmd_trial_start)
    p = ts.add_parser("stop", help="stop the running trial (after the post-roll)")
    p.add_argument("--outcome", default="", help="how it went, e.g. good or burr-slipped (into trial_end)")
    p.add_argument("--no-wait", action="store_true", help="do not wait for the file to be finished")
    add_session_args(p)
    p.set_defaults(func=cmd_trial_stop)
    p = ts.add_parser("mark", help="put an event into the running trial")
    p.add_argument("text", help="what happened, e.g. contact or breakthrough")
    add_session_args(p)
    p.set_defaults(func=cmd_trial_mark)
    p = ts.add_parser("status", help="what the recorder is doing")
    p.add_argument("--json", action="store_true", help="print the recorder's status as JSON")
    add_session_args(p)
    p.set_defaults(func=cmd_trial_status)

    c = sub.add_parser("trials", help="the trial catalog (SQLite in data_dir)")
    cs = c.add_subparsers(dest="trials_command", required=True, metavar="ACTION")
    p = cs.add_parser("list", help="list trials")
    p.add_argument("--label", default=None, help="only trials with this label")
    p.add_argument("--since", default=None, help="a date (2026-12-13) or ISO time")
    p.add_argument("--status", default=None, choices=STATUSES, help=" | ".join(STATUSES))
    p.add_argument("--no-excluded", action="store_true", help="hide excluded trials")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    _add_data_args(p)
    p.set_defaults(func=cmd_trials_list)
    p = cs.add_parser("show", help="one trial's catalog row and file metadata")
    p.add_argument("trial", help="trial id, row number or path")
    p.add_argument("--json", action="store_true", help="print the catalog row and the file summary as JSON")
    _add_data_args(p)
    p.set_defaults(func=cmd_trials_show)
    p = cs.add_parser("exclude", help="exclude a trial from analysis (with a reason)")
    p.add_argument("trial", help="trial id, row number or path")
    p.add_argument("--reason", required=True, help="why (kept in the catalog, shown by list and show)")
    p.add_argument("--undo", action="store_true", help="include it again")
    _add_data_args(p)
    p.set_defaults(func=cmd_trials_exclude)
    p = cs.add_parser("reindex", help="rebuild the catalog from the trial files")
    _add_data_args(p)
    p.set_defaults(func=cmd_trials_reindex)

    i = sub.add_parser("info", help="what a trial file holds (like `ros2 bag info`): any MCAP file or a catalog id")
    i.add_argument("trial", help="trial file (any MCAP file) or catalog id / row number")
    i.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_data_args(i)
    i.set_defaults(func=cmd_info)

    e = sub.add_parser("export", help="a trial as tables (one per stream plus one on the drill timeline) "
                                      "or as a ROS 2 bag")
    e.add_argument("trial", help="trial id or path")
    e.add_argument("--format", choices=("csv", "parquet", "mat", "rosbag2"), default="csv",
                   help="csv (plus a columns.csv of units), parquet (units in the schema), mat (MATLAB) or "
                        "rosbag2 (--out becomes a ROS 2 bag directory: MCAP, CDR, standard types and fsd_msgs)")
    e.add_argument("--out", default=None, help="output directory (default: next to the trial file, "
                                               "<trial>-export, or <trial>-rosbag2 for rosbag2, which must not "
                                               "exist yet)")
    _add_data_args(e)
    e.set_defaults(func=cmd_export)

    r = sub.add_parser("replay", help="publish a recorded trial back onto Zenoh with its original timing")
    r.add_argument("trial", help="trial id or path")
    r.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast)")
    r.add_argument("--loop", action="store_true", help="repeat until Ctrl-C")
    r.add_argument("--topics", nargs="+", default=None, help="topics to replay, e.g. /drill/measured_cf")
    r.add_argument("--config", "-c", default=None, help=f"session YAML (default: {DEFAULT_SESSION_FILE})")
    r.add_argument("--session", default=None, help="publish into this session (default: the config's)")
    r.add_argument("--data-dir", default=None, help="catalog location (default: the config's data_dir)")
    r.set_defaults(func=cmd_replay)


def _add_data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", default=None, help=f"session YAML (default: {DEFAULT_SESSION_FILE})")
    p.add_argument("--data-dir", default=None, help="data directory (default: the config's data_dir)")


def _data_dir(args: argparse.Namespace) -> Path:
    if args.data_dir:
        given = Path(args.data_dir).expanduser()
        if not given.is_dir():  # a typo would otherwise become a new, empty catalog: "no trials"
            raise FsdError(f"--data-dir {given}: no such directory")
        return given
    return load_config(args.config or DEFAULT_SESSION_FILE, REGISTRY.sections).data_dir


# --- trial control ---------------------------------------------------------------------------------


def _call(args: argparse.Namespace, command: str, cargs: dict[str, Any] | None = None) -> dict[str, Any]:
    from fsd_common.control import call

    target = resolve_target(args)
    with target.open() as s:
        return call(s, target.keys, "recorder", command, cargs or {}, timeout_s=8.0)


def cmd_trial_start(args: argparse.Namespace) -> int:
    from services.recorder import check_label

    try:
        check_label(args.label)
    except ValueError as exc:
        raise FsdError(str(exc)) from None
    r = _call(args, "start", {"label": args.label, "operator": args.operator, "specimen": args.specimen,
                              "notes": args.notes, "force": bool(args.force),
                              "include_replay": bool(args.include_replay)})
    for w in r.get("warnings") or []:
        print(f"fsd: warning (forced): {w}", file=sys.stderr)
    print(f"started {r['trial']} -> {r['path']}")
    return 0


def cmd_trial_stop(args: argparse.Namespace) -> int:
    from fsd_common.control import call

    target = resolve_target(args)
    with target.open() as s:
        r = call(s, target.keys, "recorder", "stop", {"outcome": args.outcome}, timeout_s=8.0)
        if args.no_wait:
            print(f"stopping {r['trial']} -> {r['path']}")
            return 0
        deadline = time.monotonic() + float(r.get("postroll_s", 0.5)) + 10.0
        last: dict[str, Any] = {}
        while time.monotonic() < deadline:
            st = call(s, target.keys, "recorder", "status", timeout_s=8.0)
            last = st.get("last") or {}
            if st.get("trial") != r["trial"] or st.get("state") == "idle":
                break
            time.sleep(0.1)
        else:
            raise FsdError(f"{r['trial']}: the recorder did not finish the file in time")
    status = last.get("status", "?")
    reason = f": {last['reason']}" if last.get("reason") else ""
    print(f"stopped {r['trial']} ({status}{reason}) -> {last.get('path', r['path'])}")
    # `gaps`, `overloaded`: a whole file that says where data is missing or late (usable, flagged);
    # anything else failed
    return 0 if status in ("complete", "gaps", "overloaded", "?") else 1


def cmd_trial_mark(args: argparse.Namespace) -> int:
    r = _call(args, "mark", {"text": args.text})
    print(f"marked {r['trial']} at +{r['elapsed_s']:.3f} s: {args.text}")
    return 0


def cmd_trial_status(args: argparse.Namespace) -> int:
    try:
        r = _call(args, "status")
    except ControlError as exc:
        raise FsdError(str(exc)) from None
    if args.json:
        print(json.dumps(r, indent=2, sort_keys=True))
        return 0
    if r["state"] == "idle":
        last = r.get("last") or {}
        print(f"idle; last trial: {last.get('trial') or 'none'}"
              + (f" ({last.get('status')}) {last.get('path')}" if last else ""))
    else:
        print(f"{r['state']}: {r['trial']} ({r['label']}) {r['elapsed_s']:.1f} s, {r['messages']} messages "
              f"-> {r['path']}")
    print(f"queue {r['queue']}, overflow {r['overflow']}, malformed {r['malformed']}, "
          f"free {r['free_mb']:.0f} MB (reserve {r['reserve_mb']:.0f} MB)")
    from fsd_common.table import format_table

    rows = [[topic, round(s["rate_hz"], 1), round(s["age_s"], 2)] for topic, s in sorted(r.get("streams", {}).items())]
    if rows:
        print(format_table(["stream", "rate Hz", "last s ago"], rows, indent="  "))
    for rec in r.get("recovered") or []:
        print(f"recovered after a crash: {rec['path']} ({rec['messages']} messages, incomplete)")
    return 0


# --- catalog ---------------------------------------------------------------------------------------


def _fmt_time(ns: int) -> str:
    if not ns:
        return "-"
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(ns / 1e9))


def cmd_trials_list(args: argparse.Namespace) -> int:
    from fsd_common.catalog import Catalog, CatalogError, parse_since

    try:
        since = parse_since(args.since) if args.since else None
    except CatalogError as exc:
        raise ConfigError("<command line>", "--since", str(exc)) from None
    data_dir = _data_dir(args)
    with Catalog(data_dir) as cat:
        rows = cat.list(label=args.label, since_ns=since, status=args.status,
                        include_excluded=not args.no_excluded)
    if args.json:
        print(json.dumps(rows, indent=2, sort_keys=True))
        return 0
    if not rows:  # say which catalog: outside the repository the default session's is ~/fsd-data
        print(f"no trials in the catalog at {data_dir}")
        return 0
    from fsd_common.table import format_table

    table = [[r["rowid"], r["id"], _fmt_time(r["start_ns"]), round(r["duration_s"], 1), r["status"],
              r["messages"], r["outcome"] + (f"  [excluded: {r['exclude_reason']}]" if r["excluded"] else "")]
             for r in rows]
    print(format_table(["#", "id", "start", "dur s", "status", "msgs", "outcome"], table))
    return 0


def cmd_trials_show(args: argparse.Namespace) -> int:
    """The catalog row (exclusion, metrics) and what the file holds (`fsd info`). A file that is not
    in the catalog is shown from the file alone; anything that is not an MCAP file is refused."""
    from fsd_common.catalog import Catalog, CatalogError
    from fsd_common.trialfile import check_mcap
    from services.recorder.info import format_info, trial_info

    row: dict[str, Any] | None = None
    path: Path | None = None
    if Path(args.trial).exists():
        path = check_mcap(args.trial)
        try:
            data_dir: Path | None = _data_dir(args)
        except FsdError:  # no session here: a file needs none
            data_dir = None
        if data_dir is not None and (data_dir / "catalog.sqlite").exists():
            with Catalog(data_dir) as cat:
                row = next((r for r in cat.list() if cat.abspath(r).resolve() == path.resolve()), None)
    else:
        data_dir = _data_dir(args)
        with Catalog(data_dir) as cat:
            try:
                row = cat.find(args.trial)
            except CatalogError as exc:
                raise FsdError(str(exc)) from None
            if row is None:
                raise FsdError(f"no trial {args.trial!r} in the catalog at {data_dir}")
            path = cat.abspath(row)
    info = trial_info(path) if path.exists() else None
    if args.json:
        print(json.dumps({"catalog": row, "file": info}, indent=2, sort_keys=True, default=str))
        return 0
    if row is None:
        print("(not in the catalog: from the file alone)")
    else:
        fields = [("Catalog id", row["id"]), ("Catalog row", row.get("rowid", "")),
                  ("Status", row["status"] + (f" ({row['reason']})" if row.get("reason") else ""))]
        if row.get("excluded"):
            fields.append(("Excluded", row["exclude_reason"]))
        if row.get("metrics"):
            fields.append(("Metrics", json.dumps(row["metrics"], sort_keys=True)))
        for k, v in fields:
            print(f"{k + ':':<15}{v}")
    if info is None:
        print(f"{'File:':<15}{path} is missing (fsd trials reindex?)")
        return 1
    print(format_info(info))
    return 0


def cmd_trials_exclude(args: argparse.Namespace) -> int:
    from fsd_common.catalog import Catalog, CatalogError

    with Catalog(_data_dir(args)) as cat:
        try:
            row = cat.exclude(args.trial, args.reason, excluded=not args.undo)
        except CatalogError as exc:
            raise FsdError(str(exc)) from None
    print(f"{row['id']}: {'excluded (' + row['exclude_reason'] + ')' if row['excluded'] else 'included'}")
    return 0


def cmd_trials_reindex(args: argparse.Namespace) -> int:
    from fsd_common.catalog import Catalog

    with Catalog(_data_dir(args)) as cat:
        r = cat.reindex()
    print(f"indexed {r['indexed']} trial files ({r['unreadable']} unreadable, {r['removed']} rows of missing files removed)")
    return 0


# --- export and replay -----------------------------------------------------------------------------


def _resolve(args: argparse.Namespace) -> Path:
    from fsd_common.catalog import CatalogError
    from fsd_common.trialfile import check_mcap, resolve_trial

    if Path(args.trial).exists():
        return check_mcap(args.trial)  # anything else is refused here, in one line
    try:
        return check_mcap(resolve_trial(args.trial, _data_dir(args)))
    except CatalogError as exc:
        raise FsdError(str(exc)) from None


def cmd_info(args: argparse.Namespace) -> int:
    from services.recorder.info import format_info, trial_info

    info = trial_info(_resolve(args))
    print(json.dumps(info, indent=2, sort_keys=True) if args.json else format_info(info))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from fsd_common.trialfile import read_trial
    from services.recorder.export import ExportInterrupted, export_trial

    path = _resolve(args)
    suffix = "-rosbag2" if args.format == "rosbag2" else "-export"
    out = Path(args.out) if args.out else path.parent / (path.name.removesuffix(".part").removesuffix(".mcap") + suffix)
    trial = read_trial(path)
    try:
        written = export_trial(trial, args.format, out)
    except ExportInterrupted as exc:  # Ctrl-C: what is there is whole; say what it is
        for p in exc.written:
            print(p)
        print(f"fsd export: interrupted: wrote {len(exc.written)} of {exc.total} file(s) into {out}"
              + (" (listed above, each whole)" if exc.written else "") + "; the rest were not written",
              file=sys.stderr, flush=True)
        return 130
    for p in written:
        print(p)
    if not trial.complete:  # what was read is exported; the user must know it is not the whole trial
        print(f"fsd: warning: {path} is cut short ({trial.error}): exported the {sum(trial.counts.values())} "
              "messages before the cut", file=sys.stderr)
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    import threading

    from fsd_common.cli import install_stop_handlers
    from fsd_common.trialfile import read_trial
    from services.recorder.replay import replay

    cfg = load_config(args.config or DEFAULT_SESSION_FILE, REGISTRY.sections)
    path = _resolve(args)
    stop = threading.Event()
    install_stop_handlers(stop)  # before the file is read: a stop while it loads ends it
    trial = read_trial(path)
    if stop.is_set():
        return 0
    st = replay(trial, cfg, session=args.session, rate=args.rate, loop=args.loop, topics=args.topics, stop=stop)
    print(f"replayed {st.published} messages in {st.duration_s:.2f} s ({st.loops} pass(es)); "
          f"latest {st.late_max_s * 1e3:.1f} ms behind schedule")
    return 0
