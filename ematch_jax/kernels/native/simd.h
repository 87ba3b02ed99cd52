// The float32 vector operations of the native kernels, for one of two x86-64 instruction sets, chosen at
// compile time by the build's flags (ematch_jax/kernels/native/__init__.py picks them for the CPU it runs on):
//
//   AVX-512F      (-mavx512f -mfma): 16 lanes, 32 vector registers, masked loads and stores
//   AVX2 + FMA    (-mavx2 -mfma):     8 lanes, 16 vector registers, tails through vmaskmov
//
// The kernels are written once against Vec, Tail and these functions, with their tile sizes from kLanes
// and kRegisters. A product's every output is the same fixed sequence of fused multiply-adds on both
// (lane width does not change what one lane computes); sums across lanes (row sums of the softmax, the
// local correlation's dots) are reduced in a different tree, so the two builds agree to rounding, each
// one giving the same bits on any number of threads.
#pragma once

#include <immintrin.h>

#include <cstdint>

namespace ematch_native {

#if defined(__AVX512F__)

constexpr int kLanes = 16;
constexpr int kRegisters = 32;
constexpr const char* kInstructionSet = "avx512f";
using Vec = __m512;
using Tail = __mmask16;  // the lanes [0, n) of a vector

inline Tail TailOf(int64_t n) {
  return n >= kLanes ? static_cast<Tail>(0xFFFF) : static_cast<Tail>((1u << (n > 0 ? n : 0)) - 1u);
}
inline Vec Zero() { return _mm512_setzero_ps(); }
inline Vec Set1(float x) { return _mm512_set1_ps(x); }
inline Vec Load(const float* p) { return _mm512_loadu_ps(p); }
inline Vec LoadTail(Tail t, const float* p) { return _mm512_maskz_loadu_ps(t, p); }  // 0 outside t
inline void Store(float* p, Vec v) { _mm512_storeu_ps(p, v); }
inline void StoreTail(Tail t, float* p, Vec v) { _mm512_mask_storeu_ps(p, t, v); }
inline Vec Add(Vec a, Vec b) { return _mm512_add_ps(a, b); }
inline Vec Sub(Vec a, Vec b) { return _mm512_sub_ps(a, b); }
inline Vec Mul(Vec a, Vec b) { return _mm512_mul_ps(a, b); }
inline Vec Max(Vec a, Vec b) { return _mm512_max_ps(a, b); }
inline Vec Fma(Vec a, Vec b, Vec c) { return _mm512_fmadd_ps(a, b, c); }   // a b + c
inline Vec Fnma(Vec a, Vec b, Vec c) { return _mm512_fnmadd_ps(a, b, c); } // c - a b
inline Vec Select(Tail t, Vec a, Vec b) { return _mm512_mask_blend_ps(t, b, a); }  // a in t, b outside
inline float ReduceAdd(Vec v) { return _mm512_reduce_add_ps(v); }
inline float ReduceMax(Vec v) { return _mm512_reduce_max_ps(v); }
inline Vec RoundNearest(Vec x) { return _mm512_roundscale_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC); }
// p 2^n for integer-valued n in [-126, 127]
inline Vec Ldexp(Vec p, Vec n) { return _mm512_scalef_ps(p, n); }

#elif defined(__AVX2__) && defined(__FMA__)

constexpr int kLanes = 8;
constexpr int kRegisters = 16;
constexpr const char* kInstructionSet = "avx2";
using Vec = __m256;
// The lanes [0, n) of a vector: full vectors take plain loads and stores (vmaskmov stores are slow on
// some CPUs), the rest the mask.
struct Tail {
  __m256i mask;
  int n;
};

inline Tail TailOf(int64_t n) {
  const int k = n >= kLanes ? kLanes : (n > 0 ? static_cast<int>(n) : 0);
  return Tail{_mm256_cmpgt_epi32(_mm256_set1_epi32(k), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7)), k};
}
inline Vec Zero() { return _mm256_setzero_ps(); }
inline Vec Set1(float x) { return _mm256_set1_ps(x); }
inline Vec Load(const float* p) { return _mm256_loadu_ps(p); }
inline Vec LoadTail(Tail t, const float* p) { return t.n == kLanes ? _mm256_loadu_ps(p) : _mm256_maskload_ps(p, t.mask); }
inline void Store(float* p, Vec v) { _mm256_storeu_ps(p, v); }
inline void StoreTail(Tail t, float* p, Vec v) {
  if (t.n == kLanes)
    _mm256_storeu_ps(p, v);
  else
    _mm256_maskstore_ps(p, t.mask, v);
}
inline Vec Add(Vec a, Vec b) { return _mm256_add_ps(a, b); }
inline Vec Sub(Vec a, Vec b) { return _mm256_sub_ps(a, b); }
inline Vec Mul(Vec a, Vec b) { return _mm256_mul_ps(a, b); }
inline Vec Max(Vec a, Vec b) { return _mm256_max_ps(a, b); }
inline Vec Fma(Vec a, Vec b, Vec c) { return _mm256_fmadd_ps(a, b, c); }
inline Vec Fnma(Vec a, Vec b, Vec c) { return _mm256_fnmadd_ps(a, b, c); }
inline Vec Select(Tail t, Vec a, Vec b) { return _mm256_blendv_ps(b, a, _mm256_castsi256_ps(t.mask)); }
inline float ReduceAdd(Vec v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}
inline float ReduceMax(Vec v) {
  __m128 s = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_max_ps(s, _mm_movehl_ps(s, s));
  s = _mm_max_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}
inline Vec RoundNearest(Vec x) { return _mm256_round_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC); }
// p 2^n for integer-valued n in [-126, 127]: 2^n built from its exponent bits (exact, so p 2^n is rounded
// once, as scalef rounds it)
inline Vec Ldexp(Vec p, Vec n) {
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(p, _mm256_castsi256_ps(e));
}

#else
#error "ematch_jax/kernels/native needs AVX-512F (-mavx512f -mfma) or AVX2 with FMA (-mavx2 -mfma)"
#endif

// Vectors needed for n floats.
constexpr int64_t VectorsOf(int64_t n) { return (n + kLanes - 1) / kLanes; }

// The lanes of the last of the vectors covering n >= 1 floats.
inline Tail LastTail(int64_t n) { return TailOf(n - kLanes * (VectorsOf(n) - 1)); }

// Unroll the fixed-count loops over a tile's rows and vectors early, so that the compiler keeps the
// accumulator arrays in registers (left to itself, GCC 12 keeps them in memory: half the speed).
#define EMATCH_UNROLL _Pragma("GCC unroll 16")

}  // namespace ematch_native
