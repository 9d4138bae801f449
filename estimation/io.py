"""Measurement files (CSV or Parquet), geometry files and result files (JSON).

Measurement schema, per mechanism: one row per pose, the reading columns in mm or rad
(``model.reading_names``, e.g. ``qx, qy, sx, sy, sz`` for tetra2dof), an optional ``pose``
identifier (unique), an optional ``t`` timestamp in seconds (non-decreasing) and an optional
``w`` per-pose weight (positive: the pose's reading covariance is Sigma_as / w, e.g. 1/s^2
for a point whose tracker uncertainty is s times the nominal one). A file in another length
unit than the model's is converted on load when the unit is given explicitly
(``length_unit=``, the CLI's ``--units``), never guessed.
Everything is validated on load; errors name the file, row and column. No pickle, and no
evaluation of code from any data file.
"""

from __future__ import annotations

import csv
import difflib
import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from redcal.estimation import records
from redcal.estimation.atomic import atomic_write, write_bytes
from redcal.estimation.errors import InputError
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.problem import MAX_WEIGHT, weight_ok

if TYPE_CHECKING:  # pandas where a DataFrame is made or a Parquet file read, not for a CSV
    import pandas as pd

OPTIONAL = ("pose", "t", "w")
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}  # metres per unit
PARQUET = (".parquet", ".pq")


@dataclass
class Measurements:
    q: np.ndarray  # (K, n_q) readings, q_a then q_s
    pose: np.ndarray  # (K,) pose identifiers (strings)
    t: np.ndarray | None  # (K,) timestamps [s]
    path: str
    w: np.ndarray | None = None  # (K,) per-pose weights (covariance Sigma_as / w)


def file_hash(path: str | Path) -> str:
    return "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _parquet_engine(path: Path) -> None:
    """Parquet needs pyarrow, an optional extra: say how to get it (pandas' own message names
    fastparquet, which redcal does not use)."""
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise InputError(
            f"{path}: Parquet files need pyarrow, which is not installed: "
            "pip install 'redcal[parquet]'"
        ) from None


@dataclass
class Table:
    """A measurement table as read: the header as written (stripped) and the cells, one
    row per pose, as strings (CSV) or numbers (Parquet)."""

    columns: list[str]
    cells: np.ndarray  # (n, len(columns)) object

    def column(self, name: str) -> np.ndarray:
        return self.cells[:, self.columns.index(name)]

    def drop(self, names: Sequence[str]) -> Table:
        keep = [j for j, c in enumerate(self.columns) if c not in set(names)]
        return Table([self.columns[j] for j in keep], self.cells[:, keep])


def _read_csv(path: Path) -> Table:
    """A CSV file by the standard library's reader (no pandas: a plain CSV reads ~30x
    faster and without pandas' import, measured): blank lines skipped, spaces after a
    comma dropped, a UTF-8 byte-order mark ignored; a row with more fields than the header
    is refused, a short one padded with empty cells (each then named by the row checks)."""
    with path.open(newline="", encoding="utf-8-sig") as f:
        rows = [r for r in csv.reader(f, skipinitialspace=True) if r and r != [""]]
    if not rows:
        raise ValueError("no columns to parse from file")
    header = [c.strip() for c in rows[0]]
    n = len(header)
    cells = np.empty((len(rows) - 1, n), dtype=object)
    for i, r in enumerate(rows[1:]):
        if len(r) > n:
            raise ValueError(f"expected {n} fields in data row {i + 1}, saw {len(r)}")
        cells[i] = r + [""] * (n - len(r))
    return Table(header, cells)


def _read_table(path: Path) -> Table:
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a measurement file")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: the file is empty")
    try:
        if path.suffix.lower() not in PARQUET:
            return _read_csv(path)
        _parquet_engine(path)
        import pandas as pd

        frame = pd.read_parquet(path, engine="pyarrow")
        return Table([str(c).strip() for c in frame.columns], frame.to_numpy(dtype=object))
    except (csv.Error, UnicodeDecodeError, ValueError, OSError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path}: not a readable table ({reason})") from None


def _columns(path: Path, cols: list[str], required: tuple[str, ...]) -> None:
    """InputError naming what is wrong with a header ``cols`` (stripped names): a column
    repeated, missing (with a close misspelling found) or unexpected."""
    dup = sorted({c for c in cols if cols.count(c) > 1})
    if dup:
        raise InputError(
            f"{path}: " + "; ".join(f"column '{c}' appears {_times(cols.count(c))}" for c in dup)
        )
    missing = [c for c in required if c not in cols]
    extra = [c for c in cols if c not in required and c not in OPTIONAL]
    if missing or extra:
        parts, named = [], set()
        for c in missing:
            close = difflib.get_close_matches(
                c, [e for e in extra if e not in named], n=1, cutoff=0.5
            )
            named.update(close)
            parts.append(
                f"missing column '{c}'" + (f" (found '{close[0]}': misspelt?)" if close else "")
            )
        parts += [f"unexpected column '{c}'" for c in extra if c not in named]
        raise InputError(
            f"{path}: {'; '.join(parts)}; expected columns {', '.join(required)}"
            f" (optional: {', '.join(OPTIONAL)})"
        )


def weight_reason(w: float) -> str:
    """Why a weight that ``problem.weight_ok`` refuses is refused."""
    if not np.isfinite(w):
        return f"column 'w': weight {w:g} is not a finite number"
    if w <= 0:
        return (
            f"column 'w': weight {w:g} is not positive (a pose weight scales its inverse "
            "covariance)"
        )
    return (
        f"column 'w': weight {w:g} is above {MAX_WEIGHT:g} (a pose weight scales its inverse "
        "covariance; use relative weights)"
    )


def _times(n: int) -> str:
    return "twice" if n == 2 else f"{n} times"


def _refuse_rows(path: Path, bad: np.ndarray, why, more: str | None = None) -> None:
    """InputError naming the first of the data rows ``bad`` (indices) by row and file line,
    with ``why(i)`` and, given ``more``, how many more there are; nothing when none."""
    if len(bad):
        i, n = int(bad[0]), len(bad) - 1
        raise InputError(
            f"{path}: row {i + 1} (line {i + 2}), {why(i)}"
            + (f" ({n} {more})" if more and n else "")
        )


def _numeric(path: Path, table: Table, column: str) -> np.ndarray:
    """One column as finite floats; InputError naming the first bad row otherwise."""
    values, _, reason = _numbers(table.column(column), column)
    bad = np.flatnonzero(reason != None)  # noqa: E711 (element-wise)
    _refuse_rows(path, bad, lambda i: reason[i], "more such values in this column")
    return values


def unit_factor(model: Mechanism, length_unit: str | None) -> np.ndarray:
    """Per-reading factor from a file's length unit to the model's (1 for angles)."""
    ones = np.ones(model.n_q)
    if length_unit is None or length_unit == model.length_unit:
        return ones
    if length_unit not in LENGTH_UNITS or model.length_unit not in LENGTH_UNITS:
        raise InputError(
            f"unknown length unit {length_unit!r}; choose one of {', '.join(LENGTH_UNITS)}"
        )
    if model.reading_units is None:
        raise InputError(
            f"model {model.name} does not declare the units of its readings, so a file in "
            f"{length_unit} cannot be converted to its {model.length_unit}; convert the file"
        )
    f = LENGTH_UNITS[length_unit] / LENGTH_UNITS[model.length_unit]
    return np.where(np.asarray(model.reading_units) == model.length_unit, f, 1.0)


class RowProblem(Enum):
    """Why a measurement row (or a line of a stream) is not used; the value is its label in
    the counts of skipped lines."""

    NOT_FINITE = "not a finite number"
    EMPTY_VALUE = "empty value"
    EMPTY_POSE = "empty pose id"
    DUPLICATE_POSE = "duplicate pose id"
    TIME_DECREASES = "timestamp decreases"
    UNREACHABLE = "unreachable"
    FIELD_COUNT = "wrong number of fields"
    NOT_CSV = "not a CSV line"
    NOT_UTF8 = "not UTF-8 text"
    NO_CONVERGENCE = "transforms do not converge"
    BAD_WEIGHT = "pose weight out of range"


def _float(cell: object) -> float:
    """A cell as numpy's float conversion reads it, nan where it is not a number."""
    try:
        return float(cell)
    except (ValueError, TypeError):
        return math.nan


def _numbers(raw: np.ndarray, column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells (strings or numbers) as floats, and per cell None or what is wrong with it
    (RowProblem) and a message saying so. Clean cells convert in one numpy call, cell by
    cell otherwise."""
    try:
        values = np.asarray(raw, dtype=float)
    except (ValueError, TypeError):
        values = np.array([_float(x) for x in raw], dtype=float)
    problem = np.full(len(values), None, dtype=object)
    reason = np.full(len(values), None, dtype=object)
    finite = np.isfinite(values)
    for i in () if finite.all() else np.flatnonzero(~finite):  # only the bad cells: messages
        text = str(raw[i]).strip()
        empty = text in ("", "None")
        problem[i] = RowProblem.EMPTY_VALUE if empty else RowProblem.NOT_FINITE
        what = "is empty" if empty else f"'{text}' is not a finite number"
        reason[i] = f"column '{column}': value {what}"
    return values, problem, reason


@dataclass
class Rows:
    """A validated set of measurement rows: readings, pose ids, timestamps, and per row None
    (valid) or what is wrong with it and the reason (the first problem, in column order)."""

    q: np.ndarray  # (n, n_q); rows with a reason are not to be used
    pose: np.ndarray  # (n,) pose ids (strings)
    t: np.ndarray | None  # (n,) timestamps [s]
    reason: np.ndarray  # (n,) object: None or a message naming the column
    problem: np.ndarray  # (n,) object: None or the RowProblem the reason describes
    w: np.ndarray | None = None  # (n,) pose weights (the optional 'w' column)

    @property
    def ok(self) -> np.ndarray:
        return np.array([r is None for r in self.reason], bool)


def check_rows(
    model: Mechanism,
    columns: list[str],
    cells: np.ndarray,
    pose: np.ndarray | None = None,
    seen: dict[str, str] | None = None,
    t_last: float = -np.inf,
    reachable: bool = False,
    factor: np.ndarray | None = None,
) -> Rows:
    """Validate rows of a measurement table whose header ``columns`` passed ``_columns``:
    every reading column a finite number, pose ids present and unique (also against
    ``seen``: id -> where it was first), timestamps non-decreasing (also after ``t_last``),
    pose weights (column ``w``) positive, finite and at most ``problem.MAX_WEIGHT`` and,
    with ``reachable``, actuator readings within the travel (simulate.unreachable).

    ``cells`` (n, len(columns)) holds the cells as strings (or numbers); ``pose`` gives the
    ids when the table has no pose column; ``factor`` (n_q) converts the readings to the
    model's units (``unit_factor``) before the travel is checked. Vectorised over rows:
    files validate all their rows in one call, streams one line at a time with the same
    rules."""
    from redcal.estimation.simulate import unreachable, unreachable_reason

    cells = np.asarray(cells, dtype=object).reshape(-1, len(columns))
    n = len(cells)
    reason = np.full(n, None, dtype=object)
    problem = np.full(n, None, dtype=object)

    def note(mask: np.ndarray, kind, text) -> None:  # first problem of a row wins
        if not mask.any():  # the usual case: a stream checks one clean line at a time
            return
        for i in np.flatnonzero(mask & (reason == None)):  # noqa: E711
            reason[i] = text(i)
            problem[i] = kind if isinstance(kind, RowProblem) else kind(i)

    q = np.empty((n, model.n_q))
    for j, name in enumerate(model.reading_names):
        q[:, j], kind, why = _numbers(cells[:, columns.index(name)], name)
        note(why != None, kind.__getitem__, why.__getitem__)  # noqa: E711
    if factor is not None:
        q = q * factor
    t = None
    if "t" in columns:
        t, kind, why = _numbers(cells[:, columns.index("t")], "t")
        note(why != None, kind.__getitem__, why.__getitem__)  # noqa: E711
    w = None
    if "w" in columns:
        w, kind, why = _numbers(cells[:, columns.index("w")], "w")
        note(why != None, kind.__getitem__, why.__getitem__)  # noqa: E711
        note(~weight_ok(w), RowProblem.BAD_WEIGHT, lambda i: weight_reason(w[i]))
    if "pose" in columns:
        pose = np.array([str(p).strip() for p in cells[:, columns.index("pose")]], dtype=object)
        note(pose == "", RowProblem.EMPTY_POSE, lambda i: "column 'pose': empty")
        dup = np.ones(n, bool)  # every occurrence of an id after its first
        dup[np.unique(pose.astype(str), return_index=True)[1]] = False
        dup &= pose != ""
        note(
            dup,
            RowProblem.DUPLICATE_POSE,
            lambda i: (
                f"column 'pose': duplicate pose id '{pose[i]}' "
                f"(first at row {int(np.flatnonzero(pose == pose[i])[0]) + 1})"
            ),
        )
    else:
        pose = np.asarray(pose if pose is not None else np.arange(n).astype(str), dtype=object)
    if seen:
        note(
            np.array([p in seen for p in pose], bool),
            RowProblem.DUPLICATE_POSE,
            lambda i: f"column 'pose': duplicate pose id '{pose[i]}' (first at {seen[pose[i]]})",
        )
    if t is not None:
        finite = np.where(np.isfinite(t), t, -np.inf)
        previous = np.maximum.accumulate(np.concatenate([[t_last], finite[:-1]]))
        note(
            t < previous,
            RowProblem.TIME_DECREASES,
            lambda i: (
                f"column 't': timestamp {t[i]:g} is earlier than the previous row's "
                f"{previous[i]:g} (timestamps must not decrease)"
            ),
        )
    if reachable:
        q_a = q[:, : model.n_a]
        out = unreachable(model, q_a) & np.isfinite(q_a)
        note(
            out.any(axis=1),
            RowProblem.UNREACHABLE,
            lambda i: unreachable_reason(model, q_a, i, int(np.flatnonzero(out[i])[0])),
        )
    return Rows(q, pose.astype(str), t, reason, problem, w)


def read_measurements(
    path: str | Path,
    model: Mechanism,
    length_unit: str | None = None,
    reachable: bool = False,
    ignore: Sequence[str] = (),
) -> Measurements:
    """Load and validate a measurement table for ``model`` (CSV, or Parquet by suffix).
    ``length_unit``: the file's unit of lengths when it is not the model's (converted); with
    ``reachable``, actuator readings outside the travel are refused too (check_rows).
    ``ignore``: columns dropped unread where present (a file's bookkeeping or other markers;
    every other column the model does not name is still refused)."""
    path = Path(path)
    factor = unit_factor(model, length_unit)
    named = [c for c in ignore if c in (*model.reading_names, *OPTIONAL)]
    if named:
        raise InputError(f"cannot ignore column(s) {', '.join(named)}: the model reads them")
    table = _read_table(path)
    if len(table.cells) == 0:
        raise InputError(f"{path}: the file has a header but no data rows")
    table = table.drop(ignore)
    _columns(path, table.columns, model.reading_names)
    rows = check_rows(model, table.columns, table.cells, reachable=reachable, factor=factor)
    _refuse_rows(path, np.flatnonzero(~rows.ok), lambda i: rows.reason[i], "more bad rows")
    return Measurements(rows.q, rows.pose, rows.t, str(path), rows.w)


def measurement_frame(
    model: Mechanism, q: np.ndarray, pose=None, t: np.ndarray | None = None
) -> pd.DataFrame:
    import pandas as pd

    q = np.asarray(q, float).reshape(-1, model.n_q)
    frame = pd.DataFrame(q, columns=list(model.reading_names))
    frame.insert(0, "pose", np.arange(len(q)) if pose is None else pose)
    if t is not None:
        frame["t"] = t
    return frame


def write_table(frame: pd.DataFrame, path: str | Path) -> None:
    path = Path(path)
    with atomic_write(path) as tmp:
        if path.suffix.lower() in PARQUET:
            _parquet_engine(path)
            frame.to_parquet(tmp, index=False, engine="pyarrow")
        else:
            frame.to_csv(tmp, index=False, float_format="%.17g")


def read_settings(path: str | Path, model: Mechanism) -> np.ndarray:
    """Actuator settings (K, n_a) from a table with the actuator columns (e.g. qx, qy);
    other columns (pose, sensor readings, design weights) are ignored."""
    path = Path(path)
    table = _read_table(path)
    if len(table.cells) == 0:
        raise InputError(f"{path}: the file has a header but no data rows")
    missing = [c for c in model.actuator_names if c not in table.columns]
    if missing:
        raise InputError(
            f"{path}: missing column(s) {', '.join(missing)}; a pose file needs the actuator "
            f"columns {', '.join(model.actuator_names)}"
        )
    return np.column_stack([_numeric(path, table, c) for c in model.actuator_names])


def read_geometry(path: str | Path, model: Mechanism) -> np.ndarray:
    """Full g from a geometry file {"model": ..., "parameters": {name: value}} (missing
    names stay nominal); also accepts a result file of ``calibrate --json``."""
    path = Path(path)
    data = records.read(path, ("geometry", "result"))
    if data.get("model", model.name) != model.name:
        raise InputError(f"{path}: geometry of model '{data['model']}', not '{model.name}'")
    prov = data.get("provenance")
    if isinstance(prov, dict) and prov.get("model_hash") is not None:
        if prov["model_hash"] != model.fingerprint:
            raise InputError(
                f"{path}: made with another model {prov.get('model_spec') or data.get('model')} "
                f"(model hash {str(prov['model_hash'])[:12]}) than the model "
                f"{model.spec or model.name} (hash {model.fingerprint[:12]})"
            )
    params = data.get("parameters")
    if isinstance(params, list):  # a calibration result
        params = {p.get("name"): p.get("estimate") for p in params if isinstance(p, dict)}
    if not isinstance(params, dict):
        raise InputError(f"{path}: expected 'parameters' as an object of name: value")
    for name, value in params.items():
        if name not in model.parameter_names:
            raise InputError(f"{path}: unknown parameter '{name}' for model {model.name}")
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise InputError(f"{path}: parameter '{name}': {value!r} is not a finite number")
    return model.geometry({k: float(v) for k, v in params.items()})


def geometry_dict(model: Mechanism, g: np.ndarray, **extra) -> dict:
    return dict(
        model=model.name,
        units={p.name: p.unit for p in model.parameters},
        parameters={n: float(v) for n, v in zip(model.parameter_names, g, strict=True)},
        **extra,
    )


def read_prior(path: str | Path, model: Mechanism) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Gaussian prior {"names": [...], "mean": [...], "covariance": [[...]]}: (names, mean,
    covariance), checked for size, names and finiteness. Parameters it does not name get no
    prior (zero information); the calibrator restricts it to the free parameters."""
    path = Path(path)
    data = records.read(path, "prior")
    try:
        pnames = list(data["names"])
        mean = np.asarray(data["mean"], float)
        cov = np.asarray(data["covariance"], float)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(
            f"{path}: a prior needs 'names', 'mean' and 'covariance' ({exc})"
        ) from None
    n = len(pnames)
    if mean.shape != (n,) or cov.shape != (n, n):
        raise InputError(
            f"{path}: prior of the wrong size: {n} names, mean of shape {mean.shape}, "
            f"covariance of shape {cov.shape} (expected ({n},) and ({n}, {n}))"
        )
    unknown = [p for p in pnames if p not in model.parameter_names]
    if unknown:
        raise InputError(
            f"{path}: unknown parameter(s) {', '.join(unknown)} for model {model.name}"
        )
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise InputError(f"{path}: prior mean and covariance must be finite")
    if not np.allclose(cov, cov.T, rtol=1e-12, atol=0):
        raise InputError(f"{path}: prior covariance is not symmetric")
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise InputError(
            f"{path}: prior covariance is not positive definite (singular or negative)"
        ) from None
    return np.asarray(pnames), mean, cov


def read_result(path: str | Path, model=None):
    """A calibration result file (``calibrate --json``) as a CalibrationResult (``model``: the
    user's own model, needed when the recorded one is Python code)."""
    from redcal.estimation.results import CalibrationResult

    path = Path(path)
    data = records.read(path, "result")
    try:
        return CalibrationResult.from_dict(data, str(path), model)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, np.linalg.LinAlgError) as exc:
        raise InputError(
            f"{path}: not a calibration result ({type(exc).__name__}: {exc})"
        ) from None


def write_json(data: dict, path: str | Path) -> None:
    """``data`` as indented JSON (numpy arrays and scalars as lists and numbers), atomically;
    redcal's own documents go through ``records.write``, which adds their kind."""
    write_bytes(records.encode(data).encode(), path)
