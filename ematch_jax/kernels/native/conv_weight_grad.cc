// Weight gradient of a 2-D NHWC float32 convolution on x86-64 CPUs (AVX-512 or AVX2, simd.h), for XLA's
// typed FFI.
//
//   dw[i, j, c, o] = sum_{n, ho, wo} x[n, sh*ho + i - ph, sw*wo + j - pw, c] * dy[n, ho, wo, o]
//
// (zero outside x), i.e. what jax.vjp of lax.conv_general_dilated(x, w, (sh, sw), ((ph, ph), (pw, pw)),
// ("NHWC", "HWIO", "NHWC")) gives for w. Built and loaded by ematch_jax/kernels/native/__init__.py; called from
// ematch_jax/kernels/weight_grad.py, which says why (XLA:CPU's own kernel runs narrow weight
// gradients at 20-36 GFLOP/s, on one core).
//
// Work: the output rows of each image are cut into bands of `rows` rows (0: as many, up to 4, as keep
// a band's x rows within about 600 KB). A band's input channels go in blocks whose x rows fill at most
// half this CPU's L2. Per block, x is repacked into tiles of CT channels, (rows, w, CT) each, and per
// tile of kLanes*NV output channels dy's columns into (rows, wo, kLanes*NV): unpacked, a tile read one
// cache line per pixel, at strides of ci and co floats that map every pixel onto the same few L1 sets
// (3x3 384 -> 256 at 72x96 on a Zen 3, 512 KB L2: 117 -> 92 ms; every shape measured 5-28% faster,
// the same bits). Then every tap (i, j) and every tile of CT input x kLanes*NV output channels keeps its
// CT*NV vector accumulators in registers while it walks the band's rows and columns (one load of dy per
// vector, one broadcast of x per input channel, CT*NV fused multiply-adds per output pixel), then adds
// them to the band's partial sum. Each dw element is one tile's sum per band, whatever the loop order.
//
// Determinism: the bands are grouped into at most kParts contiguous parts; each part sums its bands in
// order into its own buffer, and the parts are added in order at the end. Which thread runs a part
// does not change the result, so the same inputs give the same bits on any number of threads.
//
// Threads: the calling thread and up to (threads - 1) tasks on XLA's own CPU thread pool claim parts
// (parallel.h's ParallelFor, which cannot deadlock).
#include <algorithm>
#include <cstdint>
#include <memory>
#include <vector>

#include "parallel.h"
#include "simd.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using namespace ematch_native;  // NOLINT: ParallelFor and the vectors

namespace {

constexpr int64_t kParts = 4;

struct Geometry {
  int64_t n, h, w, ci;   // x
  int64_t ho, wo, co;    // dy
  int64_t kh, kw;        // kernel
  int64_t sh, sw, ph, pw;
};

// acc[c][v] += x[wx(wo), c] * dy[wo, kLanes v : kLanes (v + 1)] over the columns [wlo, whi) of one row pair.
template <int NV, int CT>
inline void RowTile(const float* __restrict xr, const float* __restrict dr, int64_t wlo, int64_t whi,
                    int64_t xstep, int64_t co, Tail last, Vec* __restrict sums) {
  // A local copy: a vector may alias float, so accumulating through `sums` would store every
  // accumulator back to memory at each column (half the speed).
  Vec acc[CT * NV];
#pragma GCC unroll 64
  for (int k = 0; k < CT * NV; ++k) acc[k] = sums[k];
  for (int64_t wo = wlo; wo < whi; ++wo) {
    const float* xp = xr + wo * xstep;
    const float* dp = dr + wo * co;
    Vec d[NV];
    for (int v = 0; v < NV - 1; ++v) d[v] = Load(dp + kLanes * v);
    d[NV - 1] = LoadTail(last, dp + kLanes * (NV - 1));
    for (int c = 0; c < CT; ++c) {
      const Vec b = Set1(xp[c]);
      for (int v = 0; v < NV; ++v) acc[c * NV + v] = Fma(b, d[v], acc[c * NV + v]);
    }
  }
#pragma GCC unroll 64
  for (int k = 0; k < CT * NV; ++k) sums[k] = acc[k];
}

// The x rows [hx0, hx0 + rows) of one image and its input channels [c_lo, c_hi), repacked for a tile
// height ct: channel tile t is a contiguous (rows, w, ct) block (channels past c_hi zero), so that a
// tile's broadcasts walk memory in order and use every byte of the lines they load.
struct PackedX {
  const float* data;
  int64_t hx0, rows, c_lo, c_hi, ct;
};

// x's rows and channels of px, image n, into dst (PackedX's layout); rows outside x are left out.
void PackX(const Geometry& g, const float* x, int64_t n, const PackedX& px, float* dst) {
  const int64_t tiles = (px.c_hi - px.c_lo + px.ct - 1) / px.ct;
  for (int64_t r = 0; r < px.rows; ++r) {
    const int64_t hx = px.hx0 + r;
    if (hx < 0 || hx >= g.h) continue;
    for (int64_t col = 0; col < g.w; ++col) {
      const float* src = x + ((n * g.h + hx) * g.w + col) * g.ci + px.c_lo;
      for (int64_t t = 0; t < tiles; ++t) {
        float* d = dst + ((t * px.rows + r) * g.w + col) * px.ct;
        const int64_t k = std::min(px.ct, px.c_hi - px.c_lo - t * px.ct);
        std::copy(src + t * px.ct, src + t * px.ct + k, d);
        std::fill(d + k, d + px.ct, 0.0f);
      }
    }
  }
}

// One tap and one CT x kLanes*NV tile over the rows [h0, h1) of image n (x packed in px), added into dw.
template <int NV, int CT>
void BandTile(const Geometry& g, const PackedX& px, const float* dy, float* dw, int64_t n, int64_t h0,
              int64_t h1, int64_t i, int64_t j, int64_t c0, int64_t o0, Tail last) {
  Vec acc[CT * NV];
  for (int k = 0; k < CT * NV; ++k) acc[k] = Zero();
  // columns with 0 <= sw * wo + j - pw < w
  const int64_t lead = g.pw - j;
  const int64_t wlo = lead > 0 ? (lead + g.sw - 1) / g.sw : 0;
  const int64_t whi = std::min<int64_t>(g.wo, g.w - 1 + lead >= 0 ? (g.w - 1 + lead) / g.sw + 1 : 0);
  if (wlo < whi) {
    for (int64_t ho = h0; ho < h1; ++ho) {
      const int64_t hx = g.sh * ho + i - g.ph;
      if (hx < 0 || hx >= g.h) continue;
      // the x pixel of output column wo is xr + wo * sw * ct (xr itself may point before the row)
      const int64_t tile = (c0 - px.c_lo) / px.ct;
      const float* xr = px.data + ((tile * px.rows + (hx - px.hx0)) * g.w - lead) * px.ct;
      const float* dr = dy + (ho - h0) * g.wo * kLanes * NV;  // the band's dy columns, packed
      RowTile<NV, CT>(xr, dr, wlo, whi, g.sw * px.ct, kLanes * NV, last, acc);
    }
  }
  float* out = dw + ((i * g.kw + j) * g.ci + c0) * g.co + o0;
  for (int c = 0; c < CT; ++c) {
    float* op = out + c * g.co;
    for (int v = 0; v < NV - 1; ++v) Store(op + kLanes * v, Add(Load(op + kLanes * v), acc[c * NV + v]));
    const int v = NV - 1;
    StoreTail(last, op + kLanes * v, Add(LoadTail(last, op + kLanes * v), acc[c * NV + v]));
  }
}

// BandTile with a run-time tile height ct <= CT (the input channels left over at the end).
template <int NV, int CT>
void BandTileUpTo(const Geometry& g, const PackedX& x, const float* dy, float* dw, int64_t n, int64_t h0,
                  int64_t h1, int64_t i, int64_t j, int64_t c0, int64_t o0, Tail last, int64_t ct) {
  if constexpr (CT > 1) {
    if (ct < CT) return BandTileUpTo<NV, CT - 1>(g, x, dy, dw, n, h0, h1, i, j, c0, o0, last, ct);
  }
  BandTile<NV, CT>(g, x, dy, dw, n, h0, h1, i, j, c0, o0, last);
}

// Tile height for NV output vectors: CT * NV accumulators, plus NV dy vectors and a broadcast, of the
// 32 registers (AVX2: 16; at most 3 vectors there).
template <int NV>
constexpr int TileHeight() {
  if constexpr (kRegisters == 32) return NV == 1 ? 16 : NV == 2 ? 12 : NV == 3 ? 8 : 6;
  return NV == 1 ? 12 : NV == 2 ? 6 : 4;
}
constexpr int kMaxTileVecs = kRegisters == 32 ? 4 : 3;  // vectors of the widest tile
constexpr int kWideTileVecs = 2;  // vectors of the tiles of outputs wider than kMaxTileVecs vectors

template <int NV>
void BandColumns(const Geometry& g, const float* x, const float* dy, float* dw, int64_t n, int64_t h0,
                 int64_t h1, int64_t c_lo, int64_t c_hi, int64_t o0, Tail last, PackedX& px) {
  constexpr int CT = TileHeight<NV>();
  if (px.ct != CT || px.c_lo != c_lo) {  // (re)pack for this tile height
    px = PackedX{nullptr, g.sh * h0 - g.ph, (h1 - h0 - 1) * g.sh + g.kh, c_lo, c_hi, CT};
    thread_local std::vector<float> buffer;
    const int64_t size = (c_hi - c_lo + CT - 1) / CT * CT * px.rows * g.w;
    if (static_cast<int64_t>(buffer.size()) < size) buffer.resize(size);
    PackX(g, x, n, px, buffer.data());
    px.data = buffer.data();
  }
  for (int64_t i = 0; i < g.kh; ++i)
    for (int64_t j = 0; j < g.kw; ++j)
      for (int64_t c0 = c_lo; c0 < c_hi; c0 += CT)
        BandTileUpTo<NV, CT>(g, px, dy, dw, n, h0, h1, i, j, c0, o0, last, std::min<int64_t>(CT, c_hi - c0));
}

// The input channels [c_lo, c_hi) of Band: every output tile, tap and channel tile.
void BandBlock(const Geometry& g, const float* x, const float* dy, float* dw, int64_t n, int64_t h0, int64_t h1,
               int64_t c_lo, int64_t c_hi) {
  PackedX px{nullptr, 0, 0, -1, 0, 0};
  for (int64_t o0 = 0; o0 < g.co;) {
    const int64_t rest = g.co - o0;
    int nv = static_cast<int>(std::min<int64_t>(kMaxTileVecs, VectorsOf(rest)));
    // wide outputs: tiles of 2 vectors (AVX-512: 32 columns of 12 input channels; AVX2: 16 of 6)
    if (nv == kMaxTileVecs && rest > kLanes * kMaxTileVecs) nv = kWideTileVecs;
    const int64_t width = std::min<int64_t>(rest, kLanes * nv);
    const Tail last = LastTail(width);
    // dy's columns [o0, o0 + width) of the band's rows, as (rows, wo, kLanes nv), zero-padded
    thread_local std::vector<float> dy_buffer;
    const int64_t stride = kLanes * nv, pixels = (h1 - h0) * g.wo;
    if (static_cast<int64_t>(dy_buffer.size()) < pixels * stride) dy_buffer.resize(pixels * stride);
    float* packed = dy_buffer.data();
    for (int64_t p = 0; p < pixels; ++p) {
      const float* src = dy + ((n * g.ho + h0) * g.wo + p) * g.co + o0;
      std::copy(src, src + width, packed + p * stride);
      std::fill(packed + p * stride + width, packed + (p + 1) * stride, 0.0f);
    }
    switch (nv) {
      case 1: BandColumns<1>(g, x, packed, dw, n, h0, h1, c_lo, c_hi, o0, last, px); break;
      case 2: BandColumns<2>(g, x, packed, dw, n, h0, h1, c_lo, c_hi, o0, last, px); break;
      case 3: BandColumns<3>(g, x, packed, dw, n, h0, h1, c_lo, c_hi, o0, last, px); break;
      default: BandColumns<kMaxTileVecs>(g, x, packed, dw, n, h0, h1, c_lo, c_hi, o0, last, px); break;
    }
    o0 += width;
  }
}

// Input channel blocks are a multiple of this: of every tile height (16, 12, 8, 6; AVX2 12, 6, 4).
constexpr int64_t kChannelQuantum = 48;

// Every tap and tile of the rows [h0, h1) of image n, added into dw: input channels in blocks whose
// x rows fill at most half the L2 (every output tile then re-reads them from there), and within a
// block every output tile, tap and channel tile. Each dw element comes from one tile whatever the
// order, so the blocks do not change the bits.
void Band(const Geometry& g, const float* x, const float* dy, float* dw, int64_t n, int64_t h0, int64_t h1) {
  const int64_t x_rows = (h1 - h0 - 1) * g.sh + g.kh;
  const int64_t channel_bytes = std::max<int64_t>(x_rows * g.w * 4, 1);
  const int64_t block =
      std::max(kChannelQuantum, L2Bytes(int64_t{1} << 20) / 2 / channel_bytes / kChannelQuantum * kChannelQuantum);
  for (int64_t c_lo = 0; c_lo < g.ci; c_lo += block)
    BandBlock(g, x, dy, dw, n, h0, h1, c_lo, std::min(g.ci, c_lo + block));
}

ffi::Error WeightGrad(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> dy,
                      ffi::ResultBuffer<ffi::F32> dw, int64_t sh, int64_t sw, int64_t ph, int64_t pw,
                      int64_t rows, int64_t threads) {
  const auto xd = x.dimensions(), dd = dy.dimensions(), wd = dw->dimensions();
  if (xd.size() != 4 || dd.size() != 4 || wd.size() != 4)
    return ffi::Error::InvalidArgument("conv_weight_grad: x, dy and dw must be rank 4 (NHWC, NHWC, HWIO)");
  Geometry g{xd[0], xd[1], xd[2], xd[3], dd[1], dd[2], dd[3], wd[0], wd[1], sh, sw, ph, pw};
  if (dd[0] != g.n || wd[2] != g.ci || wd[3] != g.co || sh < 1 || sw < 1 || ph < 0 || pw < 0 ||
      g.ho != (g.h + 2 * ph - g.kh) / sh + 1 || g.wo != (g.w + 2 * pw - g.kw) / sw + 1 || rows < 0)
    return ffi::Error::InvalidArgument("conv_weight_grad: shapes of x, dy and dw do not form a convolution");
  float* out = dw->typed_data();
  const int64_t size = g.kh * g.kw * g.ci * g.co;
  if (g.n == 0 || g.ho == 0 || g.wo == 0) {
    std::fill(out, out + size, 0.0f);
    return ffi::Error::Success();
  }
  if (rows == 0) {
    // A band's x rows (rows * sh + kh - sh of them) in about 600 KB of L2, 1 to 4 rows; for 1x1 kernels
    // its dy rows too (each tile streams both once; 1x1 256 -> 1024 at 2x72x96: 166 -> 250 GFLOP/s).
    // Counting dy for larger kernels measured no better (3x3 384 -> 256 at 72x96: 40 -> 46 ms).
    const int64_t x_row = g.w * g.ci * 4, dy_row = g.kh * g.kw == 1 ? g.wo * g.co * 4 : 0;
    rows = std::clamp<int64_t>((600 * 1024 - (g.kh - g.sh) * x_row) / std::max<int64_t>(g.sh * x_row + dy_row, 1),
                               1, 4);
  }
  const float* xp = x.typed_data();
  const float* dyp = dy.typed_data();
  const int64_t bands_per_image = (g.ho + rows - 1) / rows, bands = g.n * bands_per_image;
  const int64_t parts = std::min(kParts, bands);
  std::unique_ptr<float[]> partial(new float[(parts - 1) * size]);  // the other parts' sums
  ParallelFor(pool, parts, threads, [&](int64_t p) {
    float* acc = p == 0 ? out : partial.get() + (p - 1) * size;
    std::fill(acc, acc + size, 0.0f);
    for (int64_t b = p * bands / parts; b < (p + 1) * bands / parts; ++b) {
      const int64_t n = b / bands_per_image, r = b % bands_per_image;
      Band(g, xp, dyp, acc, n, r * rows, std::min(g.ho, (r + 1) * rows));
    }
  });
  for (int64_t p = 1; p < parts; ++p) {
    const float* src = partial.get() + (p - 1) * size;
    for (int64_t k = 0; k < size; ++k) out[k] += src[k];
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmatchConvWeightGradF32, WeightGrad,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("sh")
                                  .Attr<int64_t>("sw")
                                  .Attr<int64_t>("ph")
                                  .Attr<int64_t>("pw")
                                  .Attr<int64_t>("rows")
                                  .Attr<int64_t>("threads"));
