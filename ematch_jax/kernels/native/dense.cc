// Dense layers, out (N, Co) = x (N, Ci) w (Ci, Co) (or x w^T for w (Co, Ci): the input gradient), on x86-64
// CPUs (AVX-512 or AVX2, simd.h), for XLA's typed FFI. Built and loaded by ematch_jax/kernels/native/__init__.py;
// called from ematch_jax/model/layers.py (dense_native: the input gradients of the dense layers), which says
// why.
//
// Work: w is packed once per call into panels of kPanel output columns (64; AVX2 16), (ceil(Co / kPanel),
// Ci, kPanel), on the calling thread's buffers; tasks of kRows rows of x each compute their (kRows, Co)
// block of out straight into it with tiles.h's Scores (6 x kPanel micro-tiles, blocks of 256 output
// columns reused across the row tiles).
// The calling thread and up to (threads - 1) tasks on XLA's thread pool claim the tasks. Every output is
// the dot of one row and one column, summed over Ci in order: the same bits on any number of threads.
#include <algorithm>
#include <cstdint>
#include <vector>

#include "parallel.h"
#include "tiles.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using namespace ematch_native;  // NOLINT: ParallelFor and the tiles

namespace {

constexpr int64_t kRows = 48;  // rows of x per task

// Panel p of w (Ci, Co) -> (Ci, kPanel): columns [kPanel p, kPanel (p + 1)), zero-padded.
void PackColumns(const float* w, int64_t ci, int64_t co, int64_t p, float* dst) {
  const int64_t j0 = p * kPanel, n = std::min(kPanel, co - j0);
  for (int64_t c = 0; c < ci; ++c) {
    float* d = dst + c * kPanel;
    std::copy(w + c * co + j0, w + c * co + j0 + n, d);
    std::fill(d + n, d + kPanel, 0.0f);
  }
}

// 0, 1, ..., n - 1 on this thread (the identity row table), kept for the thread's next calls.
const int32_t* Iota(int64_t n) {
  thread_local std::vector<int32_t> iota;
  for (int64_t i = static_cast<int64_t>(iota.size()); i < n; ++i) iota.push_back(static_cast<int32_t>(i));
  return iota.data();
}

ffi::Error Dense(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w, ffi::ResultBuffer<ffi::F32> out,
                 bool transpose, int64_t threads) {
  const auto dx = x.dimensions(), dw = w.dimensions(), dout = out->dimensions();
  if (dx.size() != 2 || dw.size() != 2 || dout.size() != 2)
    return ffi::Error::InvalidArgument("dense: x, w and out must be rank 2");
  const int64_t n = dx[0], ci = dx[1], co = transpose ? dw[0] : dw[1];
  if ((transpose ? dw[1] : dw[0]) != ci || dout[0] != n || dout[1] != co)
    return ffi::Error::InvalidArgument("dense: shapes x (N, Ci), w (Ci, Co) (transposed: (Co, Ci)), out (N, Co) do not agree");
  if (n == 0 || co == 0) return ffi::Error::Success();
  float* o = out->typed_data();
  if (ci == 0) {
    std::fill(o, o + n * co, 0.0f);
    return ffi::Error::Success();
  }
  const int64_t panels = Panels(co), per_panel = ci * kPanel;
  const int32_t* iota = Iota(std::max(n, co));
  float* packed = Scratch(7, panels * per_panel);  // the caller's buffer; the tasks only read it
  const float* wd = w.typed_data();
  ParallelFor(pool, panels, threads, [&](int64_t p) {
    if (transpose)  // w's rows are the output columns: the attention's key packing
      Pack(Rows{wd + p * kPanel * ci, iota, ci}, std::min(kPanel, co - p * kPanel), packed + p * per_panel);
    else
      PackColumns(wd, ci, co, p, packed + p * per_panel);
  });
  const Rows xr{x.typed_data(), iota, ci};
  ParallelFor(pool, (n + kRows - 1) / kRows, threads, [&](int64_t t) {
    const int64_t i0 = t * kRows;
    Scores(xr, i0, std::min(kRows, n - i0), packed, co, 1.0f, o + i0 * co);
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmatchDenseF32, Dense,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<bool>("transpose")
                                  .Attr<int64_t>("threads"));
