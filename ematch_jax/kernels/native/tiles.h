// The register-tiled float32 products that attention.cc and dense.cc share (x86-64, simd.h's vectors):
//
//   Scores:   s[r, j] = scale * a[r] . panels[:, j]    a's rows through a row table, b packed in kPanel-column panels
//   Weighted: o[r, :] (+)= sum_j w[r, j] b[j, :]       w with any row and column strides, b's rows through a table
//
// in micro-tiles of 6 rows x kPanel columns (AVX-512: 6 x 64, 24 accumulators of the 32 registers; AVX2:
// 6 x 16, 12 of 16) over blocks of kKeys inner or output columns; every output is one fixed sequence of
// float32 operations.
#pragma once

#include <algorithm>
#include <cstdint>
#include <vector>

#include "simd.h"

namespace ematch_native {

constexpr int kTileRows = 6;   // rows per micro-tile (queries; rows of x)
// vectors per micro-tile row (keys, channels, outputs): the accumulators, one row of b and a broadcast
// fit the registers
constexpr int kTileVecs = kRegisters == 32 ? 4 : 2;
constexpr int64_t kPanel = kLanes * kTileVecs;  // columns per packed panel (64; AVX2 16)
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

// s[r * ld + j0 + :kLanes NV] = scale * a[i0 + r] . panels[:, j0 + :kLanes NV] for R rows of a (last
// vector `last`-masked); panels: (ceil(M / kPanel), C, kPanel), j0 a multiple of kPanel.
template <int R, int NV>
void ScoreTile(Rows a, const float* panels, float scale, float* s, int64_t ld, int64_t i0, int64_t j0,
               Tail last) {
  const float* ar[R];
  EMATCH_UNROLL for (int r = 0; r < R; ++r) ar[r] = a[i0 + r];
  Vec acc[R][NV];
  EMATCH_UNROLL for (int r = 0; r < R; ++r)
    EMATCH_UNROLL for (int v = 0; v < NV; ++v) acc[r][v] = Zero();
  const int64_t n = a.c;
  const float* kp = panels + (j0 / kPanel) * n * kPanel;
  for (int64_t c = 0; c < n; ++c) {
    const float* kr = kp + c * kPanel;
    Vec kv[NV];  // the panel is kPanel wide: every load stays inside it
    EMATCH_UNROLL for (int v = 0; v < NV; ++v) kv[v] = Load(kr + kLanes * v);
    EMATCH_UNROLL for (int r = 0; r < R; ++r) {
      const Vec b = Set1(ar[r][c]);
      EMATCH_UNROLL for (int v = 0; v < NV; ++v) acc[r][v] = Fma(b, kv[v], acc[r][v]);
    }
  }
  const Vec sc = Set1(scale);
  EMATCH_UNROLL for (int r = 0; r < R; ++r) {
    float* row = s + r * ld + j0;
    EMATCH_UNROLL for (int v = 0; v < NV - 1; ++v) Store(row + kLanes * v, Mul(acc[r][v], sc));
    StoreTail(last, row + kLanes * (NV - 1), Mul(acc[r][NV - 1], sc));
  }
}

// o[r * ldo + c0 + :kLanes NV] (+)= sum_{j in [j0, j1)} w[r * rs + j * cs] b[j][c0 + :kLanes NV] for R rows.
template <int R, int NV>
void WeightTile(const float* w, int64_t rs, int64_t cs, Rows b, float* o, int64_t ldo, int64_t j0, int64_t j1,
                int64_t c0, Tail last, bool first) {
  Vec acc[R][NV];
  EMATCH_UNROLL for (int r = 0; r < R; ++r)
    EMATCH_UNROLL for (int v = 0; v < NV; ++v)
      acc[r][v] = first ? Zero()
                        : (v < NV - 1 ? Load(o + r * ldo + c0 + kLanes * v)
                                      : LoadTail(last, o + r * ldo + c0 + kLanes * v));
  for (int64_t j = j0; j < j1; ++j) {
    const float* br = b[j] + c0;
    Vec bv[NV];
    EMATCH_UNROLL for (int v = 0; v < NV - 1; ++v) bv[v] = Load(br + kLanes * v);
    bv[NV - 1] = LoadTail(last, br + kLanes * (NV - 1));
    const float* wj = w + j * cs;
    EMATCH_UNROLL for (int r = 0; r < R; ++r) {
      const Vec x = Set1(wj[r * rs]);
      EMATCH_UNROLL for (int v = 0; v < NV; ++v) acc[r][v] = Fma(x, bv[v], acc[r][v]);
    }
  }
  EMATCH_UNROLL for (int r = 0; r < R; ++r) {
    float* row = o + r * ldo + c0;
    EMATCH_UNROLL for (int v = 0; v < NV - 1; ++v) Store(row + kLanes * v, acc[r][v]);
    StoreTail(last, row + kLanes * (NV - 1), acc[r][NV - 1]);
  }
}

// Dispatch on the run-time rows (1..kTileRows) and vectors (1..kTileVecs) of a tile.
template <int R, int NV = kTileVecs>
void ScoreTileAny(Rows a, const float* panels, float scale, float* s, int64_t ld, int64_t i0, int64_t j0,
                  int64_t rows, int64_t width) {
  if constexpr (R > 1) {
    if (rows < R) return ScoreTileAny<R - 1, NV>(a, panels, scale, s, ld, i0, j0, rows, width);
  }
  if constexpr (NV > 1) {
    if (VectorsOf(width) < NV) return ScoreTileAny<R, NV - 1>(a, panels, scale, s, ld, i0, j0, rows, width);
  }
  ScoreTile<R, NV>(a, panels, scale, s, ld, i0, j0, LastTail(width));
}

template <int R, int NV = kTileVecs>
void WeightTileAny(const float* w, int64_t rs, int64_t cs, Rows b, float* o, int64_t ldo, int64_t j0, int64_t j1,
                   int64_t c0, int64_t rows, int64_t width, bool first) {
  if constexpr (R > 1) {
    if (rows < R) return WeightTileAny<R - 1, NV>(w, rs, cs, b, o, ldo, j0, j1, c0, rows, width, first);
  }
  if constexpr (NV > 1) {
    if (VectorsOf(width) < NV) return WeightTileAny<R, NV - 1>(w, rs, cs, b, o, ldo, j0, j1, c0, rows, width, first);
  }
  WeightTile<R, NV>(w, rs, cs, b, o, ldo, j0, j1, c0, LastTail(width), first);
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

// Rows x[0 .. m) -> panels of kPanel rows, (ceil(m / kPanel), C, kPanel), zero-padded.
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

// This thread's scratch buffer `slot` (0 to 11; attention.cc uses 0-6, dense.cc 7-9, matmul_tn.cc 10-11) of at
// least n floats, 64-byte aligned (a kPanel-wide row of a packed panel is then whole cache lines), kept for
// the thread's next calls: no allocation (nor, where glibc would mmap it, page faults) per task.
inline float* Scratch(int slot, int64_t n) {
  constexpr int64_t kAlign = 16;  // floats
  thread_local std::vector<float> buffers[12];
  std::vector<float>& b = buffers[slot];
  if (static_cast<int64_t>(b.size()) < n + kAlign) b.resize(n + kAlign);
  const uintptr_t p = reinterpret_cast<uintptr_t>(b.data());
  return b.data() + ((kAlign * 4 - p % (kAlign * 4)) % (kAlign * 4)) / 4;
}

}  // namespace ematch_native
