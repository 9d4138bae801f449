"""The user's private cache: files derived from inputs (a URDF's parsed chain, folder ``urdf``;
a sympy-defined model's names, values and generated code, folder ``models``), kept between
runs so that a second run of the same model skips the work, keyed by a hash of everything the
file depends on and redcal's version.

The folder is ``$XDG_CACHE_HOME/redcal/<name>`` (else ``~/.cache/redcal/<name>``), made 0700
and used only while it is the user's own and nobody else can write it: a folder others could
write could feed a run a wrong geometry, and a model entry holds the numpy code sympy
generated for the model, which is run. Entries are JSON, written atomically; a stale or
unreadable entry is a miss.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from collections.abc import Callable
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from redcal.estimation.atomic import atomic_write

if TYPE_CHECKING:
    from redcal.estimation.mechanism import Mechanism


def cache_dir(name: str) -> Path | None:
    """The private folder ``redcal/<name>`` of the user's cache, or None where it cannot be
    made, is not the user's or others can write it (then nothing is cached)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    root = Path(base) / "redcal"
    folder = root / name
    try:
        root.parent.mkdir(parents=True, exist_ok=True)
        for d in (root, folder):
            d.mkdir(exist_ok=True, mode=0o700)
        return folder if _private(root) and _private(folder) else None
    except OSError:
        return None


def key(*parts: str | bytes) -> str:
    """SHA-256 of ``parts`` and redcal's version (each length-prefixed, so that no two lists
    of parts collide): an upgrade of redcal starts a fresh cache."""
    from importlib.metadata import PackageNotFoundError, version

    try:  # the library does not import the package root (that is the command line's)
        ours = version("redcal")
    except PackageNotFoundError:
        ours = "source"
    h = hashlib.sha256()
    for part in (ours, *parts):
        data = part.encode() if isinstance(part, str) else part
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def read(name: str, entry: str) -> bytes | None:
    """The bytes of cache entry ``entry`` of folder ``name``, or None (a miss) where there is
    none or it is not the user's own file in the user's private folder."""
    folder = cache_dir(name)
    if folder is None:
        return None
    path = folder / entry
    try:
        if not _private(path):
            return None
        return path.read_bytes()
    except OSError:
        return None


def write(name: str, entry: str, data: bytes) -> None:
    """Store ``data`` as cache entry ``entry`` of folder ``name`` (0600, atomically); a cache
    that cannot be written is skipped silently, as it only saves time."""
    folder = cache_dir(name)
    if folder is None:
        return
    try:
        with atomic_write(folder / entry, mode=0o600) as tmp:
            tmp.write_bytes(data)
    except OSError:
        pass


def _private(path: Path) -> bool:
    """Owned by this user and neither group- nor world-writable (a folder: not even
    enterable by others)."""
    st = path.stat()
    others = 0o077 if path.is_dir() else 0o022
    return st.st_uid == os.getuid() and not st.st_mode & others


def cached_build(parts: tuple, build: Callable[[], Mechanism]) -> Mechanism:
    """``build()``'s model, or the same model from the user's model cache (folder
    ``models``) without sympy where an entry for its definition is there
    (``mechanism.cached_mechanism``); built otherwise and, where it can be held as data
    (``mechanism.cache_entry``), stored for the next run. The entry's key: ``parts`` (what
    defines the model besides the code: a built-in's name, a model file's path and bytes),
    a hash of redcal's library code and the versions of Python, numpy and sympy. A damaged
    entry is a miss (built again and rewritten). Python files are not cached: a file's
    hash does not see the files it imports."""
    from redcal.estimation.mechanism import cache_entry, cached_mechanism

    entry = key("model", _library_code(), _versions(), *parts) + ".json"
    data = read("models", entry)
    if data is not None:
        try:
            return cached_mechanism(json.loads(data), build)
        except Exception:  # noqa: BLE001 (our own entry, damaged or stale: build again)
            pass
    model = build()
    try:
        data = cache_entry(model)
        if data is not None:
            data["start"] = _start_map(model)
        text = json.dumps(data)
    except (TypeError, ValueError, ArithmeticError):  # not data (e.g. a numpy integer)
        return model
    if text != "null":
        write("models", entry, text.encode())
    return model


def _start_map(model: Mechanism) -> list:
    """The forward transform's start map of ``model`` (``Mechanism._start``: q_a0, x_0, M of
    ``transforms.start``, or none) as lists: a cached model starts its poses from it without
    the one-pose inverse transform at p0 that makes it (nor scipy.linalg's import)."""
    from redcal.estimation.transforms import _start_map

    if model._start is None:
        model._start = _start_map(model)
    return [np.asarray(a).tolist() for a in model._start]


@cache
def _library_code() -> str:
    """SHA-256 of redcal's library code (every module of ``redcal.estimation``)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def _versions() -> str:
    try:
        sympy = metadata.version("sympy")
    except metadata.PackageNotFoundError:
        sympy = "none"
    return f"python {platform.python_version()}|numpy {np.__version__}|sympy {sympy}"
