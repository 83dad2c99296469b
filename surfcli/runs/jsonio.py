"""JSON documents with a schema name and version: ``"schema": "surfcli/<kind>@<version>"``.

Readers refuse another kind or version with a message that names both, so an old run
directory never feeds a new stage silently.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from surfcli.errors import InputError, SchemaError
from surfcli.runs.atomic import write_text

_SCHEMA_RE = re.compile(r"^surfcli/(?P<kind>[a-z0-9_-]+)@(?P<version>\d+)$")


def schema_name(kind: str, version: int) -> str:
    return f"surfcli/{kind}@{version}"


def _plain(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.ndarray):
        if o.dtype.kind in "iub" or (o.dtype.kind == "f" and np.isfinite(o).all()):
            return o.tolist()  # plain Python numbers already: nothing to convert (fast path)
        return _plain(o.tolist())
    if isinstance(o, (np.floating,)):
        o = float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, float) and not math.isfinite(o):
        return None  # JSON has no NaN/inf; null says "no value"
    if isinstance(o, Path):
        return str(o)
    return o


def dumps(kind: str, version: int, body: dict[str, Any]) -> str:
    doc = {"schema": schema_name(kind, version)}
    doc.update(_plain(body))
    return json.dumps(doc, indent=2, allow_nan=False) + "\n"


def write_json(path: str | Path, kind: str, version: int, body: dict[str, Any]) -> Path:
    """Write ``body`` with its schema header, atomically. Arrays become nested lists."""
    path = Path(path)
    write_text(path, dumps(kind, version, body))
    return path


def read_json(path: str | Path, kind: str, version: int) -> dict[str, Any]:
    """Read a surfcli JSON document and check its schema kind and version.

    Raises
    ------
    InputError
        The file is missing or is not JSON.
    SchemaError
        The document is of another kind or version.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a JSON object, found {type(doc).__name__}")
    found = doc.get("schema")
    want = schema_name(kind, version)
    if found != want:
        m = _SCHEMA_RE.match(str(found)) if found else None
        if m and m["kind"] == kind:
            raise SchemaError(f"{path}: schema version {m['version']} of '{kind}', this surfcli "
                              f"reads version {version}",
                              hint="re-create the file with this surfcli version")
        raise SchemaError(f"{path}: expected schema '{want}', found "
                          f"{repr(found) if found else 'no schema field'}")
    return doc


def matrix4(value: Any, what: str) -> np.ndarray:
    """Parse a 4x4 homogeneous transform from JSON, checking shape, finiteness and last row."""
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what}: not a 4x4 matrix of numbers") from None
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise InputError(f"{what}: must be a finite 4x4 matrix, got shape {m.shape}")
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
        raise InputError(f"{what}: last row must be [0, 0, 0, 1]")
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0:
        raise InputError(f"{what}: rotation part is not a proper rotation matrix")
    return m


def read_base_T_scene(path: str | Path, kind: str):
    """``base_T_scene`` (4, 4) of a ``rig.json`` or ``trajectory.json`` (schema
    ``surfcli/<kind>@1``), or ``None`` when the file or the field is absent."""
    path = Path(path)
    if not path.is_file():
        return None
    value = read_json(path, kind, 1).get("base_T_scene")
    return None if value is None else matrix4(value, f"{path}: base_T_scene")
