"""CPU voxel grids: a numba-compiled kernel that XLA calls through its typed FFI (``jax.ffi``).

Used by :func:`ematch_jax.voxel.voxel_grid` with ``backend="numba"``, and by ``"auto"`` when the
program runs on a CPU and numba imports. Same definition and inputs as the XLA formulation in
``voxel.py`` (which also supplies the derivatives); this file only makes the scatter fast on a CPU.

Why not XLA: XLA:CPU scatters one element at a time, each a cache miss on an 18 MB grid, and it
page-faults its large temporaries afresh on every call. Why not ``jax.pure_callback``: it copies its
operands and the result (~10 ms a call for 1M events at 480x640x15). Through the FFI the kernel reads
XLA's input buffers and writes its output buffer in place, and the program has no large temporary:
the kernel takes the raw ``x, y, t, p, valid`` and does the time normalisation itself.

Algorithm (``N`` events, output ``(H, W, B)`` float32 or float64):

1. first and last valid event (the release's ``t[0]``, ``t[-1]``) and the time span;
2. stable counting sort of the valid events by output band (at most :data:`MAX_BANDS` bands of
   ``2**k`` rows: few write streams): one pass counts per event chunk, one pass writes an 8-lane
   record per event (``y0 << 16 | x0``, the pair of bins ``tp, tp + 1`` it feeds, its four spatial
   weights ``pol * kx * ky`` and two temporal weights, the XLA formulation's float operations, with
   an exact integer floor for integer clocks); both passes work a block of 256 events at a time in
   branch-free, vectorised loops, then scatter;
3. each band of the output (16 rows at 480x640x15: 0.6 MB, stays in cache) is zeroed and receives
   its records' 2x2x2 corners in event order (the two temporal neighbours of a corner are adjacent
   in the ``(H, W, B)`` layout and go as one 2-lane vector multiply-add); the lower corners of the
   band's last row go to a spill row that is added to the next band's first row afterwards; count,
   sum and sum of squares of the non-zero cells are taken per band while it is in cache (float64);
4. the global mean and deviation; the non-zero cells are standardised in place.

Each stage is a list of work items (event chunks, bands) run on XLA's own CPU thread pool
(``XLA_FFI_ThreadPool_Schedule``): the handler publishes a stage, schedules helper tasks, and all
claim items from an atomic counter. A task only helps with the stage that is current when it
starts and never waits, so the call cannot deadlock however late the pool runs it (or inline); the
job block is reference counted. Results do not depend on which thread ran an item.

Scratch memory (records, spill rows) comes from a small pool of buffers kept for the process (fresh
memory of this size costs ~3 us of page faults per 4 KB page on every call); concurrent calls take
different buffers.

The handler and task are compiled once per dtype pair (:data:`COMBOS`) and cached on disk by numba
(~15 s of compilation the first time, ~1 s to load later). What XLA calls is a small per-process
entry point that passes this process's task and pool addresses to the cached handler, so nothing
cached holds an address. FFI ABI used (``xla/ffi/api/c_api.h``, major version 0, whose structs
only ever gain fields at the end): the call frame, argument and result buffers, the metadata query
(answered with the runtime's own API version: only fields present from the first version are read)
and, when the API struct is large enough to hold them, the thread-pool functions.
"""
from __future__ import annotations

import ctypes
import threading

import numpy as np

__all__ = ["available", "voxel_ffi", "voxel_numpy", "MAX_BANDS", "CHUNKS"]

CHUNKS = 8  # event chunks of the counting sort (work items; per-chunk band histograms)
MAX_BANDS = 32  # output bands: write streams of the counting sort (more defeat the prefetcher)
_SHIFT = 16  # record code: y0 << 16 | x0 (int32 for float32 grids): width <= 2**16, height <= 2**15

try:  # numba is optional: without it voxel_grid uses the XLA formulation
    import numba as _nb
    from numba import carray as _carray
    from numba import types as _t
    from numba.extending import intrinsic as _intrinsic
    from numba.extending import overload as _overload
    _IMPORT_ERROR = None
except Exception as e:  # noqa: BLE001 - any import failure means "not available"
    _nb = None
    _IMPORT_ERROR = e


def available() -> bool:
    """True when numba imports (the kernel compiles lazily on first use)."""
    return _nb is not None


# ----------------------------------------------------------------------------- kernel stages (numba)
if _nb is not None:
    from llvmlite import ir as _ir

    _njit = _nb.njit(nogil=True, cache=True, boundscheck=False, error_model="numpy")
    _njit_reassoc = _nb.njit(nogil=True, cache=True, boundscheck=False, error_model="numpy",
                             fastmath={"reassoc", "nsz"})

    @_intrinsic
    def _add2(typingctx, arr, off, w, a, b):
        """``arr[off] += w * a; arr[off + 1] += w * b`` as one 2-lane vector multiply, load, add, store
        (unaligned; the products are the scalar ones, lane by lane)."""
        sig = _t.void(arr, off, arr.dtype, arr.dtype, arr.dtype)

        def codegen(context, builder, signature, args):
            ary, o, vw, va, vb = args
            aryobj = context.make_array(signature.args[0])(context, builder, value=ary)
            vty = _ir.VectorType(context.get_value_type(signature.args[0].dtype), 2)
            i0, i1 = _ir.Constant(_ir.IntType(32), 0), _ir.Constant(_ir.IntType(32), 1)
            ab = builder.insert_element(builder.insert_element(_ir.Constant(vty, _ir.Undefined), va, i0), vb, i1)
            ww = builder.insert_element(builder.insert_element(_ir.Constant(vty, _ir.Undefined), vw, i0), vw, i1)
            vptr = builder.bitcast(builder.gep(aryobj.data, [o]), vty.as_pointer())
            builder.store(builder.fadd(builder.load(vptr, align=1), builder.fmul(ww, ab)), vptr, align=1)
            return context.get_dummy_value()

        return sig, codegen

    @_njit
    def _ok(xv, yv, vv, width, height):
        # NaN compares False: non-finite coordinates are dropped, as in the XLA formulation
        return vv != 0 and xv >= 0 and xv < width and yv >= 0 and yv < height

    @_njit
    def _find_span(x, y, valid, width, height):
        """Indices of the first and last valid event, ``(-1, -1)`` when there is none."""
        n = x.shape[0]
        for i in range(n):
            if _ok(x[i], y[i], valid[i], width, height):
                for j in range(n - 1, i - 1, -1):
                    if _ok(x[j], y[j], valid[j], width, height):
                        return i, j
        return -1, -1

    BLOCK = 256  # events per vectorised block of the counting sort's passes

    @_njit
    def _block_bands(xs, ys, vs, width, height, band_shift, band):
        """``band[k]``: output band of event ``k``'s lower row, -1 if the event is not valid."""
        for k in range(xs.shape[0]):
            xv = xs[k]
            yv = ys[k]
            ok = (vs[k] != 0) & (xv >= 0) & (xv < width) & (yv >= 0) & (yv < height)
            yf = np.floor(yv) if ok else 0.0
            band[k] = (np.int32(yf) >> band_shift) if ok else -1

    @_njit
    def _count_bands(x, y, valid, width, height, band_shift, i0, i1, hist):
        """``hist[k]`` += number of valid events in ``[i0, i1)`` whose lower row ``floor y`` is in band ``k``."""
        band = np.empty(BLOCK, np.int32)
        for k0 in range(i0, i1, BLOCK):
            k1 = min(k0 + BLOCK, i1)
            bb = band[:k1 - k0]
            _block_bands(x[k0:k1], y[k0:k1], valid[k0:k1], width, height, band_shift, bb)
            for k in range(bb.shape[0]):
                if bb[k] >= 0:
                    hist[bb[k]] += 1

    def _times_int(ts, t_first, t_last, span, bins, t0, ft):
        """Integer clock: exact floor ``t0`` and fraction ``ft`` of ``(bins - 1) (t - t_first) / span``
        (float64 arithmetic, exact for ``|(bins - 1)(t - t_first)| < 2**53``)."""
        sp = np.float64(span)
        sg = 1.0 if sp > 0 else -1.0  # floor(a / b) = floor(-a / -b): make the divisor positive
        spf = sp * sg
        inv = 1.0 / spf
        tf0 = np.float64(t_first)
        bm1 = np.float64(bins - 1)
        top = np.float64(bins + 1)
        ty = ft.dtype.type
        for k in range(ts.shape[0]):
            num = bm1 * (np.float64(ts[k]) - tf0) * sg
            q = np.floor(num * inv)  # within 1 of the floor
            r = num - q * spf
            neg = r < 0
            q = q - 1.0 if neg else q
            r = r + spf if neg else r
            big = r >= spf
            q = q + 1.0 if big else q
            r = r - spf if big else r
            t0[k] = np.int32(min(max(q, -2.0), top))  # far outside: both weights are 0 anyway
            ft[k] = ty(r * inv)

    def _times_float(ts, t_first, t_last, span, bins, t0, ft):
        """Float clock: ``t* = (bins - 1) (t - t_first) / span`` in t's precision, ends exact."""
        tt = ts.dtype.type
        bm1 = tt(bins - 1)
        lo = tt(-2)
        top = tt(bins + 1)
        ty = ft.dtype.type
        for k in range(ts.shape[0]):
            tv = ts[k]
            v = bm1 * (tv - t_first) / span
            v = bm1 if tv == t_last else v
            v = tt(0) if tv == t_first else v
            v = v if ((v >= lo) & (v <= top)) else lo  # far outside (unsorted events) or NaN: weights 0
            f = np.floor(v)
            t0[k] = np.int32(f)
            ft[k] = ty(v - f)

    def _times(ts, t_first, t_last, span, bins, t0, ft):
        """Lower temporal bin and fraction of a block of events: :func:`_times_int` or
        :func:`_times_float` by t's dtype."""
        raise NotImplementedError("numba only")

    @_overload(_times, jit_options=dict(nogil=True, boundscheck=False, error_model="numpy"))
    def _times_overload(ts, t_first, t_last, span, bins, t0, ft):
        return _times_int if isinstance(ts.dtype, _t.Integer) else _times_float

    @_njit
    def _block_records(xs, ys, ps, vs, width, height, bins, band_shift, t0, ft, bi, bf):
        """Per event of a block: ``bi[:, k] = (band or -1, y0 << 16 | x0, tp)``, ``bf[:, k] =`` the four
        spatial weights (``pol * kx * ky``: corners ``(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1,
        y0 + 1)``), then the weights of bins ``tp`` and ``tp + 1``; ``tp, tp + 1`` is the pair of bins inside
        ``[0, bins)`` that receives the event's temporal corners ``t0, t0 + 1`` (at the ends one weight
        of the pair is an exact zero)."""
        ty = bf.dtype.type
        zero = ty(0)
        one = ty(1)
        single = bins == 1
        for k in range(xs.shape[0]):
            xv = xs[k]
            yv = ys[k]
            ok = (vs[k] != 0) & (xv >= 0) & (xv < width) & (yv >= 0) & (yv < height)
            xf = np.floor(xv) if ok else zero
            yf = np.floor(yv) if ok else zero
            y0 = np.int32(yf)
            bi[0, k] = (y0 >> band_shift) if ok else -1
            bi[1, k] = (y0 << _SHIFT) | np.int32(xf)
            tk = t0[k]
            fk = ft[k]
            w_lo = (one - fk) if ((tk >= 0) & (tk < bins)) else zero  # bin t0
            w_hi = fk if ((tk + 1 >= 0) & (tk + 1 < bins)) else zero  # bin t0 + 1
            lo_edge = single | (tk < 0)
            hi_edge = tk >= bins - 1
            bi[2, k] = 0 if lo_edge else ((bins - 2) if hi_edge else tk)
            fx = xv - xf
            fy = yv - yf
            gx = one - fx
            gy = one - fy
            pv = ps[k]
            pol = -one if pv == 0 else pv
            bf[0, k] = pol * gx * gy  # the XLA formulation's products: pol * kx * ky
            bf[1, k] = pol * fx * gy
            bf[2, k] = pol * gx * fy
            bf[3, k] = pol * fx * fy
            bf[4, k] = w_lo if single else (w_hi if (tk < 0) else (zero if hi_edge else w_lo))
            bf[5, k] = zero if lo_edge else (w_lo if hi_edge else w_hi)

    @_njit
    def _write_records(x, y, t, p, valid, width, height, bins, band_shift, i0, i1, pos, rec, code, i_first,
                       i_last):
        """One record per valid event of ``[i0, i1)`` at ``pos[band]`` (then incremented): the stable
        counting sort by band. A record is 8 lanes: ``code`` (the int view of ``rec``) lane 0 holds
        ``y0 << 16 | x0``, lane 1 the first bin ``tp`` of the pair of bins that receive the event;
        ``rec`` lanes 2-7 hold the four spatial weights and the weights of bins ``tp`` and ``tp + 1``
        (:func:`_block_records`). Computed a block at a time in branch-free loops (vectorised), then
        scattered."""
        t_first = t[i_first]
        t_last = t[i_last]
        span = t_last - t_first
        t0 = np.zeros(BLOCK, np.int32)
        ft = np.zeros(BLOCK, rec.dtype)
        bi = np.empty((3, BLOCK), np.int32)
        bf = np.empty((6, BLOCK), rec.dtype)
        for k0 in range(i0, i1, BLOCK):
            k1 = min(k0 + BLOCK, i1)
            m = k1 - k0
            if span != 0:
                _times(t[k0:k1], t_first, t_last, span, bins, t0[:m], ft[:m])
            _block_records(x[k0:k1], y[k0:k1], p[k0:k1], valid[k0:k1], width, height, bins, band_shift,
                           t0[:m], ft[:m], bi[:, :m], bf[:, :m])
            for k in range(m):
                b = bi[0, k]
                if b < 0:
                    continue
                j = pos[b]
                pos[b] = j + 1
                code[j, 0] = bi[1, k]
                code[j, 1] = bi[2, k]
                rec[j, 2] = bf[0, k]
                rec[j, 3] = bf[1, k]
                rec[j, 4] = bf[2, k]
                rec[j, 5] = bf[3, k]
                rec[j, 6] = bf[4, k]
                rec[j, 7] = bf[5, k]

    @_njit
    def _corner(out, o, pair, w, a, b):
        """Bins ``o``, ``o + 1`` += ``w a``, ``w b`` (only ``o`` when the grid has a single bin)."""
        if pair:
            _add2(out, o, w, a, b)
        else:
            out[o] += w * a

    @_njit
    def _band(out, spill, rec, code, j0, j1, width, bins, r0, r1):
        """Rows ``[r0, r1)`` of the flat ``(H, W, B)`` output: zeroed, then every record ``[j0, j1)``
        (the events whose lower row is in the band) added; lower-row corners of the band's last row go
        to ``spill`` (one row), which :func:`_fixup` adds to the next band's first row."""
        rowlen = width * bins
        out[r0 * rowlen:r1 * rowlen] = 0
        spill[:] = 0
        mask = (1 << _SHIFT) - 1
        pair = bins > 1
        recs = rec[j0:j1]
        codes = code[j0:j1]
        for j in range(recs.shape[0]):
            c = codes[j, 0]
            y0 = c >> _SHIFT
            x0 = c & mask
            tp = codes[j, 1]
            a = recs[j, 6]
            b = recs[j, 7]
            right = x0 + 1 < width
            o = y0 * rowlen + x0 * bins + tp
            _corner(out, o, pair, recs[j, 2], a, b)
            if right:
                _corner(out, o + bins, pair, recs[j, 3], a, b)
            if y0 + 1 < r1:
                o += rowlen
                _corner(out, o, pair, recs[j, 4], a, b)
                if right:
                    _corner(out, o + bins, pair, recs[j, 5], a, b)
            else:  # the band's last row: lower corners to the spill row
                o = x0 * bins + tp
                _corner(spill, o, pair, recs[j, 4], a, b)
                if right:
                    _corner(spill, o + bins, pair, recs[j, 5], a, b)

    @_njit_reassoc
    def _moments(out, lo, hi, stats):
        """``stats[:] = (count, sum, sum of squares)`` of the non-zero entries of ``out[lo:hi]`` (float64)."""
        seg = out[lo:hi]  # (indexing a slice from 0 lets LLVM vectorise this loop)
        n = 0.0
        s = 0.0
        s2 = 0.0
        for i in range(seg.shape[0]):
            v = np.float64(seg[i])
            n += 1.0 if v != 0 else 0.0
            s += v
            s2 += v * v
        stats[0] = n
        stats[1] = s
        stats[2] = s2

    @_njit
    def _fixup(out, spill_prev, width, bins, r0, has_prev):
        """First row of a band: add the previous band's spill row."""
        if has_prev:
            rowlen = width * bins
            seg = out[r0 * rowlen:(r0 + 1) * rowlen]
            for i in range(rowlen):
                seg[i] += spill_prev[i]

    @_njit
    def _merge_stats(stats):
        """Sum the bands' ``(count, sum, sum of squares)`` -> ``(mean, 1 / std)``; ``1 / std`` is 1 when
        the deviation is 0 (then only the mean is removed), ``(0, 1)`` for an empty grid.

        Exact for a grid whose non-zero cells are all equal: their sum is exact in float64, so the
        mean is that value and every standardised cell is exactly 0, whatever rounding does to the
        variance."""
        n = 0.0
        s = 0.0
        s2 = 0.0
        for k in range(stats.shape[0]):
            n += stats[k, 0]
            s += stats[k, 1]
            s2 += stats[k, 2]
        if n == 0:
            return 0.0, 1.0
        mean = s / n
        var = s2 / n - mean * mean
        return mean, (1.0 / np.sqrt(var)) if var > 0 else 1.0

    @_njit
    def _standardize_block(out, lo, hi, mean, inv):
        """``out[lo:hi]``: non-zero cells -> ``(v - mean) * inv`` in the output precision (as XLA's)."""
        ty = out.dtype.type
        m = ty(mean)
        iv = ty(inv)
        seg = out[lo:hi]
        for i in range(seg.shape[0]):
            v = seg[i]
            r = (v - m) * iv
            seg[i] = r if v != 0 else ty(0)

    @_njit
    def _do_item(stage, item, x, y, t, p, valid, out, spill, rec, code, hist, pos, band_start, stats, width,
                 height, bins, chunks, band_shift, i_first, i_last, mean, inv):
        """Work item ``item`` of stage 0 (count an event chunk's bands), 1 (write its records), 2 (fill a
        band and measure its rows but the first), 3 (add the spill to a band's first row, measure it),
        4 (standardise a band)."""
        n = x.shape[0]
        if stage <= 1:
            i0 = item * n // chunks
            i1 = (item + 1) * n // chunks
            if stage == 0:
                _count_bands(x, y, valid, width, height, band_shift, i0, i1, hist[item])
            else:
                _write_records(x, y, t, p, valid, width, height, bins, band_shift, i0, i1, pos[item], rec,
                               code, i_first, i_last)
            return
        r0 = item << band_shift
        r1 = min(r0 + (1 << band_shift), height)
        rowlen = width * bins
        if stage == 2:
            _band(out, spill[item], rec, code, band_start[item], band_start[item + 1], width, bins, r0, r1)
            _moments(out, (r0 + 1) * rowlen, r1 * rowlen, stats[item, 0])
        elif stage == 3:
            _fixup(out, spill[max(item - 1, 0)], width, bins, r0, item > 0)
            _moments(out, r0 * rowlen, (r0 + 1) * rowlen, stats[item, 1])
        else:
            _standardize_block(out, r0 * rowlen, r1 * rowlen, mean, inv)

    @_njit
    def _offsets(hist, pos, band_start):
        """Exclusive prefix sums: band ``k``'s records start at ``band_start[k]``, chunk ``c``'s at ``pos[c, k]``."""
        acc = 0
        for k in range(hist.shape[1]):
            band_start[k] = acc
            for c in range(hist.shape[0]):
                pos[c, k] = acc
                acc += hist[c, k]
        band_start[hist.shape[1]] = acc

    def _plan(height):
        """``(band_shift, bands)``: bands of ``2**band_shift`` rows, at most :data:`MAX_BANDS` of them
        (the counting sort's write streams)."""
        shift = 0
        while -(-height >> shift) > MAX_BANDS:
            shift += 1
        return shift, -(-height >> shift)

    def voxel_numpy(x, y, t, p, valid, *, bins: int, height: int, width: int, standardize: bool = True):
        """The kernel driven from Python, single-threaded (tests; the FFI handler runs the same stages).

        ``x, y, p``: ``(N,)`` float32/float64; ``t``: ``(N,)`` int32/int64/float32/float64; ``valid``:
        ``(N,)`` bool -> ``(height, width, bins)`` of x's dtype.
        """
        x = np.ascontiguousarray(x)
        dt = x.dtype
        y, p = (np.ascontiguousarray(a, dt) for a in (y, p))
        t = np.ascontiguousarray(t)
        valid = np.ascontiguousarray(valid, bool).view(np.uint8)
        out = np.empty(height * width * bins, dt)
        i_first, i_last = _find_span(x, y, valid, width, height)
        if i_first < 0:
            out[:] = 0
            return out.reshape(height, width, bins)
        band_shift, nb = _plan(height)
        hist = np.zeros((CHUNKS, nb), np.int64)
        pos = np.empty((CHUNKS, nb), np.int64)
        band_start = np.empty(nb + 1, np.int64)
        rec = np.empty((len(x), 8), dt)
        code = rec.view(np.int32 if dt == np.float32 else np.int64)
        spill = np.empty((nb, width * bins), dt)
        stats = np.zeros((nb, 2, 3))
        args = (x, y, t, p, valid, out, spill, rec, code, hist, pos, band_start, stats, width, height, bins,
                CHUNKS, band_shift, i_first, i_last)
        for stage, items in ((0, CHUNKS), (1, CHUNKS), (2, nb), (3, nb), (4, nb)):
            if stage == 1:
                _offsets(hist, pos, band_start)
            if stage == 4:
                if not standardize:
                    break
                mean, inv = _merge_stats(stats.reshape(-1, 3))
            else:
                mean, inv = 0.0, 1.0
            for item in range(items):
                _do_item(stage, item, *args, mean, inv)
        return out.reshape(height, width, bins)


# ----------------------------------------------------------------------------- XLA FFI handler
class _Version(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("major_version", ctypes.c_int), ("minor_version", ctypes.c_int)]


class _Args(ctypes.Structure):  # XLA_FFI_Args and XLA_FFI_Rets have the same layout
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("size", ctypes.c_int64), ("types", ctypes.c_void_p), ("args", ctypes.c_void_p)]


class _CallFrame(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("api", ctypes.c_void_p), ("ctx", ctypes.c_void_p), ("stage", ctypes.c_int),
                ("args", _Args), ("rets", _Args)]


class _Buffer(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("dtype", ctypes.c_int), ("data", ctypes.c_void_p), ("rank", ctypes.c_int64),
                ("dims", ctypes.c_void_p)]


class _ExtensionBase(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("type", ctypes.c_int), ("next", ctypes.c_void_p)]


class _MetadataExtension(ctypes.Structure):
    _fields_ = [("extension_base", _ExtensionBase), ("metadata", ctypes.c_void_p)]


class _Metadata(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("api_version", _Version), ("traits", ctypes.c_uint32),
                ("state_type_id", ctypes.c_int64)]


_API_FUNCS = ("Error_Create", "Error_GetMessage", "Error_Destroy", "Handler_Register", "Stream_Get",
              "Type_Register", "ExecutionContext_Get", "State_Set", "State_Get", "DeviceMemory_Allocate",
              "DeviceMemory_Free", "ThreadPool_Schedule", "ThreadPool_NumThreads")


class _Api(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("api_version", _Version), ("internal_api", ctypes.c_void_p)] + [(f, ctypes.c_void_p) for f in _API_FUNCS]


def _word(struct, *path) -> int:
    """Offset of a (nested) field in 8-byte words (every field read here is 8-byte aligned)."""
    off = 0
    for name in path:
        field = getattr(struct, name)
        off += field.offset
        struct = dict(struct._fields_)[name]
    assert off % 8 == 0, path
    return off // 8


_F_EXT = _word(_CallFrame, "extension_start")
_F_API = _word(_CallFrame, "api")
_F_CTX = _word(_CallFrame, "ctx")
_F_STAGE = _word(_CallFrame, "stage")
_F_NARGS = _word(_CallFrame, "args", "size")
_F_ARGS = _word(_CallFrame, "args", "args")
_F_RETS = _word(_CallFrame, "rets", "args")
_B_DTYPE = _word(_Buffer, "dtype")
_B_DATA = _word(_Buffer, "data")
_B_RANK = _word(_Buffer, "rank")
_B_DIMS = _word(_Buffer, "dims")
_E_TYPE = _word(_ExtensionBase, "type")
_E_META = _word(_MetadataExtension, "metadata")
_M_VERSION = _word(_Metadata, "api_version")
_M_TRAITS = _word(_Metadata, "traits")
_M_STATE = _word(_Metadata, "state_type_id")
_META_SIZE_STATE = ctypes.sizeof(_Metadata)
_A_VERSION = _word(_Api, "api_version")
_A_ERROR_DESTROY = _word(_Api, "Error_Destroy")
_A_SCHEDULE = _word(_Api, "ThreadPool_Schedule")
_A_NUM_THREADS = _word(_Api, "ThreadPool_NumThreads")
_API_SIZE_THREADS = 8 * (_A_NUM_THREADS + 1)  # the API struct must be at least this large
_STAGE_EXECUTE = 3
_EXTENSION_METADATA = 1
MAX_HELPERS = 15  # pool tasks per stage at most (the handler's thread works too); read at trace time

# job block (int64 words, shared by the handler and the pool tasks)
_J_REF, _J_STAGE, _J_NEXT, _J_DONE, _J_ITEMS = 0, 1, 2, 7, 12  # NEXT/DONE/ITEMS: one word per stage
(_J_X, _J_Y, _J_T, _J_P, _J_V, _J_OUT, _J_SPILL, _J_REC, _J_HIST, _J_POS, _J_BSTART, _J_STATS, _J_N, _J_H,
 _J_W, _J_B, _J_NB, _J_SHIFT, _J_FIRST, _J_LAST, _J_MEAN, _J_INV) = range(17, 39)
_J_WORDS = 48
_STAGES = 5
_FINISHED = 99


if _nb is not None:
    def _pointer_intrinsic(nbtype):
        @_intrinsic
        def as_pointer(typingctx, addr):
            sig = _t.CPointer(nbtype)(addr)

            def codegen(context, builder, signature, args):
                return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

            return sig, codegen

        return as_pointer

    _p_i64 = _pointer_intrinsic(_t.int64)
    _p_i32 = _pointer_intrinsic(_t.int32)
    _p_u8 = _pointer_intrinsic(_t.uint8)
    _p_f64 = _pointer_intrinsic(_t.float64)

    @_intrinsic
    def _p_like(typingctx, addr, marker):
        """``addr`` as a pointer to the element type of the array ``marker``."""
        sig = _t.CPointer(marker.dtype)(addr, marker)

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

        return sig, codegen

    @_intrinsic
    def _p_int_like(typingctx, addr, marker):
        """``addr`` as a pointer to the signed integer of the size of ``marker``'s elements."""
        ity = _t.int32 if marker.dtype.bitwidth == 32 else _t.int64
        sig = _t.CPointer(ity)(addr, marker)

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

        return sig, codegen

    @_intrinsic
    def _atomic_add(typingctx, ptr, idx, val):
        """``old = ptr[idx]; ptr[idx] += val`` atomically (sequentially consistent); returns ``old``."""
        sig = _t.int64(ptr, idx, val)

        def codegen(context, builder, signature, args):
            p, i, v = args
            return builder.atomic_rmw("add", builder.gep(p, [i]), v, "seq_cst")

        return sig, codegen

    @_intrinsic
    def _atomic_load(typingctx, ptr, idx):
        sig = _t.int64(ptr, idx)

        def codegen(context, builder, signature, args):
            p, i = args
            return builder.load_atomic(builder.gep(p, [i]), "seq_cst", 8)

        return sig, codegen

    @_intrinsic
    def _atomic_store(typingctx, ptr, idx, val):
        sig = _t.void(ptr, idx, val)

        def codegen(context, builder, signature, args):
            p, i, v = args
            builder.store_atomic(v, builder.gep(p, [i]), "seq_cst", 8)
            return context.get_dummy_value()

        return sig, codegen

    @_intrinsic
    def _call_c(typingctx, fn, arg):
        """Call the C function at address ``fn`` with the pointer ``arg``; its pointer result as int64."""
        sig = _t.int64(fn, arg)

        def codegen(context, builder, signature, args):
            f, a = args
            i8p = _ir.IntType(8).as_pointer()
            fnty = _ir.FunctionType(i8p, [i8p])
            res = builder.call(builder.inttoptr(f, fnty.as_pointer()), [builder.inttoptr(a, i8p)])
            return builder.ptrtoint(res, _ir.IntType(64))

        return sig, codegen

    _malloc = _t.ExternalFunction("malloc", _t.int64(_t.int64))
    _free = _t.ExternalFunction("free", _t.void(_t.int64))
    _sched_yield = _t.ExternalFunction("sched_yield", _t.int32())

    _madvise = _t.ExternalFunction("madvise", _t.int32(_t.int64, _t.int64, _t.int32))
    _MADV_HUGEPAGE = 14  # Linux; elsewhere madvise fails harmlessly
    _HUGE = 1 << 21

    @_njit
    def _align64(n):
        return (n + 63) & ~63

    @_intrinsic
    def _cas(typingctx, ptr, idx, expected, new):
        """Compare-and-swap ``ptr[idx]`` from ``expected`` to ``new``; returns the old value."""
        sig = _t.int64(ptr, idx, expected, new)

        def codegen(context, builder, signature, args):
            p, i, e, v = args
            res = builder.cmpxchg(builder.gep(p, [i]), e, v, "seq_cst", "seq_cst")
            return builder.extract_value(res, 0)

        return sig, codegen

    # scratch cache: _SLOTS reusable buffers (state, malloc pointer, aligned base, capacity), kept for
    # the process. Fresh memory of this size would be page-faulted on every call (~3 us a 4 KB page);
    # the buffers are 2 MB aligned and advised for transparent huge pages. More concurrent calls than
    # slots get a temporary buffer.
    _SLOTS = 4
    _POOL = np.zeros(4 * _SLOTS, np.int64)

    @_njit
    def _scratch_acquire(pool_addr, need):
        """``(slot, base address, owned malloc pointer)`` of a buffer of at least ``need`` bytes
        (``base == 0``: out of memory)."""
        pool = _p_i64(pool_addr)
        for k in range(_SLOTS):  # a free slot large enough
            if _atomic_load(pool, 4 * k + 3) >= need and _cas(pool, 4 * k, 0, 1) == 0:
                if pool[4 * k + 3] >= need:
                    return k, pool[4 * k + 2], 0
                _atomic_store(pool, 4 * k, 0)
        for k in range(_SLOTS):  # any free slot: grow it
            if _cas(pool, 4 * k, 0, 1) == 0:
                if pool[4 * k + 3] < need:
                    if pool[4 * k + 1] != 0:
                        _free(pool[4 * k + 1])
                    size = (need + _HUGE - 1) & ~(_HUGE - 1)
                    raw = _malloc(size + _HUGE)
                    pool[4 * k + 1] = raw
                    pool[4 * k + 2] = 0 if raw == 0 else (raw + _HUGE - 1) & ~(_HUGE - 1)
                    pool[4 * k + 3] = 0 if raw == 0 else size
                    if raw != 0:
                        _madvise(pool[4 * k + 2], size, _MADV_HUGEPAGE)
                    else:
                        _atomic_store(pool, 4 * k, 0)
                        return -1, 0, 0
                return k, pool[4 * k + 2], 0
        raw = _malloc(need + 64)  # every slot busy
        return -1, 0 if raw == 0 else (raw + 63) & ~63, raw

    @_njit
    def _scratch_release(pool_addr, slot, own):
        if slot >= 0:
            _atomic_store(_p_i64(pool_addr), 4 * slot, 0)
        elif own != 0:
            _free(own)

    @_njit
    def _task_body(jp, fm, tm):
        """A pool task: help with the stage that is current when it starts, then leave. A task never
        waits (the pool may run it late, or inline in the handler's own thread)."""
        job = _carray(jp, (_J_WORDS,))
        st = _atomic_load(jp, _J_STAGE)
        if st >= 0 and st < _STAGES:
            _drain(jp, job, st, fm, tm)
        if _atomic_add(jp, _J_REF, -1) == 1:
            _free(job.ctypes.data)
    @_njit
    def _run(job, stage, item, fm, tm):
        """Work item ``item`` of ``stage`` on the arrays the job block points to (``fm``, ``tm``: empty
        arrays of the float and time dtypes)."""
        n = job[_J_N]
        height = job[_J_H]
        width = job[_J_W]
        bins = job[_J_B]
        nb = job[_J_NB]
        rowlen = width * bins
        jf = _carray(_p_f64(job.ctypes.data), (_J_WORDS,))
        args = (_carray(_p_like(job[_J_X], fm), (n,)), _carray(_p_like(job[_J_Y], fm), (n,)),
                _carray(_p_like(job[_J_T], tm), (n,)), _carray(_p_like(job[_J_P], fm), (n,)),
                _carray(_p_u8(job[_J_V]), (n,)), _carray(_p_like(job[_J_OUT], fm), (height * rowlen,)),
                _carray(_p_like(job[_J_SPILL], fm), (nb, rowlen)), _carray(_p_like(job[_J_REC], fm), (n, 8)),
                _carray(_p_int_like(job[_J_REC], fm), (n, 8)), _carray(_p_i64(job[_J_HIST]), (CHUNKS, nb)),
                _carray(_p_i64(job[_J_POS]), (CHUNKS, nb)), _carray(_p_i64(job[_J_BSTART]), (nb + 1,)),
                _carray(_p_f64(job[_J_STATS]), (nb, 2, 3)), width, height, bins, CHUNKS, job[_J_SHIFT],
                job[_J_FIRST], job[_J_LAST], jf[_J_MEAN], jf[_J_INV])
        _do_item(stage, item, *args)

    @_njit
    def _drain(jp, job, stage, fm, tm):
        """Claim and run items of ``stage`` until none is left."""
        items = job[_J_ITEMS + stage]
        while True:
            i = _atomic_add(jp, _J_NEXT + stage, 1)
            if i >= items:
                return
            _run(job, stage, i, fm, tm)
            _atomic_add(jp, _J_DONE + stage, 1)

    @_njit
    def _stage_all(jp, job, stage, items, api, words, helpers, fm, tm):
        """Run ``items`` work items of ``stage`` with up to ``helpers`` pool tasks; return when all are done."""
        job[_J_ITEMS + stage] = items
        _atomic_store(jp, _J_STAGE, stage)  # publish: from here on tasks claim items of this stage
        for _ in range(min(helpers, items - 1)):
            _atomic_add(jp, _J_REF, 1)
            err = _call_c(api[_A_SCHEDULE], words.ctypes.data)
            if err != 0:  # no pool after all: drop the reference that task would have held
                _atomic_add(jp, _J_REF, -1)
                words[5] = 24
                words[6] = 0
                words[7] = err
                _call_c(api[_A_ERROR_DESTROY], words.ctypes.data + 40)
                break
        _drain(jp, job, stage, fm, tm)
        while _atomic_load(jp, _J_DONE + stage) < items:  # items other threads are finishing
            _sched_yield()

    @_njit
    def _execute(frame, task_addr, pool_addr, fm, tm):
        """The FFI handler's body (see the module docstring). Returns 0 (XLA's "no error")."""
        api = _p_i64(frame[_F_API])
        if frame[_F_EXT] != 0:  # metadata query: answer with the runtime's own API version
            ext = _p_i64(frame[_F_EXT])
            if (ext[_E_TYPE] & 0xFFFFFFFF) == _EXTENSION_METADATA:
                md = _p_i64(ext[_E_META])
                md[_M_VERSION] = api[_A_VERSION]
                md[_M_VERSION + 1] = 0
                md[_M_VERSION + 2] = api[_A_VERSION + 2]
                md[_M_TRAITS] = 0
                if md[0] >= _META_SIZE_STATE:
                    md[_M_STATE] = 0
            return 0
        if (frame[_F_STAGE] & 0xFFFFFFFF) != _STAGE_EXECUTE or frame[_F_NARGS] != 6:
            return 0
        args = _p_i64(frame[_F_ARGS])
        ob = _p_i64(_p_i64(frame[_F_RETS])[0])
        odims = _p_i64(ob[_B_DIMS])
        height, width, bins = odims[0], odims[1], odims[2]
        b0 = _p_i64(args[0])
        n = _p_i64(b0[_B_DIMS])[0] if b0[_B_RANK] > 0 else 0
        params = _carray(_p_i32(_p_i64(args[5])[_B_DATA]), (2,))
        standardize = params[0] != 0
        max_helpers = params[1]
        fsize = fm.itemsize
        out = _carray(_p_like(ob[_B_DATA], fm), (height * width * bins,))
        valid = _carray(_p_u8(_p_i64(args[4])[_B_DATA]), (n,))
        i_first, i_last = _find_span(_carray(_p_like(_p_i64(args[0])[_B_DATA], fm), (n,)),
                                     _carray(_p_like(_p_i64(args[1])[_B_DATA], fm), (n,)), valid, width, height)
        if i_first < 0:
            out[:] = 0
            return 0
        shift = 0
        while -(-height >> shift) > MAX_BANDS:
            shift += 1
        nb = -(-height >> shift)
        rowlen = width * bins
        # scratch: records, spill rows, histograms, offsets, band starts, statistics (64-byte aligned)
        o_spill = _align64(n * 8 * fsize)
        o_hist = _align64(o_spill + nb * rowlen * fsize)
        o_pos = _align64(o_hist + CHUNKS * nb * 8)
        o_bstart = _align64(o_pos + CHUNKS * nb * 8)
        o_stats = _align64(o_bstart + (nb + 1) * 8)
        need = _align64(o_stats + nb * 6 * 8)
        slot, base, own = _scratch_acquire(pool_addr, need)
        jaddr = _malloc(8 * _J_WORDS) if base != 0 else 0
        if jaddr == 0:  # out of memory: a grid of NaN says so
            _scratch_release(pool_addr, slot, own)
            out[:] = np.nan
            return 0
        hist = _carray(_p_i64(base + o_hist), (CHUNKS, nb))
        hist[:] = 0
        stats = _carray(_p_f64(base + o_stats), (nb * 2, 3))
        stats[:] = 0
        jp = _p_i64(jaddr)
        job = _carray(jp, (_J_WORDS,))
        job[:] = 0
        job[_J_STAGE] = -1
        for k in range(5):
            job[_J_X + k] = _p_i64(args[k])[_B_DATA]
        job[_J_OUT] = ob[_B_DATA]
        job[_J_SPILL] = base + o_spill
        job[_J_REC] = base
        job[_J_HIST] = base + o_hist
        job[_J_POS] = base + o_pos
        job[_J_BSTART] = base + o_bstart
        job[_J_STATS] = base + o_stats
        job[_J_N] = n
        job[_J_H] = height
        job[_J_W] = width
        job[_J_B] = bins
        job[_J_NB] = nb
        job[_J_SHIFT] = shift
        job[_J_FIRST] = i_first
        job[_J_LAST] = i_last
        jf = _carray(_p_f64(jaddr), (_J_WORDS,))
        jf[_J_MEAN] = 0.0
        jf[_J_INV] = 1.0
        # helpers from XLA's CPU thread pool, where this runtime offers one
        tasks = 0
        words = np.zeros(8, np.int64)  # argument structs of the API calls
        if api[0] >= _API_SIZE_THREADS and api[_A_SCHEDULE] != 0 and api[_A_NUM_THREADS] != 0:
            words[0] = 32  # XLA_FFI_ThreadPool_NumThreads_Args: size, extension, ctx, out pointer
            words[2] = frame[_F_CTX]
            words[3] = words.ctypes.data + 56
            if _call_c(api[_A_NUM_THREADS], words.ctypes.data) == 0:
                tasks = min(max(words[7] - 1, 0), max_helpers)
        job[_J_REF] = 1
        words[0] = 40  # XLA_FFI_ThreadPool_Schedule_Args: size, extension, ctx, task, data
        words[1] = 0
        words[2] = frame[_F_CTX]
        words[3] = task_addr
        words[4] = jaddr
        _stage_all(jp, job, 0, CHUNKS, api, words, tasks, fm, tm)
        _offsets(hist, _carray(_p_i64(base + o_pos), (CHUNKS, nb)), _carray(_p_i64(base + o_bstart), (nb + 1,)))
        _stage_all(jp, job, 1, CHUNKS, api, words, tasks, fm, tm)
        _stage_all(jp, job, 2, nb, api, words, tasks, fm, tm)
        _stage_all(jp, job, 3, nb, api, words, tasks, fm, tm)
        if standardize:
            mean, inv = _merge_stats(stats)
            jf[_J_MEAN] = mean
            jf[_J_INV] = inv
            _stage_all(jp, job, 4, nb, api, words, tasks, fm, tm)
        _atomic_store(jp, _J_STAGE, _FINISHED)
        if _atomic_add(jp, _J_REF, -1) == 1:
            _free(jaddr)
        _scratch_release(pool_addr, slot, own)
        return 0

    @_intrinsic
    def _call_handler(typingctx, fn, frame, a, b):
        """Call the C function ``int64 fn(int64 *frame, int64 a, int64 b)`` at address ``fn``."""
        sig = _t.int64(fn, frame, a, b)

        def codegen(context, builder, signature, args):
            f, fr, va, vb = args
            i64 = _ir.IntType(64)
            fnty = _ir.FunctionType(i64, [i64.as_pointer(), i64, i64])
            return builder.call(builder.inttoptr(f, fnty.as_pointer()), [fr, va, vb])

        return sig, codegen


COMBOS = (("float32", "int32"), ("float32", "int64"), ("float32", "float32"),
          ("float64", "int32"), ("float64", "int64"), ("float64", "float64"))  # (coordinates, time) dtypes
_KERNELS: dict = {}


def _compile(fname: str, tname: str):
    """``(handler, task)`` C entry points for one dtype pair, compiled on first use and cached on disk
    by numba (no closure or global address inside, so the cache is valid in any process)."""
    sig_h = _t.int64(_t.CPointer(_t.int64), _t.int64, _t.int64)
    sig_t = _t.void(_t.CPointer(_t.int64))
    opts = dict(nogil=True, cache=True)
    if (fname, tname) == ("float32", "int32"):
        @_nb.cfunc(sig_h, **opts)
        def handle_32_i32(frame, task_addr, pool_addr):
            return _execute(frame, task_addr, pool_addr, np.empty(0, np.float32), np.empty(0, np.int32))

        @_nb.cfunc(sig_t, **opts)
        def task_32_i32(jp):
            _task_body(jp, np.empty(0, np.float32), np.empty(0, np.int32))

        return handle_32_i32, task_32_i32
    if (fname, tname) == ("float32", "int64"):
        @_nb.cfunc(sig_h, **opts)
        def handle_32_i64(frame, task_addr, pool_addr):
            return _execute(frame, task_addr, pool_addr, np.empty(0, np.float32), np.empty(0, np.int64))

        @_nb.cfunc(sig_t, **opts)
        def task_32_i64(jp):
            _task_body(jp, np.empty(0, np.float32), np.empty(0, np.int64))

        return handle_32_i64, task_32_i64
    if (fname, tname) == ("float32", "float32"):
        @_nb.cfunc(sig_h, **opts)
        def handle_32_f32(frame, task_addr, pool_addr):
            return _execute(frame, task_addr, pool_addr, np.empty(0, np.float32), np.empty(0, np.float32))

        @_nb.cfunc(sig_t, **opts)
        def task_32_f32(jp):
            _task_body(jp, np.empty(0, np.float32), np.empty(0, np.float32))

        return handle_32_f32, task_32_f32
    if (fname, tname) == ("float64", "int32"):
        @_nb.cfunc(sig_h, **opts)
        def handle_64_i32(frame, task_addr, pool_addr):
            return _execute(frame, task_addr, pool_addr, np.empty(0, np.float64), np.empty(0, np.int32))

        @_nb.cfunc(sig_t, **opts)
        def task_64_i32(jp):
            _task_body(jp, np.empty(0, np.float64), np.empty(0, np.int32))

        return handle_64_i32, task_64_i32
    if (fname, tname) == ("float64", "int64"):
        @_nb.cfunc(sig_h, **opts)
        def handle_64_i64(frame, task_addr, pool_addr):
            return _execute(frame, task_addr, pool_addr, np.empty(0, np.float64), np.empty(0, np.int64))

        @_nb.cfunc(sig_t, **opts)
        def task_64_i64(jp):
            _task_body(jp, np.empty(0, np.float64), np.empty(0, np.int64))

        return handle_64_i64, task_64_i64
    if (fname, tname) == ("float64", "float64"):
        @_nb.cfunc(sig_h, **opts)
        def handle_64_f64(frame, task_addr, pool_addr):
            return _execute(frame, task_addr, pool_addr, np.empty(0, np.float64), np.empty(0, np.float64))

        @_nb.cfunc(sig_t, **opts)
        def task_64_f64(jp):
            _task_body(jp, np.empty(0, np.float64), np.empty(0, np.float64))

        return handle_64_f64, task_64_f64
    raise ValueError(f"ematch_jax/_voxel_numba.py: no kernel for coordinates {fname}, time {tname}")


def _kernels(fname: str, tname: str) -> dict:
    """The compiled pair plus the per-process entry point that XLA calls: it hands this process's task
    and scratch-pool addresses to the cached handler."""
    key = (fname, tname)
    if key not in _KERNELS:
        handle, task = _compile(fname, tname)
        h_addr, t_addr, p_addr = handle.address, task.address, _POOL.ctypes.data

        @_nb.cfunc(_t.int64(_t.CPointer(_t.int64)), nogil=True)
        def entry(frame):
            return _call_handler(h_addr, frame, t_addr, p_addr)

        _KERNELS[key] = dict(handle=handle, task=task, entry=entry)
    return _KERNELS[key]


# ----------------------------------------------------------------------------- JAX side
_LOCK = threading.Lock()
_REGISTERED: dict = {}  # target name -> ctypes wrapper of its entry point (kept alive)


def _target(fdt, tdt) -> str:
    """Name of the FFI target for these dtypes (compiled or loaded from numba's cache, and registered,
    on first use)."""
    import jax

    key = (np.dtype(fdt).name, np.dtype(tdt).name)
    if key not in COMBOS:
        raise ValueError(f"ematch_jax/_voxel_numba.py: unsupported dtypes x {key[0]}, t {key[1]} (have {COMBOS})")
    name = f"ematch_jax_voxel_{key[0]}_{key[1]}"
    with _LOCK:
        if name not in _REGISTERED:
            if _nb is None:
                raise RuntimeError(f"ematch_jax/_voxel_numba.py: numba is not importable ({_IMPORT_ERROR})")
            entry = _kernels(*key)["entry"]
            fn = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_void_p)(entry.address)
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(fn), platform="cpu")
            _REGISTERED[name] = fn
    return name


def voxel_ffi(x, y, t, p, valid, *, bins: int, height: int, width: int, standardize: bool):
    """The kernel as an XLA custom call (CPU only; jit-able, vmap-able sequentially, not differentiable:
    :func:`ematch_jax.voxel.voxel_grid` wraps it with the XLA formulation's derivatives).

    ``x, y, p``: ``(N,)`` float32 or float64 (one dtype); ``t``: ``(N,)`` int32/int64/float32/float64;
    ``valid``: ``(N,)`` bool -> ``(height, width, bins)`` of x's dtype.
    """
    import jax
    import jax.numpy as jnp

    if width > 1 << _SHIFT or height > 1 << 15:
        raise ValueError(f"ematch_jax/_voxel_numba.py: grid {height}x{width} is too large for the kernel "
                         f"(at most {1 << 15} rows and {1 << _SHIFT} columns)")
    name = _target(x.dtype, t.dtype)
    params = jnp.asarray([int(bool(standardize)), int(MAX_HELPERS)], jnp.int32)
    return jax.ffi.ffi_call(name, jax.ShapeDtypeStruct((height, width, bins), x.dtype),
                            vmap_method="sequential")(x, y, t, p, valid, params)
