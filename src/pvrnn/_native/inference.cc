// The test phase's inference of one step (pvrnn.window_inference) as an XLA FFI custom
// call for the CPU: all of a step's Adam iterations on the window's and the
// executive's adaptive variables, each a sampled pass over the window and its reverse,
// in one call per step.
//
// Why: an iteration is a few microseconds of arithmetic per network, and as separate
// XLA operations and kernel calls (the samples, the staggered loop's inputs, the
// recurrence, the terms, their reverse passes, Adam) every iteration paid for dozens
// of dispatches. Here the passes are those of recurrence.cc (leaky_forward,
// leaky_backward) and terms.cc (window_terms_backward); this file adds what JAX did between
// them.
//
// Iteration i (count = i + 1), for every sequence s of the window's H steps:
//   z_t = tanh a0_t + e^{a1_t} ε_{i,t} (every area),  z^C_t = tanh e0 + e^{e1} ε^C_{i,t}
//   the staggered loop of pvrnn.model.staggered_states from the carried state: the
//     association's step 0 first, then iteration t advances the association to step
//     t + 1 (its inputs one step ahead) and every sensory area to step t;
//   the reverse passes for gkl, gpe: ∂F/∂ of the per-step sums of the KL (per area)
//     and of the squared errors (per sensory area), which the caller takes from
//     pvrnn.free_energy (F is linear in those sums, so they are the same at every
//     iteration), plus gexe · ∂KL(q_C ‖ N(0, 1))/∂(e0, e1) for the executive;
//   g ← g ⊙ mask (areas left out of the inference keep their values), and Adam as
//     optax.adam: m ← (1 − b1) g + b1 m, v ← (1 − b2) g² + b2 v,
//     p ← p + (−lr) (m / (1 − b1^count)) / (√(v / (1 − b2^count)) + eps).
//
// Layouts (row-major float32; B the product of the leading axes; the latent columns,
// Zall = zc + Z of them, run executive first, then every area's, as the latent
// matrix's):
//   Infer(w (B,D,D), lat (B,D,Zall), c, keep, gain (B,D), mmu, msig (B,D,Z), mx (B,D,X),
//         h_start, d_start (B,S,D), window (B,H,S,2,Z), exe (B,S,2,zc), noise (B,N,H,S,Zall),
//         x (B,H,S,X), gkl (B,H,S,A), gpe (B,H,S,K), gexe (B,S), mask (B,Zall),
//         iterations (B,) int32 ≤ N; unit_offsets, latent_area, sense_area (as terms.cc),
//         learning_rate, b1, b2, eps)
//     -> window (B,H,S,2,Z), exe (B,S,2,zc): the adaptive variables after the iterations
// Deterministic: each network runs on one thread from start to end.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "kernel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using namespace pvrnn;
using Ints = ffi::Span<const int64_t>;

constexpr const char* kKernel = "inference";  // in shape errors

struct Sizes {
  int64_t B, H, S, D, Z, zc, X, A, K, N;
  int64_t lead;          // the association's units (the first area)
  int64_t lead_latents;  // zc + the association's latents: the columns that drive the association
  int64_t zall() const { return zc + Z; }
};

// optax.adam's settings, as Python gives them (double): its constants are rounded to
// float32 from the same doubles, (1 − b1) for one.
struct Adam {
  double lr, b1, b2, eps;
};

// One network's operands.
struct Operands {
  const float *w, *lat, *c, *keep, *gain, *mmu, *msig, *mx, *h_start, *d_start, *noise, *x, *gkl, *gpe, *gexe, *mask;
  int32_t iterations;
};

// Each thread's storage, reused by later calls.
struct Scratch {
  std::vector<float> act, is_mean, exe_is_mean, recurrent, lead_latents_t, z, z_in, h0, hist, hs, g_hist, gpost, gz_in,
      gh0, gd0_loop, gz, grad_win, grad_exe, m_win, v_win, m_exe, v_exe, exe_act;
  WindowTerms terms;
};

__attribute__((noinline)) Scratch& scratch() {
  static thread_local Scratch s;
  return s;
}

float* sized(std::vector<float>& v, int64_t n) {
  v.assign(static_cast<size_t>(n), 0.0f);
  return v.data();
}

// out[k] = tanh p[k] where is_mean[k] ≠ 0, else e^{p[k]}: μ and σ of adaptive variables
// laid out (…, 2, z), 16 lanes at a time.
void activate(const float* p, const float* is_mean, int64_t n, float* out) {
  for (int64_t k = 0; k < n; k += kLanes) {
    const int m = static_cast<int>(std::min<int64_t>(kLanes, n - k));
    const vf v = load_mask(p + k, m);
    const vf mean = load_mask(is_mean + k, m);
    store_mask(out + k, select(mean != 0.0f, tanh_v(v), exp_v(v)), m);
  }
}

// 1 where a flat (…, 2, z) array holds a mean's pre-activation (a0), else 0.
void mean_pattern(int64_t rows, int64_t z, float* out) {
  for (int64_t r = 0; r < rows; ++r)
    for (int64_t k = 0; k < 2 * z; ++k) out[r * 2 * z + k] = k < z ? 1.0f : 0.0f;
}

// Rows of a few floats (a row's latents, Z or zc + Z of them) are handled a vector of
// up to 16 at a time, lane k being column k: per lane the scalar formulas, in their
// order, so the numbers are the scalar loops'. for_lanes(n, f) calls f(k, m) for the
// columns k .. k + m − 1.
template <typename F>
PVRNN_VECTOR_INLINE void for_lanes(int64_t n, F f) {
  for (int64_t k = 0; k < n; k += kLanes) f(k, static_cast<int>(std::min<int64_t>(kLanes, n - k)));
}

// dst[0, n) = src[0, n), a vector at a time (rows of a few floats: a memcpy call per row
// cost more than the copy).
PVRNN_VECTOR_INLINE void copy_row(const float* src, int64_t n, float* dst) {
  for_lanes(n, [&](int64_t k, int m) { store_mask(dst + k, load_mask(src + k, m), m); });
}

PVRNN_VECTOR_INLINE void zero_row(int64_t n, float* dst) {
  for_lanes(n, [&](int64_t k, int m) { store_mask(dst + k, vf{}, m); });
}

// One Adam step on n parameters (optax.adam's formulas, in its order).
void adam_step(const Adam& a, int count, int64_t n, const float* __restrict g, float* __restrict m,
               float* __restrict v, float* __restrict p) {
  const float b1 = static_cast<float>(a.b1), b2 = static_cast<float>(a.b2), eps = static_cast<float>(a.eps);
  const float c1 = 1.0f - std::pow(b1, static_cast<float>(count));
  const float c2 = 1.0f - std::pow(b2, static_cast<float>(count));
  const float k1 = static_cast<float>(1.0 - a.b1), k2 = static_cast<float>(1.0 - a.b2);
  const float step = static_cast<float>(-a.lr);
  for (int64_t k = 0; k < n; ++k) {
    m[k] = k1 * g[k] + b1 * m[k];
    v[k] = k2 * (g[k] * g[k]) + b2 * v[k];
    p[k] = p[k] + step * ((m[k] / c1) / (std::sqrt(v[k] / c2) + eps));
  }
}

// The window's inference of one network: params win (H,S,2,Z) and exe (S,2,zc) are
// updated in place.
class Window {
 public:
  // network: the operands' batch index (the slot of its cached plan, kernel.h's leaky_plan)
  Window(const Sizes& z, const TermsShape& terms, const Operands& o, int64_t network, Scratch& mem)
      : z_(z), o_(o), mem_(mem),
        plan_(leaky_plan(LoopSizes{z.H, z.S, z.D, z.zall()}, o.w, o.lat, o.c, o.keep, o.gain, network)) {
    const int64_t D = z.D, seq = z.H * z.S;
    plan_window_terms(terms, z.S, o.x, o.mmu, o.msig, o.mx, o.gkl, o.gpe, &mem.terms);
    mean_pattern(seq, z.Z, sized(mem.is_mean, seq * 2 * z.Z));
    mean_pattern(z.S, z.zc, sized(mem.exe_is_mean, z.S * 2 * z.zc));
    // the association's recurrent input at its step 0, W_AA d (the carried state's: the same every iteration)
    float* recurrent = sized(mem.recurrent, z.S * z.lead);
    for (int64_t s = 0; s < z.S; ++s)
      for (int64_t i = 0; i < z.lead; ++i) {
        float sum = 0.0f;
        for (int64_t j = 0; j < z.lead; ++j) sum += o.w[i * D + j] * o.d_start[s * D + j];
        recurrent[s * z.lead + i] = sum;
      }
    // the latent matrix's columns that drive the association, as rows (lead_latents, lead)
    float* lat_t = sized(mem.lead_latents_t, z.lead_latents * z.lead);
    for (int64_t q = 0; q < z.lead_latents; ++q)
      for (int64_t i = 0; i < z.lead; ++i) lat_t[q * z.lead + i] = o.lat[i * z.zall() + q];
    for (auto* v : {&mem.act, &mem.gpost, &mem.grad_win, &mem.m_win, &mem.v_win}) sized(*v, seq * 2 * z.Z);
    for (auto* v : {&mem.z, &mem.z_in, &mem.gz_in, &mem.gz}) sized(*v, seq * z.zall());
    sized(mem.hs, seq * D);
    for (auto* v : {&mem.hist, &mem.g_hist}) sized(*v, (z.H + 2) * z.S * D);
    for (auto* v : {&mem.h0, &mem.gh0, &mem.gd0_loop}) sized(*v, z.S * D);
    // the carried state, and the loop's start before its association part is computed
    std::memcpy(mem.hist.data(), o.d_start, z.S * D * sizeof(float));
    std::memcpy(loop_start(), o.d_start, z.S * D * sizeof(float));
    std::memcpy(mem.h0.data(), o.h_start, z.S * D * sizeof(float));
    for (auto* v : {&mem.grad_exe, &mem.m_exe, &mem.v_exe, &mem.exe_act}) sized(*v, z.S * 2 * z.zc);
  }

  void run(const Adam& adam, float* win, float* exe) {
    for (int i = 0; i < o_.iterations; ++i) {
      const float* eps = o_.noise + static_cast<int64_t>(i) * z_.H * z_.S * z_.zall();
      forward(win, exe, eps);
      reverse(win, eps);
      adam_step(adam, i + 1, z_.H * z_.S * 2 * z_.Z, mem_.grad_win.data(), mem_.m_win.data(), mem_.v_win.data(), win);
      adam_step(adam, i + 1, z_.S * 2 * z_.zc, mem_.grad_exe.data(), mem_.m_exe.data(), mem_.v_exe.data(), exe);
    }
  }

 private:
  // The latent samples, the loop's start (the association's step 0) and inputs, and the loop.
  void forward(const float* win, const float* exe, const float* eps) {
    const int64_t H = z_.H, S = z_.S, D = z_.D, Z = z_.Z, zc = z_.zc, all = z_.zall(), lead = z_.lead;
    float *act = mem_.act.data(), *ex = mem_.exe_act.data(), *zs = mem_.z.data();
    activate(win, mem_.is_mean.data(), H * S * 2 * Z, act);
    activate(exe, mem_.exe_is_mean.data(), S * 2 * zc, ex);
    for (int64_t t = 0; t < H; ++t)
      for (int64_t s = 0; s < S; ++s) {
        const int64_t row = (t * S + s) * all;
        const float* q = act + (t * S + s) * 2 * Z;
        for (int64_t j = 0; j < zc; ++j) zs[row + j] = ex[s * 2 * zc + j] + ex[s * 2 * zc + zc + j] * eps[row + j];
        for_lanes(Z, [&](int64_t k, int m) {
          const vf mu = load_mask(q + k, m), sigma = load_mask(q + Z + k, m), e = load_mask(eps + row + zc + k, m);
          store_mask(zs + row + zc + k, mu + sigma * e, m);
        });
      }
    // the association's step 0 from the carried state: keep ⊙ h + gain ⊙ (W_AA d + L z_0 + c),
    // a vector of units at a time (the sensory areas' columns of h0 and d0 hold the
    // carried state, from the constructor)
    float *h0 = mem_.h0.data(), *d0 = loop_start();
    const float* lat_t = mem_.lead_latents_t.data();
    for (int64_t s = 0; s < S; ++s)
      for_lanes(lead, [&](int64_t i, int m) {
        vf latent = load_mask(o_.c + i, m);
        // each product rounded before it is added (not fused), as GCC compiled the scalar
        // loop that this replaced, so that the numbers stayed
        for (int64_t q = 0; q < z_.lead_latents; ++q)
          latent += in_registers(load_mask(lat_t + q * lead + i, m) * broadcast(zs + s * all + q));
        // two statements, in the scalar formula's order: GCC fuses the first product
        // with the sum, as it did there
        const vf kept = load_mask(o_.keep + i, m) * load_mask(o_.h_start + s * D + i, m);
        const vf h = kept + load_mask(o_.gain + i, m) * (load_mask(mem_.recurrent.data() + s * lead + i, m) + latent);
        store_mask(h0 + s * D + i, h, m);
        store_mask(d0 + s * D + i, tanh_v(h), m);
      });
    // the loop's inputs: the association's one step ahead (none after the last)
    float* z_in = mem_.z_in.data();
    const int64_t ahead = z_.lead_latents;
    for (int64_t t = 0; t < H; ++t)
      for (int64_t s = 0; s < S; ++s) {
        const int64_t row = (t * S + s) * all;
        if (t + 1 < H)
          copy_row(zs + row + S * all, ahead, z_in + row);
        else
          zero_row(ahead, z_in + row);
        copy_row(zs + row + ahead, all - ahead, z_in + row + ahead);
      }
    leaky_forward(plan_, z_in, h0, d0, mem_.hs.data(), loop_states());
  }

  // The gradient of F with respect to the window's and the executive's adaptive
  // variables, masked, into grad_win and grad_exe.
  void reverse(const float* win, const float* eps) {
    const int64_t H = z_.H, S = z_.S, D = z_.D, Z = z_.Z, zc = z_.zc, all = z_.zall(), lead = z_.lead;
    // the terms' cotangents of the loop's states, oldest first as hist (the carried state's unused)
    float *gds = mem_.g_hist.data() + 2 * S * D, *gd0 = mem_.g_hist.data() + S * D, *gpost = mem_.gpost.data(),
          *gz_in = mem_.gz_in.data();
    const float* d0 = loop_start();
    window_terms_backward(mem_.terms, mem_.hist.data(), win, mem_.g_hist.data(), gpost);
    leaky_backward(plan_, mem_.z_in.data(), gds, loop_states(), d0, gz_in, mem_.gh0.data(), mem_.gd0_loop.data());
    // the latents' cotangent per step: undo the association's shift, add its step 0's share
    float* gz = mem_.gz.data();
    const int64_t ahead = z_.lead_latents;
    for (int64_t t = 0; t < H; ++t)
      for (int64_t s = 0; s < S; ++s) {
        const int64_t row = (t * S + s) * all;
        // step t's association latents entered the loop at iteration t − 1 (step 0's: before it, below)
        if (t > 0)
          copy_row(gz_in + row - S * all, ahead, gz + row);
        else
          zero_row(ahead, gz + row);
        copy_row(gz_in + row + ahead, all - ahead, gz + row + ahead);
      }
    // (the units outermost, so that each column's sum runs over them in order)
    for (int64_t s = 0; s < S; ++s)
      for_lanes(z_.lead_latents, [&](int64_t q, int m) {
        vf sum = load_mask(gz + s * all + q, m);
        for (int64_t i = 0; i < lead; ++i) {
          const float d = d0[s * D + i];
          const float g_h = mem_.gh0[s * D + i] + (gd0[s * D + i] + mem_.gd0_loop[s * D + i]) * (1.0f - d * d);
          const float g_drive = o_.gain[i] * g_h;
          sum += broadcast(&g_drive) * load_mask(o_.lat + i * all + q, m);
        }
        store_mask(gz + s * all + q, sum, m);
      });
    // through z = μ + σ ε to the adaptive variables, plus the KL's own share
    const float *act = mem_.act.data(), *ex = mem_.exe_act.data();
    float* g = mem_.grad_win.data();
    for (int64_t t = 0; t < H; ++t)
      for (int64_t s = 0; s < S; ++s) {
        const int64_t row = (t * S + s) * all, p = (t * S + s) * 2 * Z;
        for_lanes(Z, [&](int64_t k, int m) {
          const vf mu = load_mask(act + p + k, m), sigma = load_mask(act + p + Z + k, m),
                   gk = load_mask(gz + row + zc + k, m), e = load_mask(eps + row + zc + k, m),
                   keep = load_mask(o_.mask + zc + k, m);
          store_mask(g + p + k, (load_mask(gpost + p + k, m) + gk * (1.0f - mu * mu)) * keep, m);
          store_mask(g + p + Z + k, (load_mask(gpost + p + Z + k, m) + gk * e * sigma) * keep, m);
        });
      }
    float* ge = mem_.grad_exe.data();
    for (int64_t s = 0; s < S; ++s)
      for (int64_t j = 0; j < zc; ++j) {
        const float mu = ex[s * 2 * zc + j], sigma = ex[s * 2 * zc + zc + j], slope = 1.0f - mu * mu;
        float g0 = o_.gexe[s] * (mu * slope), g1 = o_.gexe[s] * (sigma * sigma - 1.0f);
        for (int64_t t = 0; t < H; ++t) {
          const int64_t at = (t * S + s) * all + j;
          g0 += gz[at] * slope;
          g1 += gz[at] * eps[at] * sigma;
        }
        ge[s * 2 * zc + j] = g0 * o_.mask[j];
        ge[s * 2 * zc + zc + j] = g1 * o_.mask[j];
      }
  }

  // The loop's states, oldest first (as the terms kernel's hist): the carried state, the
  // loop's start d0, then its H steps ds_t, (H + 2, S, D).
  float* loop_start() { return mem_.hist.data() + z_.S * z_.D; }
  float* loop_states() { return mem_.hist.data() + 2 * z_.S * z_.D; }

  const Sizes& z_;
  const Operands& o_;
  Scratch& mem_;
  const LeakyPlan& plan_;
};

ffi::Error sizes_of(ffi::Span<const int64_t> win, ffi::Span<const int64_t> exe, ffi::Span<const int64_t> noise,
                    ffi::Span<const int64_t> x, ffi::Span<const int64_t> gkl, ffi::Span<const int64_t> gpe,
                    ffi::Span<const int64_t> w, Ints unit_offsets, Sizes* z) {
  const size_t r = win.size();
  if (r < 4 || exe.size() != r - 1 || noise.size() != r || x.size() != r - 1 || gkl.size() != r - 1 ||
      gpe.size() != r - 1 || w.size() != r - 2)
    return ffi::Error::InvalidArgument("pvrnn inference: ranks of the window, executive, noise, targets or weights");
  int64_t B = 1;
  for (size_t i = 0; i + 4 < r; ++i) B *= win[i];
  const int64_t A = gkl[r - 2], lead = unit_offsets.size() > 1 ? unit_offsets[1] : 0;
  *z = Sizes{B, win[r - 4], win[r - 3], w[r - 3], win[r - 1], exe[r - 2], x[r - 2], A, gpe[r - 2], noise[r - 4], lead, 0};
  if (z->H <= 0 || z->S <= 0 || z->D <= 0 || z->Z <= 0 || z->X <= 0 || z->A < 2 || z->K != z->A - 1 || lead <= 0)
    return ffi::Error::InvalidArgument("pvrnn inference: bad sizes");
  return ffi::Error::Success();
}

ffi::Error Infer(F32 w, F32 lat, F32 c, F32 keep, F32 gain, F32 mmu, F32 msig, F32 mx, F32 h_start, F32 d_start,
                 F32 window, F32 exe, F32 noise, F32 x, F32 gkl, F32 gpe, F32 gexe, F32 mask,
                 ffi::Buffer<ffi::S32> iterations, R32 window_out, R32 exe_out, Ints unit_offsets, Ints latent_area,
                 Ints sense_area, double learning_rate, double b1, double b2, double eps) {
  Sizes z;
  ffi::Error err = sizes_of(window.dimensions(), exe.dimensions(), noise.dimensions(), x.dimensions(),
                            gkl.dimensions(), gpe.dimensions(), w.dimensions(), unit_offsets, &z);
  if (err.failure()) return err;
  const size_t B = z.B, H = z.H, S = z.S, D = z.D, Z = z.Z, zc = z.zc, all = z.zall();
  PVRNN_CHECK(static_cast<int64_t>(unit_offsets.size()) == z.A + 1 && unit_offsets[z.A] == z.D, "unit_offsets");
  PVRNN_CHECK(static_cast<int64_t>(latent_area.size()) == z.Z && static_cast<int64_t>(sense_area.size()) == z.X,
              "latent_area or sense_area");
  int64_t lead_z = 0;
  for (int64_t a : latent_area) lead_z += a == 0;
  z.lead_latents = z.zc + lead_z;
  PVRNN_CHECK(w.element_count() == B * D * D && lat.element_count() == B * D * all, "w or the latent matrix");
  PVRNN_CHECK(c.element_count() == B * D && keep.element_count() == B * D && gain.element_count() == B * D,
              "c, keep or gain");
  PVRNN_CHECK(mmu.element_count() == B * D * Z && msig.element_count() == B * D * Z, "the prior matrices");
  PVRNN_CHECK(mx.element_count() == B * D * z.X, "the readout matrix");
  PVRNN_CHECK(h_start.element_count() == B * S * D && d_start.element_count() == B * S * D, "the carried state");
  PVRNN_CHECK(window.element_count() == B * H * S * 2 * Z && window_out->element_count() == window.element_count(),
              "the window");
  PVRNN_CHECK(exe.element_count() == B * S * 2 * zc && exe_out->element_count() == exe.element_count(), "the executive");
  PVRNN_CHECK(noise.element_count() == B * z.N * H * S * all, "the noise");
  PVRNN_CHECK(x.element_count() == B * H * S * z.X, "the targets");
  PVRNN_CHECK(gkl.element_count() == B * H * S * z.A && gpe.element_count() == B * H * S * z.K, "gkl or gpe");
  PVRNN_CHECK(gexe.element_count() == B * S && mask.element_count() == B * all, "gexe or the mask");
  PVRNN_CHECK(iterations.element_count() == B, "the iteration counts");
  for (size_t b = 0; b < B; ++b)
    PVRNN_CHECK(iterations.typed_data()[b] >= 0 && iterations.typed_data()[b] <= z.N, "the iteration counts");
  const TermsShape terms{1, 1, z.H * z.S, z.D, z.Z, z.X, z.A, z.K, unit_offsets.begin(), latent_area.begin(),
                         sense_area.begin()};  // the window's steps side by side (kernel.h, WindowTerms)
  const Adam adam{learning_rate, b1, b2, eps};
  float *win_out = window_out->typed_data(), *ex_out = exe_out->typed_data();
  std::memcpy(win_out, window.typed_data(), window.element_count() * sizeof(float));
  std::memcpy(ex_out, exe.typed_data(), exe.element_count() * sizeof(float));
  const double work = static_cast<double>(B) * z.N * H * S * D * (D + all) * 2;
  parallel_for_each(z.B, work, [&](int64_t b) {
    const Operands o{w.typed_data() + b * D * D,          lat.typed_data() + b * D * all,
                     c.typed_data() + b * D,              keep.typed_data() + b * D,
                     gain.typed_data() + b * D,           mmu.typed_data() + b * D * Z,
                     msig.typed_data() + b * D * Z,       mx.typed_data() + b * D * z.X,
                     h_start.typed_data() + b * S * D,    d_start.typed_data() + b * S * D,
                     noise.typed_data() + b * z.N * H * S * all,
                     x.typed_data() + b * H * S * z.X,    gkl.typed_data() + b * H * S * z.A,
                     gpe.typed_data() + b * H * S * z.K,  gexe.typed_data() + b * S,
                     mask.typed_data() + b * all,         iterations.typed_data()[b]};
    Window net(z, terms, o, b, scratch());
    net.run(adam, win_out + b * H * S * 2 * Z, ex_out + b * S * 2 * zc);
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PvrnnWindowInference, Infer,
                              ffi::Ffi::Bind()
                                  .Arg<F32>()                   // w (B,D,D)
                                  .Arg<F32>()                   // lat (B,D,Zall)
                                  .Arg<F32>()                   // c (B,D)
                                  .Arg<F32>()                   // keep (B,D)
                                  .Arg<F32>()                   // gain (B,D)
                                  .Arg<F32>()                   // mmu (B,D,Z)
                                  .Arg<F32>()                   // msig (B,D,Z)
                                  .Arg<F32>()                   // mx (B,D,X)
                                  .Arg<F32>()                   // h_start (B,S,D)
                                  .Arg<F32>()                   // d_start (B,S,D)
                                  .Arg<F32>()                   // window (B,H,S,2,Z)
                                  .Arg<F32>()                   // exe (B,S,2,zc)
                                  .Arg<F32>()                   // noise (B,N,H,S,Zall)
                                  .Arg<F32>()                   // x (B,H,S,X)
                                  .Arg<F32>()                   // gkl (B,H,S,A)
                                  .Arg<F32>()                   // gpe (B,H,S,K)
                                  .Arg<F32>()                   // gexe (B,S)
                                  .Arg<F32>()                   // mask (B,Zall)
                                  .Arg<ffi::Buffer<ffi::S32>>()  // iterations (B,)
                                  .Ret<F32>()                   // window (B,H,S,2,Z)
                                  .Ret<F32>()                   // exe (B,S,2,zc)
                                  .Attr<Ints>("unit_offsets")
                                  .Attr<Ints>("latent_area")
                                  .Attr<Ints>("sense_area")
                                  .Attr<double>("learning_rate")
                                  .Attr<double>("b1")
                                  .Attr<double>("b2")
                                  .Attr<double>("eps"));
