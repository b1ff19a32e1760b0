// Shared by the native kernels (recurrence.cc, columns.cc, terms.cc, inference.cc): 16-float vectors, their
// loads and stores, branch-free exp and tanh, and the kernels' worker threads.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <functional>
#include <string>
#include <vector>

#include "xla/ffi/api/ffi.h"

#include <type_traits>

#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif

// Without AVX-512, GCC keeps a 64-byte vector type in memory and moves each
// operation's operands through the stack: on a 2-core AVX2 machine (Zen 3) the kernels
// ran 2–7 times slower than the plain-JAX path (learning 32.6 ms per network-epoch at
// 10 networks, 5.65 ms with pairs, 3.8 ms with their loads, stores and transposes in
// registers as below). There a 16-float vector is a pair of 8-float registers instead
// (Pair below): lane for lane the operations of one AVX-512 register.
#if defined(__AVX2__) && !defined(__AVX512F__)
#define PVRNN_VECTOR_PAIRS 1
// A Pair passed to a function that is not inlined goes through memory.
#define PVRNN_VECTOR_INLINE inline __attribute__((always_inline))
#else
#define PVRNN_VECTOR_PAIRS 0
#define PVRNN_VECTOR_INLINE inline
#endif

namespace pvrnn {

// 16 floats: one AVX-512 register, a Pair of AVX2 registers, or (elsewhere) GCC's
// lowering of a 64-byte vector to what the machine has, so the code stays portable.
constexpr int kLanes = 16;

#if PVRNN_VECTOR_PAIRS
typedef float vf8 __attribute__((vector_size(32)));
typedef int32_t vi8 __attribute__((vector_size(32)));
typedef uint32_t vu8 __attribute__((vector_size(32)));

// Two vectors V used as one of twice the lanes: lanes [0, half) in lo, the rest in hi.
// Its operators apply V's to both halves, and GCC keeps both in registers.
template <class V>
struct Pair {
  using Scalar = std::decay_t<decltype(V{}[0])>;
  static constexpr int kHalf = static_cast<int>(sizeof(V) / sizeof(Scalar));
  using Half = V;
  V lo, hi;
  Scalar operator[](int i) const { return i < kHalf ? lo[i] : hi[i - kHalf]; }
  Scalar& operator[](int i) { return i < kHalf ? lo[i] : hi[i - kHalf]; }
};

#define PVRNN_PAIR_OPERATOR(op)                                                   \
  template <class V>                                                              \
  PVRNN_VECTOR_INLINE auto operator op(Pair<V> a, Pair<V> b) {                    \
    return Pair<decltype(a.lo op b.lo)>{a.lo op b.lo, a.hi op b.hi};              \
  }                                                                               \
  template <class V, class S, std::enable_if_t<std::is_arithmetic_v<S>, int> = 0> \
  PVRNN_VECTOR_INLINE auto operator op(Pair<V> a, S s) {                          \
    return Pair<decltype(a.lo op s)>{a.lo op s, a.hi op s};                       \
  }                                                                               \
  template <class V, class S, std::enable_if_t<std::is_arithmetic_v<S>, int> = 0> \
  PVRNN_VECTOR_INLINE auto operator op(S s, Pair<V> a) {                          \
    return Pair<decltype(s op a.lo)>{s op a.lo, s op a.hi};                       \
  }
#define PVRNN_PAIR_ASSIGNMENT(op)                                \
  template <class V, class T>                                    \
  PVRNN_VECTOR_INLINE Pair<V>& operator op##=(Pair<V>& a, T b) { \
    a = a op b;                                                  \
    return a;                                                    \
  }
PVRNN_PAIR_OPERATOR(+)
PVRNN_PAIR_OPERATOR(-)
PVRNN_PAIR_OPERATOR(*)
PVRNN_PAIR_OPERATOR(/)
PVRNN_PAIR_OPERATOR(&)
PVRNN_PAIR_OPERATOR(|)
PVRNN_PAIR_OPERATOR(^)
PVRNN_PAIR_OPERATOR(<<)
PVRNN_PAIR_OPERATOR(>>)
PVRNN_PAIR_OPERATOR(<)
PVRNN_PAIR_OPERATOR(>)
PVRNN_PAIR_OPERATOR(<=)
PVRNN_PAIR_OPERATOR(>=)
PVRNN_PAIR_OPERATOR(==)
PVRNN_PAIR_OPERATOR(!=)
PVRNN_PAIR_ASSIGNMENT(+)
PVRNN_PAIR_ASSIGNMENT(-)
PVRNN_PAIR_ASSIGNMENT(*)
PVRNN_PAIR_ASSIGNMENT(/)
PVRNN_PAIR_ASSIGNMENT(&)
PVRNN_PAIR_ASSIGNMENT(|)
PVRNN_PAIR_ASSIGNMENT(^)
#undef PVRNN_PAIR_OPERATOR
#undef PVRNN_PAIR_ASSIGNMENT

template <class V>
PVRNN_VECTOR_INLINE Pair<V> operator-(Pair<V> a) {
  return {-a.lo, -a.hi};
}

// Lane by lane: a where mask ≠ 0, else b.
template <class M, class V>
PVRNN_VECTOR_INLINE Pair<V> select(Pair<M> mask, Pair<V> a, Pair<V> b) {
  return {mask.lo ? a.lo : b.lo, mask.hi ? a.hi : b.hi};
}

using vf = Pair<vf8>;
using vi = Pair<vi8>;
using vu = Pair<vu8>;

// Lane by lane float → int32 (towards zero) and int32 → float.
PVRNN_VECTOR_INLINE vi to_int(vf x) { return {__builtin_convertvector(x.lo, vi8), __builtin_convertvector(x.hi, vi8)}; }
PVRNN_VECTOR_INLINE vf to_float(vi x) { return {__builtin_convertvector(x.lo, vf8), __builtin_convertvector(x.hi, vf8)}; }
#else
typedef float vf __attribute__((vector_size(kLanes * sizeof(float))));
typedef int32_t vi __attribute__((vector_size(kLanes * sizeof(int32_t))));
typedef uint32_t vu __attribute__((vector_size(kLanes * sizeof(uint32_t))));

// Lane by lane: a where mask ≠ 0, else b.
template <class M, class V>
inline V select(M mask, V a, V b) {
  return mask ? a : b;
}

// Lane by lane float → int32 (towards zero) and int32 → float.
inline vi to_int(vf x) { return __builtin_convertvector(x, vi); }
inline vf to_float(vi x) { return __builtin_convertvector(x, vf); }
#endif

PVRNN_VECTOR_INLINE vf splat(float x) { return vf{} + x; }

// v kept in registers from here on: GCC otherwise folds a vector used by several
// multiply-adds into each of them as a memory operand, one load per use, and the loads
// then bound a product whose broadcasts already take half the load slots.
PVRNN_VECTOR_INLINE vf in_registers(vf v) {
#if defined(__AVX512F__)
  asm("" : "+v"(v));
#elif PVRNN_VECTOR_PAIRS
  asm("" : "+x"(v.lo), "+x"(v.hi));
#endif
  return v;
}

// *p in every lane, loaded straight into the register: the products' inner loops
// broadcast one input per multiply-add pair, and splat's (0 + x) costs an addition and
// a shuffle each. The two differ only for x = −0, which gives +0 here; a product that
// adds either to a sum gets the same sum (kernels' sums never hold −0: they start at +0).
PVRNN_VECTOR_INLINE vf broadcast(const float* p) {
#if defined(__AVX512F__)
  return reinterpret_cast<vf>(_mm512_set1_ps(*p));
#elif PVRNN_VECTOR_PAIRS
  const vf8 x = reinterpret_cast<vf8>(_mm256_broadcast_ss(p));
  return {x, x};
#else
  return splat(*p);
#endif
}

// Pairs are loaded, stored and reinterpreted half by half, in registers: GCC copied a
// 64-byte memcpy through the stack in 16-byte pieces, which the 32-byte loads that
// read them back cannot take from the stores (a store-forwarding stall). On the Zen 3
// learning went from 5.1 to 4.0 ms per network-epoch (10 networks) with this.
#if PVRNN_VECTOR_PAIRS
PVRNN_VECTOR_INLINE vf load(const float* p) {
  return {reinterpret_cast<vf8>(_mm256_loadu_ps(p)), reinterpret_cast<vf8>(_mm256_loadu_ps(p + 8))};
}

PVRNN_VECTOR_INLINE void store(float* p, vf v) {
  _mm256_storeu_ps(p, reinterpret_cast<__m256>(v.lo));
  _mm256_storeu_ps(p + 8, reinterpret_cast<__m256>(v.hi));
}

// The bits of x as a To of the same size (vf, vi, vu).
template <class To, class From>
PVRNN_VECTOR_INLINE To bit_cast(From x) {
  using Half = typename To::Half;
  return {reinterpret_cast<Half>(x.lo), reinterpret_cast<Half>(x.hi)};
}
#else
PVRNN_VECTOR_INLINE vf load(const float* p) {
  vf v;
  std::memcpy(&v, p, sizeof v);
  return v;
}

PVRNN_VECTOR_INLINE void store(float* p, vf v) { std::memcpy(p, &v, sizeof v); }

template <class To, class From>
PVRNN_VECTOR_INLINE To bit_cast(From x) {
  To y;
  std::memcpy(&y, &x, sizeof y);
  return y;
}
#endif

#if !PVRNN_VECTOR_PAIRS
// The first n (≤ kLanes) floats; the other lanes are zero.
PVRNN_VECTOR_INLINE vf load_part(const float* p, int n) {
  vf v = {};
  std::memcpy(&v, p, n * sizeof(float));
  return v;
}

#endif

#if PVRNN_VECTOR_PAIRS
// The mask of an 8-float register's first m lanes (none for m ≤ 0, all for m ≥ 8).
PVRNN_VECTOR_INLINE __m256i first_lanes(int m) {
  return _mm256_cmpgt_epi32(_mm256_set1_epi32(m), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
}
#endif

// The first m (1 ≤ m ≤ kLanes) floats at p, the other lanes zero; never reads past
// p + m (AVX-512's or AVX2's masked loads, else a byte copy).
PVRNN_VECTOR_INLINE vf load_mask(const float* p, int m) {
#if defined(__AVX512F__)
  if (m == kLanes) return load(p);
  return reinterpret_cast<vf>(_mm512_maskz_loadu_ps(static_cast<__mmask16>((1u << m) - 1u), p));
#elif PVRNN_VECTOR_PAIRS
  if (m == kLanes) return load(p);
  return {reinterpret_cast<vf8>(_mm256_maskload_ps(p, first_lanes(m))),
          reinterpret_cast<vf8>(_mm256_maskload_ps(p + 8, first_lanes(m - 8)))};
#else
  return m == kLanes ? load(p) : load_part(p, m);
#endif
}

// e^y = 2^n e^r for y = n ln2 + r (n a whole number in a vector of floats, |r| small):
// e^r by its Taylor polynomial to r^7, 2^n through the exponent bits.
PVRNN_VECTOR_INLINE vf exp_split(vf y, vf n) {
  const vf r = (y - n * 0.693145751953125f) - n * 1.42860682030941723212e-6f;  // ln 2 in two parts
  vf p = splat(1.0f / 5040.0f);
  p = p * r + 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  const vi bits = (to_int(n) + 127) << 23;
  return p * bit_cast<vf>(bits);
}

// e^y for 0 ≤ y ≤ 20 (or NaN): y = n ln2 + r, |r| ≤ ln2/2, e^r by its Taylor
// polynomial to r^7 (truncation ≈ 5e-9 relative), 2^n through the exponent bits.
PVRNN_VECTOR_INLINE vf exp_small(vf y) {
  return exp_split(y, to_float(to_int(y * 1.44269504088896341f + 0.5f)));
}

// tanh, accurate to a few float32 ulp, branch-free so that it runs 16 lanes at a
// time. |x| < 0.55: the odd Taylor series to x^17 (the next term is < 6e-9
// relative there). Otherwise 1 − 2/(e^{2|x|} + 1) with the sign of x; |x| is capped
// at 10 (tanh rounds to 1 in float32 from 9.01 on). NaN stays NaN (the divergence check needs it).
PVRNN_VECTOR_INLINE vf tanh_v(vf x) {
  const vi bits = bit_cast<vi>(x);
  const vi sign = bits & static_cast<int32_t>(0x80000000u);
  const vi abs_bits = bits & 0x7fffffff;
  const vf a = bit_cast<vf>(abs_bits);

  const vf x2 = x * x;
  vf p = splat(6404582.0f / 10854718875.0f);
  p = p * x2 - 929569.0f / 638512875.0f;
  p = p * x2 + 21844.0f / 6081075.0f;
  p = p * x2 - 1382.0f / 155925.0f;
  p = p * x2 + 62.0f / 2835.0f;
  p = p * x2 - 17.0f / 315.0f;
  p = p * x2 + 2.0f / 15.0f;
  p = p * x2 - 1.0f / 3.0f;
  const vf small = x + x * (x2 * p);

  const vf capped = select(a > 10.0f, splat(10.0f), a);  // NaN > 10 is false: NaN stays
  const vf e = exp_small(capped + capped);
  const vf big_abs = 1.0f - 2.0f / (e + 1.0f);
  const vf big = bit_cast<vf>(bit_cast<vi>(big_abs) | sign);
  return select(a < 0.55f, small, big);
}

#if PVRNN_VECTOR_PAIRS
// The first m (0 ≤ m ≤ 8) lanes of x to p, as one store of 8, 4, 2 or 1 floats per
// set bit of m: AVX2's masked store (vmaskmovps) takes about 16 cycles on the Zen 3
// against a plain store's 1.4 (measured in a loop of each), and learning went from
// 5.9 to 5.1 ms per network-epoch (10 networks) without it.
PVRNN_VECTOR_INLINE void store_first8(float* p, __m256 x, int m) {
  if (m >= 8) {
    _mm256_storeu_ps(p, x);
    return;
  }
  __m128 part = _mm256_castps256_ps128(x);
  if (m & 4) {
    _mm_storeu_ps(p, part);
    p += 4;
    part = _mm256_extractf128_ps(x, 1);
  }
  if (m & 2) {
    _mm_storel_pi(reinterpret_cast<__m64*>(p), part);
    p += 2;
    part = _mm_movehl_ps(part, part);
  }
  if (m & 1) _mm_store_ss(p, part);
}
#endif

// The first m (0 ≤ m ≤ kLanes) lanes of v to p; never writes past p + m.
PVRNN_VECTOR_INLINE void store_mask(float* p, vf v, int m) {
#if defined(__AVX512F__)
  _mm512_mask_storeu_ps(p, static_cast<__mmask16>(m == kLanes ? 0xffffu : (1u << m) - 1u), reinterpret_cast<__m512>(v));
#elif PVRNN_VECTOR_PAIRS
  if (m >= 8) {
    _mm256_storeu_ps(p, reinterpret_cast<__m256>(v.lo));
    store_first8(p + 8, reinterpret_cast<__m256>(v.hi), m - 8);
  } else {
    store_first8(p, reinterpret_cast<__m256>(v.lo), m);
  }
#else
  std::memcpy(p, &v, m * sizeof(float));
#endif
}

#if PVRNN_VECTOR_PAIRS
// An 8 × 8 tile in registers, transposed in place: pairs of rows interleaved, then
// pairs of pairs, then the 128-bit halves exchanged.
PVRNN_VECTOR_INLINE void transpose8(__m256 x[8]) {
  __m256 a[8], b[8];
  for (int i = 0; i < 4; ++i) {
    a[2 * i] = _mm256_unpacklo_ps(x[2 * i], x[2 * i + 1]);
    a[2 * i + 1] = _mm256_unpackhi_ps(x[2 * i], x[2 * i + 1]);
  }
  for (int i = 0; i < 2; ++i) {
    b[4 * i] = _mm256_shuffle_ps(a[4 * i], a[4 * i + 2], 0x44);
    b[4 * i + 1] = _mm256_shuffle_ps(a[4 * i], a[4 * i + 2], 0xee);
    b[4 * i + 2] = _mm256_shuffle_ps(a[4 * i + 1], a[4 * i + 3], 0x44);
    b[4 * i + 3] = _mm256_shuffle_ps(a[4 * i + 1], a[4 * i + 3], 0xee);
  }
  for (int i = 0; i < 4; ++i) {
    x[i] = _mm256_permute2f128_ps(b[i], b[i + 4], 0x20);
    x[i + 4] = _mm256_permute2f128_ps(b[i], b[i + 4], 0x31);
  }
}
#endif

// A 16 × 16 tile in registers, transposed in place: r[i] holds row i before and
// column i after.
PVRNN_VECTOR_INLINE void transpose_tile(vf r[kLanes]) {
#if defined(__AVX512F__)
  __m512 a[16], b[16];
  auto ps = [](vf v) { return reinterpret_cast<__m512>(v); };
  auto pd = [](__m512 v) { return _mm512_castps_pd(v); };
  for (int i = 0; i < 8; ++i) {
    a[2 * i] = _mm512_unpacklo_ps(ps(r[2 * i]), ps(r[2 * i + 1]));
    a[2 * i + 1] = _mm512_unpackhi_ps(ps(r[2 * i]), ps(r[2 * i + 1]));
  }
  for (int i = 0; i < 4; ++i) {
    b[4 * i] = _mm512_castpd_ps(_mm512_unpacklo_pd(pd(a[4 * i]), pd(a[4 * i + 2])));
    b[4 * i + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(pd(a[4 * i]), pd(a[4 * i + 2])));
    b[4 * i + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(pd(a[4 * i + 1]), pd(a[4 * i + 3])));
    b[4 * i + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(pd(a[4 * i + 1]), pd(a[4 * i + 3])));
  }
  for (int i = 0; i < 4; ++i) {
    a[i] = _mm512_shuffle_f32x4(b[i], b[i + 4], 0x88);
    a[i + 4] = _mm512_shuffle_f32x4(b[i], b[i + 4], 0xdd);
    a[i + 8] = _mm512_shuffle_f32x4(b[i + 8], b[i + 12], 0x88);
    a[i + 12] = _mm512_shuffle_f32x4(b[i + 8], b[i + 12], 0xdd);
  }
  for (int i = 0; i < 4; ++i) {
    r[i] = reinterpret_cast<vf>(_mm512_shuffle_f32x4(a[i], a[i + 8], 0x88));
    r[i + 8] = reinterpret_cast<vf>(_mm512_shuffle_f32x4(a[i], a[i + 8], 0xdd));
    r[i + 4] = reinterpret_cast<vf>(_mm512_shuffle_f32x4(a[i + 4], a[i + 12], 0x88));
    r[i + 12] = reinterpret_cast<vf>(_mm512_shuffle_f32x4(a[i + 4], a[i + 12], 0xdd));
  }
#elif PVRNN_VECTOR_PAIRS
  // Four 8 × 8 transposes: rows 0–7 of the result hold the transposes of the upper-left
  // and lower-left blocks, rows 8–15 those of the upper-right and lower-right ones.
  __m256 ul[8], ur[8], ll[8], lr[8];
  for (int i = 0; i < 8; ++i) {
    ul[i] = reinterpret_cast<__m256>(r[i].lo);
    ur[i] = reinterpret_cast<__m256>(r[i].hi);
    ll[i] = reinterpret_cast<__m256>(r[i + 8].lo);
    lr[i] = reinterpret_cast<__m256>(r[i + 8].hi);
  }
  transpose8(ul);
  transpose8(ur);
  transpose8(ll);
  transpose8(lr);
  for (int i = 0; i < 8; ++i) {
    r[i] = {reinterpret_cast<vf8>(ul[i]), reinterpret_cast<vf8>(ll[i])};
    r[i + 8] = {reinterpret_cast<vf8>(ur[i]), reinterpret_cast<vf8>(lr[i])};
  }
#else
  float m[kLanes][kLanes];
  for (int i = 0; i < kLanes; ++i) std::memcpy(m[i], &r[i], sizeof m[i]);
  for (int i = 0; i < kLanes; ++i)
    for (int j = 0; j < kLanes; ++j) reinterpret_cast<float*>(&r[i])[j] = m[j][i];
#endif
}

// out (cols, ·) rows ldo apart = the transpose of in (rows, cols) rows ldi apart, for
// rows, cols ≤ kLanes; reads and writes only the tile's own floats.
PVRNN_VECTOR_INLINE void transpose_block(const float* in, int64_t ldi, int rows, int cols, float* out, int64_t ldo) {
#if defined(__AVX512F__)
  // Branch-free: a row or column outside the block is a masked load (zeros) or store
  // (nothing) with an empty mask, so the tile stays in registers. With a branch per
  // row GCC kept it in a stack array, and the block cost about three times as much.
  auto lanes = [](int m) { return static_cast<__mmask16>(m >= kLanes ? 0xffffu : (1u << m) - 1u); };
  const __mmask16 in_cols = lanes(cols), out_cols = lanes(rows);
  vf r[kLanes];
  for (int i = 0; i < kLanes; ++i)
    r[i] = reinterpret_cast<vf>(_mm512_maskz_loadu_ps(i < rows ? in_cols : 0, in + (i < rows ? i : 0) * ldi));
  transpose_tile(r);
  for (int j = 0; j < kLanes; ++j)
    _mm512_mask_storeu_ps(out + (j < cols ? j : 0) * ldo, j < cols ? out_cols : 0, reinterpret_cast<__m512>(r[j]));
#elif PVRNN_VECTOR_PAIRS
  // As four 8 × 8 tiles, each from memory to memory: a 16 × 16 tile takes 32 of AVX2's
  // 16 registers, and GCC moved it through the stack (learning 4.0 → 3.65 ms per
  // network-epoch on the Zen 3 with the tiles).
  for (int bi = 0; bi < 2; ++bi) {
    const int tile_rows = std::min(8, rows - 8 * bi);
    if (tile_rows <= 0) break;
    for (int bj = 0; bj < 2; ++bj) {
      const int tile_cols = std::min(8, cols - 8 * bj);
      if (tile_cols <= 0) break;
      const float* from = in + 8 * bi * ldi + 8 * bj;
      const __m256i mask = first_lanes(tile_cols);
      __m256 x[8];
      for (int i = 0; i < 8; ++i)
        x[i] = i >= tile_rows    ? _mm256_setzero_ps()
               : tile_cols == 8 ? _mm256_loadu_ps(from + i * ldi)
                                : _mm256_maskload_ps(from + i * ldi, mask);
      transpose8(x);
      float* to = out + 8 * bj * ldo + 8 * bi;
      for (int j = 0; j < 8; ++j)
        if (j < tile_cols) store_first8(to + j * ldo, x[j], tile_rows);
    }
  }
#else
  // Loops over all kLanes rows: with a constant trip count the tile stays in registers.
  // A loop to ``rows`` kept it in a stack array that every call first cleared (memset).
  vf r[kLanes];
  for (int i = 0; i < kLanes; ++i) r[i] = i < rows ? load_mask(in + i * ldi, cols) : vf{};
  transpose_tile(r);
  for (int j = 0; j < kLanes; ++j)
    if (j < cols) store_mask(out + j * ldo, r[j], rows);
#endif
}

// e^y for any float y: y is clamped to [−87, 88] (e^y then stays a normal float;
// NaN stays NaN), y = n ln2 + r with n the nearest integer, |r| ≤ ln2/2, and e^r by
// its Taylor polynomial to r^7 (truncation ≈ 5e-9 relative).
PVRNN_VECTOR_INLINE vf exp_v(vf y) {
  y = select(y < -87.0f, splat(-87.0f), y);
  y = select(y > 88.0f, splat(88.0f), y);
  const vf scaled = y * 1.44269504088896341f;
  vf n = to_float(to_int(scaled));              // rounds towards zero
  n = select(n > scaled, n - 1.0f, n);          // the floor
  n = select(scaled - n >= 0.5f, n + 1.0f, n);  // the nearest integer
  return exp_split(y, n);
}

// Asks for the cache lines of [p, p + bytes) ahead of their use (no-op for null p): a
// reverse pass walks its steps from the last, which the hardware's prefetcher, trained on
// ascending addresses, does not foresee, and a step's operands come from main memory.
// The rows of m (rows × cols, row-major) as cols columns of ``ld`` floats (≥ rows), in
// 16 × 16 tiles: row i becomes lane i of every column. Lanes past ``rows`` are left as they are.
inline void to_columns(const float* m, int64_t rows, int64_t cols, int64_t ld, float* out) {
  for (int64_t i = 0; i < rows; i += kLanes)
    for (int64_t j = 0; j < cols; j += kLanes)
      transpose_block(m + i * cols + j, cols, static_cast<int>(std::min<int64_t>(kLanes, rows - i)),
                      static_cast<int>(std::min<int64_t>(kLanes, cols - j)), out + j * ld + i, ld);
}

// The inverse of to_columns: m (rows × cols, row-major) from the columns.
inline void from_columns(const float* in, int64_t rows, int64_t cols, int64_t ld, float* m) {
  for (int64_t i = 0; i < rows; i += kLanes)
    for (int64_t j = 0; j < cols; j += kLanes)
      transpose_block(in + j * ld + i, ld, static_cast<int>(std::min<int64_t>(kLanes, cols - j)),
                      static_cast<int>(std::min<int64_t>(kLanes, rows - i)), m + i * cols + j, cols);
}

// dst[0, n) = src[0, n), a vector at a time: the kernels copy columns of a few dozen
// floats, where a call to memcpy per column costs more than the copy.
inline void copy_floats(float* dst, const float* src, int64_t n) {
  for (int64_t i = 0; i < n; i += kLanes) {
    const int m = static_cast<int>(std::min<int64_t>(kLanes, n - i));
    store_mask(dst + i, load_mask(src + i, m), m);
  }
}

// Floats per column for ``rows`` lanes: rows rounded up to whole vectors.
inline int64_t lanes_for(int64_t rows) { return (rows + kLanes - 1) / kLanes * kLanes; }

inline void prefetch(const void* p, int64_t bytes) {
  if (!p) return;
  const char* c = static_cast<const char*>(p);
  for (int64_t i = 0; i < bytes; i += 64) __builtin_prefetch(c + i);
}

// The same for lines about to be written (a store to a line not in the cache first
// waits for it).
inline void prefetch_for_write(void* p, int64_t bytes) {
  char* c = static_cast<char*>(p);
  for (int64_t i = 0; i < bytes; i += 64) __builtin_prefetch(c + i, 1);
}

// Success, or an InvalidArgument error "pvrnn KERNEL: wrong shape of WHAT".
inline xla::ffi::Error expect_shape(bool ok, const char* kernel, const char* what) {
  if (ok) return xla::ffi::Error::Success();
  return xla::ffi::Error::InvalidArgument(std::string("pvrnn ") + kernel + ": wrong shape of " + what);
}

// Returns from the calling handler when ``cond`` fails; the file defines kKernel (its name).
#define PVRNN_CHECK(cond, what)                                          \
  do {                                                                   \
    xla::ffi::Error e_ = pvrnn::expect_shape((cond), kKernel, (what));   \
    if (e_.failure()) return e_;                                         \
  } while (0)

using F32 = xla::ffi::Buffer<xla::ffi::F32>;
using R32 = xla::ffi::ResultBuffer<xla::ffi::F32>;

// n elements of storage the calling thread keeps for later calls (contents
// undefined): one call of the test phase's window is a few microseconds of
// arithmetic, and fresh buffers (allocation, zeroing) cost a sizeable share of it.
template <typename T>
T* reused(std::vector<T>& storage, size_t n) {
  if (storage.size() < n) storage.resize(n);
  return storage.data();
}

// The recurrence of one network (recurrence.cc), for kernels that run whole passes
// themselves (inference.cc): T steps of S sequences, D units, Z latent inputs.
struct LoopSizes {
  int64_t T, S, D, Z;
};

// Units laid out as rows of vectors for a product's outputs (recurrence.cc): vector v
// holds units [first[v], first[v] + width[v]) of one group of units whose weights
// share their zero blocks (an area, say), its other lanes zero.
struct VectorLayout {
  std::vector<int> first, width;  // per vector
  std::vector<int> lane;          // per unit: its lane in a row of the vectors
  int vectors() const { return static_cast<int>(first.size()); }
  int padded() const { return vectors() * kLanes; }
};

// Per output vector of a product, the ascending runs [begin, end) of the input rows
// whose matrix entries there are not all zero: vector v's runs are [first[v], first[v + 1]).
struct Runs {
  std::vector<int> begin, end, first;
  int common = -1;  // ≥ 0 when every vector's one run is [0, common) (no zero blocks), else −1
};

// A network's recurrence weights laid out for its loops, built once (leaky_plan) for
// any number of passes with those weights.
struct LeakyPlan {
  LoopSizes size;
  VectorLayout out;                          // the forward product's outputs (h_t's units)
  std::vector<vf> forward, forward_latent;   // Wᵀdiag(gain), Lᵀdiag(gain): D and Z rows of out's vectors
  Runs forward_runs, latent_runs;
  std::vector<float> keep_f, gain_f, bias_f;  // keep, gain and gain ⊙ c in out's lanes
  VectorLayout back;                         // the reverse pass's state cotangent
  std::vector<vf> reverse;                   // [Wb | diag(gain) L]: a row per lane of back
  Runs reverse_runs;
  std::vector<float> keep, gain, row, wb;    // keep, gain in back's lanes; row, wb: scratch of the build
};

// The plan of w (D, D) and lat (D, Z) [out, in], c, keep, gain (D,) for passes of z.T
// steps of z.S sequences, from the calling thread's cache: batch element ``slot``'s
// weights are planned again only when they differ bit for bit from those it last
// planned. The reference holds until the thread's next call.
const LeakyPlan& leaky_plan(const LoopSizes& z, const float* w, const float* lat, const float* c, const float* keep,
                            const float* gain, int64_t slot);

// hs, ds (T, S, D) of h_t = keep ⊙ h_{t−1} + gain ⊙ (W d_{t−1} + L z_t + c), d_t = tanh h_t;
// zs (T, S, Z), h0, d0 (S, D).
void leaky_forward(const LeakyPlan& plan, const float* zs, const float* h0, const float* d0, float* hs, float* ds);

// The reverse pass of leaky_forward for the cotangent gd (T, S, D) of ds, without the
// weight gradients: gz (T, S, Z), gh0 and gd0 (S, D).
void leaky_backward(const LeakyPlan& plan, const float* zs, const float* gd, const float* ds, const float* d0,
                    float* gz, float* gh0, float* gd0);

// Learning's recurrence in columns (columns.cc): one vector holds one unit of 16
// sequences, a column S floats rounded up to whole vectors (lanes_for(S)), the layout of
// the terms' kernel. Both passes run on the calling thread, in its own storage.
//
// Where W (D, D) and L (D, Z) hold weights: 1 in the entries of the model's blocks, 0
// where its areas' connections leave zeros (pvrnn.model.loop_structure). The products
// skip the zeros, and the weight gradients are summed over the blocks only (zero
// elsewhere): a weight of a block may be zero, and still gets its gradient.
struct LoopStructure {
  const float *w, *lat;
};

// columns_forward: one network's forward pass (w (D, D), lat (D, Z) [out, in], where,
// zs (T, Z, S): the latents as columns, c, keep, gain (D,), h0, d0, start (S, D)). Returns its states as T + 2 steps of D
// columns, oldest first: start, d0, then d_t at step t + 2 (the terms' hist), valid
// until the thread's next columns_forward.
const float* columns_forward(const LoopSizes& z, const float* w, const float* lat, const LoopStructure& where,
                             const float* zs, const float* c, const float* h0, const float* d0, const float* start,
                             const float* keep, const float* gain);

// The cotangent of the loop's output d_t, step by step, for a reverse pass that does not
// read it from a (T, S, D) array: called for t = T − 1 down to 0, each just before step t,
// it returns D columns (columns_forward's layout), valid until its next call.
using StateCotangentFeed = std::function<const float*(int64_t t)>;

// The reverse pass of the network of the thread's last columns_forward, for the cotangent
// of d_t that gd_at gives: gw (D, D), glat (D, Z), gc (D,), gz (T, Z, S), gh0 and gd0
// (S, D), the cotangents of the forward pass's operands.
void columns_backward(const LoopSizes& z, const float* w, const float* lat, const LoopStructure& where,
                      const float* keep, const float* gain, const StateCotangentFeed& gd_at, float* gw, float* glat,
                      float* gz, float* gc, float* gh0, float* gd0);

// The free energy's per-step terms (terms.cc): B networks of T steps × S sequences, D
// state units, Z latents, X sensed columns, A areas, K = A − 1 sensory areas.
struct TermsShape {
  int64_t B, T, S, D, Z, X, A, K;
  const int64_t* unit_offsets;  // (A + 1,): area a holds the state columns [unit_offsets[a], unit_offsets[a + 1])
  const int64_t* latent_area;   // (Z,)
  const int64_t* sense_area;    // (X,): sensory area k is area k + 1
};

// The test phase's window (inference.cc) as the terms' one step of R rows (its H steps
// of S sequences side by side, so z.S = R and z.T = 1): the states are views of one
// array hist ((R + 2·shift) rows of D, oldest first, shift = S): row r's d_{t−1} is the
// association part of hist row r and the sensory parts of row r + shift, its d_t row
// r + 2·shift. hist is then laid out in lanes once per iteration, not once per view, and
// the views' cotangents add up in one array. Built once per step (plan_window_terms):
// the targets and the terms' cotangents stay the same over its iterations.
struct WindowTerms {
  TermsShape shape;
  int64_t shift;
  const float *mmu, *msig, *mx;                    // (D, Z), (D, Z), (D, X)
  std::vector<float> target, g_kl, g_pe;           // x (R, X), gkl (R, A), gpe (R, K) in lanes
  std::vector<float> hist, g_hist, post, g_post;   // an iteration's, in lanes
};

// x (R, X), gkl (R, A), gpe (R, K); the matrices as the terms kernel's (kept by pointer).
void plan_window_terms(const TermsShape& z, int64_t shift, const float* x, const float* mmu, const float* msig,
                       const float* mx, const float* gkl, const float* gpe, WindowTerms* plan);

// The terms' reverse pass of one iteration, without the weight gradients: g_hist
// ((R + 2·shift), D), the cotangent of hist (its first shift rows: of the carried state),
// and gpost (R, 2, Z) for the adaptive variables post (R, 2, Z).
void window_terms_backward(WindowTerms& plan, const float* hist, const float* post, float* g_hist, float* gpost);

// fn(b) for every b in [0, B) on the kernels' worker threads, each b on one thread
// from start to end (the split never changes a result); ``work`` (multiply-adds)
// below a threshold runs everything on the calling thread.
void parallel_for_each(int64_t B, double work, const std::function<void(int64_t)>& fn);

}  // namespace pvrnn
