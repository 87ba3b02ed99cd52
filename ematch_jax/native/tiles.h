// The register-tiled float32 products that attention.cc and dense.cc share (x86-64, AVX-512):
//
//   Scores:   s[r, j] = scale * a[r] . panels[:, j]    a's rows through a row table, b packed in 64-column panels
//   Weighted: o[r, :] (+)= sum_j w[r, j] b[j, :]       w with any row and column strides, b's rows through a table
//
// in micro-tiles of 6 rows x 64 columns (24 AVX-512 accumulators) over blocks of kKeys inner or output
// columns; every output is one fixed sequence of float32 operations.
#pragma once

#include <immintrin.h>

#include <algorithm>
#include <cstdint>
#include <vector>

namespace ematch_native {

// Unroll the fixed-count loops over a tile's rows and vectors early, so that the compiler keeps the
// accumulator arrays in registers (left to itself, GCC 12 keeps them in memory: half the speed).
#define EMATCH_UNROLL _Pragma("GCC unroll 16")

constexpr int kTileRows = 6;   // rows per micro-tile (queries; rows of x)
constexpr int kTileVecs = 4;   // 16-float vectors per micro-tile row: 64 columns (keys, channels, outputs)
constexpr int64_t kPanel = 16 * kTileVecs;  // columns per packed panel
constexpr int64_t kKeys = 256; // columns (Scores) or inner rows (Weighted) per block

// Feature rows through a row table: row i is base + rows[i] * c.
struct Rows {
  const float* base;
  const int32_t* rows;
  int64_t c;
  const float* operator[](int64_t i) const { return base + static_cast<int64_t>(rows[i]) * c; }
  Rows From(int64_t i) const { return Rows{base, rows + i, c}; }
};

inline int64_t Panels(int64_t m) { return (m + kPanel - 1) / kPanel; }

inline __mmask16 Mask(int64_t n) { return n >= 16 ? static_cast<__mmask16>(0xFFFF) : static_cast<__mmask16>((1u << n) - 1u); }

// s[r * ld + j0 + :16 NV] = scale * a[i0 + r] . panels[:, j0 + :16 NV] for R rows of a (last vector
// `last`-masked); panels: (ceil(M / 64), C, 64), j0 a multiple of 64.
template <int R, int NV>
void ScoreTile(Rows a, const float* panels, float scale, float* s, int64_t ld, int64_t i0, int64_t j0,
               __mmask16 last) {
  const float* ar[R];
  EMATCH_UNROLL for (int r = 0; r < R; ++r) ar[r] = a[i0 + r];
  __m512 acc[R][NV];
  EMATCH_UNROLL for (int r = 0; r < R; ++r)
    EMATCH_UNROLL for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_setzero_ps();
  const int64_t n = a.c;
  const float* kp = panels + (j0 / kPanel) * n * kPanel;
  for (int64_t c = 0; c < n; ++c) {
    const float* kr = kp + c * kPanel;
    __m512 kv[NV];
    EMATCH_UNROLL for (int v = 0; v < NV - 1; ++v) kv[v] = _mm512_loadu_ps(kr + 16 * v);
    kv[NV - 1] = _mm512_maskz_loadu_ps(last, kr + 16 * (NV - 1));
    EMATCH_UNROLL for (int r = 0; r < R; ++r) {
      const __m512 b = _mm512_set1_ps(ar[r][c]);
      EMATCH_UNROLL for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(b, kv[v], acc[r][v]);
    }
  }
  const __m512 sc = _mm512_set1_ps(scale);
  EMATCH_UNROLL for (int r = 0; r < R; ++r) {
    float* row = s + r * ld + j0;
    EMATCH_UNROLL for (int v = 0; v < NV - 1; ++v) _mm512_storeu_ps(row + 16 * v, _mm512_mul_ps(acc[r][v], sc));
    _mm512_mask_storeu_ps(row + 16 * (NV - 1), last, _mm512_mul_ps(acc[r][NV - 1], sc));
  }
}

// o[r * ldo + c0 + :16 NV] (+)= sum_{j in [j0, j1)} w[r * rs + j * cs] b[j][c0 + :16 NV] for R rows.
template <int R, int NV>
void WeightTile(const float* w, int64_t rs, int64_t cs, Rows b, float* o, int64_t ldo, int64_t j0, int64_t j1,
                int64_t c0, __mmask16 last, bool first) {
  __m512 acc[R][NV];
  EMATCH_UNROLL for (int r = 0; r < R; ++r)
    EMATCH_UNROLL for (int v = 0; v < NV; ++v)
      acc[r][v] = first ? _mm512_setzero_ps()
                        : (v < NV - 1 ? _mm512_loadu_ps(o + r * ldo + c0 + 16 * v)
                                      : _mm512_maskz_loadu_ps(last, o + r * ldo + c0 + 16 * v));
  for (int64_t j = j0; j < j1; ++j) {
    const float* br = b[j] + c0;
    __m512 bv[NV];
    EMATCH_UNROLL for (int v = 0; v < NV - 1; ++v) bv[v] = _mm512_loadu_ps(br + 16 * v);
    bv[NV - 1] = _mm512_maskz_loadu_ps(last, br + 16 * (NV - 1));
    const float* wj = w + j * cs;
    EMATCH_UNROLL for (int r = 0; r < R; ++r) {
      const __m512 x = _mm512_set1_ps(wj[r * rs]);
      EMATCH_UNROLL for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(x, bv[v], acc[r][v]);
    }
  }
  EMATCH_UNROLL for (int r = 0; r < R; ++r) {
    float* row = o + r * ldo + c0;
    EMATCH_UNROLL for (int v = 0; v < NV - 1; ++v) _mm512_storeu_ps(row + 16 * v, acc[r][v]);
    _mm512_mask_storeu_ps(row + 16 * (NV - 1), last, acc[r][NV - 1]);
  }
}

// Dispatch on the run-time rows (1..kTileRows) and vectors (1..kTileVecs) of a tile.
template <int R>
void ScoreTileAny(Rows a, const float* panels, float scale, float* s, int64_t ld, int64_t i0, int64_t j0,
                  int64_t rows, int64_t width) {
  if constexpr (R > 1) {
    if (rows < R) return ScoreTileAny<R - 1>(a, panels, scale, s, ld, i0, j0, rows, width);
  }
  const __mmask16 last = Mask(width - 16 * ((width + 15) / 16 - 1));
  switch ((width + 15) / 16) {
    case 1: return ScoreTile<R, 1>(a, panels, scale, s, ld, i0, j0, last);
    case 2: return ScoreTile<R, 2>(a, panels, scale, s, ld, i0, j0, last);
    case 3: return ScoreTile<R, 3>(a, panels, scale, s, ld, i0, j0, last);
    default: return ScoreTile<R, 4>(a, panels, scale, s, ld, i0, j0, last);
  }
}

template <int R>
void WeightTileAny(const float* w, int64_t rs, int64_t cs, Rows b, float* o, int64_t ldo, int64_t j0, int64_t j1,
                   int64_t c0, int64_t rows, int64_t width, bool first) {
  if constexpr (R > 1) {
    if (rows < R) return WeightTileAny<R - 1>(w, rs, cs, b, o, ldo, j0, j1, c0, rows, width, first);
  }
  const __mmask16 last = Mask(width - 16 * ((width + 15) / 16 - 1));
  switch ((width + 15) / 16) {
    case 1: return WeightTile<R, 1>(w, rs, cs, b, o, ldo, j0, j1, c0, last, first);
    case 2: return WeightTile<R, 2>(w, rs, cs, b, o, ldo, j0, j1, c0, last, first);
    case 3: return WeightTile<R, 3>(w, rs, cs, b, o, ldo, j0, j1, c0, last, first);
    default: return WeightTile<R, 4>(w, rs, cs, b, o, ldo, j0, j1, c0, last, first);
  }
}

// s[r * m + j] = scale * a[i0 + r] . panels[:, j] for r < rows, j < m: key blocks of kKeys, each
// reused across the rows' tiles.
inline void Scores(Rows a, int64_t i0, int64_t rows, const float* panels, int64_t m, float scale, float* s) {
  for (int64_t jb = 0; jb < m; jb += kKeys) {
    const int64_t je = std::min(m, jb + kKeys);
    for (int64_t r0 = 0; r0 < rows; r0 += kTileRows)
      for (int64_t j0 = jb; j0 < je; j0 += kPanel)
        ScoreTileAny<kTileRows>(a, panels, scale, s + r0 * m, m, i0 + r0, j0, std::min<int64_t>(kTileRows, rows - r0),
                                std::min(kPanel, je - j0));
  }
}

// o[r * c + :] (+)= sum_{j < n} w[r * rs + j * cs] b[j] for r < rows (b's rows of c floats): blocks of
// kKeys inner rows, each reused across the rows' tiles. `accumulate`: add to o, else overwrite.
inline void Weighted(const float* w, int64_t rs, int64_t cs, int64_t rows, int64_t n, Rows b, float* o, bool accumulate) {
  const int64_t c = b.c;
  for (int64_t jb = 0; jb < n; jb += kKeys) {
    const int64_t je = std::min(n, jb + kKeys);
    for (int64_t r0 = 0; r0 < rows; r0 += kTileRows)
      for (int64_t c0 = 0; c0 < c; c0 += kPanel)
        WeightTileAny<kTileRows>(w + r0 * rs, rs, cs, b, o + r0 * c, c, jb, je, c0,
                                 std::min<int64_t>(kTileRows, rows - r0), std::min(kPanel, c - c0),
                                 jb == 0 && !accumulate);
  }
}

// Rows x[0 .. m) -> panels of 64 rows, (ceil(m / 64), C, 64), zero-padded.
inline void Pack(Rows x, int64_t m, float* dst) {
  for (int64_t j0 = 0; j0 < m; j0 += kPanel, dst += x.c * kPanel) {
    const int64_t n = std::min(kPanel, m - j0);
    if (n < kPanel) std::fill(dst, dst + x.c * kPanel, 0.0f);
    for (int64_t j = 0; j < n; ++j) {
      const float* src = x[j0 + j];
      for (int64_t c = 0; c < x.c; ++c) dst[c * kPanel + j] = src[c];
    }
  }
}

// This thread's scratch buffer `slot` (0 to 9; attention.cc uses 0-6, dense.cc 7-9) of at least n floats, kept for the thread's next calls: no
// allocation (nor, where glibc would mmap it, page faults) per task.
inline float* Scratch(int slot, int64_t n) {
  thread_local std::vector<float> buffers[10];
  std::vector<float>& b = buffers[slot];
  if (static_cast<int64_t>(b.size()) < n) b.resize(n);
  return b.data();
}

}  // namespace ematch_native
