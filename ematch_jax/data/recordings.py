"""Event recordings from your own camera: one reader for the usual file formats.

``open_recording(path, *, sensor_size=None, rectify_map=None) -> Recording`` reads

* Prophesee EVT 2.0 / EVT 3.0 ``.raw`` (``.evt``), iniVation ``.aedat4``, Event Stream ``.es`` and
  Prophesee ``.dat``: decoded by `faery <https://github.com/aestream/faery>`_ (Rust core; the
  ``recordings`` extra: ``pip install 'ematch-jax[recordings]'``), which streams a file in packets
  of a few thousand events;
* CSV (``.csv`` / ``.txt``): one event a line, integer microseconds. A first line holding names
  (``t,x,y,p`` in any order; ``timestamp``/``ts``/``time`` and ``polarity``/``pol``/``on`` also
  work; faery's own ``t,x@W,y@H,on`` header gives the sensor size) picks the columns, without one
  the columns are ``t,x,y,p``; separator ``,``, ``;``, tab or spaces; ``#`` starts a comment.
  Parsed by ``numpy.loadtxt`` in blocks of lines (faery's CSV reader silently raises a backwards
  timestamp to the previous one and only takes 0/1 polarities);
* ``.npz`` with 1-D arrays ``t`` (integer microseconds), ``x``, ``y`` (integers), ``p``
  (0/1, -1/+1 or bool), saved by ``numpy.savez`` or ``savez_compressed``: each member is streamed
  from the zip through NumPy's own ``.npy`` header reader, never loaded whole;
* DSEC ``events.h5`` (:class:`ematch_jax.data.events_h5.EventSlicer`: raw coordinates, or rectified
  ones when ``rectify_map`` is given; times on the ground-truth clock, file time + ``t_offset``).

The format is found from the file's first bytes (AEDAT4, Event Stream, HDF5, zip) and else from its
extension; an unknown kind is a :class:`~ematch_jax.errors.DataError` listing the known ones.

Every format gives the same events: :meth:`Recording.events_between` returns a dict ``x, y``
float32, ``t`` int64 microseconds, ``p`` int8 in {-1, +1}, the dtypes of
``EventSlicer.read(rectify=False)``, so :mod:`ematch_jax.data.voxel` takes them unchanged. Windows
are exact and half-open, ``t0 <= t < t1``; a window holding no events (inside the recording or
outside it) gives four empty arrays of those dtypes.

Streaming. Only ``events.h5`` has a time index. The other formats are read forward by a cursor
that keeps just the decoded events at or after the start of the last window asked for (plus the
packet in progress): windows asked in increasing start order (:meth:`Recording.windows` does so)
stream through the file once, with memory bounded by one window's events whatever the length of the
file. A window that starts before the previous one restarts the cursor from the file's beginning
(correct, but it re-decodes the file up to there).

Sizes and times. ``width`` / ``height`` come from the file's header where the format has one (EVT,
AEDAT4, ES, DAT; ``sensor_size=(width, height)`` is then only the fallback for a header without
it), else from ``sensor_size``, else they are inferred as the largest ``x`` / ``y`` plus one (CSV,
NPZ; DSEC ``events.h5`` defaults to its 640x480 camera or the rectify map's size). ``t_start_us`` is
the first event's time, ``t_end_us`` the last event's time plus one, so that
``events_between(t_start_us, t_end_us)`` is the whole recording; without an index, ``t_end_us`` and
an inferred size cost one decoding pass over the file the first time they are asked (then cached).

Checks, each a ``DataError`` naming the file: a truncated file (AEDAT4, CSV and NPZ report it while
decoding; EVT and DAT payloads that are not a whole number of words; a header cut short); timestamps
that run backwards (the first offending event and time; faery's EVT and DAT decoders hold a
backwards step at the previous time while rebuilding timestamps, as the formats' wrap-around rules
do, so there it cannot be seen; an ES file stores time differences, which cannot be negative);
coordinates outside the sensor; a file holding no events. A file cut at an event boundary cannot be
told from a shorter recording in the formats without an event count (EVT, ES, DAT, CSV), and ES
has no fixed word size: a partial last ES event is dropped by faery. EVT 2.1 is refused: faery 0.7
does not decode it.
"""
from __future__ import annotations

import os
import re
import zipfile
from pathlib import Path
from typing import Iterator

import numpy as np

from ematch_jax.errors import DataError

__all__ = ["Recording", "open_recording", "detect_format", "KNOWN_FORMATS"]

KNOWN_FORMATS = ("Prophesee EVT 2.0/3.0 .raw/.evt", "iniVation .aedat4", "Event Stream .es", "Prophesee .dat",
                 "CSV .csv/.txt (t,x,y,p)", "NumPy .npz (t, x, y, p)", "DSEC events.h5 (.h5/.hdf5)")

_MAGIC = ((b"#!AER-DAT4.0", "aedat4"), (b"Event Stream", "es"), (b"\x89HDF\r\n\x1a\n", "h5"),
          (b"PK\x03\x04", "npz"), (b"PK\x05\x06", "npz"))
_EXTENSIONS = {".raw": "evt", ".evt": "evt", ".aedat4": "aedat4", ".es": "es", ".dat": "dat", ".csv": "csv",
               ".txt": "csv", ".npz": "npz", ".h5": "h5", ".hdf5": "h5"}
_MAGIC_OF = {"aedat4": b"#!AER-DAT4.0", "es": b"Event Stream", "h5": b"\x89HDF\r\n\x1a\n", "npz": b"PK"}

CSV_BLOCK_BYTES = 1 << 20      # lines parsed per numpy.loadtxt call (~50k events)
NPZ_BLOCK_EVENTS = 1 << 16     # elements read per member and step

# Chunks travel as (t int64, x uint16, y uint16, p int8 in {-1, +1}), one array each.
_Chunk = tuple


def _empty_chunk() -> _Chunk:
    return (np.empty(0, np.int64), np.empty(0, np.uint16), np.empty(0, np.uint16), np.empty(0, np.int8))


def _as_events(parts: list) -> dict[str, np.ndarray]:
    """Chunks -> the dict ``x, y`` float32, ``t`` int64, ``p`` int8 (new arrays)."""
    if not parts:
        parts = [_empty_chunk()]
    t, x, y, p = (np.concatenate([c[i] for c in parts]) for i in range(4))
    return {"x": x.astype(np.float32), "y": y.astype(np.float32), "t": t, "p": p}


def _fail(path: Path, what: str, e: BaseException | None = None) -> DataError:
    msg = f"{path}: {what}"
    if e is not None:
        detail = " ".join(str(e).split()) or type(e).__name__
        msg += f" ({detail})"
    return DataError(msg)


_PASS_THROUGH = (KeyboardInterrupt, SystemExit, GeneratorExit, MemoryError, DataError)


def _integer_chunk(path: Path, t, x, y, p, where: str) -> _Chunk:
    """Integer arrays of one block -> a chunk; coordinates must fit uint16, polarities be 0/1 or -1/+1."""
    t = np.asarray(t, np.int64)
    for name, v in (("x", x), ("y", y)):
        if v.size and (v.min() < 0 or v.max() > 65535):
            bad = int(np.flatnonzero((v < 0) | (v > 65535))[0])
            raise DataError(f"{path}: {where}: {name} = {int(v[bad])} is not a pixel coordinate (0 to 65535)")
    p = np.asarray(p)
    if p.dtype != np.bool_ and p.size and (p.min() < -1 or p.max() > 1):
        bad = int(np.flatnonzero((p < -1) | (p > 1))[0])
        raise DataError(f"{path}: {where}: polarity {p[bad]} is not 0/1 or -1/+1")
    return t, np.asarray(x, np.uint16), np.asarray(y, np.uint16), np.where(p > 0, 1, -1).astype(np.int8)


# ------------------------------------------------------------------------------------------- sources
class _FaerySource:
    """EVT / AEDAT4 / ES / DAT through faery's file decoder; ``chunks()`` restarts from the beginning."""

    def __init__(self, path: Path, kind: str, sensor_size):
        try:
            import faery
        except ImportError as e:
            raise DataError(f"{path}: reading {kind} recordings needs faery "
                            f"(pip install 'ematch-jax[recordings]'): {e}") from None
        self.path = path
        version = None
        fallback = (1280, 720) if sensor_size is None else (int(sensor_size[0]), int(sensor_size[1]))
        if kind == "evt":
            version = _check_evt_payload(path, fallback)
        elif kind == "dat":
            _check_dat_payload(path)
        try:
            self._decoder = faery.events_stream_from_file(path, dimensions_fallback=fallback,
                                                          file_type="evt" if kind == "evt" else
                                                          ("aedat" if kind == "aedat4" else kind))
            w, h = self._decoder.dimensions()
        except _PASS_THROUGH:
            raise
        except BaseException as e:  # noqa: BLE001 - faery raises RuntimeError, Exception, AssertionError, panics
            raise _fail(path, f"cannot read the {kind} header; truncated or corrupt file?", e) from None
        self.kind = version or kind
        self.sensor_size = (int(w), int(h))

    def chunks(self) -> Iterator[_Chunk]:
        it = iter(self._decoder)
        try:
            while True:
                try:
                    ev = next(it)
                except StopIteration:
                    return
                except _PASS_THROUGH:
                    raise
                except BaseException as e:  # noqa: BLE001
                    msg = str(e)
                    what = ("truncated file" if "fill whole buffer" in msg or "EOF" in msg
                            else f"cannot decode the {self.kind} events; truncated or corrupt file?")
                    raise _fail(self.path, what, e) from None
                if len(ev):
                    yield (ev["t"].astype(np.int64), ev["x"].copy(), ev["y"].copy(),
                           ev["on"].astype(np.int8) * np.int8(2) - np.int8(1))
        finally:
            it.close()


def _prophesee_header(path: Path) -> tuple[int, int]:
    """Length of the ``%`` header (as faery counts it: the leading UTF-8 lines starting with ``%``) and
    the file's size. A header line running to the end of the file is a truncation."""
    size = path.stat().st_size
    length = 0
    with open(path, "rb") as f:
        while f.peek(1)[:1] == b"%":
            line = f.readline()
            if not line.endswith(b"\n"):
                raise DataError(f"{path}: truncated file (the header line {line[:60]!r} runs to the end of the file)")
            try:
                line.decode("utf-8")
            except UnicodeDecodeError:
                break
            length += len(line)
    return length, size


def _check_evt_payload(path: Path, fallback) -> str:
    """The EVT version faery reads from the header (``evt3`` when none is given); the words after the
    header must be whole: 4 bytes (EVT 2.0) or 2 bytes (EVT 3.0)."""
    from faery.extension import evt

    length, size = _prophesee_header(path)
    try:
        with evt.Decoder(path, fallback, "evt3") as decoder:
            version = decoder.version
    except _PASS_THROUGH:
        raise
    except BaseException as e:  # noqa: BLE001
        raise _fail(path, "cannot read the EVT header; truncated or corrupt file?", e) from None
    if version == "evt2.1":
        raise DataError(f"{path}: EVT 2.1 recordings are not supported (faery does not decode them yet); "
                        f"convert to EVT 3.0 with Metavision's tools")
    word = 4 if version == "evt2" else 2
    if (size - length) % word:
        raise DataError(f"{path}: truncated file ({size - length} bytes of {version.upper()} data after the header "
                        f"are not a whole number of {word}-byte words)")
    return version


def _check_dat_payload(path: Path) -> None:
    """A DAT file is its ``%`` header, 2 bytes (event type, event size 8), then 8-byte events."""
    length, size = _prophesee_header(path)
    if size < length + 2:
        raise DataError(f"{path}: truncated file (it ends inside the DAT header)")
    if (size - length - 2) % 8:
        raise DataError(f"{path}: truncated file ({size - length - 2} bytes of DAT events are not a whole number "
                        f"of 8-byte events)")


_CSV_NAMES = {"t": ("t", "ts", "time", "timestamp", "t_us", "timestamp_us"), "x": ("x",), "y": ("y",),
              "p": ("p", "pol", "polarity", "on")}


class _CsvSource:
    """CSV: header sniffed from the first non-comment line, blocks of lines parsed by ``numpy.loadtxt``."""

    kind = "csv"

    def __init__(self, path: Path):
        self.path = path
        self.sensor_size = None
        first, self._skip = None, 0
        try:
            with open(path, encoding="utf-8", newline=None) as f:
                for line in f:
                    self._skip += 1
                    s = line.split("#", 1)[0].strip()
                    if s:
                        first = s
                        break
        except UnicodeDecodeError as e:
            raise _fail(path, "not a text (CSV) file", e) from None
        if first is None:
            raise DataError(f"{path}: the recording holds no events (empty CSV file)")
        self._delim = next((d for d in (",", ";", "\t") if d in first), None)
        fields = [f.strip() for f in first.split(self._delim)]
        if any(re.search(r"[A-Za-z_]", f) for f in fields):  # a header line
            names = [f.split("@")[0].strip().lower() for f in fields]
            cols = []
            for key, options in _CSV_NAMES.items():
                hit = [i for i, n in enumerate(names) if n in options]
                if not hit:
                    raise DataError(f"{path}: the CSV header {first!r} has no {key} column "
                                    f"(expected names like t,x,y,p)")
                cols.append(hit[0])
            self._cols = tuple(cols)
            sizes = [f.split("@", 1)[1] for f in (fields[cols[1]], fields[cols[2]]) if "@" in f]
            if len(sizes) == 2 and all(s.strip().isdigit() for s in sizes):
                self.sensor_size = (int(sizes[0]), int(sizes[1]))
            self._ncols = None
        else:
            if len(fields) != 4:
                raise DataError(f"{path}: line {self._skip}: {len(fields)} columns; a CSV without a header line "
                                f"must have the 4 columns t,x,y,p")
            self._skip -= 1
            self._cols = (0, 1, 2, 3)
            self._ncols = 4

    def chunks(self) -> Iterator[_Chunk]:
        with open(self.path, encoding="utf-8", newline=None) as f:
            for _ in range(self._skip):
                f.readline()
            line_no = self._skip
            while True:
                try:
                    lines = f.readlines(CSV_BLOCK_BYTES)
                except UnicodeDecodeError as e:
                    raise _fail(self.path, f"after line {line_no}: not text; corrupt CSV file?", e) from None
                if not lines:
                    return
                where = f"lines {line_no + 1}-{line_no + len(lines)}"
                try:
                    a = np.loadtxt(lines, delimiter=self._delim, comments="#", dtype=np.int64, ndmin=2,
                                   usecols=None if self._ncols else self._cols)
                except ValueError as e:
                    raise _fail(self.path, f"{where}: not integer t,x,y,p rows; truncated or malformed CSV file?",
                                e) from None
                line_no += len(lines)
                if not a.size:
                    continue
                if self._ncols and a.shape[1] != self._ncols:
                    raise DataError(f"{self.path}: {where}: {a.shape[1]} columns, expected t,x,y,p")
                c = (0, 1, 2, 3) if self._ncols else range(4)
                yield _integer_chunk(self.path, a[:, c[0]], a[:, c[1]], a[:, c[2]], a[:, c[3]], where)


class _NpzSource:
    """``.npz`` members ``t, x, y, p`` read in step, a block at a time, straight from the zip."""

    kind = "npz"
    _KEYS = ("t", "x", "y", "p")

    def __init__(self, path: Path):
        self.path = path
        self.sensor_size = None
        with self._open() as zf:
            names = set(zf.namelist())
            missing = [k for k in self._KEYS if f"{k}.npy" not in names]
            if missing:
                raise DataError(f"{path}: the .npz lacks the arrays {missing} (it holds "
                                f"{sorted(n.removesuffix('.npy') for n in names)}; expected t, x, y, p)")
            heads = {}
            for k in self._KEYS:
                with zf.open(f"{k}.npy") as fp:
                    heads[k] = self._header(fp, k)
        shapes = {k: h[0] for k, h in heads.items()}
        if len(set(shapes.values())) != 1 or len(shapes["t"]) != 1:
            raise DataError(f"{path}: t, x, y, p must be 1-D arrays of one length, got shapes {shapes}")
        self._n = shapes["t"][0]
        self._dtypes = {k: h[1] for k, h in heads.items()}
        for k in ("t", "x", "y"):
            if self._dtypes[k].kind not in "iu":
                raise DataError(f"{path}: '{k}' has dtype {self._dtypes[k]}; integers expected"
                                + (" (microseconds)" if k == "t" else ""))
        if self._dtypes["p"].kind not in "iub":
            raise DataError(f"{path}: 'p' has dtype {self._dtypes['p']}; 0/1, -1/+1 or bool expected")

    def _open(self) -> zipfile.ZipFile:
        try:
            return zipfile.ZipFile(self.path)
        except (zipfile.BadZipFile, OSError, EOFError) as e:
            raise _fail(self.path, "not a readable .npz (zip) file; truncated?", e) from None

    def _header(self, fp, key: str):
        fmt = np.lib.format
        try:
            version = fmt.read_magic(fp)
            if version == (1, 0):
                shape, _fortran, dtype = fmt.read_array_header_1_0(fp)
            elif version == (2, 0):
                shape, _fortran, dtype = fmt.read_array_header_2_0(fp)
            else:
                raise ValueError(f".npy format version {version} is not supported")
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise _fail(self.path, f"cannot read the header of '{key}'; truncated or corrupt file?", e) from None
        if dtype.hasobject:
            raise DataError(f"{self.path}: '{key}' holds Python objects; numeric arrays expected")
        return shape, dtype

    def chunks(self) -> Iterator[_Chunk]:
        zf = self._open()
        streams = {}
        try:
            for k in self._KEYS:
                streams[k] = zf.open(f"{k}.npy")
                self._header(streams[k], k)
            done = 0
            while done < self._n:
                m = min(NPZ_BLOCK_EVENTS, self._n - done)
                arrays = {}
                for k, fp in streams.items():
                    want = m * self._dtypes[k].itemsize
                    try:
                        data = fp.read(want)
                    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
                        raise _fail(self.path, f"cannot read '{k}' after {done} events; truncated or corrupt "
                                               f"file?", e) from None
                    if len(data) != want:
                        raise DataError(f"{self.path}: truncated file ('{k}' ends after "
                                        f"{done + len(data) // self._dtypes[k].itemsize} of {self._n} events)")
                    arrays[k] = np.frombuffer(data, self._dtypes[k])
                yield _integer_chunk(self.path, arrays["t"], arrays["x"], arrays["y"], arrays["p"],
                                     f"events {done}-{done + m - 1}")
                done += m
        finally:
            for fp in streams.values():
                fp.close()
            zf.close()


# ---------------------------------------------------------------------------------------- recordings
class Recording:
    """One recording: ``path``, ``format`` (``evt2``, ``evt3``, ``aedat4``, ``es``, ``dat``, ``csv``,
    ``npz``, ``dsec-h5``), ``width`` / ``height`` (pixels), ``t_start_us`` / ``t_end_us`` (first event,
    last event + 1, microseconds); :meth:`events_between`, :meth:`windows`, :meth:`close`, and a context
    manager. Not thread-safe (one cursor)."""

    path: Path
    format: str

    @property
    def width(self) -> int:
        return self.sensor_size[0]

    @property
    def height(self) -> int:
        return self.sensor_size[1]

    @property
    def sensor_size(self) -> tuple[int, int]:
        """``(width, height)``."""
        raise NotImplementedError

    @property
    def t_start_us(self) -> int:
        raise NotImplementedError

    @property
    def t_end_us(self) -> int:
        raise NotImplementedError

    def events_between(self, t0_us: int, t1_us: int) -> dict[str, np.ndarray]:
        """Events with ``t0_us <= t < t1_us``: dict ``x, y`` float32 ``(N,)``, ``t`` int64 ``(N,)``
        microseconds, ``p`` int8 ``(N,)`` in {-1, +1}; N = 0 for a window without events."""
        raise NotImplementedError

    def _known_end(self) -> int | None:
        """``t_end_us`` when it is known without another pass over the file."""
        return self.t_end_us

    def windows(self, dt_us: int, t0_us: int | None = None, t1_us: int | None = None,
                every_us: int | None = None) -> Iterator[tuple[int, int, dict[str, np.ndarray]]]:
        """``(t0, t1, events)`` for the windows ``[s, s + dt_us)``, ``s = t0_us, t0_us + every_us, ...``
        (``every_us`` defaults to ``dt_us``; ``t0_us`` to ``t_start_us``), in increasing time, streaming
        forward through the file. With ``t1_us`` every window ending at or before it; without, every
        window ending at or before ``t_end_us`` (whole windows only). ``events`` as :meth:`events_between`."""
        dt = int(dt_us)
        every = dt if every_us is None else int(every_us)
        if dt <= 0 or every <= 0:
            raise ValueError(f"window length {dt_us} and step {every_us} must be positive microseconds")
        s = self.t_start_us if t0_us is None else int(t0_us)
        while True:
            e = s + dt
            if t1_us is not None and e > int(t1_us):
                return
            events = self.events_between(s, e)
            if t1_us is None:
                end = self._known_end()
                if end is not None and e > end:
                    return
            yield s, e, events
            s += every

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<Recording {self.format} {self.path}>"

    @staticmethod
    def _window(path: Path, t0_us, t1_us) -> tuple[int, int]:
        t0, t1 = int(t0_us), int(t1_us)
        if t1 < t0:
            raise DataError(f"{path}: window end {t1} us is before its start {t0} us")
        return t0, t1


class _StreamRecording(Recording):
    """A format without a time index: a forward cursor over the decoder's chunks (module docstring)."""

    def __init__(self, path: Path, source, sensor_size):
        self.path = path
        self.format = source.kind
        self._src = source
        self._given_size = None if sensor_size is None else (int(sensor_size[0]), int(sensor_size[1]))
        self._size = self._given_size or source.sensor_size
        self._stats = None        # (t_first, t_last, x_max, y_max, count) after a full pass
        self._it = None
        self._closed = False
        self._restart()
        while not self._buf and not self._eof:
            self._pull()
        if not self._buf:
            self.close()
            raise DataError(f"{path}: the recording holds no events")
        self._t_start = int(self._buf[0][0][0])

    # -- decoding -------------------------------------------------------------------------------------
    def _checked(self, chunks) -> Iterator[_Chunk]:
        """The source's chunks, checked: time never runs backwards, coordinates inside a known sensor."""
        last, count = None, 0
        size = self._size
        try:
            for chunk in chunks:
                t, x, y = chunk[0], chunk[1], chunk[2]
                if last is not None and t[0] < last:
                    raise DataError(f"{self.path}: timestamps run backwards (event {count} at {int(t[0])} us "
                                    f"follows {last} us)")
                bad = np.flatnonzero(t[1:] < t[:-1])
                if bad.size:
                    k = int(bad[0])
                    raise DataError(f"{self.path}: timestamps run backwards (event {count + k + 1} at "
                                    f"{int(t[k + 1])} us follows {int(t[k])} us)")
                if size is not None and (x.max() >= size[0] or y.max() >= size[1]):
                    k = int(np.flatnonzero((x >= size[0]) | (y >= size[1]))[0])
                    raise DataError(f"{self.path}: event {count + k} at ({int(x[k])}, {int(y[k])}) lies outside "
                                    f"the {size[0]}x{size[1]} sensor")
                last = int(t[-1])
                count += t.size
                yield chunk
        finally:
            close = getattr(chunks, "close", None)
            if close is not None:
                close()

    def _restart(self) -> None:
        if self._it is not None:
            self._it.close()
        self._it = self._checked(self._src.chunks())
        self._buf: list[_Chunk] = []
        self._floor: int | None = None   # events before it have been discarded
        self._eof = False
        self._last_t: int | None = None
        self._error: DataError | None = None

    def _pull(self) -> None:
        """Decode one more chunk into the buffer, cut below the floor."""
        try:
            chunk = next(self._it)
        except StopIteration:
            self._eof = True
            return
        except DataError as e:
            self._error = e          # the decoder is gone: every later read says so again
            raise
        self._last_t = int(chunk[0][-1])
        if self._floor is not None:
            if self._last_t < self._floor:
                return
            k = int(np.searchsorted(chunk[0], self._floor, side="left"))
            if k:
                chunk = tuple(a[k:] for a in chunk)
        self._buf.append(chunk)

    def _drop_before(self, t0: int) -> None:
        buf = self._buf
        while buf and buf[0][0][-1] < t0:
            buf.pop(0)
        if buf and buf[0][0][0] < t0:
            k = int(np.searchsorted(buf[0][0], t0, side="left"))
            buf[0] = tuple(a[k:] for a in buf[0])

    def events_between(self, t0_us: int, t1_us: int) -> dict[str, np.ndarray]:
        if self._closed:
            raise ValueError(f"{self.path}: the recording is closed")
        t0, t1 = self._window(self.path, t0_us, t1_us)
        if self._error is not None:
            raise self._error
        if self._floor is not None and t0 < self._floor and self._floor > self._t_start:
            self._restart()      # events before the cursor were discarded: decode again from the start
        self._drop_before(t0)
        self._floor = t0
        while not self._eof and (not self._buf or self._buf[-1][0][-1] < t1):
            self._pull()
        parts = []
        for chunk in self._buf:
            if chunk[0][-1] < t1:
                parts.append(chunk)
            else:
                k = int(np.searchsorted(chunk[0], t1, side="left"))
                if k:
                    parts.append(tuple(a[:k] for a in chunk))
                break
        return _as_events(parts)

    # -- whole-file facts -----------------------------------------------------------------------------
    def _scan(self):
        if self._stats is None:
            t_first = t_last = None
            x_max = y_max = -1
            count = 0
            for t, x, y, _p in self._checked(self._src.chunks()):
                if t_first is None:
                    t_first = int(t[0])
                t_last = int(t[-1])
                x_max, y_max = max(x_max, int(x.max())), max(y_max, int(y.max()))
                count += t.size
            self._stats = (t_first, t_last, x_max, y_max, count)
        return self._stats

    @property
    def sensor_size(self) -> tuple[int, int]:
        if self._size is None:
            _, _, x_max, y_max, _ = self._scan()
            if max(x_max, y_max) >= MAX_INFERRED_SIDE:
                raise DataError(f"{self.path}: the largest coordinates ({x_max}, {y_max}) would make a "
                                f"{x_max + 1}x{y_max + 1} sensor, larger than any event camera (an outlier?); give "
                                f"the sensor size (--sensor-size WxH) and events outside it are reported")
            self._size = (x_max + 1, y_max + 1)
        return self._size

    @property
    def num_events(self) -> int:
        """The number of events (one decoding pass the first time it is asked)."""
        return self._scan()[4]

    @property
    def t_start_us(self) -> int:
        return self._t_start

    @property
    def t_end_us(self) -> int:
        end = self._known_end()
        return self._scan()[1] + 1 if end is None else end

    def _known_end(self) -> int | None:
        if self._eof and self._last_t is not None:
            return self._last_t + 1
        if self._stats is not None:
            return self._stats[1] + 1
        return None

    def close(self) -> None:
        if self._it is not None:
            self._it.close()
            self._it = None
        self._buf = []
        self._closed = True


class _DsecRecording(Recording):
    """DSEC ``events.h5`` through :class:`~ematch_jax.data.events_h5.EventSlicer` (random access)."""

    format = "dsec-h5"

    def __init__(self, path: Path, sensor_size, rectify_map):
        from ematch_jax.data.events_h5 import EventSlicer

        self.path = path
        self._slicer = EventSlicer(path, rectify_map=rectify_map)
        self._rectify = self._slicer.rectify_map is not None
        if self._slicer.num_events == 0:
            self._slicer.close()
            raise DataError(f"{path}: the recording holds no events")
        if sensor_size is not None:
            self._size = (int(sensor_size[0]), int(sensor_size[1]))
        elif self._rectify:
            self._size = (self._slicer.rectify_map.shape[1], self._slicer.rectify_map.shape[0])
        else:
            self._size = (640, 480)   # DSEC's event cameras

    @property
    def sensor_size(self) -> tuple[int, int]:
        return self._size

    @property
    def num_events(self) -> int:
        return self._slicer.num_events

    @property
    def t_offset_us(self) -> int:
        """``t_offset``: file time + ``t_offset`` = the times this recording gives (DSEC's ground-truth clock)."""
        return self._slicer.t_offset

    @property
    def t_start_us(self) -> int:
        return self._slicer.t_first_us

    @property
    def t_end_us(self) -> int:
        return self._slicer.t_last_us + 1

    def events_between(self, t0_us: int, t1_us: int) -> dict[str, np.ndarray]:
        t0, t1 = self._window(self.path, t0_us, t1_us)
        if t1 <= self.t_start_us or t0 >= self.t_end_us or t0 == t1:
            return _as_events([])
        ev = self._slicer.read(t0, t1, rectify=self._rectify)
        if not self._rectify and ev["x"].size:  # the streamed formats' check: an event outside the sensor is an error
            w, h = self._size
            bad = np.flatnonzero((ev["x"] >= w) | (ev["y"] >= h))
            if bad.size:
                k = int(bad[0])
                raise DataError(f"{self.path}: the event at {int(ev['t'][k]) - self.t_offset_us} us (file time) at "
                                f"({int(ev['x'][k])}, {int(ev['y'][k])}) lies outside the {w}x{h} sensor")
        return ev

    def close(self) -> None:
        self._slicer.close()


#: the largest sensor side inferred from the coordinates (the largest event cameras are 1280x720 / 1280x960)
MAX_INFERRED_SIDE = 8192


# ------------------------------------------------------------------------------------------- opening
def _looks_like_text(path: Path) -> bool:
    """The first kilobyte is printable ASCII lines holding digits (a CSV of events), not binary words."""
    with open(path, "rb") as f:
        head = f.read(1024)
    try:
        text = head.decode("ascii")
    except UnicodeDecodeError:
        return False
    return all(c.isprintable() or c in "\r\n\t" for c in text) and any(c.isdigit() for c in text)


def detect_format(path: str | os.PathLike) -> str:
    """``evt``, ``aedat4``, ``es``, ``dat``, ``csv``, ``npz`` or ``h5``: from the first bytes, else the
    extension; DataError for a missing, empty or unknown file."""
    path = Path(path)
    if path.is_dir():
        raise DataError(f"{path}: is a folder, not a recording file")
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    with open(path, "rb") as f:
        head = f.read(16)
    if not head:
        raise DataError(f"{path}: empty file")
    for magic, kind in _MAGIC:
        if head.startswith(magic):
            return kind
    kind = _EXTENSIONS.get(path.suffix.lower())
    if kind in ("evt", "dat") and not head.startswith(b"%") and _looks_like_text(path):
        first = head.splitlines()[0].decode()
        raise DataError(f"{path}: a text file (it starts with {first!r}), not a Prophesee "
                        f"{path.suffix} recording; a CSV recording must be named .csv or .txt")
    if kind in _MAGIC_OF:
        raise DataError(f"{path}: not a {path.suffix} file (it does not start with {_MAGIC_OF[kind]!r}); "
                        f"truncated or mislabelled?")
    if kind is None:
        extra = " (AEDAT 2/3 files are not supported; convert them to AEDAT4 with DV)" \
            if head.startswith(b"#!AER-DAT") else ""
        raise DataError(f"{path}: unknown recording format{extra} (known: {', '.join(KNOWN_FORMATS)})")
    return kind


def open_recording(path: str | os.PathLike, *, sensor_size: tuple[int, int] | None = None,
                   rectify_map=None) -> Recording:
    """Open an event recording (module docstring: formats, streaming, checks).

    ``sensor_size``: ``(width, height)``, the size for CSV / NPZ / ``events.h5`` and the fallback for
    EVT / DAT headers without one. ``rectify_map``: DSEC ``events.h5`` only, an ``(H, W, 2)`` array or
    the path of a ``rectify_map.h5`` (events come rectified, those outside the frame dropped).
    """
    path = Path(path)
    kind = detect_format(path)
    if rectify_map is not None and kind != "h5":
        raise ValueError(f"{path}: rectify_map applies to DSEC events.h5 files only")
    if kind == "h5":
        return _DsecRecording(path, sensor_size, rectify_map)
    if kind == "csv":
        source = _CsvSource(path)
    elif kind == "npz":
        source = _NpzSource(path)
    else:
        source = _FaerySource(path, kind, sensor_size)
        sensor_size = None   # the header's (faery used sensor_size as its fallback)
    return _StreamRecording(path, source, sensor_size)
