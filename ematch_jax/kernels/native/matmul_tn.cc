// Batched products over a long inner axis, c[b] = a[b]^T bm[b], on x86-64 CPUs (AVX-512 or AVX2, simd.h),
// for XLA's typed FFI:
//
//   c[b, i, j] = sum_k a[b, k, i] * bm[b, k, j]      a (B, K, M), bm (B, K, N), c (B, M, N), row-major
//
// These are the weight gradients of 1x1 convolutions and dense layers (K = N H W pixels, a = x, bm = dy)
// and of Winograd convolutions (b = the 16 tile positions, K = tiles, a = the input's transform, bm = the
// output gradient's). Built and loaded by ematch_jax/kernels/native/__init__.py; called from
// ematch_jax/kernels/weight_grad.py (matmul_tn), which says why.
//
// Work (BLIS's order): K is cut into at most kParts fixed parts (of at least kPartRows rows); a part walks
// its K in blocks of kc rows (as many as keep the block of a in half this CPU's L2, 64 to 512). Per block
// the rows of a are packed into micro-panels of 6 columns, (kc, 6) each, and those of bm into panels of
// kPanel columns, (kc, kPanel) each (tiles.h's tile shape: AVX-512 6 x 64, AVX2 6 x 16), zero-padded;
// then each panel of bm (in L1) meets every micro-panel of a (in L2) in one register tile, and the tile's
// sums are added to the part's c (its rows prefetched while the tile computes). Tasks are (batch, part,
// group of bm panels); the groups only split the work.
//
// Determinism: each c element is, per part, the sum of its blocks in order (each block one fixed chain
// of fused multiply-adds from zero), and the parts are added in order at the end. The parts and blocks
// depend on the shapes (and the L2 size), not on the thread count: the same bits on any number of threads.
#include <algorithm>
#include <cstdint>
#include <memory>

#include "parallel.h"
#include "simd.h"
#include "tiles.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using namespace ematch_native;  // NOLINT: ParallelFor, the vectors and the tile shape

namespace {

constexpr int64_t kParts = 4;         // K in at most this many parts (each its own partial sum)
constexpr int64_t kPartRows = 1024;   // and at least this many rows of K a part
constexpr int64_t kMinBlock = 64, kMaxBlock = 512;  // rows of K per packed block

struct Shape {
  int64_t batch, k, m, n;
};

// Rows of K per block: the packed block of a, (kc, M), in half the L2 (at least kMinBlock rows, so that
// the tiles' sums are added to c rarely).
inline int64_t BlockRows(int64_t m) {
  const int64_t l2 = L2Bytes(int64_t{512} << 10);
  return std::clamp<int64_t>(l2 / 2 / (4 * std::max<int64_t>(m, 1)) / 16 * 16, kMinBlock, kMaxBlock);
}

inline int64_t Parts(int64_t k) { return std::clamp<int64_t>(k / kPartRows, 1, kParts); }

// c[r * ldc + :kLanes NV] (+)= sum_k ap[k * kTileRows + r] * bp[k * kPanel + :kLanes NV] for R rows: ap one
// packed micro-panel of a, bp one packed panel of bm. `first`: store, else add to c.
template <int R, int NV>
void Tile(const float* __restrict ap, const float* __restrict bp, int64_t kc, float* c, int64_t ldc, Tail last,
          bool first) {
  // c's rows are far apart (and, for wide outputs, out of cache): fetch them while the tile computes
  if (!first) {
    EMATCH_UNROLL for (int r = 0; r < R; ++r) {
      _mm_prefetch(reinterpret_cast<const char*>(c + r * ldc), _MM_HINT_T0);
      _mm_prefetch(reinterpret_cast<const char*>(c + r * ldc + kLanes * NV - 1), _MM_HINT_T0);
    }
  }
  Vec acc[R][NV];
  EMATCH_UNROLL for (int r = 0; r < R; ++r)
    EMATCH_UNROLL for (int v = 0; v < NV; ++v) acc[r][v] = Zero();
  for (int64_t k = 0; k < kc; ++k) {
    Vec b[NV];
    EMATCH_UNROLL for (int v = 0; v < NV; ++v) b[v] = Load(bp + k * kPanel + kLanes * v);
    EMATCH_UNROLL for (int r = 0; r < R; ++r) {
      const Vec a = Set1(ap[k * kTileRows + r]);
      EMATCH_UNROLL for (int v = 0; v < NV; ++v) acc[r][v] = Fma(a, b[v], acc[r][v]);
    }
  }
  EMATCH_UNROLL for (int r = 0; r < R; ++r) {
    float* row = c + r * ldc;
    EMATCH_UNROLL for (int v = 0; v < NV - 1; ++v)
      Store(row + kLanes * v, first ? acc[r][v] : Add(Load(row + kLanes * v), acc[r][v]));
    float* tail = row + kLanes * (NV - 1);
    StoreTail(last, tail, first ? acc[r][NV - 1] : Add(LoadTail(last, tail), acc[r][NV - 1]));
  }
}

// Tile for run-time rows (1..kTileRows) and width (1..kPanel columns).
template <int R, int NV = kTileVecs>
void TileAny(const float* ap, const float* bp, int64_t kc, float* c, int64_t ldc, int64_t rows, int64_t width,
             bool first) {
  if constexpr (R > 1) {
    if (rows < R) return TileAny<R - 1, NV>(ap, bp, kc, c, ldc, rows, width, first);
  }
  if constexpr (NV > 1) {
    if (VectorsOf(width) < NV) return TileAny<R, NV - 1>(ap, bp, kc, c, ldc, rows, width, first);
  }
  Tile<R, NV>(ap, bp, kc, c, ldc, LastTail(width), first);
}

// Rows [k0, k0 + kc) of a (K, M) -> micro-panels of kTileRows columns, (ceil(M / 6), kc, 6), zero-padded.
void PackA(const float* a, int64_t m, int64_t k0, int64_t kc, float* dst) {
  for (int64_t i0 = 0; i0 < m; i0 += kTileRows, dst += kc * kTileRows) {
    const int64_t w = std::min<int64_t>(kTileRows, m - i0);
    for (int64_t k = 0; k < kc; ++k) {
      const float* src = a + (k0 + k) * m + i0;
      float* d = dst + k * kTileRows;
      for (int64_t r = 0; r < w; ++r) d[r] = src[r];
      for (int64_t r = w; r < kTileRows; ++r) d[r] = 0.0f;
    }
  }
}

// Rows [k0, k0 + kc) and panels [p0, p1) of bm (K, N) -> (p1 - p0, kc, kPanel), zero-padded.
void PackB(const float* b, int64_t n, int64_t k0, int64_t kc, int64_t p0, int64_t p1, float* dst) {
  for (int64_t p = p0; p < p1; ++p, dst += kc * kPanel) {
    const int64_t j0 = p * kPanel, w = std::min<int64_t>(kPanel, n - j0);
    for (int64_t k = 0; k < kc; ++k) {
      const float* src = b + (k0 + k) * n + j0;
      float* d = dst + k * kPanel;
      std::copy(src, src + w, d);
      std::fill(d + w, d + kPanel, 0.0f);
    }
  }
}

// Rows [k_lo, k_hi) of one batch entry, panels [p0, p1) of its output: into c (M, N) (stored at the first
// block, then added).
void PartRange(const Shape& s, const float* a, const float* b, float* c, int64_t k_lo, int64_t k_hi, int64_t p0,
               int64_t p1) {
  const int64_t kc_max = BlockRows(s.m), tiles_m = (s.m + kTileRows - 1) / kTileRows;
  float* pa = Scratch(10, tiles_m * kTileRows * kc_max);
  float* pb = Scratch(11, (p1 - p0) * kPanel * kc_max);
  for (int64_t k0 = k_lo; k0 < k_hi; k0 += kc_max) {
    const int64_t kc = std::min(kc_max, k_hi - k0);
    const bool first = k0 == k_lo;
    PackA(a, s.m, k0, kc, pa);
    PackB(b, s.n, k0, kc, p0, p1, pb);
    for (int64_t p = p0; p < p1; ++p) {
      const int64_t j0 = p * kPanel, width = std::min<int64_t>(kPanel, s.n - j0);
      const float* bp = pb + (p - p0) * kc * kPanel;
      for (int64_t t = 0; t < tiles_m; ++t) {
        const int64_t i0 = t * kTileRows;
        TileAny<kTileRows>(pa + t * kc * kTileRows, bp, kc, c + i0 * s.n + j0, s.n,
                           std::min<int64_t>(kTileRows, s.m - i0), width, first);
      }
    }
  }
}

ffi::Error MatmulTn(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> a, ffi::Buffer<ffi::F32> b,
                    ffi::ResultBuffer<ffi::F32> c, int64_t threads) {
  const auto da = a.dimensions(), db = b.dimensions(), dc = c->dimensions();
  if (da.size() != 3 || db.size() != 3 || dc.size() != 3)
    return ffi::Error::InvalidArgument("matmul_tn: a, b and c must be rank 3: (B, K, M), (B, K, N), (B, M, N)");
  const Shape s{da[0], da[1], da[2], db[2]};
  if (db[0] != s.batch || db[1] != s.k || dc[0] != s.batch || dc[1] != s.m || dc[2] != s.n)
    return ffi::Error::InvalidArgument("matmul_tn: shapes a (B, K, M), b (B, K, N), c (B, M, N) do not agree");
  float* out = c->typed_data();
  const int64_t mn = s.m * s.n;
  if (s.batch == 0 || mn == 0) return ffi::Error::Success();
  if (s.k == 0) {
    std::fill(out, out + s.batch * mn, 0.0f);
    return ffi::Error::Success();
  }
  const int64_t parts = Parts(s.k), panels = Panels(s.n);
  // enough tasks for the threads: groups of panels where batch and parts give too few
  const int64_t workers = std::max<int64_t>(1, std::min<int64_t>(threads, pool.num_threads()));
  const int64_t groups = std::min(panels, std::max<int64_t>(1, (2 * workers + s.batch * parts - 1) / (s.batch * parts)));
  std::unique_ptr<float[]> partial(parts > 1 ? new float[s.batch * (parts - 1) * mn] : nullptr);
  const float* ap = a.typed_data();
  const float* bp = b.typed_data();
  ParallelFor(pool, s.batch * parts * groups, threads, [&](int64_t t) {
    const int64_t g = t % groups, part = t / groups % parts, e = t / groups / parts;
    float* dst = part == 0 ? out + e * mn : partial.get() + (e * (parts - 1) + part - 1) * mn;
    PartRange(s, ap + e * s.k * s.m, bp + e * s.k * s.n, dst, part * s.k / parts, (part + 1) * s.k / parts,
              g * panels / groups, (g + 1) * panels / groups);
  });
  if (parts > 1) {
    // c += the other parts, in part order; rows of c in tasks
    const int64_t rows = s.batch * s.m, chunk = std::max<int64_t>(1, 4096 / std::max<int64_t>(s.n, 1));
    ParallelFor(pool, (rows + chunk - 1) / chunk, threads, [&](int64_t t) {
      for (int64_t r = t * chunk; r < std::min(rows, (t + 1) * chunk); ++r) {
        const int64_t e = r / s.m, i = r % s.m;
        float* row = out + e * mn + i * s.n;
        for (int64_t part = 1; part < parts; ++part) {
          const float* src = partial.get() + (e * (parts - 1) + part - 1) * mn + i * s.n;
          for (int64_t j = 0; j < s.n; j += kLanes) {
            const Tail k = TailOf(s.n - j);
            StoreTail(k, row + j, Add(LoadTail(k, row + j), LoadTail(k, src + j)));
          }
        }
      }
    });
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmatchMatmulTnF32, MatmulTn,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("threads"));
