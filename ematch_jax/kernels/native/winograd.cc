// The input transform of Winograd's F(2x2, 3x3) convolution, on x86-64 CPUs (AVX-512 or AVX2, simd.h), for
// XLA's typed FFI. Built and loaded by ematch_jax/kernels/native/__init__.py; called from ematch_jax/kernels/winograd.py,
// which does the rest of the convolution (the 16 products and the output transform) in XLA and says why.
//
// x (N, H, W, C), H and W even, zero-padded by one pixel on every side, is cut into 4 x 4 tiles at a stride
// of 2 (tile (i, j) covers padded rows 2i .. 2i + 3 and columns 2j .. 2j + 3), and every tile d becomes
// B^T d B with
//
//   B^T = [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]],
//
// written to v (16, N * H/2 * W/2, C) as v[4 p + q, (n H/2 + i) W/2 + j, c] = (B^T d B)[p, q]. Each output is
// the same sequence of adds and subtractions of four inputs whatever the thread count or instruction set
// (no products, no sums across lanes): the same bits everywhere.
//
// Work: tasks of one tile row (n, i) each, on the calling thread and up to (threads - 1) tasks on XLA's
// thread pool. Per padded column the row transform (over the tile's 4 rows) is computed once, into a
// (W + 2, 4, C) buffer of the task's thread; then each tile's column transform reads 4 of its columns.
#include <algorithm>
#include <cstdint>
#include <string>
#include <vector>

#include "parallel.h"
#include "simd.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using namespace ematch_native;  // NOLINT: ParallelFor and the vector operations

namespace {

// t[0..3] = B^T applied to the column (d0, d1, d2, d3).
inline void Transform4(Vec d0, Vec d1, Vec d2, Vec d3, Vec* t) {
  t[0] = Sub(d0, d2);
  t[1] = Add(d1, d2);
  t[2] = Sub(d2, d1);
  t[3] = Sub(d1, d3);
}

// One tile row: rows 2i - 1 .. 2i + 2 of image n (outside the image: zeros) -> v[:, tile row's tiles, :].
void TileRow(const float* x, int64_t h, int64_t w, int64_t c, int64_t n, int64_t i, int64_t tiles, float* v,
             float* rows_t) {
  const int64_t wp = w + 2, tw = w / 2, vecs = VectorsOf(c);
  const Tail last = LastTail(c);
  const float* image = x + n * h * w * c;
  // rows_t[(col, p, c)]: B^T over the 4 rows at padded column col (col 0 and wp - 1 are the zero padding)
  std::fill(rows_t, rows_t + 4 * c, 0.0f);
  std::fill(rows_t + (wp - 1) * 4 * c, rows_t + wp * 4 * c, 0.0f);
  const float* row[4];
  for (int a = 0; a < 4; ++a) {
    const int64_t r = 2 * i + a - 1;
    row[a] = (r >= 0 && r < h) ? image + r * w * c : nullptr;
  }
  for (int64_t col = 1; col + 1 < wp; ++col) {
    float* out = rows_t + col * 4 * c;
    for (int64_t k = 0; k < vecs; ++k) {
      const Tail t = k + 1 == vecs ? last : TailOf(kLanes);
      Vec d[4], r[4];
      for (int a = 0; a < 4; ++a) d[a] = row[a] ? LoadTail(t, row[a] + (col - 1) * c + k * kLanes) : Zero();
      Transform4(d[0], d[1], d[2], d[3], r);
      for (int p = 0; p < 4; ++p) StoreTail(t, out + p * c + k * kLanes, r[p]);
    }
  }
  const int64_t t0 = (n * (h / 2) + i) * tw;
  for (int64_t j = 0; j < tw; ++j) {
    const float* cols = rows_t + 2 * j * 4 * c;  // padded columns 2j .. 2j + 3
    for (int64_t k = 0; k < vecs; ++k) {
      const Tail t = k + 1 == vecs ? last : TailOf(kLanes);
      for (int p = 0; p < 4; ++p) {
        Vec d[4], q[4];
        for (int b = 0; b < 4; ++b) d[b] = LoadTail(t, cols + (b * 4 + p) * c + k * kLanes);
        Transform4(d[0], d[1], d[2], d[3], q);
        for (int b = 0; b < 4; ++b) StoreTail(t, v + ((4 * p + b) * tiles + t0 + j) * c + k * kLanes, q[b]);
      }
    }
  }
}

ffi::Error WinogradInput(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::ResultBuffer<ffi::F32> v,
                         int64_t threads) {
  const auto dx = x.dimensions(), dv = v->dimensions();
  if (dx.size() != 4 || dv.size() != 3) return ffi::Error::InvalidArgument("winograd_input: x must be rank 4, v rank 3");
  const int64_t n = dx[0], h = dx[1], w = dx[2], c = dx[3];
  if (h % 2 || w % 2) return ffi::Error::InvalidArgument("winograd_input: H and W must be even");
  const int64_t tiles = n * (h / 2) * (w / 2);
  if (dv[0] != 16 || dv[1] != tiles || dv[2] != c)
    return ffi::Error::InvalidArgument("winograd_input: v must be (16, N * H/2 * W/2, C)");
  if (tiles == 0 || c == 0) return ffi::Error::Success();
  const float* xd = x.typed_data();
  float* vd = v->typed_data();
  const int64_t scratch = (w + 2) * 4 * c;
  ParallelFor(pool, n * (h / 2), threads, [&](int64_t task) {
    thread_local std::vector<float> rows_t;
    if (static_cast<int64_t>(rows_t.size()) < scratch) rows_t.resize(scratch);
    TileRow(xd, h, w, c, task / (h / 2), task % (h / 2), tiles, vd, rows_t.data());
  });
  return ffi::Error::Success();
}

// The transpose of the output transform y = A^T m A (A^T = [[1, 1, 1, 0], [0, 1, -1, -1]]), for the kernel
// gradient: out[4 p + q, tile] = sum_{r, c} A^T[r, p] A^T[c, q] dy[2i + r, 2j + c], over r first, then c, in
// the order of ematch_jax/kernels/winograd.py's XLA definition (A = [[1, 0], [1, 1], [1, -1], [0, -1]] per axis):
// the same bits. Tasks of one tile row each.
inline void OutTransposed(Vec e0, Vec e1, Vec* v) {
  v[0] = e0;
  v[1] = Add(e0, e1);
  v[2] = Sub(e0, e1);
  v[3] = Mul(e1, Set1(-1.0f));  // -e1, as XLA's negation (-0 for 0)
}

void OutputTransposeTileRow(const float* dy, int64_t h, int64_t w, int64_t c, int64_t n, int64_t i, int64_t tiles,
                            float* v) {
  const int64_t tw = w / 2, vecs = VectorsOf(c), t0 = (n * (h / 2) + i) * tw;
  const Tail last = LastTail(c);
  const float* rows[2] = {dy + ((n * h + 2 * i) * w) * c, dy + ((n * h + 2 * i + 1) * w) * c};
  for (int64_t j = 0; j < tw; ++j) {
    for (int64_t k = 0; k < vecs; ++k) {
      const Tail t = k + 1 == vecs ? last : TailOf(kLanes);
      Vec cols[2][4];  // cols[c][p]: over the 2 rows of column 2j + c
      for (int cc = 0; cc < 2; ++cc)
        OutTransposed(LoadTail(t, rows[0] + (2 * j + cc) * c + k * kLanes),
                      LoadTail(t, rows[1] + (2 * j + cc) * c + k * kLanes), cols[cc]);
      for (int p = 0; p < 4; ++p) {
        Vec o[4];
        OutTransposed(cols[0][p], cols[1][p], o);
        for (int q = 0; q < 4; ++q) StoreTail(t, v + ((4 * p + q) * tiles + t0 + j) * c + k * kLanes, o[q]);
      }
    }
  }
}

// Checks (16, N * H/2 * W/2, C) against (N, H, W, C); the tile count or an error.
ffi::Error CheckTiles(const char* what, ffi::Span<const int64_t> planes, ffi::Span<const int64_t> image, int64_t* tiles) {
  if (planes.size() != 3 || image.size() != 4)
    return ffi::Error::InvalidArgument(std::string(what) + ": the planes must be rank 3, the image rank 4");
  if (image[1] % 2 || image[2] % 2) return ffi::Error::InvalidArgument(std::string(what) + ": H and W must be even");
  *tiles = image[0] * (image[1] / 2) * (image[2] / 2);
  if (planes[0] != 16 || planes[1] != *tiles || planes[2] != image[3])
    return ffi::Error::InvalidArgument(std::string(what) + ": the planes must be (16, N * H/2 * W/2, C) of the (N, H, W, C) image");
  return ffi::Error::Success();
}

ffi::Error WinogradOutputTranspose(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> dy, ffi::ResultBuffer<ffi::F32> v,
                                   int64_t threads) {
  int64_t tiles;
  const auto dd = dy.dimensions();
  if (ffi::Error e = CheckTiles("winograd_output_transpose", v->dimensions(), dd, &tiles); e.failure()) return e;
  const int64_t n = dd[0], h = dd[1], w = dd[2], c = dd[3];
  if (tiles == 0 || c == 0) return ffi::Error::Success();
  const float* d = dy.typed_data();
  float* vd = v->typed_data();
  ParallelFor(pool, n * (h / 2), threads, [&](int64_t task) {
    OutputTransposeTileRow(d, h, w, c, task / (h / 2), task % (h / 2), tiles, vd);
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmatchWinogradInputF32, WinogradInput,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("threads"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmatchWinogradOutputTransposeF32, WinogradOutputTranspose,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("threads"));
