"""Dotted scenario keys (``"controller.P"``) on plain nested dicts, and the TOML writer of a
cell's effective scenario (tables, numbers, strings, booleans, lists)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any


def get_dotted(d: Mapping[str, Any], key: str, default: Any = None) -> Any:
    node: Any = d
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return default
        node = node[part]
    return node


def set_dotted(d: dict[str, Any], key: str, value: Any) -> None:
    """Set ``key``, creating the tables on the way (a non-table in the way is replaced); the
    value is copied, so cells never share a list or a table."""
    parts = key.split(".")
    node = d
    for p in parts[:-1]:
        nxt = node.get(p)
        if not isinstance(nxt, dict):
            nxt = {}
            node[p] = nxt
        node = nxt
    node[parts[-1]] = copy_data(value)


def unset_dotted(d: dict[str, Any], key: str) -> None:
    parts = key.split(".")
    node: Any = d
    for p in parts[:-1]:
        node = node.get(p) if isinstance(node, dict) else None
        if node is None:
            return
    if isinstance(node, dict):
        node.pop(parts[-1], None)


def copy_data(v: Any) -> Any:
    """A deep copy of plain (JSON) data; a tuple comes back as a list, as TOML would give it."""
    return json.loads(json.dumps(v))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML: non-finite number {v!r}")
        return repr(v)  # repr round-trips a float exactly: the cell runs the value it hashed
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()
                                if x is not None) + " }"
    raise ValueError(f"TOML: cannot write {v!r}")


def to_toml(d: Mapping[str, Any], header: str = "") -> str:
    """A nested dict as TOML; ``None`` values are left out (they mean "default")."""
    lines: list[str] = []
    subs: list[tuple[str, Mapping[str, Any]]] = []
    for k, v in d.items():
        if v is None:
            continue
        if isinstance(v, dict):
            subs.append((k, v))
        else:
            lines.append(f"{json.dumps(k) if not k.isidentifier() else k} = {_toml_value(v)}")
    out = ""
    if header and (lines or not subs):
        out += f"[{header}]\n"
    if lines:
        out += "\n".join(lines) + "\n"
    for k, v in subs:
        name = f"{header}.{k}" if header else k
        out += ("\n" if out else "") + to_toml(v, name)
    return out
