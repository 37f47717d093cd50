"""schemas/ is generated from the message dataclasses (`fsd schemas`); a test checks they agree.

Two forms of every message type come out of its field annotations:

- `schemas/<name>.json`: the JSON Schema (`fsd_common.messages.schema_for`), the wire and trial-file contract;
- `schemas/fsd_msgs/msg/<Name>.msg`: the ROS 2 message of the same record, which `fsd export --format
  rosbag2` writes into bags (`ros_fields` is the one field mapping the .msg text and the bag export
  share), with `package.xml` and `CMakeLists.txt` so `schemas/fsd_msgs` builds as a ROS 2 interface
  package (`colcon build`) for tools that want the types compiled in.

The ROS form of each field type: int -> int64, float -> float64, str -> string, bool -> bool, bytes ->
uint8[], tuple[float, ...] of n -> float64[n], list[X] -> X[], dict[str, X] -> two parallel arrays
`<field>_keys` (string[]) and `<field>_values` (X[]), dict[str, Any] -> string (JSON text). A type
with an integer `stamp` starts with `std_msgs/Header header`: in a bag, `header.stamp` is the
acquisition time (docs/recorder.md), the `stamp` field what the sender wrote.
"""

from __future__ import annotations

import dataclasses
import json
import re
import typing
from pathlib import Path
from typing import Any

from fsd_common.messages import Message, all_message_types, schema_for

ROS_PACKAGE = "fsd_msgs"
HEADER_FIELD = "header"
HEADER_TYPE = "std_msgs/Header"
_ROS_SCALARS: dict[Any, str] = {int: "int64", float: "float64", str: "string", bool: "bool"}
_ROS_FIELD_NAME = re.compile(r"^[a-z][a-z0-9]*(_[a-z0-9]+)*$")  # rosidl's rule: no __, no trailing _


def schema_text(cls: type) -> str:
    return json.dumps(schema_for(cls), indent=2, ensure_ascii=False) + "\n"


@dataclasses.dataclass(frozen=True, slots=True)
class RosField:
    """One field of an fsd_msgs type: its ROS name and type, the message field it comes from and
    which part of it (`value`; a map's `keys` or `values`; `json` for a free-form map)."""

    name: str
    ros_type: str
    source: str
    part: str
    doc: str


def ros_type_name(cls: type[Message]) -> str:
    """fsd.WrenchSample -> fsd_msgs/msg/WrenchSample (the type's name in a bag)."""
    return f"{ROS_PACKAGE}/msg/{cls.SCHEMA_NAME.rpartition('.')[2]}"


def has_header(cls: type[Message]) -> bool:
    """The ROS form starts with a `std_msgs/Header`: the class has an integer `stamp`."""
    return typing.get_type_hints(cls).get("stamp") is int


def _element(tp: Any, where: str) -> str:
    if tp in _ROS_SCALARS:
        return _ROS_SCALARS[tp]
    raise TypeError(f"{where}: no ROS 2 type for {tp!r}")


def ros_fields(cls: type[Message]) -> list[RosField]:
    """The fields of `cls`'s ROS 2 form, after the header (module doc); TypeError for a field that
    has none or whose name ROS refuses."""
    hints = typing.get_type_hints(cls)
    out: list[RosField] = []
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        tp = hints[f.name]
        where = f"{cls.SCHEMA_NAME}.{f.name}"
        doc = str(f.metadata.get("doc", ""))
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if tp is bytes:
            out.append(RosField(f.name, "uint8[]", f.name, "value", doc))
        elif tp in _ROS_SCALARS:
            out.append(RosField(f.name, _ROS_SCALARS[tp], f.name, "value", doc))
        elif origin is tuple and args and Ellipsis not in args:
            out.append(RosField(f.name, f"{_element(args[0], where)}[{len(args)}]", f.name, "value", doc))
        elif origin is list:
            out.append(RosField(f.name, f"{_element(args[0], where)}[]", f.name, "value", doc))
        elif origin is dict and args[1] is Any:
            out.append(RosField(f.name, "string", f.name, "json", f"JSON text: {doc}" if doc else "JSON text"))
        elif origin is dict:
            out.append(RosField(f"{f.name}_keys", "string[]", f.name, "keys", f"keys of {f.name}: {doc}"))
            out.append(RosField(f"{f.name}_values", f"{_element(args[1], where)}[]", f.name, "values",
                                f"values of {f.name}, in the order of {f.name}_keys"))
        else:
            raise TypeError(f"{where}: no ROS 2 type for {tp!r}")
    names = [HEADER_FIELD] if has_header(cls) else []
    names += [r.name for r in out]
    for name in names:
        if not _ROS_FIELD_NAME.match(name):
            raise TypeError(f"{cls.SCHEMA_NAME}: {name!r} is not a valid ROS 2 field name "
                            f"({_ROS_FIELD_NAME.pattern})")
    if len(set(names)) != len(names):
        raise TypeError(f"{cls.SCHEMA_NAME}: ROS 2 field names collide: {names}")
    return out


def ros_msg_text(cls: type[Message]) -> str:
    """The `.msg` definition of `cls` (schemas/fsd_msgs/msg/<Name>.msg), comments from the docs."""
    lines = [f"# {cls.SCHEMA_NAME}: {line}".rstrip() if i == 0 else f"# {line}".rstrip()
             for i, line in enumerate(_doc_lines(cls))]
    lines.append(f"# generated from the {cls.SCHEMA_NAME} dataclass by `fsd schemas`: do not edit")
    lines.append("")
    if has_header(cls):
        lines.append(f"{HEADER_TYPE} {HEADER_FIELD}  # stamp: acquisition time (in bags written by fsd export)")
    for r in ros_fields(cls):
        lines.append(f"{r.ros_type} {r.name}" + (f"  # {r.doc}" if r.doc else ""))
    return "\n".join(lines) + "\n"


def _doc_lines(cls: type) -> list[str]:
    text = (cls.__doc__ or "").strip()
    return [" ".join(p.split()) for p in text.split("\n\n") if p.strip()] or [cls.__name__]


def ros_package_files(types: dict[str, type[Message]] | None = None) -> dict[str, str]:
    """Every file of the fsd_msgs package, by path relative to schemas/: the .msg files,
    package.xml and CMakeLists.txt."""
    types = all_message_types() if types is None else types
    files = {f"{ROS_PACKAGE}/msg/{ros_type_name(cls).rpartition('/')[2]}.msg": ros_msg_text(cls)
             for cls in types.values()}
    msgs = "\n".join(f'  "msg/{Path(p).name}"' for p in sorted(files))
    files[f"{ROS_PACKAGE}/CMakeLists.txt"] = (
        "# generated by `fsd schemas`: the fsd message types as a ROS 2 interface package\n"
        "cmake_minimum_required(VERSION 3.8)\n"
        f"project({ROS_PACKAGE})\n"
        "find_package(ament_cmake REQUIRED)\n"
        "find_package(rosidl_default_generators REQUIRED)\n"
        "find_package(std_msgs REQUIRED)\n"
        "rosidl_generate_interfaces(${PROJECT_NAME}\n"
        f"{msgs}\n"
        "  DEPENDENCIES std_msgs\n"
        ")\n"
        "ament_export_dependencies(rosidl_default_runtime)\n"
        "ament_package()\n"
    )
    files[f"{ROS_PACKAGE}/package.xml"] = (
        '<?xml version="1.0"?>\n'
        '<?xml-model href="http://download.ros.org/schema/package_format3.xsd" '
        'schematypens="http://www.w3.org/2001/XMLSchema"?>\n'
        '<!-- generated by `fsd schemas` -->\n'
        '<package format="3">\n'
        f"  <name>{ROS_PACKAGE}</name>\n"
        "  <version>0.1.0</version>\n"
        "  <description>The fsd force-sensing drill's message types, as fsd export --format rosbag2 "
        "writes them</description>\n"
        "  <maintainer email=\"fsd@localhost\">fsd</maintainer>\n"
        "  <license>proprietary</license>\n"
        "  <buildtool_depend>ament_cmake</buildtool_depend>\n"
        "  <buildtool_depend>rosidl_default_generators</buildtool_depend>\n"
        "  <depend>std_msgs</depend>\n"
        "  <exec_depend>rosidl_default_runtime</exec_depend>\n"
        "  <member_of_group>rosidl_interface_packages</member_of_group>\n"
        "  <export>\n"
        "    <build_type>ament_cmake</build_type>\n"
        "  </export>\n"
        "</package>\n"
    )
    return dict(sorted(files.items()))


def write_schemas(out: str | Path = "schemas") -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, cls in all_message_types().items():
        path = out / f"{name}.json"
        path.write_text(schema_text(cls))
        paths.append(path)
    for rel, text in ros_package_files().items():
        path = out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        paths.append(path)
    return paths
