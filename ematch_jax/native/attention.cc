// Single-head softmax attention over independent groups on x86-64 CPUs with AVX-512, for XLA's typed FFI:
//
//   out[qi[g, i], :] = sum_j softmax_j(scale * q[qi[g, i], :] . k[ki[g, j], :] + mask[g % W, i, j]) v[ki[g, j], :]
//
// q and out (Nq, C), k and v (Nk, C): feature rows; qi (G, L) and ki (G, M): the rows of group g's queries
// and keys (for windows, the pixels of each window of the NHWC maps, rolled or not: no copies in window
// order); every row of out must be some (g, i) exactly once. mask (W, L, M) when `masked` (Swin's shifted
// windows; W windows per image, groups image-major). Built and loaded by ematch_jax/native/__init__.py; called
// from ematch_jax/model/attention.py, which says why.
//
// Work: tasks of (group, block of kRows queries), claimed by the calling thread and up to (threads - 1)
// tasks on XLA's thread pool; a small group (a window: at most kGroupScores scores) is one task. Keys are
// first transposed into panels of 64 keys, (C, 64) each, so that a score tile streams one contiguous
// panel (a small group's into its task's own buffer, which stays in L2). A task computes its (kRows, M) score block (in L2) in tiles of 6 queries x 64 keys
// (24 AVX-512 accumulators, key blocks of kKeys reused across the query tiles), takes each row's max,
// exponent and sum, then accumulates P v in tiles of 6 queries x 64 channels over the same key blocks
// and divides by the sums. Every output is one fixed sequence of float32 operations: the same bits on
// any number of threads.
#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <memory>
#include <vector>

#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using ematch_native::ParallelFor;

namespace {

constexpr int kTileRows = 6;   // queries per micro-tile
constexpr int kTileVecs = 4;   // 16-float vectors per micro-tile row: 64 keys or channels
constexpr int64_t kRows = 48;  // queries per task
constexpr int64_t kKeys = 256; // keys per block
constexpr int64_t kGroupScores = 128 * 1024;  // groups with at most this many scores run as one task

struct Problem {
  int64_t g, l, m, c, w;
  float scale;
  bool masked;
  const float* q;
  const float* v;
  const int32_t* qi;
  const int32_t* ki;
  const float* mask;
  float* out;
};

inline int64_t Panels(int64_t m) { return (m + 16 * kTileVecs - 1) / (16 * kTileVecs); }

inline __mmask16 Mask(int64_t n) { return n >= 16 ? static_cast<__mmask16>(0xFFFF) : static_cast<__mmask16>((1u << n) - 1u); }

// exp(x) for x <= 0 (scores minus their row maximum), to about 1 ulp: 2^n * p(r), r = x - n ln2 in
// [-ln2/2, ln2/2], p the degree-6 Taylor polynomial; below -87.3 the result flushes towards 0.
inline __m512 ExpNonPositive(__m512 x) {
  x = _mm512_max_ps(x, _mm512_set1_ps(-87.3f));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 p = _mm512_set1_ps(1.0f / 720);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 120));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 24));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 6));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.5f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f));
  return _mm512_scalef_ps(p, n);
}

// s[r, j0 + :16 NV] = scale * q[i0 + r, :] . kt[:, j0 + :16 NV] for R queries (last vector `last`-masked).
template <int R, int NV>
void ScoreTile(const Problem& p, const int32_t* qrows, const float* ktg, float* s, int64_t ld, int64_t i0, int64_t j0,
               __mmask16 last) {
  const float* qr[R];
  for (int r = 0; r < R; ++r) qr[r] = p.q + static_cast<int64_t>(qrows[i0 + r]) * p.c;
  __m512 acc[R][NV];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_setzero_ps();
  for (int64_t c = 0; c < p.c; ++c) {
    const float* kr = ktg + ((j0 / (16 * kTileVecs)) * p.c + c) * (16 * kTileVecs);
    __m512 kv[NV];
    for (int v = 0; v < NV - 1; ++v) kv[v] = _mm512_loadu_ps(kr + 16 * v);
    kv[NV - 1] = _mm512_maskz_loadu_ps(last, kr + 16 * (NV - 1));
    for (int r = 0; r < R; ++r) {
      const __m512 b = _mm512_set1_ps(qr[r][c]);
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(b, kv[v], acc[r][v]);
    }
  }
  const __m512 sc = _mm512_set1_ps(p.scale);
  for (int r = 0; r < R; ++r) {
    float* row = s + r * ld + j0;
    for (int v = 0; v < NV - 1; ++v) _mm512_storeu_ps(row + 16 * v, _mm512_mul_ps(acc[r][v], sc));
    _mm512_mask_storeu_ps(row + 16 * (NV - 1), last, _mm512_mul_ps(acc[r][NV - 1], sc));
  }
}

// o[r, c0 + :16 NV] (+)= sum_{j in [j0, j1)} pr[r, j] v[j, c0 + :16 NV] for R queries.
template <int R, int NV>
void ValueTile(const Problem& p, const float* pr, int64_t ld, const int32_t* krows, float* o, int64_t j0, int64_t j1,
               int64_t c0, __mmask16 last, bool first) {
  __m512 acc[R][NV];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v)
      acc[r][v] = first ? _mm512_setzero_ps()
                        : (v < NV - 1 ? _mm512_loadu_ps(o + r * p.c + c0 + 16 * v)
                                      : _mm512_maskz_loadu_ps(last, o + r * p.c + c0 + 16 * v));
  for (int64_t j = j0; j < j1; ++j) {
    const float* vr = p.v + static_cast<int64_t>(krows[j]) * p.c + c0;
    __m512 vv[NV];
    for (int v = 0; v < NV - 1; ++v) vv[v] = _mm512_loadu_ps(vr + 16 * v);
    vv[NV - 1] = _mm512_maskz_loadu_ps(last, vr + 16 * (NV - 1));
    for (int r = 0; r < R; ++r) {
      const __m512 b = _mm512_set1_ps(pr[r * ld + j]);
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(b, vv[v], acc[r][v]);
    }
  }
  for (int r = 0; r < R; ++r) {
    float* row = o + r * p.c + c0;
    for (int v = 0; v < NV - 1; ++v) _mm512_storeu_ps(row + 16 * v, acc[r][v]);
    _mm512_mask_storeu_ps(row + 16 * (NV - 1), last, acc[r][NV - 1]);
  }
}

// Dispatch on the run-time rows (1..kTileRows) and vectors (1..kTileVecs) of a tile.
template <int R>
void ScoreTileAny(const Problem& p, const int32_t* qrows, const float* ktg, float* s, int64_t ld, int64_t i0,
                  int64_t j0, int64_t rows, int64_t width) {
  if constexpr (R > 1) {
    if (rows < R) return ScoreTileAny<R - 1>(p, qrows, ktg, s, ld, i0, j0, rows, width);
  }
  const __mmask16 last = Mask(width - 16 * ((width + 15) / 16 - 1));
  switch ((width + 15) / 16) {
    case 1: return ScoreTile<R, 1>(p, qrows, ktg, s, ld, i0, j0, last);
    case 2: return ScoreTile<R, 2>(p, qrows, ktg, s, ld, i0, j0, last);
    case 3: return ScoreTile<R, 3>(p, qrows, ktg, s, ld, i0, j0, last);
    default: return ScoreTile<R, 4>(p, qrows, ktg, s, ld, i0, j0, last);
  }
}

template <int R>
void ValueTileAny(const Problem& p, const float* pr, int64_t ld, const int32_t* krows, float* o, int64_t j0,
                  int64_t j1, int64_t c0, int64_t rows, int64_t width, bool first) {
  if constexpr (R > 1) {
    if (rows < R) return ValueTileAny<R - 1>(p, pr, ld, krows, o, j0, j1, c0, rows, width, first);
  }
  const __mmask16 last = Mask(width - 16 * ((width + 15) / 16 - 1));
  switch ((width + 15) / 16) {
    case 1: return ValueTile<R, 1>(p, pr, ld, krows, o, j0, j1, c0, last, first);
    case 2: return ValueTile<R, 2>(p, pr, ld, krows, o, j0, j1, c0, last, first);
    case 3: return ValueTile<R, 3>(p, pr, ld, krows, o, j0, j1, c0, last, first);
    default: return ValueTile<R, 4>(p, pr, ld, krows, o, j0, j1, c0, last, first);
  }
}

// Group g's keys (rows ki[g, :] of k) -> panels of 64 keys, (ceil(M / 64), C, 64), zero-padded.
void PackKeys(const Problem& p, const float* k, int64_t g, float* dst) {
  constexpr int64_t pw = 16 * kTileVecs;
  const int32_t* rows = p.ki + g * p.m;
  for (int64_t j0 = 0; j0 < p.m; j0 += pw, dst += p.c * pw) {
    const int64_t n = std::min(pw, p.m - j0);
    if (n < pw) std::fill(dst, dst + p.c * pw, 0.0f);
    for (int64_t j = 0; j < n; ++j) {
      const float* src = k + static_cast<int64_t>(rows[j0 + j]) * p.c;
      for (int64_t c = 0; c < p.c; ++c) dst[c * pw + j] = src[c];
    }
  }
}

// This thread's scratch buffer `slot` (0, 1 or 2) of at least n floats, kept for the thread's next calls: no
// allocation (nor, where glibc would mmap it, page faults) per task.
float* Scratch(int slot, int64_t n) {
  thread_local std::vector<float> buffers[3];
  std::vector<float>& b = buffers[slot];
  if (static_cast<int64_t>(b.size()) < n) b.resize(n);
  return b.data();
}

// Queries [i0, i1) of group g (at most kRows), with its packed keys ktg; s is a (kRows, M) scratch block.
void Block(const Problem& p, const float* ktg, int64_t g, int64_t i0, int64_t i1, float* s) {
  const int64_t rows = i1 - i0, ld = p.m;
  const int32_t* qrows = p.qi + g * p.l;
  const int32_t* krows = p.ki + g * p.m;
  constexpr int64_t tile_w = 16 * kTileVecs;
  for (int64_t jb = 0; jb < p.m; jb += kKeys) {
    const int64_t je = std::min(p.m, jb + kKeys);
    for (int64_t r0 = 0; r0 < rows; r0 += kTileRows)
      for (int64_t j0 = jb; j0 < je; j0 += tile_w)
        ScoreTileAny<kTileRows>(p, qrows, ktg, s + r0 * ld, ld, i0 + r0, j0, std::min<int64_t>(kTileRows, rows - r0),
                                std::min(tile_w, je - j0));
  }
  float inv[kRows];
  for (int64_t r = 0; r < rows; ++r) {
    float* row = s + r * ld;
    if (p.masked) {
      const float* mr = p.mask + ((g % p.w) * p.l + i0 + r) * p.m;
      for (int64_t j = 0; j < p.m; j += 16) {
        const __mmask16 k = Mask(p.m - j);
        _mm512_mask_storeu_ps(row + j, k, _mm512_add_ps(_mm512_maskz_loadu_ps(k, row + j), _mm512_maskz_loadu_ps(k, mr + j)));
      }
    }
    __m512 mx = _mm512_set1_ps(-INFINITY);
    for (int64_t j = 0; j < p.m; j += 16) {
      const __mmask16 k = Mask(p.m - j);
      mx = _mm512_mask_max_ps(mx, k, mx, _mm512_maskz_loadu_ps(k, row + j));
    }
    const __m512 m = _mm512_set1_ps(_mm512_reduce_max_ps(mx));
    __m512 sum = _mm512_setzero_ps();
    for (int64_t j = 0; j < p.m; j += 16) {
      const __mmask16 k = Mask(p.m - j);
      const __m512 e = ExpNonPositive(_mm512_sub_ps(_mm512_maskz_loadu_ps(k, row + j), m));
      _mm512_mask_storeu_ps(row + j, k, e);
      sum = _mm512_mask_add_ps(sum, k, sum, e);
    }
    inv[r] = 1.0f / _mm512_reduce_add_ps(sum);
  }
  float* og = Scratch(2, kRows * p.c);  // the block's output rows, scattered to out at the end
  for (int64_t jb = 0; jb < p.m; jb += kKeys) {
    const int64_t je = std::min(p.m, jb + kKeys);
    for (int64_t r0 = 0; r0 < rows; r0 += kTileRows)
      for (int64_t c0 = 0; c0 < p.c; c0 += tile_w)
        ValueTileAny<kTileRows>(p, s + r0 * ld, ld, krows, og + r0 * p.c, jb, je, c0,
                                std::min<int64_t>(kTileRows, rows - r0), std::min(tile_w, p.c - c0), jb == 0);
  }
  for (int64_t r = 0; r < rows; ++r) {
    const __m512 f = _mm512_set1_ps(inv[r]);
    const float* row = og + r * p.c;
    float* dst = p.out + static_cast<int64_t>(qrows[i0 + r]) * p.c;
    for (int64_t c = 0; c < p.c; c += 16) {
      const __mmask16 k = Mask(p.c - c);
      _mm512_mask_storeu_ps(dst + c, k, _mm512_mul_ps(_mm512_maskz_loadu_ps(k, row + c), f));
    }
  }
}

ffi::Error Attention(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                     ffi::Buffer<ffi::S32> qi, ffi::Buffer<ffi::S32> ki, ffi::Buffer<ffi::F32> mask,
                     ffi::ResultBuffer<ffi::F32> out, float scale, bool masked, int64_t threads) {
  const auto dq = q.dimensions(), dk = k.dimensions(), dv = v.dimensions(), dqi = qi.dimensions(),
             dki = ki.dimensions(), dm = mask.dimensions(), dout = out->dimensions();
  if (dq.size() != 2 || dk.size() != 2 || dv.size() != 2 || dqi.size() != 2 || dki.size() != 2 || dm.size() != 3 ||
      dout.size() != 2)
    return ffi::Error::InvalidArgument("attention: q, k, v, out must be rank 2, qi, ki rank 2, mask rank 3");
  Problem p{dqi[0], dqi[1], dki[1], dq[1], dm[0], scale, masked, q.typed_data(), v.typed_data(),
            qi.typed_data(), ki.typed_data(), mask.typed_data(), out->typed_data()};
  const int64_t nq = dq[0], nk = dk[0];
  if (dki[0] != p.g || dk[1] != p.c || dv[0] != nk || dv[1] != p.c || dout[0] != nq || dout[1] != p.c ||
      p.g * p.l != nq || p.m < 1 || (masked && (p.w < 1 || p.g % p.w != 0 || dm[1] != p.l || dm[2] != p.m)))
    return ffi::Error::InvalidArgument(
        "attention: shapes q, out (Nq, C), k, v (Nk, C), qi (G, L) with G L = Nq, ki (G, M), mask (W, L, M) do "
        "not agree");
  for (int64_t t = 0; t < p.g * p.m; ++t)
    if (p.ki[t] < 0 || p.ki[t] >= nk) return ffi::Error::InvalidArgument("attention: a key row is outside k");
  {
    std::vector<bool> seen(nq, false);  // every output row written exactly once
    for (int64_t t = 0; t < nq; ++t) {
      const int32_t r = p.qi[t];
      if (r < 0 || r >= nq || seen[r])
        return ffi::Error::InvalidArgument("attention: qi must list every query row exactly once");
      seen[r] = true;
    }
  }
  if (p.g == 0 || p.l == 0 || p.c == 0) return ffi::Error::Success();
  const float* kp = k.typed_data();
  const int64_t packed = Panels(p.m) * p.c * 16 * kTileVecs;  // floats of one group's packed keys
  if (p.l * p.m <= kGroupScores) {
    // Small groups (windows): one task per group, its packed keys and scores in the task's own buffers.
    ParallelFor(pool, p.g, threads, [&](int64_t g) {
      float* kt = Scratch(0, packed);
      float* s = Scratch(1, kRows * p.m);
      PackKeys(p, kp, g, kt);
      for (int64_t i0 = 0; i0 < p.l; i0 += kRows) Block(p, kt, g, i0, std::min(p.l, i0 + kRows), s);
    });
    return ffi::Error::Success();
  }
  // Large groups (global attention): every group's keys packed once, then tasks of kRows queries.
  std::unique_ptr<float[]> kt(new float[p.g * packed]);
  ParallelFor(pool, p.g, threads, [&](int64_t g) { PackKeys(p, kp, g, kt.get() + g * packed); });
  const int64_t blocks = (p.l + kRows - 1) / kRows;
  ParallelFor(pool, p.g * blocks, threads, [&](int64_t t) {
    const int64_t g = t / blocks, i0 = (t % blocks) * kRows;
    Block(p, kt.get() + g * packed, g, i0, std::min(p.l, i0 + kRows), Scratch(1, kRows * p.m));
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmatchAttentionF32, Attention,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("scale")
                                  .Attr<bool>("masked")
                                  .Attr<int64_t>("threads"));
