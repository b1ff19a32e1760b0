// Standard-normal draws for the CPU, built the way jax.random.normal builds them
// from a threefry2x32 key (JAX's default generator, "partitionable" counters):
//
//   bits_i  = x0 ^ x1 of threefry2x32(key; counter (i >> 32, i & 0xffffffff)),
//             i the element's row-major index                      (exact)
//   f_i     = bitcast((bits_i >> 9) | 0x3f800000) − 1 ∈ [0, 1)      (exact)
//   u_i     = max(lo, 2 f_i + lo), lo = the float after −1          (exact)
//   ε_i     = √2 · erfinv(u_i)   (Giles' single-precision polynomials, as XLA)
//
// The integer part is bit for bit JAX's; erfinv agrees with XLA's to a few float32
// ulp (its logarithm is computed here). Why: XLA's CPU code for these draws costs
// about as much as a network's whole forward pass at the paper's sizes; here
// they are a small fraction of it.
//
// Normal(key (B, 2) uint32, out (B, ...) float32): B independent keys, each
// filling its share of ``out`` as jax.random.normal(key, shape) would. The keys
// (networks) run on the kernels' worker threads (recurrence.cc), each on one thread:
// the draws do not depend on the thread count.

#include <cmath>
#include <cstdint>
#include <cstring>

#include "kernel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

// No fused multiply-adds in this file: the uniform and u·u must round as in XLA.
#pragma GCC optimize("fp-contract=off")

namespace {

using pvrnn::bit_cast;
using pvrnn::kLanes;
using pvrnn::select;
using pvrnn::store_mask;
using pvrnn::vf;
using pvrnn::vi;
using pvrnn::vu;

inline vu rotl(vu x, int r) { return (x << r) | (x >> (32 - r)); }

// Threefry-2x32 with 20 rounds (Salmon et al., SC 2011), 16 counters at a time.
inline void threefry(uint32_t k0, uint32_t k1, vu& x0, vu& x1) {
  const uint32_t ks[3] = {k0, k1, k0 ^ k1 ^ 0x1BD11BDAu};
  static const int rot[2][4] = {{13, 15, 26, 6}, {17, 29, 16, 24}};
  x0 += ks[0];
  x1 += ks[1];
  for (int g = 0; g < 5; ++g) {
    for (int r : rot[g % 2]) {
      x0 += x1;
      x1 = rotl(x1, r);
      x1 ^= x0;
    }
    x0 += ks[(g + 1) % 3];
    x1 += ks[(g + 2) % 3] + static_cast<uint32_t>(g + 1);
  }
}

// Natural logarithm of normal positive floats: y = m 2^e with m ∈ [√½, √2), and
// log m = 2 atanh(s), s = (m − 1)/(m + 1), by its series to s^11 (|s| ≤ 0.172).
inline vf log_positive(vf y) {
  const vi b = bit_cast<vi>(y);
  vi e = ((b >> 23) & 0xff) - 127;
  vf m = bit_cast<vf>((b & 0x007fffff) | 0x3f800000);
  const vi big = m > 1.41421356f;
  m = select(big, m * 0.5f, m);
  e = select(big, e + 1, e);
  const vf s = (m - 1.0f) / (m + 1.0f);
  const vf s2 = s * s;
  vf p = vf{} + 1.0f / 11.0f;
  p = p * s2 + 1.0f / 9.0f;
  p = p * s2 + 1.0f / 7.0f;
  p = p * s2 + 1.0f / 5.0f;
  p = p * s2 + 1.0f / 3.0f;
  p = p * s2 + 1.0f;
  const vf ef = pvrnn::to_float(e);
  return ef * 0.693145751953125f + (ef * 1.42860682030941723212e-6f + 2.0f * s * p);
}

// √2 · erfinv(u) for 16 values u ∈ (−1, 1). w = −log(1 − u²) is formed as XLA
// forms it, −log1p(−u·u) with u·u rounded first (not fused: see the pragma above),
// so that the tail (|u| → 1, where that rounding dominates) matches its draws.
inline vf sqrt2_erfinv(vf u) {
  const vf q = u * u;
  vf w = -log_positive(1.0f - q);
  const vi central = w < 5.0f;
  vf tail_w = w;
  bool all_central = true;
  for (int l = 0; l < kLanes; ++l) all_central &= central[l] != 0;
  if (!all_central) {
    // |u| > 0.9966: rare, so the square root is taken lane by lane
    for (int l = 0; l < kLanes; ++l) tail_w[l] = std::sqrt(w[l]) - 3.0f;
  }
  const vf x = select(central, w - 2.5f, tail_w);
  // Giles (2010), "Approximating the erfinv function", single precision.
  const float c[9] = {2.81022636e-08f, 3.43273939e-07f, -3.5233877e-06f, -4.39150654e-06f, 0.00021858087f,
                      -0.00125372503f, -0.00417768164f, 0.246640727f, 1.50140941f};
  const float t[9] = {-0.000200214257f, 0.000100950558f, 0.00134934322f, -0.00367342844f, 0.00573950773f,
                      -0.0076224613f, 0.00943887047f, 1.00167406f, 2.83297682f};
  vf p = select(central, vf{} + c[0], vf{} + t[0]);
  for (int i = 1; i < 9; ++i) p = p * x + select(central, vf{} + c[i], vf{} + t[i]);
  return 1.41421354f * (p * u);
}

void fill(uint32_t k0, uint32_t k1, int64_t n, float* out) {
  const float lo = std::nextafter(-1.0f, 0.0f);
  const float range = 1.0f - lo;  // rounds to 2: the scaling below is exact
  vu lane;
  for (int l = 0; l < kLanes; ++l) lane[l] = static_cast<uint32_t>(l);
  for (int64_t i = 0; i < n; i += kLanes) {
    // counters (i >> 32, i & 0xffffffff), one block of 16 never straddling 2^32
    vu x0 = vu{} + static_cast<uint32_t>(static_cast<uint64_t>(i) >> 32);
    vu x1 = lane + static_cast<uint32_t>(i);
    threefry(k0, k1, x0, x1);
    const vu bits = x0 ^ x1;
    const vf f = bit_cast<vf>((bits >> 9) | 0x3f800000u) - 1.0f;
    vf u = f * range + lo;
    u = select(u < lo, vf{} + lo, u);
    const vf eps = sqrt2_erfinv(u);
    const int64_t m = n - i < kLanes ? n - i : kLanes;
    store_mask(out + i, eps, static_cast<int>(m));
  }
}

ffi::Error Normal(ffi::Buffer<ffi::U32> key, ffi::ResultBuffer<ffi::F32> out) {
  const int64_t B = static_cast<int64_t>(key.element_count() / 2);
  if (B < 1 || key.element_count() != static_cast<size_t>(2 * B) || out->element_count() % B != 0)
    return ffi::Error::InvalidArgument("pvrnn normal: expected keys (B, 2) and an output with B equal parts");
  const int64_t n = static_cast<int64_t>(out->element_count()) / B;
  const uint32_t* k = key.typed_data();
  float* o = out->typed_data();
  // work in multiply-adds, as the other kernels count it: about 150 operations a draw
  pvrnn::parallel_for_each(B, 150.0 * B * n, [=](int64_t b) { fill(k[2 * b], k[2 * b + 1], n, o + b * n); });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PvrnnNormal, Normal,
                              ffi::Ffi::Bind().Arg<ffi::Buffer<ffi::U32>>().Ret<ffi::Buffer<ffi::F32>>());
