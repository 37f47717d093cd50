"""The shipped Foxglove layout (deploy/foxglove/fsd-trial.json) against what the recorder writes:
every message path names a recorded topic and a field of its file schema, plots on the header
stamp only where files carry one, and the Log panel reads the foxglove.Log copy of the events."""

from __future__ import annotations

import json
import re
from pathlib import Path

from fsd_common.trialfile import TIME_FIELD, file_schema_for, has_time
from services.recorder import _class_for_topic
from services.recorder.conventions import LOG_SCHEMA_NAME, LOG_TOPIC

LAYOUT = Path(__file__).resolve().parents[1] / "deploy" / "foxglove" / "fsd-trial.json"
PATH_RE = re.compile(r"^(?P<topic>(/[a-z_-]+)+)\.(?P<field>[a-z_]+)(\[(?P<index>\d+)\])?$")


def _panels(node):
    if isinstance(node, str):
        yield node
    else:
        yield from _panels(node["first"])
        yield from _panels(node["second"])


def test_layout_paths_resolve_against_the_recorded_schemas():
    layout = json.loads(LAYOUT.read_text())
    panels = list(_panels(layout["layout"]))
    assert sorted(panels) == sorted(layout["configById"]), "every configured panel is placed, and only those"
    checked = 0
    for pid, cfg in layout["configById"].items():
        for p in cfg.get("paths", []):
            m = PATH_RE.match(p["value"])
            assert m, p["value"]
            cls = _class_for_topic(m["topic"])
            assert cls is not None, f"{pid}: {m['topic']} is not a topic the recorder writes"
            prop = file_schema_for(cls)["properties"].get(m["field"])
            assert prop is not None, f"{pid}: {cls.SCHEMA_NAME} has no field {m['field']}"
            if m["index"] is not None:
                assert prop["type"] == "array" and int(m["index"]) < prop["maxItems"], p["value"]
            if p.get("timestampMethod") == "headerStamp":
                assert has_time(cls) and TIME_FIELD == "header", f"{p['value']}: no header.stamp in files"
            checked += 1
    assert checked >= 10
    logs = [c for pid, c in layout["configById"].items() if pid.startswith("RosOut!")]
    assert [c["topicToRender"] for c in logs] == [LOG_TOPIC] and LOG_SCHEMA_NAME == "foxglove.Log"
    tip = layout["configById"]["Plot!tip"]
    assert {p["value"] for p in tip["paths"]} >= {"/tip/alarm.warn_level", "/tip/alarm.limit_level"}
