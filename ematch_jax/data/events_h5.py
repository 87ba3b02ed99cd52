"""DSEC ``events.h5`` and ``rectify_map.h5``: exact microsecond windows, rectified events.

``events.h5`` (``shared/spec/DATA.md``): ``events/x``, ``events/y`` (uint16), ``events/t`` (uint32,
microseconds of file time), ``events/p`` (uint8, 0/1), ``ms_to_idx`` (uint64, index of the first
event with ``t >= ms * 1000``), scalar ``t_offset`` (int64, file time + ``t_offset`` = the clock of
the ground-truth and timestamp files). Blosc/ZSTD-compressed: ``hdf5plugin`` registers the filters
when it imports; without it uncompressed files still read and a compressed one names its filter.

A window ``[t0, t1)`` (ground-truth clock) is cut exactly: ``ms_to_idx`` bounds each end to one
millisecond of events, a binary search over that slice finds the exact microsecond, and only the
window's slice of the four datasets is read. Half-open ``t0 <= t < t1`` as DATA.md says (the
release's reader also keeps events at ``t == t1``; at DSEC's event rates that is a handful of
events of ~1e6). A window reaching past either end of the recording is clipped to it, as the
release does; a window with no overlap at all is an error. What is read is checked: the times
must be sorted and the window's edges must agree with them (``t[i0-1] < t0 <= t[i0]``,
``t[i1-1] < t1 <= t[i1]``), so a stale ``ms_to_idx`` is an error, not a wrong voxel grid.
"""
from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np

from ematch_jax.errors import DataError

__all__ = ["EventSlicer", "read_events", "read_rectify_map", "rectify_events", "missing_filter"]

_EVENT_KEYS = ("events/x", "events/y", "events/t", "events/p")


def _h5():
    import h5py

    try:
        import hdf5plugin  # noqa: F401  (registers the Blosc/ZSTD filters)
    except ImportError:  # uncompressed files still read; compressed ones say which filter is missing
        pass
    return h5py


def missing_filter(dataset) -> str | None:
    """The first compression filter of an h5py ``dataset`` this process cannot decode, as
    ``"name (id N)"``, or None when every filter is available."""
    import h5py

    try:
        plist = dataset.id.get_create_plist()
        for i in range(plist.get_nfilters()):
            code, _flags, _values, name = plist.get_filter(i)
            if not h5py.h5z.filter_avail(code):
                name = name.decode(errors="replace") if isinstance(name, bytes) else str(name)
                return f"{name or 'unnamed'} (id {code})"
    except Exception:  # noqa: BLE001 - a dataset whose filter pipeline cannot be read: report the read error
        return None
    return None


def read_error(path: Path, f, key: str, e: Exception, what: str = "corrupt file?") -> DataError:
    """The error for a failed read of ``f[key]``: a missing compression filter by name, else ``what``."""
    try:
        filt = missing_filter(f[key])
    except Exception:  # noqa: BLE001
        filt = None
    if filt:
        return DataError(f"{path}: '{key}' is compressed with the HDF5 filter {filt}, which is not available "
                         f"here (pip install hdf5plugin)")
    return DataError(f"{path}: cannot read '{key}' ({what} {e})")


def _open_h5(path: Path):
    h5py = _h5()
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DataError(f"{path}: not a readable HDF5 file ({e})") from None


def read_rectify_map(path: str | os.PathLike) -> np.ndarray:
    """``rectify_map.h5`` -> ``(H, W, 2)`` float32: ``(x_rect, y_rect) = map[y, x]`` for raw ``(x, y)``."""
    path = Path(path)
    with _open_h5(path) as f:
        if "rectify_map" not in f:
            raise DataError(f"{path}: missing dataset 'rectify_map'")
        try:
            rmap = np.asarray(f["rectify_map"][()], np.float32)
        except (OSError, ValueError, TypeError) as e:
            raise read_error(path, f, "rectify_map", e, "") from None
    if rmap.ndim != 3 or rmap.shape[2] != 2 or rmap.shape[0] < 1 or rmap.shape[1] < 1:
        raise DataError(f"{path}: 'rectify_map' has shape {rmap.shape}, expected (H, W, 2)")
    return rmap


def rectify_events(x: np.ndarray, y: np.ndarray, rectify_map: np.ndarray, *, where: str = "events"):
    """Raw integer ``x, y`` -> rectified float32 ``x, y`` and the mask of events inside the frame.

    The frame is the map's own ``H x W`` (``[0, W) x [0, H)``); raw coordinates outside the map are
    an error (the map does not belong to these events).
    """
    h, w = rectify_map.shape[:2]
    xi = np.asarray(x, np.int64)
    yi = np.asarray(y, np.int64)
    if xi.size and (xi.max() >= w or yi.max() >= h or xi.min() < 0 or yi.min() < 0):
        raise DataError(f"{where}: raw event coordinates up to ({xi.max()}, {yi.max()}) do not fit the "
                        f"{w}x{h} rectify map")
    r = rectify_map[yi, xi]
    xr = r[:, 0].astype(np.float32, copy=False)
    yr = r[:, 1].astype(np.float32, copy=False)
    inside = (xr >= 0) & (xr < w) & (yr >= 0) & (yr < h)
    return xr, yr, inside


class EventSlicer:
    """Exact ``[t0, t1)`` windows of one DSEC ``events.h5`` (times on the ground-truth clock).

    ``EventSlicer(h5_path, rectify_map=None)``; ``rectify_map`` is an ``(H, W, 2)`` array or the
    path of a ``rectify_map.h5``. The file is opened lazily and reopened after ``fork``; reads are
    serialised by a lock (h5py is not thread-safe). Attributes: ``t_offset``, ``num_events``,
    ``t_first_us`` / ``t_last_us`` (first / last event, ground-truth clock).
    """

    def __init__(self, h5_path: str | os.PathLike, rectify_map=None):
        self.path = Path(h5_path)
        if rectify_map is not None and not isinstance(rectify_map, np.ndarray):
            rectify_map = read_rectify_map(rectify_map)
        self.rectify_map = None if rectify_map is None else np.asarray(rectify_map, np.float32)
        self._lock = threading.Lock()
        self._file = None
        self._pid = None
        f = self._handle()
        for key in _EVENT_KEYS + ("ms_to_idx", "t_offset"):
            if key not in f:
                raise DataError(f"{self.path}: missing dataset '{key}'")
        sizes = {k: f[k].shape for k in _EVENT_KEYS}
        if len({s for s in sizes.values()}) != 1 or len(sizes["events/t"]) != 1:
            raise DataError(f"{self.path}: event datasets differ in shape {sizes}")
        self.num_events = int(sizes["events/t"][0])
        try:
            self.t_offset = int(np.asarray(f["t_offset"][()]).reshape(-1)[0])
            self.ms_to_idx = np.asarray(f["ms_to_idx"][()], np.int64).reshape(-1)
            if self.num_events:
                self._t_first_file = int(f["events/t"][0])
                self._t_last_file = int(f["events/t"][self.num_events - 1])
            else:
                self._t_first_file = self._t_last_file = 0
        except (OSError, ValueError, TypeError, IndexError) as e:
            for key in ("events/t", "ms_to_idx", "t_offset"):
                if missing_filter(f[key]):
                    raise read_error(self.path, f, key, e) from None
            raise DataError(f"{self.path}: corrupt event file ({e})") from None
        if self._t_last_file < self._t_first_file:
            raise DataError(f"{self.path}: 'events/t' is not sorted (the last event, at {self._t_last_file} us, is "
                            f"before the first, at {self._t_first_file} us)")
        if self.ms_to_idx.size == 0 or np.any(np.diff(self.ms_to_idx) < 0) or self.ms_to_idx[-1] > self.num_events:
            raise DataError(f"{self.path}: 'ms_to_idx' is empty, not monotonic or points past the "
                            f"{self.num_events} events")

    # -- file handle -------------------------------------------------------------------------------
    def _handle(self):
        if self._file is None or self._pid != os.getpid():
            self._file = _open_h5(self.path)
            self._pid = os.getpid()
        return self._file

    def close(self) -> None:
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_file"] = None
        d["_lock"] = None
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._lock = threading.Lock()

    @property
    def t_first_us(self) -> int:
        return self._t_first_file + self.t_offset

    @property
    def t_last_us(self) -> int:
        return self._t_last_file + self.t_offset

    @property
    def t_end_us(self) -> int:
        """End of the recording: its last event or the last millisecond ``ms_to_idx`` covers."""
        return max(self._t_last_file, (len(self.ms_to_idx) - 1) * 1000) + self.t_offset

    # -- slicing -----------------------------------------------------------------------------------
    def _read(self, key: str, a: int, b: int) -> np.ndarray:
        f = self._handle()
        try:
            return f[key][a:b]
        except (OSError, ValueError, TypeError) as e:
            raise read_error(self.path, f, key, e) from None

    def _unsorted(self, t: np.ndarray, start: int) -> None:
        """Error when the times ``t`` read from event ``start`` on are not sorted."""
        if t.size > 1:
            bad = np.flatnonzero(t[1:] < t[:-1])
            if bad.size:
                k = int(bad[0])
                raise DataError(f"{self.path}: 'events/t' is not sorted (event {start + k + 1} at {int(t[k + 1])} us "
                                f"follows {int(t[k])} us)")

    def _check_edges(self, t: np.ndarray, i0: int, i1: int, t0: int, t1: int) -> None:
        """The window ``[i0, i1)`` (times ``t``) must be exactly the events in ``[t0, t1)`` (file time)."""
        self._unsorted(t, i0)
        edges = []
        if t.size:
            edges += [(i0, int(t[0]), int(t[0]) >= t0), (i1 - 1, int(t[-1]), int(t[-1]) < t1)]
        if i0 > 0:
            before = int(self._read("events/t", i0 - 1, i0)[0])
            edges.append((i0 - 1, before, before < t0))
        if i1 < self.num_events:
            after = int(self._read("events/t", i1, i1 + 1)[0])
            edges.append((i1, after, after >= t1))
        for i, ti, ok in edges:
            if not ok:
                raise DataError(f"{self.path}: 'ms_to_idx' does not match 'events/t' (event {i} at {ti} us falls on "
                                f"the wrong side of the window [{t0}, {t1}) us, file time); stale index or unsorted "
                                f"events")

    def index_of(self, t_file_us: int) -> int:
        """Index of the first event with file time ``t >= t_file_us`` (``num_events`` if none)."""
        if t_file_us <= 0:
            return 0
        ms = t_file_us // 1000
        m = self.ms_to_idx
        if ms >= len(m):
            lo = int(m[-1])
            hi = self.num_events
        else:
            lo = int(m[ms])
            hi = int(m[ms + 1]) if ms + 1 < len(m) else self.num_events
        if hi <= lo:
            return lo
        ts = self._read("events/t", lo, hi)
        self._unsorted(ts, lo)
        return lo + int(np.searchsorted(ts, t_file_us, side="left"))

    def window_indices(self, t0_us: int, t1_us: int) -> tuple[int, int]:
        """``[i0, i1)`` of the events with ``t0_us <= t + t_offset < t1_us``."""
        t0_us, t1_us = int(t0_us), int(t1_us)
        if t1_us < t0_us:
            raise DataError(f"{self.path}: window end {t1_us} us is before its start {t0_us} us")
        if self.num_events == 0:
            raise DataError(f"{self.path}: the file holds no events")
        if t1_us <= self.t_first_us or t0_us > self.t_end_us:
            raise DataError(
                f"{self.path}: window [{t0_us}, {t1_us}) us is outside the recording "
                f"[{self.t_first_us}, {self.t_end_us}] us (t_offset {self.t_offset}); wrong timestamp file?")
        with self._lock:
            return self.index_of(t0_us - self.t_offset), self.index_of(t1_us - self.t_offset)

    def read(self, t0_us: int, t1_us: int, *, rectify: bool = True) -> dict[str, np.ndarray]:
        """Events of ``[t0_us, t1_us)``: dict ``x, y`` float32 (rectified when a map is set, events
        outside the frame dropped), ``t`` int64 (ground-truth clock), ``p`` int8 in {-1, +1}."""
        i0, i1 = self.window_indices(t0_us, t1_us)
        with self._lock:
            x = self._read("events/x", i0, i1)
            y = self._read("events/y", i0, i1)
            t = self._read("events/t", i0, i1)
            p = self._read("events/p", i0, i1)
            self._check_edges(t, i0, i1, int(t0_us) - self.t_offset, int(t1_us) - self.t_offset)
        t = t.astype(np.int64) + self.t_offset
        p = np.where(p > 0, 1, -1).astype(np.int8)
        if rectify and self.rectify_map is not None:
            xr, yr, inside = rectify_events(x, y, self.rectify_map, where=str(self.path))
            return {"x": xr[inside], "y": yr[inside], "t": t[inside], "p": p[inside]}
        return {"x": x.astype(np.float32), "y": y.astype(np.float32), "t": t, "p": p}


def read_events(h5_path: str | os.PathLike, t0_us: int, t1_us: int, rectify_map=None) -> dict[str, np.ndarray]:
    """Events of ``events.h5`` in ``[t0_us, t1_us)`` (ground-truth clock) as a dict ``x, y, t, p``.

    ``rectify_map``: ``(H, W, 2)`` array, path of a ``rectify_map.h5``, or None for raw coordinates.
    See :meth:`EventSlicer.read` for the dtypes.
    """
    s = EventSlicer(h5_path, rectify_map=rectify_map)
    try:
        return s.read(t0_us, t1_us)
    finally:
        s.close()
