// The refinement's local correlation with the integer neighbours of each pixel's estimate, on x86-64 CPUs
// (AVX-512 or AVX2, simd.h), for XLA's typed FFI. Forward:
//
//   corr[p, a, b] = f0[p, :] . f1[base[p] + b * wp + a, :]        (p < P, a, b < n)
//
// f0 (P, C): the reference features, one row per pixel; f1 (R, C): the target features, zero-padded and
// flattened (row stride wp pixels); base[p]: the flat index of the window's corner (a = b = 0), so the
// window of pixel p is the n x n block below and right of it. Backward, for the cotangent g (P, n, n):
//
//   df0[p, :] = sum_{a, b} g[p, a, b] f1[base[p] + b * wp + a, :]
//   df1[q, :] = sum_{p, a, b : base[p] + b * wp + a = q} g[p, a, b] f0[p, :]
//
// Built and loaded by ematch_jax/kernels/native/__init__.py; called from ematch_jax/model/correlation.py, which says
// why (XLA:CPU gathers one feature map per neighbour: 115 ms for 120x160x128 and r = 4; this: 9.6 ms).
//
// Work: pixels in chunks of 64 claimed from an atomic counter by the calling thread and up to
// (threads - 1) tasks on XLA's thread pool. A window (n rows of n * C floats) stays in L1/L2, and the
// windows of neighbouring pixels overlap. Each dot product is one vector accumulator per tap, reduced
// at the end; the same inputs give the same bits on any number of threads. The backward pass scatters
// into df1: pixels are cut into at most kParts fixed contiguous parts, each adding into its own copy of
// df1 in pixel order, and the copies are added in order at the end (deterministic too).
#include <algorithm>
#include <cstdint>
#include <memory>
#include <type_traits>

#include "parallel.h"
#include "simd.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using namespace ematch_native;  // NOLINT: ParallelFor and the vectors

namespace {

constexpr int64_t kChunk = 64;
constexpr int64_t kParts = 4;
constexpr int64_t kMaxChannels = 256;
constexpr int kMaxVectors = kMaxChannels / kLanes;

struct Shape {
  int64_t p, c, r, n, wp;
};

template <int NV>
inline void LoadRow(const float* src, Tail last, Vec* v) {
  for (int k = 0; k < NV - 1; ++k) v[k] = Load(src + kLanes * k);
  v[NV - 1] = LoadTail(last, src + kLanes * (NV - 1));
}

template <int NV>
inline float Dot(const Vec* q, const float* t, Tail last) {
  Vec s = Mul(q[0], NV == 1 ? LoadTail(last, t) : Load(t));
  for (int k = 1; k < NV - 1; ++k) s = Fma(q[k], Load(t + kLanes * k), s);
  if (NV > 1) s = Fma(q[NV - 1], LoadTail(last, t + kLanes * (NV - 1)), s);
  return ReduceAdd(s);
}

template <int NV>
void ForwardPixels(const Shape& s, const float* f0, const float* f1, const int32_t* base, float* out, int64_t p0,
                   int64_t p1, Tail last) {
  for (int64_t p = p0; p < p1; ++p) {
    Vec q[NV];
    LoadRow<NV>(f0 + p * s.c, last, q);
    const float* window = f1 + static_cast<int64_t>(base[p]) * s.c;
    float* o = out + p * s.n * s.n;
    for (int64_t b = 0; b < s.n; ++b) {
      const float* row = window + b * s.wp * s.c;
      for (int64_t a = 0; a < s.n; ++a) o[a * s.n + b] = Dot<NV>(q, row + a * s.c, last);
    }
  }
}

template <int NV>
void BackwardPixels(const Shape& s, const float* g, const float* f0, const float* f1, const int32_t* base,
                    float* df0, float* df1, int64_t p0, int64_t p1, Tail last) {
  for (int64_t p = p0; p < p1; ++p) {
    Vec q[NV], d[NV];
    LoadRow<NV>(f0 + p * s.c, last, q);
    for (int k = 0; k < NV; ++k) d[k] = Zero();
    const int64_t corner = static_cast<int64_t>(base[p]) * s.c;
    const float* gp = g + p * s.n * s.n;
    for (int64_t b = 0; b < s.n; ++b) {
      for (int64_t a = 0; a < s.n; ++a) {
        const int64_t at = corner + (b * s.wp + a) * s.c;
        const Vec w = Set1(gp[a * s.n + b]);
        const float* t = f1 + at;
        float* dt = df1 + at;
        for (int k = 0; k < NV - 1; ++k) {
          d[k] = Fma(w, Load(t + kLanes * k), d[k]);
          Store(dt + kLanes * k, Fma(w, q[k], Load(dt + kLanes * k)));
        }
        const int k = NV - 1;
        d[k] = Fma(w, LoadTail(last, t + kLanes * k), d[k]);
        StoreTail(last, dt + kLanes * k, Fma(w, q[k], LoadTail(last, dt + kLanes * k)));
      }
    }
    float* o = df0 + p * s.c;
    for (int k = 0; k < NV - 1; ++k) Store(o + kLanes * k, d[k]);
    StoreTail(last, o + kLanes * (NV - 1), d[NV - 1]);
  }
}

// fn(std::integral_constant<int, nv>{}) for the run-time vector count nv in [NV, kMaxVectors].
template <int NV = 1, typename Fn>
void WithVectors(int64_t nv, Fn&& fn) {
  if constexpr (NV < kMaxVectors) {
    if (nv > NV) return WithVectors<NV + 1>(nv, fn);
  }
  fn(std::integral_constant<int, NV>{});
}

// Shapes and the windows' bounds; an error names what is wrong.
ffi::Error Check(const Shape& s, const int32_t* base, int64_t base_size, int64_t f1_rank, int64_t out_n2) {
  if (s.c < 1 || s.c > kMaxChannels)
    return ffi::Error::InvalidArgument("local_correlation: need 1 <= C <= 256 channels");
  if (f1_rank != 2 || base_size != s.p || s.n < 1 || out_n2 != s.n || s.wp < s.n)
    return ffi::Error::InvalidArgument("local_correlation: f0 (P, C), f1 (R, C), base (P,) and (P, n, n) do not agree");
  const int64_t span = (s.n - 1) * s.wp + (s.n - 1);
  for (int64_t p = 0; p < s.p; ++p)
    if (base[p] < 0 || base[p] + span >= s.r)
      return ffi::Error::InvalidArgument("local_correlation: a window reaches outside f1");
  return ffi::Error::Success();
}

ffi::Error Forward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> f0, ffi::Buffer<ffi::F32> f1,
                   ffi::Buffer<ffi::S32> base, ffi::ResultBuffer<ffi::F32> out, int64_t wp, int64_t threads) {
  const auto d0 = f0.dimensions(), d1 = f1.dimensions(), dout = out->dimensions();
  if (d0.size() != 2 || dout.size() != 3 || d1.size() < 1 || d1[d1.size() - 1] != d0[1] || dout[0] != d0[0])
    return ffi::Error::InvalidArgument("local_correlation: f0 (P, C), f1 (R, C) and the output (P, n, n) do not agree");
  const Shape s{d0[0], d0[1], d1[0], dout[1], wp};
  if (auto e = Check(s, base.typed_data(), base.element_count(), d1.size(), dout[2]); e.failure()) return e;
  const float* x0 = f0.typed_data();
  const float* x1 = f1.typed_data();
  const int32_t* bp = base.typed_data();
  float* o = out->typed_data();
  const Tail last = LastTail(s.c);
  ParallelFor(pool, (s.p + kChunk - 1) / kChunk, threads, [&](int64_t k) {
    const int64_t p0 = k * kChunk, p1 = std::min(s.p, p0 + kChunk);
    WithVectors(VectorsOf(s.c), [&](auto nv) { ForwardPixels<decltype(nv)::value>(s, x0, x1, bp, o, p0, p1, last); });
  });
  return ffi::Error::Success();
}

ffi::Error Backward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> g, ffi::Buffer<ffi::F32> f0,
                    ffi::Buffer<ffi::F32> f1, ffi::Buffer<ffi::S32> base, ffi::ResultBuffer<ffi::F32> df0,
                    ffi::ResultBuffer<ffi::F32> df1, int64_t wp, int64_t threads) {
  const auto dg = g.dimensions(), d0 = f0.dimensions(), d1 = f1.dimensions();
  if (d0.size() != 2 || dg.size() != 3 || d1.size() < 1 || d1[d1.size() - 1] != d0[1] || dg[0] != d0[0] ||
      df0->element_count() != f0.element_count() || df1->element_count() != f1.element_count())
    return ffi::Error::InvalidArgument("local_correlation_bwd: g (P, n, n), f0 (P, C), f1 (R, C) do not agree");
  const Shape s{d0[0], d0[1], d1[0], dg[1], wp};
  if (auto e = Check(s, base.typed_data(), base.element_count(), d1.size(), dg[2]); e.failure()) return e;
  const float* gp = g.typed_data();
  const float* x0 = f0.typed_data();
  const float* x1 = f1.typed_data();
  const int32_t* bp = base.typed_data();
  float* o0 = df0->typed_data();
  float* o1 = df1->typed_data();
  const Tail last = LastTail(s.c);
  const int64_t size = s.r * s.c;
  const int64_t parts = std::max<int64_t>(1, std::min(kParts, (s.p + kChunk - 1) / kChunk));
  std::unique_ptr<float[]> partial(new float[(parts - 1) * size]);
  ParallelFor(pool, parts, threads, [&](int64_t part) {
    float* acc = part == 0 ? o1 : partial.get() + (part - 1) * size;
    std::fill(acc, acc + size, 0.0f);
    const int64_t p0 = part * s.p / parts, p1 = (part + 1) * s.p / parts;
    WithVectors(VectorsOf(s.c),
                [&](auto nv) { BackwardPixels<decltype(nv)::value>(s, gp, x0, x1, bp, o0, acc, p0, p1, last); });
  });
  for (int64_t part = 1; part < parts; ++part) {
    const float* src = partial.get() + (part - 1) * size;
    for (int64_t k = 0; k < size; ++k) o1[k] += src[k];
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmatchLocalCorrelationF32, Forward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("wp")
                                  .Attr<int64_t>("threads"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmatchLocalCorrelationBwdF32, Backward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("wp")
                                  .Attr<int64_t>("threads"));
