"""What every node of the suite shares: declared, documented parameters and the main loop.

A node's parameters are one frozen dataclass whose fields carry a description
(`param(default, "...")`); `declare(node, Params)` declares each one on the node (with the
description, as Nav2 does) and returns the typed values, so a typo in a parameter name is an
AttributeError in the code, not a silently ignored setting. `parameter_table(Params)` is the
documentation table, `ros_parameters(Params)` the defaults in `ros__parameters` form.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from typing import Any, TypeVar

P = TypeVar("P")


def param(default: Any, description: str) -> Any:
    """A parameter field: default value and its one-line description (units in brackets)."""
    factory = (lambda: list(default)) if isinstance(default, list) else (lambda: default)
    return dataclasses.field(default_factory=factory, metadata={"description": description})


def _coerce(name: str, value: Any, default: Any) -> Any:
    """The value as the default's type; ValueError with one line if it cannot be."""
    try:
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise TypeError
            return value
        if isinstance(default, list):
            return list(value) if value is not None else []
        if isinstance(default, float):
            if isinstance(value, bool):
                raise TypeError
            return float(value)
        if isinstance(default, int):
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise TypeError
            return int(value)
        return str(value)
    except (TypeError, ValueError):
        raise ValueError(f"parameter {name}: expected {type(default).__name__}, "
                         f"got {value!r}") from None


def declare(node: Any, params_cls: type[P]) -> P:
    """Declare every field of `params_cls` on the rclpy `node`; return the typed values."""
    from rcl_interfaces.msg import ParameterDescriptor

    values = {}
    for f in dataclasses.fields(params_cls):
        default = f.default_factory()
        descriptor = ParameterDescriptor(description=f.metadata["description"],
                                         dynamic_typing=True)
        value = node.declare_parameter(f.name, default, descriptor).value
        values[f.name] = _coerce(f.name, value, default)
    return params_cls(**values)


def ros_parameters(params_cls: type) -> dict[str, Any]:
    """Defaults of every parameter, name -> value."""
    return {f.name: f.default_factory() for f in dataclasses.fields(params_cls)}


def parameter_table(params_cls: type) -> str:
    """Markdown table: parameter, default, description."""
    rows = ["| parameter | default | description |", "|---|---|---|"]
    for f in dataclasses.fields(params_cls):
        rows.append(f"| `{f.name}` | `{f.default_factory()!r}` | {f.metadata['description']} |")
    return "\n".join(rows)


def run(make_node: Callable[[], Any], threads: int = 1, argv: list[str] | None = None) -> int:
    """rclpy main loop of one node: init, spin (multi-threaded if `threads` > 1) until SIGINT
    or SIGTERM, clean shutdown. A bad parameter or file is one line on stderr and status 2."""
    import rclpy
    from rclpy.executors import (
        ExternalShutdownException,
        MultiThreadedExecutor,
        SingleThreadedExecutor,
    )

    rclpy.init(args=sys.argv if argv is None else argv)
    node = None
    try:
        node = make_node()
        executor = MultiThreadedExecutor(threads) if threads > 1 else SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, OSError, RuntimeError) as exc:
        if not rclpy.ok():  # shutting down already: whatever failed, it is not the input
            return 0
        print(f"{getattr(node, 'get_name', lambda: 'node')()}: error: {exc}".splitlines()[0],
              file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
