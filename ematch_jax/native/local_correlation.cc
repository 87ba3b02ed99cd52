// The refinement's local correlation with the integer neighbours of each pixel's estimate, on x86-64 CPUs
// with AVX-512, for XLA's typed FFI. Forward:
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
// Built and loaded by ematch_jax/native/__init__.py; called from ematch_jax/correlation.py, which says
// why (XLA:CPU gathers one feature map per neighbour: 115 ms for 120x160x128 and r = 4; this: 9.6 ms).
//
// Work: pixels in chunks of 64 claimed from an atomic counter by the calling thread and up to
// (threads - 1) tasks on XLA's thread pool. A window (n rows of n * C floats) stays in L1/L2, and the
// windows of neighbouring pixels overlap. Each dot product is one AVX-512 accumulator per tap, reduced
// at the end; the same inputs give the same bits on any number of threads. The backward pass scatters
// into df1: pixels are cut into at most kParts fixed contiguous parts, each adding into its own copy of
// df1 in pixel order, and the copies are added in order at the end (deterministic too).
#include <immintrin.h>

#include <algorithm>
#include <cstdint>
#include <memory>

#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using ematch_native::ParallelFor;

namespace {

constexpr int64_t kChunk = 64;
constexpr int64_t kParts = 4;
constexpr int kMaxVectors = 16;  // C <= 256

struct Shape {
  int64_t p, c, r, n, wp;
};

template <int NV>
inline void LoadRow(const float* src, __mmask16 last, __m512* v) {
  for (int k = 0; k < NV - 1; ++k) v[k] = _mm512_loadu_ps(src + 16 * k);
  v[NV - 1] = _mm512_maskz_loadu_ps(last, src + 16 * (NV - 1));
}

template <int NV>
inline float Dot(const __m512* q, const float* t, __mmask16 last) {
  __m512 s = _mm512_mul_ps(q[0], NV == 1 ? _mm512_maskz_loadu_ps(last, t) : _mm512_loadu_ps(t));
  for (int k = 1; k < NV - 1; ++k) s = _mm512_fmadd_ps(q[k], _mm512_loadu_ps(t + 16 * k), s);
  if (NV > 1) s = _mm512_fmadd_ps(q[NV - 1], _mm512_maskz_loadu_ps(last, t + 16 * (NV - 1)), s);
  return _mm512_reduce_add_ps(s);
}

template <int NV>
void ForwardPixels(const Shape& s, const float* f0, const float* f1, const int32_t* base, float* out, int64_t p0,
                   int64_t p1, __mmask16 last) {
  for (int64_t p = p0; p < p1; ++p) {
    __m512 q[NV];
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
                    float* df0, float* df1, int64_t p0, int64_t p1, __mmask16 last) {
  for (int64_t p = p0; p < p1; ++p) {
    __m512 q[NV], d[NV];
    LoadRow<NV>(f0 + p * s.c, last, q);
    for (int k = 0; k < NV; ++k) d[k] = _mm512_setzero_ps();
    const int64_t corner = static_cast<int64_t>(base[p]) * s.c;
    const float* gp = g + p * s.n * s.n;
    for (int64_t b = 0; b < s.n; ++b) {
      for (int64_t a = 0; a < s.n; ++a) {
        const int64_t at = corner + (b * s.wp + a) * s.c;
        const __m512 w = _mm512_set1_ps(gp[a * s.n + b]);
        const float* t = f1 + at;
        float* dt = df1 + at;
        for (int k = 0; k < NV - 1; ++k) {
          d[k] = _mm512_fmadd_ps(w, _mm512_loadu_ps(t + 16 * k), d[k]);
          _mm512_storeu_ps(dt + 16 * k, _mm512_fmadd_ps(w, q[k], _mm512_loadu_ps(dt + 16 * k)));
        }
        const int k = NV - 1;
        d[k] = _mm512_fmadd_ps(w, _mm512_maskz_loadu_ps(last, t + 16 * k), d[k]);
        _mm512_mask_storeu_ps(dt + 16 * k, last, _mm512_fmadd_ps(w, q[k], _mm512_maskz_loadu_ps(last, dt + 16 * k)));
      }
    }
    float* o = df0 + p * s.c;
    for (int k = 0; k < NV - 1; ++k) _mm512_storeu_ps(o + 16 * k, d[k]);
    _mm512_mask_storeu_ps(o + 16 * (NV - 1), last, d[NV - 1]);
  }
}

// The cases NV = 1..kMaxVectors of a switch on ceil(C / 16), each calling CALL(NV).
#define EMATCH_VECTOR_CASES(CALL)                                                                       \
  case 1: CALL(1); break;   case 2: CALL(2); break;   case 3: CALL(3); break;   case 4: CALL(4); break;   \
  case 5: CALL(5); break;   case 6: CALL(6); break;   case 7: CALL(7); break;   case 8: CALL(8); break;   \
  case 9: CALL(9); break;   case 10: CALL(10); break; case 11: CALL(11); break; case 12: CALL(12); break; \
  case 13: CALL(13); break; case 14: CALL(14); break; case 15: CALL(15); break; case 16: CALL(16); break;

// Shapes and the windows' bounds; an error names what is wrong.
ffi::Error Check(const Shape& s, const int32_t* base, int64_t base_size, int64_t f1_rank, int64_t out_n2) {
  if (s.c < 1 || s.c > 16 * kMaxVectors)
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
  const __mmask16 last = static_cast<__mmask16>((1u << (s.c - 16 * ((s.c + 15) / 16 - 1))) - 1u);
  ParallelFor(pool, (s.p + kChunk - 1) / kChunk, threads, [&](int64_t k) {
    const int64_t p0 = k * kChunk, p1 = std::min(s.p, p0 + kChunk);
#define EMATCH_FORWARD(NV) ForwardPixels<NV>(s, x0, x1, bp, o, p0, p1, last)
    switch ((s.c + 15) / 16) { EMATCH_VECTOR_CASES(EMATCH_FORWARD) }
#undef EMATCH_FORWARD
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
  const __mmask16 last = static_cast<__mmask16>((1u << (s.c - 16 * ((s.c + 15) / 16 - 1))) - 1u);
  const int64_t size = s.r * s.c;
  const int64_t parts = std::max<int64_t>(1, std::min(kParts, (s.p + kChunk - 1) / kChunk));
  std::unique_ptr<float[]> partial(new float[(parts - 1) * size]);
  ParallelFor(pool, parts, threads, [&](int64_t part) {
    float* acc = part == 0 ? o1 : partial.get() + (part - 1) * size;
    std::fill(acc, acc + size, 0.0f);
    const int64_t p0 = part * s.p / parts, p1 = (part + 1) * s.p / parts;
#define EMATCH_BACKWARD(NV) BackwardPixels<NV>(s, gp, x0, x1, bp, o0, acc, p0, p1, last)
    switch ((s.c + 15) / 16) { EMATCH_VECTOR_CASES(EMATCH_BACKWARD) }
#undef EMATCH_BACKWARD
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
