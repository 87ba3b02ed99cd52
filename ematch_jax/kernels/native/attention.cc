// Single-head softmax attention over independent groups on x86-64 CPUs (AVX-512 or AVX2, simd.h), for XLA's
// typed FFI:
//
//   out[qi[g, i], :] = sum_j softmax_j(scale * q[qi[g, i], :] . k[ki[g, j], :] + mask[g % W, i, j]) v[ki[g, j], :]
//
// q and out (Nq, C), k and v (Nk, C): feature rows; qi (G, L) and ki (G, M): the rows of group g's queries
// and keys (for windows, the pixels of each window of the NHWC maps, rolled or not: no copies in window
// order); every row of out must be some (g, i) exactly once. mask (W, L, M) when `masked` (Swin's shifted
// windows; W windows per image, groups image-major). Built and loaded by ematch_jax/kernels/native/__init__.py; called
// from ematch_jax/model/attention.py, which says why.
//
// The forward handler also returns lse (Nq,), each query's log-sum-exp of its masked, scaled scores; the
// backward handler takes q, k, v, out, lse and dout and returns dq, dk, dv (flash-attention style: the
// probabilities are recomputed block by block from lse, never stored). It needs ki to list every key row
// exactly once (windows; images), so that each key's gradient comes from one group.
//
// Forward work: tasks of (group, block of kRows queries), claimed by the calling thread and up to
// (threads - 1) tasks on XLA's thread pool; a small group (a window: at most kGroupScores scores) is one
// task. Keys are first transposed into panels of kPanel keys, (C, kPanel) each (64; AVX2 16), so that a
// score tile streams one contiguous panel (a small group's into its task's own buffer, which stays in L2).
// A task computes its (kRows, M) score block (in L2) in tiles of 6 queries x kPanel keys (tiles.h; key
// blocks of kKeys reused across the query tiles), takes each row's max, exponent and sum, then accumulates
// P v in tiles of 6 queries x kPanel channels over the same key blocks and divides by the sums.
//
// Backward work, per block of kRows queries: S = q k^T again (k packed as above), P = exp(S + mask - lse),
// dP = dout v^T (v packed likewise), dS = scale P (dP - rowsum(dout * out)); dq = dS k for the block, and
// P^T dout, dS^T q added to the group's (M, C) dv, dk accumulators (5 products, no score matrix in
// memory). A small group is one task; a larger group's blocks are split into kParts fixed parts, each
// with its own accumulators, which are added in part order at the end.
//
// Every output is one fixed sequence of float32 operations: the same bits on any number of threads.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <memory>
#include <vector>

#include "parallel.h"
#include "simd.h"
#include "tiles.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using namespace ematch_native;  // NOLINT: ParallelFor and the tiles

namespace {

constexpr int64_t kRows = 48;  // queries per task
constexpr int64_t kGroupScores = 128 * 1024;  // groups with at most this many scores run as one task
constexpr int64_t kParts = 8;  // backward of a larger group: its query blocks in this many fixed parts

// exp(x) for x <= 0 (scores minus their row maximum), to about 1 ulp: 2^n * p(r), r = x - n ln2 in
// [-ln2/2, ln2/2], p the degree-6 Taylor polynomial; below -87.3 the result flushes towards 0.
inline Vec ExpNonPositive(Vec x) {
  x = Max(x, Set1(-87.3f));
  const Vec n = RoundNearest(Mul(x, Set1(1.44269504088896341f)));
  Vec r = Fnma(n, Set1(0.693359375f), x);
  r = Fnma(n, Set1(-2.12194440e-4f), r);
  Vec p = Set1(1.0f / 720);
  p = Fma(p, r, Set1(1.0f / 120));
  p = Fma(p, r, Set1(1.0f / 24));
  p = Fma(p, r, Set1(1.0f / 6));
  p = Fma(p, r, Set1(0.5f));
  p = Fma(p, r, Set1(1.0f));
  p = Fma(p, r, Set1(1.0f));
  return Ldexp(p, n);
}

struct Problem {
  int64_t g, l, m, c, w;
  float scale;
  bool masked;
  const float *q, *k, *v;
  const int32_t *qi, *ki;
  const float* mask;
  Rows Q(const float* x, int64_t g_) const { return Rows{x, qi + g_ * l, c}; }  // group g_'s query rows of x
  Rows K(const float* x, int64_t g_) const { return Rows{x, ki + g_ * m, c}; }  // its key rows of x
  float* KeyRow(float* x, int64_t g_, int64_t j) const { return x + static_cast<int64_t>(ki[g_ * m + j]) * c; }
  int64_t PackedFloats() const { return Panels(m) * c * kPanel; }
  // row (M scores of query i of group g_) += its mask row
  void AddMask(int64_t g_, int64_t i, float* row) const {
    const float* mr = mask + ((g_ % w) * l + i) * m;
    for (int64_t j = 0; j < m; j += kLanes) {
      const Tail k = TailOf(m - j);
      StoreTail(k, row + j, Add(LoadTail(k, row + j), LoadTail(k, mr + j)));
    }
  }
};

inline bool Same(ffi::Span<const int64_t> a, ffi::Span<const int64_t> b) {
  return a.size() == b.size() && std::equal(a.begin(), a.end(), b.begin());
}

// dst[:c] = src[:c] * f
inline void ScaledCopy(const float* src, float f, int64_t c, float* dst) {
  const Vec fv = Set1(f);
  for (int64_t j = 0; j < c; j += kLanes) {
    const Tail k = TailOf(c - j);
    StoreTail(k, dst + j, Mul(LoadTail(k, src + j), fv));
  }
}

// Forward, queries [i0, i1) of group g (at most kRows), with its packed keys kt; s: a (kRows, M) scratch
// block. Writes the queries' rows of out and lse (log-sum-exp of each row's masked, scaled scores).
void Block(const Problem& p, const float* kt, int64_t g, int64_t i0, int64_t i1, float* s, float* out, float* lse) {
  const int64_t rows = i1 - i0, m = p.m;
  const Rows qr = p.Q(p.q, g);
  Scores(qr, i0, rows, kt, m, p.scale, s);
  float inv[kRows];
  for (int64_t r = 0; r < rows; ++r) {
    float* row = s + r * m;
    if (p.masked) p.AddMask(g, i0 + r, row);
    Vec mx = Set1(-INFINITY);
    for (int64_t j = 0; j < m; j += kLanes) {
      const Tail k = TailOf(m - j);
      mx = Select(k, Max(mx, LoadTail(k, row + j)), mx);
    }
    const float top = ReduceMax(mx);
    const Vec mv = Set1(top);
    Vec sum = Zero();
    for (int64_t j = 0; j < m; j += kLanes) {
      const Tail k = TailOf(m - j);
      const Vec e = ExpNonPositive(Sub(LoadTail(k, row + j), mv));
      StoreTail(k, row + j, e);
      sum = Select(k, Add(sum, e), sum);
    }
    const float total = ReduceAdd(sum);
    inv[r] = 1.0f / total;
    lse[qr.rows[i0 + r]] = top + std::log(total);
  }
  float* og = Scratch(2, kRows * p.c);  // the block's output rows, scattered to out at the end
  Weighted(s, m, 1, rows, m, p.K(p.v, g), og, false);
  for (int64_t r = 0; r < rows; ++r) ScaledCopy(og + r * p.c, inv[r], p.c, out + static_cast<int64_t>(qr.rows[i0 + r]) * p.c);
}

// Shapes and row tables of a call; `keys_once`: ki must also list every key row exactly once (the backward
// pass writes each key's gradient from one group).
ffi::Error Check(const Problem& p, ffi::Span<const int64_t> dq, ffi::Span<const int64_t> dk, ffi::Span<const int64_t> dv,
                 ffi::Span<const int64_t> dqi, ffi::Span<const int64_t> dki, ffi::Span<const int64_t> dm, bool keys_once) {
  if (dq.size() != 2 || dk.size() != 2 || dv.size() != 2 || dqi.size() != 2 || dki.size() != 2 || dm.size() != 3)
    return ffi::Error::InvalidArgument("attention: q, k, v must be rank 2, qi, ki rank 2, mask rank 3");
  const int64_t nq = dq[0], nk = dk[0];
  if (dki[0] != p.g || dk[1] != p.c || dv[0] != nk || dv[1] != p.c || p.g * p.l != nq || p.m < 1 ||
      (p.masked && (p.w < 1 || p.g % p.w != 0 || dm[1] != p.l || dm[2] != p.m)))
    return ffi::Error::InvalidArgument(
        "attention: shapes q, out (Nq, C), k, v (Nk, C), qi (G, L) with G L = Nq, ki (G, M), mask (W, L, M) do "
        "not agree");
  std::vector<bool> seen(std::max(nq, nk), false);
  for (int64_t t = 0; t < nq; ++t) {  // every output row written exactly once
    const int32_t r = p.qi[t];
    if (r < 0 || r >= nq || seen[r]) return ffi::Error::InvalidArgument("attention: qi must list every query row exactly once");
    seen[r] = true;
  }
  if (keys_once) {
    if (p.g * p.m != nk) return ffi::Error::InvalidArgument("attention backward: ki must list every key row exactly once");
    std::fill(seen.begin(), seen.end(), false);
  }
  for (int64_t t = 0; t < p.g * p.m; ++t) {
    const int32_t r = p.ki[t];
    if (r < 0 || r >= nk) return ffi::Error::InvalidArgument("attention: a key row is outside k");
    if (keys_once) {
      if (seen[r]) return ffi::Error::InvalidArgument("attention backward: ki must list every key row exactly once");
      seen[r] = true;
    }
  }
  return ffi::Error::Success();
}

ffi::Error Attention(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                     ffi::Buffer<ffi::S32> qi, ffi::Buffer<ffi::S32> ki, ffi::Buffer<ffi::F32> mask,
                     ffi::ResultBuffer<ffi::F32> out, ffi::ResultBuffer<ffi::F32> lse, float scale, bool masked,
                     int64_t threads) {
  const auto dq = q.dimensions(), dqi = qi.dimensions(), dki = ki.dimensions(), dm = mask.dimensions();
  if (dqi.size() != 2 || dki.size() != 2 || dm.size() != 3 || dq.size() != 2)
    return ffi::Error::InvalidArgument("attention: q, k, v must be rank 2, qi, ki rank 2, mask rank 3");
  const Problem p{dqi[0], dqi[1], dki[1], dq[1], dm[0], scale, masked, q.typed_data(), k.typed_data(), v.typed_data(),
                  qi.typed_data(), ki.typed_data(), mask.typed_data()};
  if (ffi::Error e = Check(p, dq, k.dimensions(), v.dimensions(), dqi, dki, dm, false); e.failure()) return e;
  if (!Same(out->dimensions(), dq) || lse->element_count() != dq[0])
    return ffi::Error::InvalidArgument("attention: out must be (Nq, C) and lse (Nq,)");
  if (p.g == 0 || p.l == 0 || p.c == 0) return ffi::Error::Success();
  float *o = out->typed_data(), *ls = lse->typed_data();
  const int64_t packed = p.PackedFloats();
  if (p.l * p.m <= kGroupScores) {
    // Small groups (windows): one task per group, its packed keys and scores in the task's own buffers.
    ParallelFor(pool, p.g, threads, [&](int64_t g) {
      float* kt = Scratch(0, packed);
      float* s = Scratch(1, kRows * p.m);
      Pack(p.K(p.k, g), p.m, kt);
      for (int64_t i0 = 0; i0 < p.l; i0 += kRows) Block(p, kt, g, i0, std::min(p.l, i0 + kRows), s, o, ls);
    });
    return ffi::Error::Success();
  }
  // Large groups (global attention): every group's keys packed once, then tasks of kRows queries.
  std::unique_ptr<float[]> kt(new float[p.g * packed]);
  ParallelFor(pool, p.g, threads, [&](int64_t g) { Pack(p.K(p.k, g), p.m, kt.get() + g * packed); });
  const int64_t blocks = (p.l + kRows - 1) / kRows;
  ParallelFor(pool, p.g * blocks, threads, [&](int64_t t) {
    const int64_t g = t / blocks, i0 = (t % blocks) * kRows;
    Block(p, kt.get() + g * packed, g, i0, std::min(p.l, i0 + kRows), Scratch(1, kRows * p.m), o, ls);
  });
  return ffi::Error::Success();
}

// The backward pass's buffers beyond Problem.
struct Grads {
  const float *o, *lse, *dout;
  float *dq, *dk, *dv;
};

// Backward, queries [i0, i1) of group g with its packed keys kt and values vt: recomputes P = exp(S - lse),
// dS = scale P (dO v^T - rowsum(dO o)); writes dq = dS k of these queries and adds P^T dO, dS^T q to the
// group's (M, C) accumulators dv_acc, dk_acc. s, t: (kRows, M) scratch; og: (kRows, C).
void BwdBlock(const Problem& p, const Grads& gr, const float* kt, const float* vt, int64_t g, int64_t i0, int64_t i1,
              float* s, float* t, float* og, float* dk_acc, float* dv_acc) {
  const int64_t rows = i1 - i0, m = p.m, c = p.c;
  const Rows qr = p.Q(p.q, g), dor = p.Q(gr.dout, g), orow = p.Q(gr.o, g);
  Scores(qr, i0, rows, kt, m, p.scale, s);
  Scores(dor, i0, rows, vt, m, 1.0f, t);
  const Vec sc = Set1(p.scale);
  for (int64_t r = 0; r < rows; ++r) {
    float* pr = s + r * m;
    float* dp = t + r * m;
    if (p.masked) p.AddMask(g, i0 + r, pr);
    const Vec top = Set1(gr.lse[qr.rows[i0 + r]]);
    Vec dot = Zero();
    for (int64_t j = 0; j < c; j += kLanes) {
      const Tail k = TailOf(c - j);
      dot = Fma(LoadTail(k, dor[i0 + r] + j), LoadTail(k, orow[i0 + r] + j), dot);
    }
    const Vec d = Set1(ReduceAdd(dot));
    for (int64_t j = 0; j < m; j += kLanes) {
      const Tail k = TailOf(m - j);
      const Vec e = ExpNonPositive(Sub(LoadTail(k, pr + j), top));
      StoreTail(k, pr + j, e);
      StoreTail(k, dp + j, Mul(Mul(e, sc), Sub(LoadTail(k, dp + j), d)));
    }
  }
  Weighted(t, m, 1, rows, m, p.K(p.k, g), og, false);
  for (int64_t r = 0; r < rows; ++r) std::copy(og + r * c, og + (r + 1) * c, gr.dq + static_cast<int64_t>(qr.rows[i0 + r]) * c);
  Weighted(s, 1, m, m, rows, dor.From(i0), dv_acc, true);
  Weighted(t, 1, m, m, rows, qr.From(i0), dk_acc, true);
}

ffi::Error AttentionBwd(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                        ffi::Buffer<ffi::S32> qi, ffi::Buffer<ffi::S32> ki, ffi::Buffer<ffi::F32> mask,
                        ffi::Buffer<ffi::F32> out, ffi::Buffer<ffi::F32> lse, ffi::Buffer<ffi::F32> dout,
                        ffi::ResultBuffer<ffi::F32> dq, ffi::ResultBuffer<ffi::F32> dk, ffi::ResultBuffer<ffi::F32> dv,
                        float scale, bool masked, int64_t threads) {
  const auto dqs = q.dimensions(), dqi = qi.dimensions(), dki = ki.dimensions(), dm = mask.dimensions();
  if (dqi.size() != 2 || dki.size() != 2 || dm.size() != 3 || dqs.size() != 2)
    return ffi::Error::InvalidArgument("attention backward: q, k, v must be rank 2, qi, ki rank 2, mask rank 3");
  const Problem p{dqi[0], dqi[1], dki[1], dqs[1], dm[0], scale, masked, q.typed_data(), k.typed_data(), v.typed_data(),
                  qi.typed_data(), ki.typed_data(), mask.typed_data()};
  if (ffi::Error e = Check(p, dqs, k.dimensions(), v.dimensions(), dqi, dki, dm, true); e.failure()) return e;
  if (!Same(out.dimensions(), dqs) || !Same(dout.dimensions(), dqs) || lse.element_count() != dqs[0] ||
      !Same(dq->dimensions(), dqs) || !Same(dk->dimensions(), k.dimensions()) || !Same(dv->dimensions(), v.dimensions()))
    return ffi::Error::InvalidArgument("attention backward: out, dout, dq must be (Nq, C), lse (Nq,), dk, dv (Nk, C)");
  if (p.g == 0 || p.l == 0 || p.c == 0) {
    std::fill(dk->typed_data(), dk->typed_data() + dk->element_count(), 0.0f);
    std::fill(dv->typed_data(), dv->typed_data() + dv->element_count(), 0.0f);
    return ffi::Error::Success();
  }
  const Grads gr{out.typed_data(), lse.typed_data(), dout.typed_data(), dq->typed_data(), dk->typed_data(), dv->typed_data()};
  const int64_t packed = p.PackedFloats(), mc = p.m * p.c, blocks = (p.l + kRows - 1) / kRows;
  const bool small = p.l * p.m <= kGroupScores;
  // A small group is one task. A larger group's query blocks go to kParts fixed parts (whatever the thread
  // count), each with its own dk, dv accumulators, added in part order at the end: the same bits every time.
  const int64_t parts = small ? 1 : std::min(kParts, blocks);
  std::unique_ptr<float[]> kvt, acc;
  if (!small) {
    kvt.reset(new float[2 * p.g * packed]);
    ParallelFor(pool, 2 * p.g, threads, [&](int64_t t) {
      const int64_t g = t / 2;
      Pack(p.K(t % 2 ? p.v : p.k, g), p.m, kvt.get() + t * packed);
    });
    acc.reset(new float[p.g * parts * 2 * mc]);
  }
  ParallelFor(pool, p.g * parts, threads, [&](int64_t t) {
    const int64_t g = t / parts, part = t % parts;
    const float *kt, *vt;
    if (small) {
      float* ktw = Scratch(0, packed);
      float* vtw = Scratch(1, packed);
      Pack(p.K(p.k, g), p.m, ktw);
      Pack(p.K(p.v, g), p.m, vtw);
      kt = ktw;
      vt = vtw;
    } else {
      kt = kvt.get() + 2 * g * packed;
      vt = kt + packed;
    }
    float* dk_acc = small ? Scratch(5, mc) : acc.get() + t * 2 * mc;
    float* dv_acc = small ? Scratch(6, mc) : dk_acc + mc;
    std::fill(dk_acc, dk_acc + mc, 0.0f);
    std::fill(dv_acc, dv_acc + mc, 0.0f);
    float* s = Scratch(2, kRows * p.m);
    float* tt = Scratch(3, kRows * p.m);
    float* og = Scratch(4, kRows * p.c);
    for (int64_t b = part * blocks / parts; b < (part + 1) * blocks / parts; ++b)
      BwdBlock(p, gr, kt, vt, g, b * kRows, std::min(p.l, (b + 1) * kRows), s, tt, og, dk_acc, dv_acc);
    if (small) {
      for (int64_t j = 0; j < p.m; ++j) {
        std::copy(dk_acc + j * p.c, dk_acc + (j + 1) * p.c, p.KeyRow(gr.dk, g, j));
        std::copy(dv_acc + j * p.c, dv_acc + (j + 1) * p.c, p.KeyRow(gr.dv, g, j));
      }
    }
  });
  if (!small) {
    const int64_t chunks = (p.m + kPanel - 1) / kPanel;
    ParallelFor(pool, p.g * chunks, threads, [&](int64_t t) {
      const int64_t g = t / chunks, j0 = (t % chunks) * kPanel, j1 = std::min(p.m, j0 + kPanel);
      for (int which = 0; which < 2; ++which) {
        for (int64_t j = j0; j < j1; ++j) {
          float* row = p.KeyRow(which ? gr.dv : gr.dk, g, j);
          const float* src = acc.get() + (g * parts * 2 + which) * mc + j * p.c;
          std::copy(src, src + p.c, row);
          for (int64_t part = 1; part < parts; ++part) {
            src += 2 * mc;
            for (int64_t x = 0; x < p.c; x += kLanes) {
              const Tail k = TailOf(p.c - x);
              StoreTail(k, row + x, Add(LoadTail(k, row + x), LoadTail(k, src + x)));
            }
          }
        }
      }
    });
  }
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
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("scale")
                                  .Attr<bool>("masked")
                                  .Attr<int64_t>("threads"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmatchAttentionBwdF32, AttentionBwd,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("scale")
                                  .Attr<bool>("masked")
                                  .Attr<int64_t>("threads"));
