"""MCAP schema text (encoding `ros2msg`) of installed ROS 2 message types.

Exactly what rosbag2's MCAP storage plugin writes: the type's `.msg` file, then each
dependency not written yet, depth first in sorted order, behind a line of 80 `=` and a
`MSG: pkg/Type` header (the dependency's name as the field declares it). Definitions are
looked up like ament does: the `rosidl_interfaces` resource index under each prefix of
`AMENT_PREFIX_PATH` (a sourced ROS), then the running interpreter's prefix (pip wheels).
"""

from __future__ import annotations

import os
import re
import sys
from functools import cache
from pathlib import Path

SCHEMA_ENCODING = "ros2msg"
SEPARATOR = "=" * 80

_TYPE_NAME = re.compile(r"^([a-zA-Z0-9_]+)/(?:msg/)?([a-zA-Z0-9_]+)$")
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
                         "uint16", "int32", "uint32", "int64", "uint64", "string"})


class SchemaNotFound(LookupError):
    """No installed `.msg` definition for a type."""


def prefixes() -> list[Path]:
    """Install prefixes searched for definitions, in order, existing ones only."""
    paths = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    paths.append(Path(sys.prefix))
    seen: list[Path] = []
    for p in paths:
        if p.is_dir() and p not in seen:
            seen.append(p)
    return seen


@cache
def definition_path(type_name: str) -> Path:
    """The `.msg` file of `pkg/msg/Type` (or `pkg/Type`)."""
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise SchemaNotFound(f"not a message type name: {type_name!r}")
    package, name = match.groups()
    for prefix in prefixes():
        index = prefix / "share" / "ament_index" / "resource_index" / "rosidl_interfaces" / package
        if not index.is_file():
            continue
        for line in index.read_text().splitlines():
            if line.endswith(f"/{name}.msg") or line == f"{name}.msg":
                return prefix / "share" / package / line
    raise SchemaNotFound(f"no installed .msg definition of {type_name} (searched "
                         f"{', '.join(str(p) for p in prefixes())})")


def _dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for match in _FIELD_TYPE.finditer(text):
        name = match.group(1)
        if name in _PRIMITIVES:
            continue
        deps.add(name if "/" in name else f"{package}/{name}")
    return sorted(deps)


@cache
def schema_text(type_name: str) -> str:
    """The full `ros2msg` schema of `pkg/msg/Type`, as rosbag2 writes it into MCAP files."""
    seen: set[str] = set()

    def expand(name: str) -> str:
        text = definition_path(name).read_text()
        out = text
        for dep in _dependencies(text, _TYPE_NAME.match(name).group(1)):
            if dep not in seen:
                seen.add(dep)
                out += f"\n{SEPARATOR}\nMSG: {dep}\n" + expand(dep)
        return out

    return expand(type_name)


def schema_name(type_name: str) -> str:
    """The MCAP schema name: `pkg/msg/Type` (rosbag2's type string)."""
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise SchemaNotFound(f"not a message type name: {type_name!r}")
    return f"{match.group(1)}/msg/{match.group(2)}"
