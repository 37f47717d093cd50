"""schemas/ is generated from the message dataclasses (`fsd schemas`); a test checks they agree."""

from __future__ import annotations

import json
from pathlib import Path

from fsd_common.messages import all_message_types, schema_for


def schema_text(cls: type) -> str:
    return json.dumps(schema_for(cls), indent=2, ensure_ascii=False) + "\n"


def write_schemas(out: str | Path = "schemas") -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, cls in all_message_types().items():
        path = out / f"{name}.json"
        path.write_text(schema_text(cls))
        paths.append(path)
    return paths
