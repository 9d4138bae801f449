"""Versioned JSON records: every JSON document redcal writes names its kind and the version of
its layout, ``{"format": "redcal.<kind>", "format_version": N, ...}``, and is read back
through ``read``, which refuses another kind or a newer version with an error naming the
file. Documents without ``format`` (written before records were versioned) are taken to be
of the kind asked for.

Bump a kind's version when its layout changes in a way an older reader would misread.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from redcal.estimation.atomic import write_bytes
from redcal.estimation.errors import RecordError

PREFIX = "redcal."


@dataclass(frozen=True)
class Kind:
    """One kind of record: its current version, what it is, what writes and reads it."""

    version: int
    what: str
    written_by: str
    read_by: str | None = None


KINDS: dict[str, Kind] = {
    "result": Kind(
        1,
        "a calibration result",
        "redcal calibrate --json",
        "redcal validate, export, report and the --geometry/--truth options",
    ),
    "identify": Kind(
        1, "an identifiability analysis", "redcal identify --json", "redcal report --identify"
    ),
    "design": Kind(1, "a pose design", "redcal design --json", "redcal report --design"),
    "validation": Kind(1, "a held-out validation", "redcal validate --json"),
    "comparison": Kind(1, "a model comparison", "redcal compare --json"),
    "update": Kind(1, "an online update", "redcal online --jsonl"),
    "geometry": Kind(1, "a geometry", "a study (or by hand)", "the --geometry and --truth options"),
    "prior": Kind(1, "a Gaussian prior", "by hand", "the --prior option"),
    "summary": Kind(1, "a study summary", "redcal study"),
}


def dump(kind: str, payload: dict) -> dict:
    """``payload`` as a record of ``kind``: its keys after ``format`` and ``format_version``
    (any older ``format`` keys of the payload replaced)."""
    spec = KINDS[kind]
    body = {k: v for k, v in payload.items() if k not in ("format", "format_version")}
    return {"format": PREFIX + kind, "format_version": spec.version, **body}


def encode(data: dict) -> str:
    """Indented JSON text; numpy arrays and scalars as lists and numbers, no NaN."""
    return json.dumps(data, indent=2, allow_nan=False, default=_jsonable) + "\n"


def _jsonable(o):
    if hasattr(o, "tolist"):  # numpy arrays and scalars (duck-typed: the CLI starts without numpy)
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write(path: str | Path, kind: str, payload: dict) -> None:
    """Write ``payload`` as a record of ``kind`` to ``path``, atomically."""
    write_bytes(encode(dump(kind, payload)).encode(), path)


def parse(data: object, kind: str | tuple[str, ...], source: str) -> dict:
    """Check that a decoded JSON document is a record of ``kind`` (or one of the kinds) that
    this redcal can read; ``source`` names it in the errors. Returns the document."""
    kinds = (kind,) if isinstance(kind, str) else tuple(kind)
    want = " or ".join(KINDS[k].what for k in kinds)
    if not isinstance(data, dict):
        raise RecordError(f"{source}: expected a JSON object ({want})")
    fmt = data.get("format")
    if fmt is None:
        return data  # written before records were versioned: taken to be what was asked for
    if not isinstance(fmt, str) or not fmt.startswith(PREFIX):
        raise RecordError(f"{source}: not a redcal record (format {fmt!r}); expected {want}")
    have = fmt[len(PREFIX) :]
    if have not in kinds:
        if have not in KINDS:
            raise RecordError(
                f"{source}: a record of kind {have!r} that this redcal does not know (a newer "
                f"redcal?); expected {want}"
            )
        other = KINDS[have]
        reads = f"; it goes to {other.read_by}" if other.read_by else ""
        raise RecordError(
            f"{source}: this is {other.what} (written by {other.written_by}), not {want} "
            f"(written by {', '.join(KINDS[k].written_by for k in kinds)}){reads}"
        )
    version = data.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise RecordError(f"{source}: format_version must be a positive integer, got {version!r}")
    if version > KINDS[have].version:
        raise RecordError(
            f"{source}: {KINDS[have].what} of format version {version}, written by a newer "
            f"redcal; this one reads up to version {KINDS[have].version}: upgrade redcal"
        )
    return data


def read(path: str | Path, kind: str | tuple[str, ...]) -> dict:
    """The record of ``kind`` (or one of the kinds) in the JSON file ``path``. Raises
    RecordError naming the file when it is missing, not JSON, of another kind or of a newer
    version than this redcal reads."""
    path = Path(path)
    if not path.exists():
        raise RecordError(f"{path}: no such file")
    if path.is_dir():
        raise RecordError(f"{path}: is a directory, not a JSON file")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RecordError(f"{path}: not valid JSON ({exc})") from None
    return parse(data, kind, str(path))
