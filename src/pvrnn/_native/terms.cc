// The per-step terms of the free energy (pvrnn.step_terms), forward and reverse, as
// XLA FFI custom calls for the CPU: every area's KL divergence of posterior to
// prior and every sensory area's squared prediction error, computed from the
// states of the staggered recurrence (pvrnn.model) in one pass per network.
//
// The loop's states, oldest first: hist_{−2} = start, hist_{−1} = d0, hist_t = ds_t,
// where ds_t holds the association area at step t + 1 and every sensory area at
// step t. For step t and sequence s (row n = t·S + s):
//   prev = [association part of hist_{t−2} | sensory parts of hist_{t−1}]   d_{t−1} of every area
//   cur  = hist_t                                                          d_t of the sensory areas
//   m = prev Mμ,  l = prev Mσ   the prior's mean pre-activation and log σ_p, one lane per latent
//   y = cur Mx                  the prediction's pre-activation, one lane per sensed column
//   kl lane q = l − a1 + ((tanh a0 − tanh m)² + e^{2 a1}) e^{−2 l} / 2 − 1/2
//   pe lane c = (x − tanh y)²
//   kl[n, latent_area[q]] = Σ its lanes,   pe[n, sense_area[c]] = Σ its lanes
// with a0, a1 the posterior's adaptive variables (μ_q = tanh a0, σ_q = e^{a1}) and
// x the target. Mμ, Mσ (D, Z) and Mx (D, X) are block matrices [in, out] of every
// area's prior and readout weights; the kernel knows areas only through
// latent_area and sense_area. Weighting the terms is left to JAX (free_energy.py).
//
// Layouts (row-major float32; B is the product of the leading axes):
//   Fwd(ds (B,T,S,D), d0 (B,S,D), start (B,S,D), post (B,T,S,2,Z), x (B,T,S,X),
//       mmu (B,D,Z), msig (B,D,Z), mx (B,D,X); unit_offsets (A+1,), latent_area (Z,), sense_area (X,))
//       -> kl (B,T,S,A), pe (B,T,S,K)
//   Bwd(the same operands, gkl (B,T,S,A), gpe (B,T,S,K))
//       -> gds, gd0, gstart, gpost, gmmu, gmsig, gmx (the operands' cotangents; x gets none)
//   BwdSums(the same as Bwd) -> Bwd's results, then kl and pe as Fwd computes them:
//       the reverse pass recomputes every lane anyway, so where the cotangents are
//       known before the pass (F linear in the sums, pvrnn.step_terms) one call gives both.
//   LearningPass(the recurrence's operands w, lat, zs, c, h0, d0, keep, gain, the
//       structure of w and lat (pvrnn.model.loop_structure); then start, post, x, mmu,
//       msig, mx, gkl, gpe) -> the recurrence's cotangents (gw, glat, gz, gc, gh0, gd0),
//       then the terms' but gds (gd0, gstart, gpost, gmmu, gmsig, gmx), kl and pe:
//       learning's pass after the draws, the recurrence's forward pass in columns
//       (columns.cc) and then BwdSums run inside its reverse pass, which takes each
//       step's cotangent of d_t from it in the same columns. zs, post, x, gkl, gpe, gz,
//       kl and pe come and go as columns, each step's (S, C) matrix transposed:
//       (B,T,C,S), post's C = 2Z; gpost is (B,T,S,2,Z), rows as the other handlers'.
// Area a holds the state columns [unit_offsets[a], unit_offsets[a + 1]); area 0 is the
// association area, sensory area k is area k + 1. Mμ, Mσ and Mx are zero outside
// their areas' blocks, which the kernel never reads.
// Deterministic: each network runs on one thread, its sums in a fixed order.
//
// The test phase's window (inference.cc) calls window_terms_backward instead, with the
// same arithmetic per lane (Latent, Sensed): its H steps are one step of H·S rows whose
// states are shifted views of one array (kernel.h, WindowTerms), so that array is
// transposed once per iteration, and the targets and the terms' cotangents once per
// step; its results are bit for bit those of the reverse pass on the three views.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <string>
#include <utility>
#include <vector>

#include "kernel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using namespace pvrnn;

using Shape = TermsShape;

// Rows run 16 to a vector (one sequence per lane): each latent's and each sensed
// column's arithmetic then fills whole vectors, and a product touches only the
// weights of its own area. So every operand is transposed, step by step, just
// before the step that reads it (and every result just after the step that
// completes it): a thread's scratch holds a few steps (tens of kilobytes), not
// whole sequences (megabytes at 200 steps × 48 sequences), and the steps in use
// stay in the first-level cache.

// A ring of ``kSteps`` (S, cols) matrices, each transposed into ``cols`` columns of S
// floats (``ld`` apart: S rounded up to whole vectors); step k lives in slot
// k mod kSteps. Storage is the calling thread's own, reused by later calls (no
// allocation, no page faults, per call). The ring's size is a constant so that the
// slot costs no division: at() runs for every unit of every block of rows, and a
// division there took about a tenth of the reverse pass.
template <int64_t kSteps>
struct Tiles {
  static constexpr int64_t steps = kSteps;
  int64_t S, cols, ld;
  float* data;

  Tiles(int64_t s, int64_t c, std::vector<float>& storage)
      : S(s), cols(c), ld(lanes_for(s)) {
    const size_t size = static_cast<size_t>(kSteps) * c * ld;
    if (storage.size() < size) storage.resize(size);
    data = storage.data();
  }

  // Column c of step k (S floats).
  const float* at(int64_t k, int64_t c) const { return data + ((k % steps) * cols + c) * ld; }
  float* at(int64_t k, int64_t c) { return data + ((k % steps) * cols + c) * ld; }

  void zero(int64_t k) { std::fill(at(k, 0), at(k, 0) + cols * ld, 0.0f); }

  // Step k from m (S × cols, row-major).
  void fill(const float* m, int64_t k) { to_columns(m, S, cols, ld, at(k, 0)); }

  // Step k to m (S × cols, row-major).
  void write(float* m, int64_t k) const { from_columns(at(k, 0), S, cols, ld, m); }

  // The same from and to m already in columns (cols × S, row-major): copies, no transposes.
  void fill_columns(const float* m, int64_t k) {
    for (int64_t c = 0; c < cols; ++c) copy_floats(at(k, c), m + c * S, S);
  }
  void write_columns(float* m, int64_t k) const {
    for (int64_t c = 0; c < cols; ++c) copy_floats(m + c * S, at(k, c), S);
  }
};

constexpr int64_t kHistRing = 3;  // a step reads hist steps t, t + 1 and t + 2
using Ring = Tiles<kHistRing>;
using Step = Tiles<1>;  // one step at a time

// Each thread's reusable storage for the columns of one network.
struct Scratch {
  std::vector<float> hist, adaptive, target, out_a, out_b, g_hist, g_adaptive, g_kl, g_pe;
  std::vector<vf> sums_mu, sums_sigma, sums_x;
  std::vector<vf> prev, cur, g_prev, g_cur;  // the window's (window_terms_backward)
  std::vector<float> states, g_last;         // LearningPass's ds (T, S, D) and cotangent of d_t (S, D)
};

// Not inlined: the caller then holds plain references, not a thread-local address that
// the compiler would look up again (a call in a shared library) inside its loops.
__attribute__((noinline)) Scratch& scratch() {
  static thread_local Scratch s;
  return s;
}

// Step k of hist holds d_{k−2} of every area's loop state: k = 0 is start, 1 is d0,
// k ≥ 2 is ds_{k−2}. The (S, D) matrix of step k among those three arrays (or among
// their cotangents); ``state`` = S · D.
template <typename T>
T* hist_step(T* start, T* d0, T* ds, int64_t state, int64_t k) {
  return k == 0 ? start : k == 1 ? d0 : ds + (k - 2) * state;
}


// Σ_j M[j, col] v[j] over the units [first, last) of an area; M is (D, width) row-major.
inline vf units_product(const float* M, int64_t width, int64_t col, int64_t first, int64_t last, const vf* v) {
  vf acc = {};
  for (int64_t j = first; j < last; ++j) acc += M[j * width + col] * v[j];
  return acc;
}

// The same for two matrices at once, each sum in the same order: two independent
// chains of additions in one loop, so that each waits less for the other's latency.
inline void units_products(const float* M, const float* N, int64_t width, int64_t col, int64_t first, int64_t last,
                           const vf* v, vf* m, vf* n) {
  vf acc_m = {}, acc_n = {};
  for (int64_t j = first; j < last; ++j) {
    acc_m += M[j * width + col] * v[j];
    acc_n += N[j * width + col] * v[j];
  }
  *m = acc_m;
  *n = acc_n;
}

// A block of n rows of the loop's states, from columns ``ld`` floats apart: prev
// (d_{t−1} of every area: the association's from the columns at older, the sensory
// areas' from those at old) and cur (d_t of the sensory areas, from now; zero for the
// association).
inline void load_prev_cur(const TermsShape& z, const float* older, const float* old, const float* now, int64_t ld,
                          int n, vf* prev, vf* cur) {
  const int64_t lead = z.unit_offsets[1];
  for (int64_t j = 0; j < lead; ++j) {
    prev[j] = load_mask(older + j * ld, n);
    cur[j] = vf{};
  }
  for (int64_t j = lead; j < z.D; ++j) {
    prev[j] = load_mask(old + j * ld, n);
    cur[j] = load_mask(now + j * ld, n);
  }
}

// The reverse of load_prev_cur: adds the block's cotangents of prev and cur to the
// columns they came from.
inline void spread_prev_cur(const TermsShape& z, const vf* g_prev, const vf* g_cur, float* older, float* old,
                            float* now, int64_t ld, int n) {
  const int64_t lead = z.unit_offsets[1];
  for (int64_t j = 0; j < lead; ++j) store_mask(older + j * ld, load_mask(older + j * ld, n) + g_prev[j], n);
  for (int64_t j = lead; j < z.D; ++j) {
    store_mask(old + j * ld, load_mask(old + j * ld, n) + g_prev[j], n);
    store_mask(now + j * ld, load_mask(now + j * ld, n) + g_cur[j], n);
  }
}

// One network's operands; ``prepare(t)`` transposes what step t reads: hist step
// t + 2 going forward, t going back (the ring holds the other two), the adaptive
// variables and the targets of step t.
struct Network {
  const Shape& z;
  const float *ds, *d0, *start, *post, *x;
  const float *mmu, *msig, *mx;
  Ring hist;
  Step adaptive, target;
  std::vector<vf> prev, cur;  // (D,) vectors of a block of rows: d_{t−1} of every area, d_t of the sensory areas

  Network(const Shape& shape, int64_t b, const float* ds_, const float* d0_, const float* start_, const float* post_,
          const float* x_, const float* mmu_, const float* msig_, const float* mx_)
      : z(shape), ds(ds_ + b * shape.T * shape.S * shape.D), d0(d0_ + b * shape.S * shape.D),
        start(start_ + b * shape.S * shape.D), post(post_ + b * shape.T * shape.S * 2 * shape.Z),
        x(x_ + b * shape.T * shape.S * shape.X), mmu(mmu_ + b * shape.D * shape.Z),
        msig(msig_ + b * shape.D * shape.Z), mx(mx_ + b * shape.D * shape.X),
        hist(shape.S, shape.D, scratch().hist), adaptive(shape.S, 2 * shape.Z, scratch().adaptive),
        target(shape.S, shape.X, scratch().target), prev(shape.D), cur(shape.D) {}

  // Where the states are already columns (LearningPass: columns_forward's T + 2 steps of
  // D columns, hist.ld floats each), or null: they are transposed from ds, d0 and start.
  // With columns, post and x (and the Reverse's gkl, gpe, kl and pe) hold each step as
  // columns too, (2Z, S) and (X, S), not as rows (S, 2Z) and (S, X).
  const float* columns = nullptr;

  void fill_hist(int64_t k) {
    if (columns)
      std::memcpy(hist.at(k, 0), columns + k * z.D * hist.ld, z.D * hist.ld * sizeof(float));
    else
      hist.fill(hist_step(start, d0, ds, z.S * z.D, k), k);
  }

  void prepare(int64_t t, bool forward) {
    if (forward) {
      if (t == 0) {
        fill_hist(0);
        fill_hist(1);
      }
      fill_hist(t + 2);
    } else {
      if (t == z.T - 1) {
        fill_hist(t + 2);
        fill_hist(t + 1);
      }
      fill_hist(t);
    }
    if (columns) {
      adaptive.fill_columns(post + t * z.S * 2 * z.Z, t);
      target.fill_columns(x + t * z.S * z.X, t);
    } else {
      adaptive.fill(post + t * z.S * 2 * z.Z, t);
      target.fill(x + t * z.S * z.X, t);
    }
    prefetch_step(forward ? t + 1 : t - 1, forward);
  }

  // Fetches into the cache what prepare(t, forward) will read; called a step early.
  void prefetch_step(int64_t t, bool forward) const {
    if (t < 0 || t >= z.T) return;
    const int64_t k = forward ? t + 2 : t;
    if (columns)
      prefetch(columns + k * z.D * hist.ld, z.D * hist.ld * sizeof(float));
    else
      prefetch(hist_step(start, d0, ds, z.S * z.D, k), z.S * z.D * sizeof(float));
    prefetch(post + t * z.S * 2 * z.Z, z.S * 2 * z.Z * sizeof(float));
    prefetch(x + t * z.S * z.X, z.S * z.X * sizeof(float));
  }

  // prev and cur of rows s .. s + n − 1 of step t.
  void load_block(int64_t t, int64_t s, int n) {
    load_prev_cur(z, hist.at(t, 0) + s, hist.at(t + 1, 0) + s, hist.at(t + 2, 0) + s, hist.ld, n, prev.data(),
                  cur.data());
  }

  vf area_product(const float* M, int64_t width, int64_t col, int64_t a, const std::vector<vf>& v) const {
    return units_product(M, width, col, z.unit_offsets[a], z.unit_offsets[a + 1], v.data());
  }

  void area_products(const float* M, const float* N, int64_t width, int64_t col, int64_t a, const std::vector<vf>& v,
                     vf* m, vf* n) const {
    units_products(M, N, width, col, z.unit_offsets[a], z.unit_offsets[a + 1], v.data(), m, n);
  }
};

// The cotangents of one latent's lanes of gk · KL: of the prior's pre-activations m
// (mean) and l (log σ_p) and of the posterior's adaptive variables a0, a1.
struct LatentCotangents {
  vf m, l, a0, a1;
};

// The KL lanes of one latent and their pieces, from the prior's pre-activations m, l
// and the posterior's adaptive variables a0, a1 of the same lanes.
struct Latent {
  vf l, a1, mu_p, mu_q, inv, sq2, diff;  // log σ_p, a1, μ_p, μ_q, 1/σ_p², σ_q², μ_q − μ_p

  Latent(vf m, vf l_, vf a0, vf a1_)
      : l(l_), a1(a1_), mu_p(tanh_v(m)), mu_q(tanh_v(a0)), inv(exp_v(-2.0f * l_)), sq2(exp_v(a1_ + a1_)),
        diff(mu_q - mu_p) {}

  // Latent q for the block of rows s .. s + n − 1 of step t.
  static Latent of(const Network& net, int64_t q, int64_t t, int64_t s, int n) {
    vf m, l;
    net.area_products(net.mmu, net.msig, net.z.Z, q, net.z.latent_area[q], net.prev, &m, &l);
    return Latent(m, l, load_mask(net.adaptive.at(t, q) + s, n), load_mask(net.adaptive.at(t, net.z.Z + q) + s, n));
  }

  vf kl() const { return l - a1 + (diff * diff + sq2) * inv * 0.5f - 0.5f; }

  LatentCotangents cotangents(vf gk) const {
    const vf scaled = diff * inv;
    return {gk * -scaled * (1.0f - mu_p * mu_p), gk * (1.0f - (diff * diff + sq2) * inv),
            gk * scaled * (1.0f - mu_q * mu_q), gk * (sq2 * inv - 1.0f)};
  }
};

// The prediction error lanes of one sensed column: x − x̂ and x̂, from the
// prediction's pre-activation y and the target x.
struct Sensed {
  vf prediction, error;  // in this order: error is computed from prediction

  Sensed(vf y, vf x) : prediction(tanh_v(y)), error(x - prediction) {}

  // Sensed column c for the block of rows s .. s + n − 1 of step t.
  static Sensed of(const Network& net, int64_t c, int64_t t, int64_t s, int n) {
    return Sensed(net.area_product(net.mx, net.z.X, c, net.z.sense_area[c] + 1, net.cur),
                  load_mask(net.target.at(t, c) + s, n));
  }

  // The cotangent of y for gp · (x − x̂)².
  vf cotangent(vf gp) const { return gp * -2.0f * error * (1.0f - prediction * prediction); }
};

// g[i] += the prior's share of latent q's cotangents for the units [first, first + units)
// of its area: Mμ[i, q] ∂/∂m + Mσ[i, q] ∂/∂l.
inline void add_prior_cotangent(const float* mmu, const float* msig, int64_t Z, int64_t q, int64_t first,
                                int64_t units, const LatentCotangents& g, vf* out) {
  const float *mu_col = mmu + first * Z + q, *sigma_col = msig + first * Z + q;
  vf* o = out + first;
  for (int64_t i = 0; i < units; ++i) o[i] += mu_col[i * Z] * g.m + sigma_col[i * Z] * g.l;
}

// The same for the readout of sensed column c: Mx[i, c] gy.
inline void add_readout_cotangent(const float* mx, int64_t X, int64_t c, int64_t first, int64_t units, vf gy,
                                  vf* out) {
  const float* x_col = mx + first * X + c;
  vf* o = out + first;
  for (int64_t i = 0; i < units; ++i) o[i] += x_col[i * X] * gy;
}

void forward_one(const Shape& z, Network& net, float* kl, float* pe) {
  Step kl_cols(z.S, z.A, scratch().out_a), pe_cols(z.S, z.K, scratch().out_b);
  for (int64_t t = 0; t < z.T; ++t) {
    net.prepare(t, true);
    kl_cols.zero(t);
    pe_cols.zero(t);
    for (int64_t s = 0; s < z.S; s += kLanes) {
      const int n = static_cast<int>(std::min<int64_t>(kLanes, z.S - s));
      net.load_block(t, s, n);
      for (int64_t q = 0; q < z.Z; ++q) {
        float* out = kl_cols.at(t, z.latent_area[q]) + s;
        store_mask(out, load_mask(out, n) + Latent::of(net, q, t, s, n).kl(), n);
      }
      for (int64_t c = 0; c < z.X; ++c) {
        const vf e = Sensed::of(net, c, t, s, n).error;
        float* out = pe_cols.at(t, z.sense_area[c]) + s;
        store_mask(out, load_mask(out, n) + e * e, n);
      }
    }
    kl_cols.write(kl + t * z.S * z.A, t);
    pe_cols.write(pe + t * z.S * z.K, t);
  }
}

// A weight gradient (D, width) as vectors of lane sums, one per entry of the areas'
// blocks (entry (j, q) for the units j of the area of output q): summed over a few
// steps (kStepsPerSum), then over those sums, then over lanes (rounding grows with
// kStepsPerSum·S/kLanes + T/kStepsPerSum + kLanes additions, not T·S). The vectors
// live in the calling thread's storage, reused by later calls.
struct LaneSums {
  const Shape& z;
  int64_t width;
  const int64_t* area_of;      // (width,) the area of each output, less ``shift``
  int64_t shift;               // 0 for the latents, 1 for the sensed columns (sensory area k is area k + 1)
  std::vector<int64_t> first;  // (width,) where output q's entries start
  vf *total, *step;
  int64_t size;

  LaneSums(const Shape& shape, int64_t w, const int64_t* area, int64_t area_shift, std::vector<vf>& storage)
      : z(shape), width(w), area_of(area), shift(area_shift), first(w) {
    size = 0;
    for (int64_t q = 0; q < w; ++q) {
      first[q] = size;
      const int64_t a = area[q] + shift;
      size += z.unit_offsets[a + 1] - z.unit_offsets[a];
    }
    if (storage.size() < static_cast<size_t>(2 * size)) storage.resize(2 * size);
    total = storage.data();
    step = total + size;
    std::fill(total, total + size, vf{});
  }

  // The vector of entry (j, q); j is one of the units of q's area.
  vf& at(int64_t j, int64_t q) { return step[first[q] + j - z.unit_offsets[area_of[q] + shift]]; }

  // Output q's entries, for its area's units in order.
  vf* entries(int64_t q) { return step + first[q]; }

  void begin() { std::fill(step, step + size, vf{}); }
  void end() {
    for (int64_t i = 0; i < size; ++i) total[i] += step[i];
  }

  // The (D, width) gradient, zero outside the blocks.
  void write(float* out) const {
    std::fill(out, out + z.D * width, 0.0f);
    for (int64_t q = 0; q < width; ++q) {
      const int64_t a = area_of[q] + shift;
      for (int64_t j = z.unit_offsets[a]; j < z.unit_offsets[a + 1]; ++j) {
        float lanes[kLanes];
        std::memcpy(lanes, &total[first[q] + j - z.unit_offsets[a]], sizeof lanes);
        float sum = 0.0f;
        for (float v : lanes) sum += v;
        out[j * width + q] = sum;
      }
    }
  }
};

// The reverse pass of one network: the weight gradients, and the cotangents of hist
// (a ring like the network's: step k gets its last share at step k, which is when it
// is written out) and of the adaptive variables.
struct Reverse {
  const Shape& z;
  Network& net;
  const float *gkl, *gpe;
  LaneSums gmu, gsig, gx;
  Ring g_hist;
  Step g_adaptive, g_kl, g_pe;
  std::vector<vf> g_prev, g_cur;  // (D,) the block's cotangents of prev and cur
  bool weights;                   // whether the weight gradients are summed
  float *kl, *pe;                 // where the terms' values go (B = 1's layout), or null: not computed
  Step kl_cols, pe_cols;          // step t's values, summed as forward_one sums them

  Reverse(const Shape& shape, Network& n, const float* gkl_, const float* gpe_, bool with_weights = true,
          float* kl_ = nullptr, float* pe_ = nullptr)
      : z(shape), net(n), gkl(gkl_), gpe(gpe_), gmu(shape, shape.Z, shape.latent_area, 0, scratch().sums_mu),
        gsig(shape, shape.Z, shape.latent_area, 0, scratch().sums_sigma),
        gx(shape, shape.X, shape.sense_area, 1, scratch().sums_x),
        g_hist(shape.S, shape.D, scratch().g_hist), g_adaptive(shape.S, 2 * shape.Z, scratch().g_adaptive),
        g_kl(shape.S, shape.A, scratch().g_kl), g_pe(shape.S, shape.K, scratch().g_pe), g_prev(shape.D),
        g_cur(shape.D), weights(with_weights), kl(kl_), pe(pe_), kl_cols(shape.S, shape.A, scratch().out_a),
        pe_cols(shape.S, shape.K, scratch().out_b) {
    g_hist.zero(z.T + 1);
    g_hist.zero(z.T);
  }

  // Before step t (the steps run backwards): its cotangents of the terms, and a zero
  // hist step t, which step t is the first to add to; those of step t − 1 are asked for.
  void prepare(int64_t t) {
    if (net.columns) {
      g_kl.fill_columns(gkl + t * z.S * z.A, t);
      g_pe.fill_columns(gpe + t * z.S * z.K, t);
    } else {
      g_kl.fill(gkl + t * z.S * z.A, t);
      g_pe.fill(gpe + t * z.S * z.K, t);
    }
    g_hist.zero(t);
    if (kl) {  // only with kSums
      kl_cols.zero(t);
      pe_cols.zero(t);
    }
    if (t > 0) {
      prefetch(gkl + (t - 1) * z.S * z.A, z.S * z.A * sizeof(float));
      prefetch(gpe + (t - 1) * z.S * z.K, z.S * z.K * sizeof(float));
    }
  }

  // kSums: whether the terms' values are summed too (a template parameter, so that the
  // pass without them compiles as it did before they existed)
  template <bool kSums>
  void latent(int64_t q, int64_t t, int64_t s, int n) {
    const int64_t a = z.latent_area[q];
    const Latent v = Latent::of(net, q, t, s, n);
    const LatentCotangents g = v.cotangents(load_mask(g_kl.at(t, a) + s, n));
    store_mask(g_adaptive.at(t, q) + s, g.a0, n);
    store_mask(g_adaptive.at(t, z.Z + q) + s, g.a1, n);
    if constexpr (kSums) {
      float* out = kl_cols.at(t, a) + s;
      store_mask(out, load_mask(out, n) + v.kl(), n);
    }
    const int64_t first = z.unit_offsets[a], units = z.unit_offsets[a + 1] - first;
    const vf* prev = net.prev.data() + first;
    if (weights) {
      vf *g_mu = gmu.entries(q), *g_sigma = gsig.entries(q);
      for (int64_t i = 0; i < units; ++i) {
        g_mu[i] += g.m * prev[i];
        g_sigma[i] += g.l * prev[i];
      }
    }
    add_prior_cotangent(net.mmu, net.msig, z.Z, q, first, units, g, g_prev.data());
  }

  template <bool kSums>
  void sensed(int64_t c, int64_t t, int64_t s, int n) {
    const Sensed v = Sensed::of(net, c, t, s, n);
    const vf gy = v.cotangent(load_mask(g_pe.at(t, z.sense_area[c]) + s, n));
    if constexpr (kSums) {
      float* out = pe_cols.at(t, z.sense_area[c]) + s;
      store_mask(out, load_mask(out, n) + v.error * v.error, n);
    }
    const int64_t a = z.sense_area[c] + 1;
    const int64_t first = z.unit_offsets[a], units = z.unit_offsets[a + 1] - first;
    const vf* cur = net.cur.data() + first;
    if (weights) {
      vf* g_x = gx.entries(c);
      for (int64_t i = 0; i < units; ++i) g_x[i] += gy * cur[i];
    }
    add_readout_cotangent(net.mx, z.X, c, first, units, gy, g_cur.data());
  }

  // Adds the block's g_prev and g_cur to the rows of hist they came from.
  void spread(int64_t t, int64_t s, int n) {
    spread_prev_cur(z, g_prev.data(), g_cur.data(), g_hist.at(t, 0) + s, g_hist.at(t + 1, 0) + s,
                    g_hist.at(t + 2, 0) + s, g_hist.ld, n);
  }
};

constexpr int64_t kStepsPerSum = 8;

// Where the cotangents of hist's steps go.
struct HistCotangents {
  float *g_start, *g_d0, *g_ds;
  int64_t state;  // S · D
  float* step(int64_t k) const { return hist_step(g_start, g_d0, g_ds, state, k); }
};

// Step t of the reverse pass (the steps run from the last to the first, as in the
// recurrence's own reverse pass, which LearningPass runs it inside): the cotangents of
// step t's adaptive variables to g_post, and hist step t + 2's, complete now, to g_last
// (S, D; or null: LearningPass reads them from r.g_hist's columns). ``next_last``: where
// step t − 1's g_last will go, fetched for writing (or null).
template <bool kSums>
void backward_step(const Shape& z, Network& net, Reverse& r, int64_t t, float* g_post, float* g_last,
                   float* next_last) {
  const int64_t back = z.T - 1 - t;  // steps done before this one
  if (r.weights && back % kStepsPerSum == 0) {
    r.gmu.begin();
    r.gsig.begin();
    r.gx.begin();
  }
  net.prepare(t, false);
  r.prepare(t);
  for (int64_t s = 0; s < z.S; s += kLanes) {
    const int n = static_cast<int>(std::min<int64_t>(kLanes, z.S - s));
    net.load_block(t, s, n);
    std::fill(r.g_prev.begin(), r.g_prev.end(), vf{});
    std::fill(r.g_cur.begin(), r.g_cur.end(), vf{});
    for (int64_t q = 0; q < z.Z; ++q) r.latent<kSums>(q, t, s, n);
    for (int64_t c = 0; c < z.X; ++c) r.sensed<kSums>(c, t, s, n);
    r.spread(t, s, n);
  }
  if (r.weights && (back % kStepsPerSum == kStepsPerSum - 1 || t == 0)) {
    r.gmu.end();
    r.gsig.end();
    r.gx.end();
  }
  // g_post in rows always: Adam reads it beside the posterior's own (T, S, 2, Z) arrays,
  // and XLA's loops over it in columns took about three times as long
  r.g_adaptive.write(g_post + t * z.S * 2 * z.Z, t);
  if constexpr (kSums) {
    if (net.columns) {
      r.kl_cols.write_columns(r.kl + t * z.S * z.A, t);
      r.pe_cols.write_columns(r.pe + t * z.S * z.K, t);
    } else {
      r.kl_cols.write(r.kl + t * z.S * z.A, t);
      r.pe_cols.write(r.pe + t * z.S * z.K, t);
    }
  }
  if (g_last) r.g_hist.write(g_last, t + 2);
  if (t > 0) {
    prefetch_for_write(g_post + (t - 1) * z.S * 2 * z.Z, z.S * 2 * z.Z * sizeof(float));
    if (next_last) prefetch_for_write(next_last, z.S * z.D * sizeof(float));
  }
}

template <bool kSums>
void backward_one(const Shape& z, Network& net, Reverse& r, const HistCotangents& out, float* g_post) {
  for (int64_t t = z.T - 1; t >= 0; --t)
    backward_step<kSums>(z, net, r, t, g_post, out.step(t + 2), out.step(t + 1));
  r.g_hist.write(out.step(1), 1);
  r.g_hist.write(out.step(0), 0);
}

ffi::Error shape_of(ffi::Span<const int64_t> ds, ffi::Span<const int64_t> post, ffi::Span<const int64_t> x,
                    ffi::Span<const int64_t> kl, ffi::Span<const int64_t> pe, ffi::Span<const int64_t> unit_offsets,
                    ffi::Span<const int64_t> latent_area, ffi::Span<const int64_t> sense_area, Shape* z) {
  const size_t r = ds.size();
  if (r < 3 || post.size() != r + 1 || x.size() != r || kl.size() != r || pe.size() != r)
    return ffi::Error::InvalidArgument("pvrnn terms: ranks of the states, posterior, targets or terms");
  int64_t B = 1;
  for (size_t i = 0; i + 3 < r; ++i) B *= ds[i];
  *z = Shape{B,         ds[r - 3], ds[r - 2], ds[r - 1],          post[r],           x[r - 1], kl[r - 1],
             pe[r - 1], unit_offsets.begin(), latent_area.begin(), sense_area.begin()};
  if (z->D <= 0 || z->Z <= 0 || z->X <= 0 || z->A < 2 || z->K != z->A - 1)
    return ffi::Error::InvalidArgument("pvrnn terms: bad sizes");
  if (static_cast<int64_t>(unit_offsets.size()) != z->A + 1 || unit_offsets[0] != 0 || unit_offsets[z->A] != z->D)
    return ffi::Error::InvalidArgument("pvrnn terms: unit_offsets do not cover the states");
  for (int64_t a = 0; a < z->A; ++a)
    if (unit_offsets[a + 1] <= unit_offsets[a]) return ffi::Error::InvalidArgument("pvrnn terms: an empty area");
  if (static_cast<int64_t>(latent_area.size()) != z->Z || static_cast<int64_t>(sense_area.size()) != z->X)
    return ffi::Error::InvalidArgument("pvrnn terms: latent_area or sense_area of the wrong length");
  for (int64_t a : latent_area)
    if (a < 0 || a >= z->A) return ffi::Error::InvalidArgument("pvrnn terms: latent_area out of range");
  for (int64_t k : sense_area)
    if (k < 0 || k >= z->K) return ffi::Error::InvalidArgument("pvrnn terms: sense_area out of range");
  return ffi::Error::Success();
}

constexpr const char* kKernel = "terms";  // in shape errors
using Ints = ffi::Span<const int64_t>;

// The operands but the states ds (which LearningPass computes itself).
ffi::Error check_given_operands(const Shape& z, F32& d0, F32& start, F32& post, F32& x, F32& mmu, F32& msig,
                                F32& mx) {
  const size_t B = z.B, T = z.T, S = z.S, D = z.D, Z = z.Z, X = z.X;
  PVRNN_CHECK(d0.element_count() == B * S * D && start.element_count() == B * S * D, "d0 or start");
  PVRNN_CHECK(post.element_count() == B * T * S * 2 * Z, "the posterior");
  PVRNN_CHECK(x.element_count() == B * T * S * X, "the targets");
  PVRNN_CHECK(mmu.element_count() == B * D * Z && msig.element_count() == B * D * Z, "the prior matrices");
  PVRNN_CHECK(mx.element_count() == B * D * X, "the readout matrix");
  return ffi::Error::Success();
}

ffi::Error check_operands(const Shape& z, F32& ds, F32& d0, F32& start, F32& post, F32& x, F32& mmu, F32& msig,
                          F32& mx) {
  PVRNN_CHECK(ds.element_count() == static_cast<size_t>(z.B * z.T * z.S * z.D), "ds");
  return check_given_operands(z, d0, start, post, x, mmu, msig, mx);
}

double work_of(const Shape& z) { return static_cast<double>(z.B) * z.T * z.S * (3 * z.D + 4 * (z.Z + z.X)); }

ffi::Error Forward(F32 ds, F32 d0, F32 start, F32 post, F32 x, F32 mmu, F32 msig, F32 mx, R32 kl, R32 pe,
                   Ints unit_offsets, Ints latent_area, Ints sense_area) {
  Shape z;
  ffi::Error err = shape_of(ds.dimensions(), post.dimensions(), x.dimensions(), kl->dimensions(), pe->dimensions(),
                            unit_offsets, latent_area, sense_area, &z);
  if (err.failure()) return err;
  err = check_operands(z, ds, d0, start, post, x, mmu, msig, mx);
  if (err.failure()) return err;
  const float *p_ds = ds.typed_data(), *p_d0 = d0.typed_data(), *p_start = start.typed_data(),
              *p_post = post.typed_data(), *p_x = x.typed_data(), *p_mmu = mmu.typed_data(),
              *p_msig = msig.typed_data(), *p_mx = mx.typed_data();
  float *p_kl = kl->typed_data(), *p_pe = pe->typed_data();
  parallel_for_each(z.B, work_of(z), [&](int64_t b) {
    Network net(z, b, p_ds, p_d0, p_start, p_post, p_x, p_mmu, p_msig, p_mx);
    forward_one(z, net, p_kl + b * z.T * z.S * z.A, p_pe + b * z.T * z.S * z.K);
  });
  return ffi::Error::Success();
}

// The reverse pass of every network; kl and pe null or where the terms' values go.
ffi::Error reverse_all(F32& ds, F32& d0, F32& start, F32& post, F32& x, F32& mmu, F32& msig, F32& mx, F32& gkl,
                       F32& gpe, R32& gds, R32& gd0, R32& gstart, R32& gpost, R32& gmmu, R32& gmsig, R32& gmx,
                       float* p_kl, float* p_pe, Ints unit_offsets, Ints latent_area, Ints sense_area) {
  Shape z;
  ffi::Error err = shape_of(ds.dimensions(), post.dimensions(), x.dimensions(), gkl.dimensions(), gpe.dimensions(),
                            unit_offsets, latent_area, sense_area, &z);
  if (err.failure()) return err;
  err = check_operands(z, ds, d0, start, post, x, mmu, msig, mx);
  if (err.failure()) return err;
  PVRNN_CHECK(gds->element_count() == ds.element_count() && gd0->element_count() == d0.element_count() &&
                  gstart->element_count() == start.element_count() && gpost->element_count() == post.element_count(),
              "the states' or posterior's cotangents");
  PVRNN_CHECK(gmmu->element_count() == mmu.element_count() && gmsig->element_count() == msig.element_count() &&
                  gmx->element_count() == mx.element_count(),
              "the matrices' cotangents");
  const float *p_ds = ds.typed_data(), *p_d0 = d0.typed_data(), *p_start = start.typed_data(),
              *p_post = post.typed_data(), *p_x = x.typed_data(), *p_mmu = mmu.typed_data(),
              *p_msig = msig.typed_data(), *p_mx = mx.typed_data(), *p_gkl = gkl.typed_data(),
              *p_gpe = gpe.typed_data();
  float *p_gds = gds->typed_data(), *p_gd0 = gd0->typed_data(), *p_gstart = gstart->typed_data(),
        *p_gpost = gpost->typed_data(), *p_gmmu = gmmu->typed_data(), *p_gmsig = gmsig->typed_data(),
        *p_gmx = gmx->typed_data();
  parallel_for_each(z.B, 2.0 * work_of(z), [&](int64_t b) {
    const int64_t seq = z.T * z.S, state = z.S * z.D;
    Network net(z, b, p_ds, p_d0, p_start, p_post, p_x, p_mmu, p_msig, p_mx);
    Reverse r(z, net, p_gkl + b * seq * z.A, p_gpe + b * seq * z.K, true, p_kl ? p_kl + b * seq * z.A : nullptr,
              p_pe ? p_pe + b * seq * z.K : nullptr);
    const HistCotangents out{p_gstart + b * state, p_gd0 + b * state, p_gds + b * seq * z.D, state};
    if (p_kl)
      backward_one<true>(z, net, r, out, p_gpost + b * seq * 2 * z.Z);
    else
      backward_one<false>(z, net, r, out, p_gpost + b * seq * 2 * z.Z);
    r.gmu.write(p_gmmu + b * z.D * z.Z);
    r.gsig.write(p_gmsig + b * z.D * z.Z);
    r.gx.write(p_gmx + b * z.D * z.X);
  });
  return ffi::Error::Success();
}

ffi::Error Backward(F32 ds, F32 d0, F32 start, F32 post, F32 x, F32 mmu, F32 msig, F32 mx, F32 gkl, F32 gpe,
                    R32 gds, R32 gd0, R32 gstart, R32 gpost, R32 gmmu, R32 gmsig, R32 gmx,
                    Ints unit_offsets, Ints latent_area, Ints sense_area) {
  return reverse_all(ds, d0, start, post, x, mmu, msig, mx, gkl, gpe, gds, gd0, gstart, gpost, gmmu, gmsig, gmx,
                     nullptr, nullptr, unit_offsets, latent_area, sense_area);
}

ffi::Error BackwardSums(F32 ds, F32 d0, F32 start, F32 post, F32 x, F32 mmu, F32 msig, F32 mx, F32 gkl, F32 gpe,
                        R32 gds, R32 gd0, R32 gstart, R32 gpost, R32 gmmu, R32 gmsig, R32 gmx, R32 kl, R32 pe,
                        Ints unit_offsets, Ints latent_area, Ints sense_area) {
  PVRNN_CHECK(kl->element_count() == gkl.element_count() && pe->element_count() == gpe.element_count(),
              "the terms");
  return reverse_all(ds, d0, start, post, x, mmu, msig, mx, gkl, gpe, gds, gd0, gstart, gpost, gmmu, gmsig, gmx,
                     kl->typed_data(), pe->typed_data(), unit_offsets, latent_area, sense_area);
}

// Learning's pass of one network after its latents are drawn: the recurrence's forward
// pass in columns (columns.cc) into the thread's storage, then the terms' reverse pass
// (with their values) run inside the recurrence's, step by step from the last. Step t of
// the terms completes the cotangent of d_t in its ring's columns, where the recurrence's
// step t reads it at once: the states and their cotangent pass between the two in one
// layout, neither transposed nor written to or read back from a (T, S, D) array of XLA's.
ffi::Error LearningPass(F32 w, F32 lat, F32 zs, F32 c, F32 h0, F32 d0, F32 keep, F32 gain, F32 w_in, F32 lat_in, F32 start,
                        F32 post, F32 x, F32 mmu, F32 msig, F32 mx, F32 gkl, F32 gpe, R32 gw, R32 glat, R32 gz,
                        R32 gc, R32 gh0, R32 gd0_loop, R32 gd0, R32 gstart, R32 gpost, R32 gmmu, R32 gmsig, R32 gmx,
                        R32 kl, R32 pe, Ints unit_offsets, Ints latent_area, Ints sense_area) {
  // post, x, zs, gkl and gpe (and their results) come as columns, (..., T, C, S): their
  // shapes as the other handlers' rows (..., T, S, C), the posterior's (..., T, S, 2, Z)
  auto rows_of = [](ffi::Span<const int64_t> columns) {
    std::vector<int64_t> d(columns.begin(), columns.end());
    if (d.size() >= 2) std::swap(d[d.size() - 1], d[d.size() - 2]);
    return d;
  };
  const std::vector<int64_t> x_rows = rows_of(x.dimensions()), gkl_rows = rows_of(gkl.dimensions()),
                             gpe_rows = rows_of(gpe.dimensions());
  std::vector<int64_t> post_rows = rows_of(post.dimensions());
  PVRNN_CHECK(!post_rows.empty() && post_rows.back() % 2 == 0, "the posterior");
  post_rows.back() /= 2;
  post_rows.insert(post_rows.end() - 1, 2);
  // the states' shape (..., T, S, D): the targets' with the units of h0
  std::vector<int64_t> states = x_rows;
  PVRNN_CHECK(!states.empty() && h0.dimensions().size() > 0, "the targets or h0");
  states.back() = h0.dimensions()[h0.dimensions().size() - 1];
  Shape z;
  ffi::Error err =
      shape_of(states, post_rows, x_rows, gkl_rows, gpe_rows, unit_offsets, latent_area, sense_area, &z);
  if (err.failure()) return err;
  const auto zdims = zs.dimensions();
  PVRNN_CHECK(zdims.size() == states.size(), "the latents");
  const int64_t B = z.B, D = z.D, Zr = zdims[zdims.size() - 2], state = z.S * z.D, seq = z.T * z.S;
  err = check_given_operands(z, d0, start, post, x, mmu, msig, mx);
  if (err.failure()) return err;
  const size_t b = B, d = D, zr = Zr;
  PVRNN_CHECK(h0.element_count() == b * state, "h0");
  PVRNN_CHECK(zs.element_count() == b * seq * zr && gz->element_count() == b * seq * zr, "the latents or gz");
  PVRNN_CHECK(w.element_count() == b * d * d && gw->element_count() == b * d * d && w_in.element_count() == b * d * d,
              "w, gw or w's structure");
  PVRNN_CHECK(lat.element_count() == b * d * zr && glat->element_count() == b * d * zr &&
                  lat_in.element_count() == b * d * zr,
              "the latent matrix, its cotangent or its structure");
  PVRNN_CHECK(c.element_count() == b * d && keep.element_count() == b * d && gain.element_count() == b * d &&
                  gc->element_count() == b * d,
              "c, keep, gain or gc");
  PVRNN_CHECK(gh0->element_count() == b * state && gd0_loop->element_count() == b * state &&
                  gd0->element_count() == b * state && gstart->element_count() == b * state &&
                  gpost->element_count() == post.element_count(),
              "the states' or posterior's cotangents");
  PVRNN_CHECK(gmmu->element_count() == mmu.element_count() && gmsig->element_count() == msig.element_count() &&
                  gmx->element_count() == mx.element_count(),
              "the matrices' cotangents");
  PVRNN_CHECK(kl->element_count() == gkl.element_count() && pe->element_count() == gpe.element_count(), "the terms");
  const double work = 2.0 * work_of(z) + 3.0 * B * seq * D * (D + Zr);
  parallel_for_each(B, work, [&](int64_t n) {
    const LoopSizes loop{z.T, z.S, D, Zr};
    const float *w_n = w.typed_data() + n * D * D, *lat_n = lat.typed_data() + n * D * Zr,
                *keep_n = keep.typed_data() + n * D, *gain_n = gain.typed_data() + n * D;
    const float* start_n = start.typed_data() + n * state;
    const LoopStructure where{w_in.typed_data() + n * D * D, lat_in.typed_data() + n * D * Zr};
    const float* columns = columns_forward(loop, w_n, lat_n, where, zs.typed_data() + n * seq * Zr,
                                           c.typed_data() + n * D, h0.typed_data() + n * state,
                                           d0.typed_data() + n * state, start_n, keep_n, gain_n);
    Network net(z, 0, nullptr, d0.typed_data() + n * state, start_n, post.typed_data() + n * seq * 2 * z.Z,
                x.typed_data() + n * seq * z.X, mmu.typed_data() + n * D * z.Z, msig.typed_data() + n * D * z.Z,
                mx.typed_data() + n * D * z.X);
    net.columns = columns;
    Reverse r(z, net, gkl.typed_data() + n * seq * z.A, gpe.typed_data() + n * seq * z.K, true,
              kl->typed_data() + n * seq * z.A, pe->typed_data() + n * seq * z.K);
    float* g_post = gpost->typed_data() + n * seq * 2 * z.Z;
    const StateCotangentFeed feed = [&](int64_t t) {
      backward_step<true>(z, net, r, t, g_post, nullptr, nullptr);
      return static_cast<const float*>(r.g_hist.at(t + 2, 0));
    };
    columns_backward(loop, w_n, lat_n, where, keep_n, gain_n, feed, gw->typed_data() + n * D * D,
                     glat->typed_data() + n * D * Zr, gz->typed_data() + n * seq * Zr, gc->typed_data() + n * D,
                     gh0->typed_data() + n * state, gd0_loop->typed_data() + n * state);
    r.g_hist.write(gd0->typed_data() + n * state, 1);
    r.g_hist.write(gstart->typed_data() + n * state, 0);
    r.gmu.write(gmmu->typed_data() + n * D * z.Z);
    r.gsig.write(gmsig->typed_data() + n * D * z.Z);
    r.gx.write(gmx->typed_data() + n * D * z.X);
  });
  return ffi::Error::Success();
}
}  // namespace

void pvrnn::plan_window_terms(const TermsShape& z, int64_t shift, const float* x, const float* mmu,
                              const float* msig, const float* mx, const float* gkl, const float* gpe,
                              WindowTerms* plan) {
  plan->shape = z;
  plan->shift = shift;
  plan->mmu = mmu;
  plan->msig = msig;
  plan->mx = mx;
  const int64_t R = z.S, ld = lanes_for(R);
  to_columns(x, R, z.X, ld, reused(plan->target, z.X * ld));
  to_columns(gkl, R, z.A, ld, reused(plan->g_kl, z.A * ld));
  to_columns(gpe, R, z.K, ld, reused(plan->g_pe, z.K * ld));
  reused(plan->post, 2 * z.Z * ld);
  reused(plan->g_post, 2 * z.Z * ld);
  reused(plan->hist, z.D * lanes_for(R + 2 * shift));
  reused(plan->g_hist, z.D * lanes_for(R + 2 * shift));
}

namespace {

// The terms' reverse pass for the window's rows s .. s + n − 1, from their d_{t−1}
// (prev) and d_t (cur): the cotangents of their adaptive variables into the columns
// g_post (2Z of them, ``ld`` floats apart, as post's), and of prev and cur (zeroed here).
void window_block(const WindowTerms& p, const float* post, int64_t ld, int64_t s, int n, const vf* prev, const vf* cur,
                  float* g_post, vf* g_prev, vf* g_cur) {
  const TermsShape& z = p.shape;
  const int64_t Z = z.Z, *off = z.unit_offsets;
  std::fill(g_prev, g_prev + z.D, vf{});
  std::fill(g_cur, g_cur + z.D, vf{});
  for (int64_t q = 0; q < Z; ++q) {
    const int64_t area = z.latent_area[q], first = off[area], units = off[area + 1] - first;
    vf m, l;
    units_products(p.mmu, p.msig, Z, q, first, first + units, prev, &m, &l);
    const Latent v(m, l, load_mask(post + q * ld + s, n), load_mask(post + (Z + q) * ld + s, n));
    const LatentCotangents g = v.cotangents(load_mask(p.g_kl.data() + area * ld + s, n));
    store_mask(g_post + q * ld + s, g.a0, n);
    store_mask(g_post + (Z + q) * ld + s, g.a1, n);
    add_prior_cotangent(p.mmu, p.msig, Z, q, first, units, g, g_prev);
  }
  for (int64_t c = 0; c < z.X; ++c) {
    const int64_t sense = z.sense_area[c], first = off[sense + 1], units = off[sense + 2] - first;
    const Sensed v(units_product(p.mx, z.X, c, first, first + units, cur), load_mask(p.target.data() + c * ld + s, n));
    const vf gy = v.cotangent(load_mask(p.g_pe.data() + sense * ld + s, n));
    add_readout_cotangent(p.mx, z.X, c, first, units, gy, g_cur);
  }
}

}  // namespace

void pvrnn::window_terms_backward(WindowTerms& p, const float* hist, const float* post, float* g_hist, float* gpost) {
  const TermsShape& z = p.shape;
  const int64_t R = z.S, ld = lanes_for(R), rows = R + 2 * p.shift, ldh = lanes_for(rows);
  float *h = p.hist.data(), *g_h = p.g_hist.data(), *a = p.post.data(), *g_a = p.g_post.data();
  to_columns(hist, rows, z.D, ldh, h);
  to_columns(post, R, 2 * z.Z, ld, a);
  std::fill(g_h, g_h + z.D * ldh, 0.0f);
  Scratch& mem = scratch();
  vf *prev = reused(mem.prev, z.D), *cur = reused(mem.cur, z.D), *g_prev = reused(mem.g_prev, z.D),
     *g_cur = reused(mem.g_cur, z.D);
  for (int64_t s = 0; s < R; s += kLanes) {
    const int n = static_cast<int>(std::min<int64_t>(kLanes, R - s));
    // the views of hist at lanes s, s + shift and s + 2·shift (their cotangents overlap
    // too, and each lane of a unit gets at most two shares, so their order is no matter)
    load_prev_cur(z, h + s, h + s + p.shift, h + s + 2 * p.shift, ldh, n, prev, cur);
    window_block(p, a, ld, s, n, prev, cur, g_a, g_prev, g_cur);
    spread_prev_cur(z, g_prev, g_cur, g_h + s, g_h + s + p.shift, g_h + s + 2 * p.shift, ldh, n);
  }
  from_columns(g_h, rows, z.D, ldh, g_hist);
  from_columns(g_a, R, 2 * z.Z, ld, gpost);
}

namespace {

// Every handler's operands after the loop's: those of the terms' own.
template <typename Binding>
auto with_terms_operands(Binding binding) {
  return std::move(binding).template Arg<F32>()  // start (B,S,D)
      .template Arg<F32>()             // post (B,T,S,2,Z)
      .template Arg<F32>()             // x (B,T,S,X)
      .template Arg<F32>()             // mmu (B,D,Z)
      .template Arg<F32>()             // msig (B,D,Z)
      .template Arg<F32>();            // mx (B,D,X)
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PvrnnTermsForward, Forward,
                              with_terms_operands(ffi::Ffi::Bind()
                                                      .Arg<F32>()   // ds (B,T,S,D)
                                                      .Arg<F32>())  // d0 (B,S,D)
                                  .Ret<F32>()  // kl (B,T,S,A)
                                  .Ret<F32>()  // pe (B,T,S,K)
                                  .Attr<Ints>("unit_offsets")
                                  .Attr<Ints>("latent_area")
                                  .Attr<Ints>("sense_area"));

namespace {

// What both reverse handlers take and the cotangents they return.
auto reverse_binding() {
  return with_terms_operands(ffi::Ffi::Bind()
                                 .Arg<F32>()   // ds
                                 .Arg<F32>())  // d0
      .Arg<F32>()   // gkl (B,T,S,A)
      .Arg<F32>()   // gpe (B,T,S,K)
      .Ret<F32>()   // gds
      .Ret<F32>()   // gd0
      .Ret<F32>()   // gstart
      .Ret<F32>()   // gpost
      .Ret<F32>()   // gmmu
      .Ret<F32>()   // gmsig
      .Ret<F32>();  // gmx
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PvrnnTermsBackward, Backward,
                              reverse_binding()
                                  .Attr<Ints>("unit_offsets")
                                  .Attr<Ints>("latent_area")
                                  .Attr<Ints>("sense_area"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(PvrnnTermsBackwardSums, BackwardSums,
                              reverse_binding()
                                  .Ret<F32>()  // kl (B,T,S,A)
                                  .Ret<F32>()  // pe (B,T,S,K)
                                  .Attr<Ints>("unit_offsets")
                                  .Attr<Ints>("latent_area")
                                  .Attr<Ints>("sense_area"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(PvrnnLearningPass, LearningPass,
                              with_terms_operands(ffi::Ffi::Bind()
                                                      .Arg<F32>()   // w (B,D,D) [out, in]
                                                      .Arg<F32>()   // lat (B,D,Zr): the loop's latent matrix
                                                      .Arg<F32>()   // zs (B,T,Zr,S): its latent inputs, as columns
                                                      .Arg<F32>()   // c (B,D)
                                                      .Arg<F32>()   // h0 (B,S,D)
                                                      .Arg<F32>()   // d0 (B,S,D)
                                                      .Arg<F32>()   // keep (B,D)
                                                      .Arg<F32>()   // gain (B,D)
                                                      .Arg<F32>()   // w's structure (B,D,D): 1 in its blocks, else 0
                                                      .Arg<F32>())  // lat's structure (B,D,Zr)
                                  .Arg<F32>()   // gkl (B,T,A,S), as columns like post, x and their results
                                  .Arg<F32>()   // gpe (B,T,K,S)
                                  .Ret<F32>()   // gw (B,D,D)
                                  .Ret<F32>()   // glat (B,D,Zr)
                                  .Ret<F32>()   // gz (B,T,Zr,S)
                                  .Ret<F32>()   // gc (B,D)
                                  .Ret<F32>()   // gh0 (B,S,D)
                                  .Ret<F32>()   // gd0 through the recurrence (B,S,D)
                                  .Ret<F32>()   // gd0 through the terms (B,S,D)
                                  .Ret<F32>()   // gstart (B,S,D)
                                  .Ret<F32>()   // gpost (B,T,S,2,Z): in rows
                                  .Ret<F32>()   // gmmu
                                  .Ret<F32>()   // gmsig
                                  .Ret<F32>()   // gmx
                                  .Ret<F32>()   // kl (B,T,A,S)
                                  .Ret<F32>()   // pe (B,T,K,S)
                                  .Attr<Ints>("unit_offsets")
                                  .Attr<Ints>("latent_area")
                                  .Attr<Ints>("sense_area"));
