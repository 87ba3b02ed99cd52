"""DSEC timestamp files: ``forward_timestamps.txt``, ``timestamps.txt`` and the test CSVs.

* ``flow/forward_timestamps.txt``: ``# from_timestamp_us, to_timestamp_us`` header, then one
  comma-separated row per flow map.
* ``disparity/timestamps.txt``: one microsecond timestamp per disparity map (a ``#`` header is
  tolerated).
* ``test_forward_optical_flow_timestamps/<seq>.csv``: header line, rows
  ``from_timestamp_us, to_timestamp_us, file_index``; ``test_disparity_timestamps/<seq>.csv``:
  header line, rows ``timestamp_us, file_index``.

All values are integers (microseconds on the ground-truth clock); a malformed file raises
:class:`~ematch_jax.errors.DataError` naming the file, the line and the problem.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ematch_jax.errors import DataError

__all__ = ["read_flow_timestamps", "read_disparity_timestamps", "read_test_csv"]


def _int(tok: str, path: Path, lineno: int) -> int:
    tok = tok.strip()
    try:
        return int(tok)
    except ValueError:
        pass
    try:
        v = float(tok)
    except ValueError:
        raise DataError(f"{path}:{lineno}: {tok!r} is not a number") from None
    if not np.isfinite(v) or v != int(v):
        raise DataError(f"{path}:{lineno}: {tok!r} is not an integer microsecond value")
    return int(v)


def _read_rows(path, ncols: int, *, header_line: bool) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: cannot read ({e})") from None
    rows = []
    first_data = True
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        toks = [t for t in s.replace(",", " ").split()]
        if first_data and header_line and not _looks_numeric(toks[0]):
            first_data = False
            continue  # the CSV's header line
        first_data = False
        if len(toks) < ncols:
            raise DataError(f"{path}:{lineno}: expected {ncols} comma-separated values, got {len(toks)}: {s!r}")
        rows.append([_int(t, path, lineno) for t in toks[:ncols]])
    if not rows:
        raise DataError(f"{path}: no timestamp rows")
    return np.asarray(rows, np.int64).reshape(-1, ncols)


def _looks_numeric(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def _check_increasing(path, t: np.ndarray, what: str) -> None:
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise DataError(f"{path}: {what} not strictly increasing (row {bad[0] + 2} after row {bad[0] + 1})")


def read_flow_timestamps(path: str | os.PathLike) -> np.ndarray:
    """``forward_timestamps.txt`` -> ``(N, 2)`` int64 ``[from_us, to_us]`` (``to > from``)."""
    rows = _read_rows(path, 2, header_line=True)
    bad = np.nonzero(rows[:, 1] <= rows[:, 0])[0]
    if bad.size:
        raise DataError(f"{path}: row {bad[0] + 1} has to_timestamp {rows[bad[0], 1]} <= from_timestamp {rows[bad[0], 0]}")
    _check_increasing(path, rows[:, 0], "from_timestamps")
    return rows


def read_disparity_timestamps(path: str | os.PathLike) -> np.ndarray:
    """``timestamps.txt`` -> ``(N,)`` int64 microseconds."""
    rows = _read_rows(path, 1, header_line=True)[:, 0]
    _check_increasing(path, rows, "timestamps")
    return rows


def read_test_csv(path: str | os.PathLike, task: str) -> np.ndarray:
    """Test CSV -> flow ``(N, 3)`` int64 ``[from_us, to_us, file_index]`` or disparity ``(N, 2)``
    int64 ``[t_us, file_index]``."""
    if task not in ("flow", "disparity"):
        raise ValueError(f"task must be 'flow' or 'disparity', got {task!r}")
    rows = _read_rows(path, 3 if task == "flow" else 2, header_line=True)
    if task == "flow":
        bad = np.nonzero(rows[:, 1] <= rows[:, 0])[0]
        if bad.size:
            raise DataError(f"{path}: row {bad[0] + 1} has to_timestamp <= from_timestamp")
    if np.any(rows[:, -1] < 0):
        raise DataError(f"{path}: negative file_index")
    return rows
