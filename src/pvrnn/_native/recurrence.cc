// The leaky-integrator recurrence of pvrnn.recurrence, forward and reverse, as
// XLA FFI custom calls for the CPU.
//
//   forward:  h_t = keep ⊙ h_{t−1} + d_{t−1} Wg + gain ⊙ u_t,   d_t = tanh(h_t)
//             with Wg = Wᵀ diag(gain), the same folding of 1/τ as the lax.scan
//   reverse:  δ_t = keep ⊙ δ_{t+1} + gh_t + (gd_t + δ_{t+1} Wb) ⊙ (1 − d_t²)
//
// Why native code: one step is a (S, D) × (D, D) product with D ≈ 45 and S ≈ 48
// plus an elementwise pass — microseconds of arithmetic. Run as a lax.scan, every
// step pays XLA's per-operation overhead several times, which costs more than the
// arithmetic. Here the whole loop runs inside one call, batched over every leading
// axis (networks under vmap), with the product and the elementwise pass kept in
// registers and L1.
//
// The products skip the weights' exact zeros a block at a time: the model's areas
// leave nearly half of them zero (at the paper's sizes, 4 of the recurrent matrix's 9
// blocks and two thirds of the latents' matrix; see "Products that skip the weights'
// zero blocks" below), and skipping a zero changes no number.
//
// With low-rank inputs (the latents of every area, Z ≪ D) the drive is formed in
// the loop, so that no (T, S, D) input array exists at all:
//   h_t = keep ⊙ h_{t−1} + gain ⊙ (W d_{t−1} + L z_t + c [+ u_t])
//
// Layouts (row-major, all float32). B is the product of all leading axes.
//   Fwd(w (B,D,D) [out, in], lat (B,D,Z) [out, in], zs (B,T,S,Z), c (B,D), u (B,T,S,D),
//       h0 (B,S,D), d0 (B,S,D), keep (B,D), gain (B,D); with_u, with_hs) -> hs, ds (B,T,S,D)
//       (with_hs = 0: hs is a placeholder, not written)
//   Bwd(wb = diag(gain) W (B,D,D), lat, zs, keep, gain, gh, gd, ds (B,T,S,D), d0 (B,S,D);
//       with_gh, with_gd, with_gu)
//       -> gu (B,T,S,D) = gain ⊙ δ_t (the cotangent of u), gw (B,D,D), glat (B,D,Z),
//          gz (B,T,S,Z), gc (B,D), gh0 = keep ⊙ δ_0, gd0 = δ_0 Wb (B,S,D)
//   where gh, gd are the cotangents of hs, ds. A flag of 0 says that an operand is
//   zero or unused (a placeholder of any shape is passed then): in learning nothing
//   depends on hs, and reading a zero array costs as much as a real one.
// Deterministic: the result does not depend on threads or on the batch size. The
// batch elements (networks) run in parallel on the kernel's own threads
// (PvrnnSetThreads), each element on one thread from start to end.

#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <memory>
#include <mutex>
#include <string>
#include <algorithm>
#include <chrono>
#include <functional>
#include <thread>

#include <sched.h>
#include <vector>

#include "kernel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using namespace pvrnn;

// Rows s .. s+R−1 of times_matrix: R × NV accumulators stay in registers.
template <int R, int NV>
inline void rows_times_matrix(const float* x, int s, int K, int ldx, const vf* M, const float* x2, int K2,
                              int ldx2, const vf* M2, float* out, int ldo) {
  vf acc[R][NV] = {};
  const float* xs = x + static_cast<int64_t>(s) * ldx;
  for (int j = 0; j < K; ++j) {
    const vf* m = M + j * NV;
    for (int r = 0; r < R; ++r) {
      const vf xr = broadcast(&xs[r * ldx + j]);
      for (int v = 0; v < NV; ++v) acc[r][v] += xr * m[v];
    }
  }
  const float* xs2 = x2 + static_cast<int64_t>(s) * ldx2;
  for (int j = 0; j < K2; ++j) {
    const vf* m = M2 + j * NV;
    for (int r = 0; r < R; ++r) {
      const vf xr = broadcast(&xs2[r * ldx2 + j]);
      for (int v = 0; v < NV; ++v) acc[r][v] += xr * m[v];
    }
  }
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) store(out + static_cast<int64_t>(s + r) * ldo + v * kLanes, acc[r][v]);
}

// Rows per register block. Six rows of three or four vectors (18 or 24 accumulators)
// still fit AVX-512's 32 registers with the matrix's row and a broadcast, and each
// vector of the matrix loaded serves six multiply-adds: at the baseline sizes the
// forward loop took 0.90 and the reverse loop 0.92 of their time with four rows (GCC 12,
// Zen 5); eight rows spill. Narrower matrices keep four rows. Any block size gives
// the same numbers: a row's sums do not depend on the rows beside it. With AVX2's 16
// registers, where a vector takes two (kernel.h's Pair), the rows are as many as keep
// the accumulators within 14 of them.
template <int NV>
constexpr int big_block() {
#if PVRNN_VECTOR_PAIRS
  constexpr int rows = 7 / NV;  // 2 · rows · NV registers of accumulators ≤ 14
  return rows > 6 ? 6 : rows < 1 ? 1 : rows;
#else
  return NV >= 3 ? 6 : 4;
#endif
}

// The rows of the blocks after the big ones: four, or fewer where those spill.
template <int NV>
constexpr int small_block() {
  return big_block<NV>() < 4 ? big_block<NV>() : 4;
}

// out (S, ·) = x (S, K) × M (K, ·) + x2 (S, K2) × M2 (K2, ·), with M and M2 given
// as rows of NV zero-padded vectors; x rows are ldx apart, x2 rows ldx2, out rows
// ldo. Rows are stored in increasing order with whole-vector stores: a row's
// overhang lands in the next row's start, which that row then overwrites, and in
// the slack of ``out`` (≥ kLanes floats) after the last row.
template <int NV>
void times_matrix(const float* x, int S, int K, int ldx, const vf* M, const float* x2, int K2, int ldx2,
                  const vf* M2, float* out, int ldo) {
  constexpr int R = big_block<NV>(), R2 = small_block<NV>();
  int s = 0;
  for (; s + R <= S; s += R) rows_times_matrix<R, NV>(x, s, K, ldx, M, x2, K2, ldx2, M2, out, ldo);
  for (; s + R2 <= S; s += R2) rows_times_matrix<R2, NV>(x, s, K, ldx, M, x2, K2, ldx2, M2, out, ldo);
  for (; s < S; ++s) rows_times_matrix<1, NV>(x, s, K, ldx, M, x2, K2, ldx2, M2, out, ldo);
}

// Any width: the same product with the vector count at run time (slower, rarely used).
void times_matrix_any(const float* x, int S, int K, int ldx, const vf* M, const float* x2, int K2, int ldx2,
                      const vf* M2, float* out, int ldo, int nv) {
  std::vector<vf> acc(nv);
  for (int s = 0; s < S; ++s) {
    for (auto& a : acc) a = vf{};
    for (int j = 0; j < K; ++j) {
      const vf xr = splat(x[static_cast<int64_t>(s) * ldx + j]);
      for (int v = 0; v < nv; ++v) acc[v] += xr * M[j * nv + v];
    }
    for (int j = 0; j < K2; ++j) {
      const vf xr = splat(x2[static_cast<int64_t>(s) * ldx2 + j]);
      for (int v = 0; v < nv; ++v) acc[v] += xr * M2[j * nv + v];
    }
    for (int v = 0; v < nv; ++v) store(out + static_cast<int64_t>(s) * ldo + v * kLanes, acc[v]);
  }
}

void product2(const float* x, int S, int K, int ldx, const vf* M, const float* x2, int K2, int ldx2,
              const vf* M2, float* out, int ldo, int nv) {
  switch (nv) {
    case 0: return;
    case 1: return times_matrix<1>(x, S, K, ldx, M, x2, K2, ldx2, M2, out, ldo);
    case 2: return times_matrix<2>(x, S, K, ldx, M, x2, K2, ldx2, M2, out, ldo);
    case 3: return times_matrix<3>(x, S, K, ldx, M, x2, K2, ldx2, M2, out, ldo);
    case 4: return times_matrix<4>(x, S, K, ldx, M, x2, K2, ldx2, M2, out, ldo);
    default: return times_matrix_any(x, S, K, ldx, M, x2, K2, ldx2, M2, out, ldo, nv);
  }
}

// Products that skip the weights' zero blocks. The areas' connections leave most of
// the recurrent matrix zero (a sensory area hears only itself and the association
// area; each area's latents drive only that area): a product's output vector is the
// sum over only those inputs whose matrix entries there are not all zero (Runs), and
// the output vectors follow the groups of units that share their zero blocks
// (VectorLayout, chosen by plan_layout). Skipping an exact zero changes no sum: the
// products still add in the same order, and adding x · 0 to a sum that starts at +0
// leaves it as it was.

// A product's operand: x (rows ldx apart) times M (rows of nv vectors), over runs.
struct Factor {
  const float* x;
  int ldx;
  const vf* M;
  const Runs* runs;
};

// acc[r] += Σ over vector v's runs of x[s + r][j] M[j][v], j ascending.
template <int R>
PVRNN_VECTOR_INLINE void add_runs(const Factor& f, int nv, int s, int v, vf (&acc)[R]) {
  const float* rows[R];
  for (int r = 0; r < R; ++r) rows[r] = f.x + static_cast<int64_t>(s + r) * f.ldx;
  const Runs& runs = *f.runs;
  for (int k = runs.first[v]; k < runs.first[v + 1]; ++k) {
    const vf* m = f.M + static_cast<int64_t>(runs.begin[k]) * nv + v;
    for (int j = runs.begin[k], end = runs.end[k]; j < end; ++j, m += nv) {
      const vf mj = in_registers(*m);
      for (int r = 0; r < R; ++r) acc[r] += broadcast(rows[r] + j) * mj;
    }
  }
}

// Rows s .. s+R−1, one output vector at a time: R accumulators in registers.
template <int R>
void rows_times(const Factor& a, const Factor* b, int nv, int s, float* out, int ldo) {
  for (int v = 0; v < nv; ++v) {
    vf acc[R] = {};
    add_runs<R>(a, nv, s, v, acc);
    if (b) add_runs<R>(*b, nv, s, v, acc);
    for (int r = 0; r < R; ++r) store(out + static_cast<int64_t>(s + r) * ldo + v * kLanes, acc[r]);
  }
}

// Rows per register block: eight accumulators keep both multiply-add units busy
// through their latency (four cycles), in one AVX-512 register each or in AVX2 pairs.
// Any block size gives the same numbers: a row's sums do not depend on the rows beside it.
constexpr int kRows = PVRNN_VECTOR_PAIRS ? 4 : 8;

// out (S rows ldo apart, nv vectors each) = a.x a.M + b.x b.M (b may be null). Where
// every vector needs the same inputs (no zero blocks), the row blocks of product2 are
// quicker: each broadcast input serves all the vectors there.
void times(const Factor& a, const Factor* b, int S, int nv, float* out, int ldo) {
  if (a.runs->common >= 0 && (!b || b->runs->common >= 0))
    return product2(a.x, S, a.runs->common, a.ldx, a.M, b ? b->x : nullptr, b ? b->runs->common : 0,
                    b ? b->ldx : 0, b ? b->M : nullptr, out, ldo, nv);
  int s = 0;
  for (; s + kRows <= S; s += kRows) rows_times<kRows>(a, b, nv, s, out, ldo);
  for (; s + 2 <= S; s += 2) rows_times<2>(a, b, nv, s, out, ldo);
  for (; s < S; ++s) rows_times<1>(a, b, nv, s, out, ldo);
}

// Per vector of M (K rows of nv vectors), the ascending runs of rows whose vector there
// is not all zero.
void find_runs(const std::vector<vf>& M, int K, int nv, Runs* runs) {
  runs->begin.clear();
  runs->end.clear();
  runs->first.assign(1, 0);
  for (int v = 0; v < nv; ++v) {
    bool open = false;
    for (int j = 0; j < K; ++j) {
      const vf m = M[static_cast<size_t>(j) * nv + v];
      bool nonzero = false;
      for (int l = 0; l < kLanes; ++l) nonzero |= m[l] != 0.0f;  // NaN counts as nonzero
      if (nonzero && !open) runs->begin.push_back(j);
      if (!nonzero && open) runs->end.push_back(j);
      open = nonzero;
    }
    if (open) runs->end.push_back(K);
    runs->first.push_back(static_cast<int>(runs->begin.size()));
  }
  // common: every vector's one run is the same [0, common) (no zero blocks; zero rows
  // after it are skipped all the same), else −1; 0 for a matrix of zeros
  runs->common = runs->begin.empty() ? 0 : runs->end[0];
  for (int v = 0; v < nv && !runs->begin.empty(); ++v) {
    const int k = runs->first[v];
    if (runs->first[v + 1] != k + 1 || runs->begin[k] != 0 || runs->end[k] != runs->common) runs->common = -1;
  }
}

// Units [0, D) in vectors of at most kLanes units, none spanning two groups; starts:
// the groups' first units, ascending from 0.
void lay_out(const std::vector<int>& starts, int D, VectorLayout* l) {
  l->first.clear();
  l->width.clear();
  l->lane.assign(D, 0);
  for (size_t g = 0; g < starts.size(); ++g) {
    const int end = g + 1 < starts.size() ? starts[g + 1] : D;
    for (int u = starts[g]; u < end; u += kLanes) {
      const int v = l->vectors(), width = std::min(kLanes, end - u);
      l->first.push_back(u);
      l->width.push_back(width);
      for (int i = u; i < u + width; ++i) l->lane[i] = v * kLanes + (i - u);
    }
  }
}

// Units' zero patterns: for each of D units a bitset over K inputs.
struct Patterns {
  int words;
  std::vector<uint64_t> bits;  // unit i's words [i · words, (i + 1) · words)
  template <class F>
  Patterns(int D, int K, F nonzero) : words((K + 63) / 64), bits(static_cast<size_t>(D) * words, 0) {
    for (int i = 0; i < D; ++i)
      for (int j = 0; j < K; ++j)
        if (nonzero(i, j)) bits[static_cast<size_t>(i) * words + j / 64] |= uint64_t{1} << (j % 64);
  }
  const uint64_t* of(int i) const { return &bits[static_cast<size_t>(i) * words]; }
};

// The groups of units: a unit starts a new group where its zero pattern differs from
// the unit's before it.
std::vector<int> pattern_groups(const Patterns& p, int D) {
  std::vector<int> starts{0};
  for (int i = 1; i < D; ++i)
    if (!std::equal(p.of(i), p.of(i) + p.words, p.of(i - 1))) starts.push_back(i);
  return starts;
}

// How many (input, vector) pairs a product over l's vectors multiplies: input j
// counts for vector v when one of its units has a nonzero weight from j.
int64_t active_pairs(const Patterns& p, const VectorLayout& l) {
  int64_t pairs = 0;
  for (int v = 0; v < l.vectors(); ++v)
    for (int w = 0; w < p.words; ++w) {
      uint64_t any = 0;
      for (int i = l.first[v]; i < l.first[v] + l.width[v]; ++i) any |= p.of(i)[w];
      pairs += __builtin_popcountll(any);
    }
  return pairs;
}

// The cheaper of two layouts of D units for a product over K inputs, where
// nonzero(i, j) says whether unit i's weight from input j is: in vectors by the
// units' zero patterns, or simply 16 units at a time. A vector costs its (input,
// vector) pairs plus ``per_vector``; ties keep the plain layout.
template <class F>
void plan_layout(int D, int K, F nonzero, int64_t per_vector, VectorLayout* l) {
  const Patterns patterns(D, K, nonzero);
  VectorLayout grouped;
  lay_out(pattern_groups(patterns, D), D, &grouped);
  lay_out({0}, D, l);
  if (grouped.vectors() > l->vectors() + 1) return;  // fragmented: not worth laying out
  auto cost = [&](const VectorLayout& x) { return active_pairs(patterns, x) + per_vector * x.vectors(); };
  if (cost(grouped) < cost(*l)) *l = std::move(grouped);
}

struct Sizes {
  int64_t B, T, S, D, Z;
};

int vectors(int64_t width) { return static_cast<int>((width + kLanes - 1) / kLanes); }

// What one output vector costs beyond its products' multiply-adds, in their units (a
// (row, vector) pair of a product): the forward pass's tanh and the reverse pass's
// elementwise step, measured roughly. They only choose a layout, never a number.
constexpr int64_t kForwardVectorCost = 16, kReverseVectorCost = 8;

// value(j, i) for input j and unit i as K rows of l's vectors (zero in the padding).
template <class F>
void lay_rows(const VectorLayout& l, int K, F value, std::vector<vf>& out) {
  const int nv = l.vectors();
  out.assign(static_cast<size_t>(K) * nv, vf{});
  for (int j = 0; j < K; ++j)
    for (int v = 0; v < nv; ++v) {
      vf& m = out[static_cast<size_t>(j) * nv + v];
      for (int q = 0; q < l.width[v]; ++q) m[q] = value(j, l.first[v] + q);
    }
}

// (D,) per-unit values in l's lanes, zero in the padding.
void lay_units(const VectorLayout& l, const float* units, int D, std::vector<float>& out) {
  out.assign(static_cast<size_t>(l.padded()), 0.0f);
  for (int i = 0; i < D; ++i) out[l.lane[i]] = units[i];
}

// Each thread's storage for the loops of one batch element.
struct LoopScratch {
  LeakyPlan plan;  // the reverse handler's element's weights, laid out again by every call
  std::vector<vf> x, G_total, G_step, gc_step;
  std::vector<float> acc, total, gu, back;
  std::vector<float> h_steps;  // the forward loop's last two h_t, where hs is not kept
  std::vector<double> gc;
};

// Not inlined: the caller then holds plain references, not a thread-local address that
// the compiler would look up again (a call in a shared library) inside its loops.
__attribute__((noinline)) LoopScratch& loop_scratch() {
  static thread_local LoopScratch s;
  return s;
}

// The forward loop's operands that depend only on the weights: Wᵀdiag(gain) and
// Lᵀdiag(gain) as rows of the output layout's vectors, their runs, and keep, gain and
// gain ⊙ c in its lanes. Output unit i's inputs are row i of [W | L].
void plan_forward(int D, int Z, const float* w, const float* lat, const float* c, const float* keep,
                  const float* g, LeakyPlan& p) {
  auto nonzero = [=](int i, int j) {
    return j < D ? w[static_cast<int64_t>(i) * D + j] != 0.0f : lat[static_cast<int64_t>(i) * Z + j - D] != 0.0f;
  };
  plan_layout(D, D + Z, nonzero, kForwardVectorCost, &p.out);
  lay_rows(p.out, D, [=](int j, int i) { return w[static_cast<int64_t>(i) * D + j] * g[i]; }, p.forward);
  lay_rows(p.out, Z, [=](int q, int i) { return lat[static_cast<int64_t>(i) * Z + q] * g[i]; }, p.forward_latent);
  find_runs(p.forward, D, p.out.vectors(), &p.forward_runs);
  find_runs(p.forward_latent, Z, p.out.vectors(), &p.latent_runs);
  lay_units(p.out, keep, D, p.keep_f);
  lay_units(p.out, g, D, p.gain_f);
  std::vector<float>& bias = p.row;
  bias.resize(D);
  for (int i = 0; i < D; ++i) bias[i] = g[i] * c[i];
  lay_units(p.out, bias.data(), D, p.bias_f);
}

// The forward loop of one batch element (its operands at the pointers):
//   h_t = keep ⊙ h_{t−1} + d_{t−1} Wᵀdiag(gain) + z_t Lᵀdiag(gain) + gain ⊙ c [+ gain ⊙ u_t].
// The product's rows are the output layout's vectors; h_t and d_t are written unit by
// unit as rows of D, each vector whole (its padding lands on the next vector's units,
// which that vector then writes) except where it would pass the step's last row.
// A null hs keeps only the two latest h_t, in the thread's storage: writing the
// (T, S, D) array that learning never reads took about a fifth of the forward pass on the Zen 5.
void forward_loop(const Sizes& z, const LeakyPlan& p, const float* zs, const float* us, const float* h0,
                  const float* d0, float* hs, float* ds) {
  const int S = z.S, D = z.D, Z = z.Z, nv = p.out.vectors(), ldo = p.out.padded();
  const int64_t n = static_cast<int64_t>(S) * D;
  const Factor state{nullptr, D, p.forward.data(), &p.forward_runs};
  const Factor latents{nullptr, Z, p.forward_latent.data(), &p.latent_runs};
  const float *keep = p.keep_f.data(), *gain = p.gain_f.data(), *bias = p.bias_f.data();
  float* acc = reused(loop_scratch().acc, static_cast<size_t>(S) * ldo);
  float* h_steps = hs ? nullptr : reused(loop_scratch().h_steps, static_cast<size_t>(2 * n));
  const float* h_prev = h0;
  const float* d_prev = d0;
  for (int64_t t = 0; t < z.T; ++t) {
    const int64_t at = t * n;
    Factor x = state, x2 = latents;
    x.x = d_prev;
    x2.x = zs + t * S * Z;
    times(x, Z > 0 ? &x2 : nullptr, S, nv, acc, ldo);
    const float* u = us ? us + at : nullptr;
    float* h = hs ? hs + at : h_steps + (t % 2) * n;
    float* d = ds + at;
    for (int s = 0; s < S; ++s)
      for (int v = 0; v < nv; ++v) {
        const int64_t k = static_cast<int64_t>(s) * D + p.out.first[v];
        const int m = p.out.width[v];
        const bool whole = k + kLanes <= n;
        auto ld = [whole, m](const float* q) { return whole ? load(q) : load_mask(q, m); };
        vf hk = load(&keep[v * kLanes]) * ld(h_prev + k) + load(&acc[s * ldo + v * kLanes]) +
                load(&bias[v * kLanes]);
        if (u) hk += ld(u + k) * load(&gain[v * kLanes]);
        const vf dk = tanh_v(hk);
        if (whole) {
          store(h + k, hk);
          store(d + k, dk);
        } else {
          store_mask(h + k, hk, m);
          store_mask(d + k, dk, m);
        }
      }
    h_prev = h;
    d_prev = d;
    if (t + 1 < z.T) {
      if (hs) prefetch_for_write(h + n, n * sizeof(float));
      prefetch_for_write(d + n, n * sizeof(float));
    }
  }
}

const LeakyPlan& cached_plan(const LoopSizes& z, const float* w, const float* lat, const float* c, const float* keep,
                             const float* gain, int64_t slot, bool with_reverse);

void forward_one(const Sizes& z, int64_t b, const float* w, const float* lat, const float* zs, const float* c,
                 const float* us, const float* h0, const float* d0, const float* keep, const float* gain,
                 float* hs, float* ds) {
  const int64_t D = z.D, Z = z.Z, n = z.S * z.D;
  const LeakyPlan& p = cached_plan(LoopSizes{z.T, z.S, D, Z}, w + b * D * D, lat + b * D * Z, c + b * D, keep + b * D,
                                   gain + b * D, b, false);
  forward_loop(z, p, zs + b * z.T * z.S * Z, us ? us + b * z.T * n : nullptr, h0 + b * n, d0 + b * n,
               hs ? hs + b * z.T * n : nullptr, ds + b * z.T * n);
}

// Rows i .. i+R−1 of G (rows of NV vectors) += g (S rows, ldg apart)ᵀ × x (S rows of
// NV vectors): a weight gradient's share of one step, an outer-product sum over the
// S rows, with the R × NV block of G in registers while the rows stream past.
template <int R, int NV>
inline void rows_add_outer(const float* g, int ldg, const vf* x, int S, int i, vf* G) {
  vf acc[R][NV];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) acc[r][v] = G[(i + r) * NV + v];
  for (int s = 0; s < S; ++s) {
    const vf* xs = x + s * NV;
    for (int r = 0; r < R; ++r) {
      const vf gr = broadcast(&g[static_cast<int64_t>(s) * ldg + i + r]);
      for (int v = 0; v < NV; ++v) acc[r][v] += gr * xs[v];
    }
  }
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) G[(i + r) * NV + v] = acc[r][v];
}

template <int NV>
void add_outer(const float* g, int ldg, const vf* x, int S, int D, vf* G) {
  constexpr int R = big_block<NV>(), R2 = small_block<NV>();
  int i = 0;
  for (; i + R <= D; i += R) rows_add_outer<R, NV>(g, ldg, x, S, i, G);
  for (; i + R2 <= D; i += R2) rows_add_outer<R2, NV>(g, ldg, x, S, i, G);
  for (; i < D; ++i) rows_add_outer<1, NV>(g, ldg, x, S, i, G);
}

void add_outer_any(const float* g, int ldg, const vf* x, int S, int D, int nv, vf* G) {
  for (int i = 0; i < D; ++i)
    for (int s = 0; s < S; ++s) {
      const vf gr = splat(g[static_cast<int64_t>(s) * ldg + i]);
      for (int v = 0; v < nv; ++v) G[i * nv + v] += gr * x[s * nv + v];
    }
}

// G (D rows of nv vectors) += g (S × D, rows ldg apart)ᵀ × x (S rows of nv vectors).
void outer(const float* g, int ldg, const vf* x, int S, int D, int nv, vf* G) {
  switch (nv) {
    case 0: return;
    case 1: return add_outer<1>(g, ldg, x, S, D, G);
    case 2: return add_outer<2>(g, ldg, x, S, D, G);
    case 3: return add_outer<3>(g, ldg, x, S, D, G);
    case 4: return add_outer<4>(g, ldg, x, S, D, G);
    default: return add_outer_any(g, ldg, x, S, D, nv, G);
  }
}

// A sum over steps kept in two levels: each step's share is summed apart and then
// added, so that rounding grows with T + S additions rather than T·S.
struct StepSum {
  std::vector<vf>&total, &step;
  StepSum(size_t n, std::vector<vf>& total_storage, std::vector<vf>& step_storage)
      : total(total_storage), step(step_storage) {
    total.assign(n, vf{});
    step.assign(n, vf{});
  }
  void begin() { for (auto& x : step) x = vf{}; }
  void end() { for (size_t i = 0; i < total.size(); ++i) total[i] += step[i]; }
};

// Columns [first, first + width) of the rows of nv vectors at units' lanes (the rows
// of G are in a layout's lanes), as a (D, width) matrix.
void unpad_columns(const std::vector<vf>& G, const VectorLayout& l, int D, int nv, int first, int width, float* out) {
  for (int i = 0; i < D; ++i) {
    const float* row = reinterpret_cast<const float*>(&G[static_cast<size_t>(l.lane[i]) * nv]);
    std::memcpy(out + static_cast<int64_t>(i) * width, row + first, width * sizeof(float));
  }
}

// The reverse loop's operands that depend only on the weights. The state cotangent δ
// lives in a layout of its own (plan.back: unit i's inputs there are column i of Wb),
// and the product δ [Wb | diag(gain) L] has a row for each of its lanes (zero in the
// padding): its columns are the layout's vectors (the step back) and then the Z
// latents' (their share). keep and gain in the layout's lanes.
void plan_reverse(int D, int Z, const float* wb, const float* lat, const float* k, const float* g, LeakyPlan& p) {
  plan_layout(D, D, [=](int i, int j) { return wb[static_cast<int64_t>(j) * D + i] != 0.0f; }, kReverseVectorCost,
              &p.back);
  const VectorLayout& l = p.back;
  const int nv = l.vectors(), nvc = nv + vectors(Z);
  p.reverse.assign(static_cast<size_t>(l.padded()) * nvc, vf{});
  for (int j = 0; j < D; ++j) {
    vf* row = &p.reverse[static_cast<size_t>(l.lane[j]) * nvc];
    for (int v = 0; v < nv; ++v)
      for (int q = 0; q < l.width[v]; ++q) row[v][q] = wb[static_cast<int64_t>(j) * D + l.first[v] + q];
    for (int q = 0; q < Z; ++q) row[nv + q / kLanes][q % kLanes] = g[j] * lat[static_cast<int64_t>(j) * Z + q];
  }
  find_runs(p.reverse, l.padded(), nvc, &p.reverse_runs);
  lay_units(l, k, D, p.keep);
  lay_units(l, g, D, p.gain);
}

// Plans of recent weights, a thread's own: batch element b's in slot b mod kPlanSlots.
// The test phase plans each network's fixed weights a few times per step over its 200
// steps; planning took about a tenth of its time outside the inference iterations.
struct PlanSlot {
  int64_t D = -1, Z = -1;
  bool reverse = false;        // whether the reverse pass's part is planned too
  std::vector<float> weights;  // w, lat, c, keep, gain as planned
  LeakyPlan plan;
};
constexpr int64_t kPlanSlots = 32;

__attribute__((noinline)) std::vector<PlanSlot>& plan_slots() {
  static thread_local std::vector<PlanSlot> slots(kPlanSlots);
  return slots;
}

// Whether ``slot`` planned these weights: the same sizes and the same bits (a plan is
// a function of the bits alone, so an equal copy gives an equal plan).
bool planned(const PlanSlot& slot, int64_t D, int64_t Z, const float* const (&parts)[5], const int64_t (&sizes)[5]) {
  if (slot.D != D || slot.Z != Z) return false;
  const float* k = slot.weights.data();
  for (int i = 0; i < 5; ++i) {
    if (std::memcmp(k, parts[i], sizes[i] * sizeof(float)) != 0) return false;
    k += sizes[i];
  }
  return true;
}

// The plan of these weights (w (D, D), lat (D, Z) [out, in], c, keep, gain (D,)) for
// passes of z.T steps of z.S sequences, with the reverse pass's part when asked: from
// the calling thread's slot, planned again only when its weights differ. The reference
// holds until the thread's next call.
const LeakyPlan& cached_plan(const LoopSizes& z, const float* w, const float* lat, const float* c, const float* keep,
                             const float* gain, int64_t slot, bool with_reverse) {
  const int64_t D = z.D, Z = z.Z;
  const float* const parts[5] = {w, lat, c, keep, gain};
  const int64_t sizes[5] = {D * D, D * Z, D, D, D};
  PlanSlot& s = plan_slots()[static_cast<size_t>(slot % kPlanSlots)];
  const bool same = planned(s, D, Z, parts, sizes);
  if (!same) {
    s.weights.clear();
    for (int i = 0; i < 5; ++i) s.weights.insert(s.weights.end(), parts[i], parts[i] + sizes[i]);
    s.D = D;
    s.Z = Z;
    s.reverse = false;
    plan_forward(static_cast<int>(D), static_cast<int>(Z), w, lat, c, keep, gain, s.plan);
  }
  if (with_reverse && !s.reverse) {
    // Wb = diag(gain) W, as the FFI reverse pass receives it (the same float products)
    std::vector<float>& wb = s.plan.wb;
    wb.resize(static_cast<size_t>(D) * D);
    for (int64_t i = 0; i < D; ++i)
      for (int64_t j = 0; j < D; ++j) wb[i * D + j] = gain[i] * w[i * D + j];
    plan_reverse(static_cast<int>(D), static_cast<int>(Z), wb.data(), lat, keep, gain, s.plan);
    s.reverse = true;
  }
  s.plan.size = z;
  return s.plan;
}

// The reverse pass's per-element state of one batch element, in the calling thread's
// storage (LoopScratch; ``assign`` keeps its capacity, so a later call allocates
// nothing). δ's rows are in the plan's layout (nv vectors, P floats; padded lanes hold
// zeros); the product's rows hold PC floats (its nvc vectors: the layout's, then the
// latents'); the weight gradients' inputs [d_{t−1} | z_t] are nvx plain vectors.
struct Reverse {
  int S, D, Z, nv, nvc, nvx, P, PC;
  const VectorLayout& layout;
  const std::vector<vf>& M;          // plan_reverse's matrix
  const Runs& runs;
  const std::vector<float>&keep, &gain;  // (P,) with zero padding
  std::vector<float>& total;         // δ_t (S × P)
  std::vector<float>& gu;            // gain ⊙ δ_t (S × P)
  std::vector<float>& back;          // δ_t [Wb | gain L] (S × PC): from_next and gz
  std::vector<vf>& x;                // [d_{t−1} | z_t] (S rows of nvx vectors, + slack)
  StepSum G;                         // Σ_t gu_tᵀ [d_{t−1} | z_t] (P rows of nvx vectors)
  std::vector<vf>& gc_step;
  std::vector<double>& gc;

  // weights: whether the pass keeps gu_t and sums the weight gradients (otherwise the
  // storage only they use is left as it is: the test phase's window runs this pass 50
  // times a step, and zeroing that storage took about 1 % of its time).
  Reverse(const Sizes& z, const LeakyPlan& plan, LoopScratch& mem, bool weights)
      : S(z.S), D(z.D), Z(z.Z), nv(plan.back.vectors()), nvc(nv + vectors(z.Z)), nvx(vectors(z.D + z.Z)),
        P(nv * kLanes), PC(nvc * kLanes), layout(plan.back), M(plan.reverse), runs(plan.reverse_runs),
        keep(plan.keep), gain(plan.gain), total(mem.total), gu(mem.gu), back(mem.back), x(mem.x),
        G(weights ? static_cast<size_t>(P) * nvx : 0, mem.G_total, mem.G_step), gc_step(mem.gc_step), gc(mem.gc) {
    total.assign(static_cast<size_t>(S) * P, 0.0f);
    back.assign(static_cast<size_t>(S) * PC, 0.0f);
    if (!weights) return;
    gu.assign(static_cast<size_t>(S) * P, 0.0f);
    x.assign(static_cast<size_t>(S) * nvx + 1, vf{});
    gc_step.assign(nv, vf{});
    gc.assign(D, 0.0);
  }

  // δ_t = keep ⊙ δ_{t+1} + gh_t + (gd_t + δ_{t+1} Wb) ⊙ (1 − d_t²), gu_t = gain ⊙ δ_t, and
  // the step's share of gc. gh, gd, d: rows of D floats (gh, gd may be null). ``ahead``:
  // (S, D) matrices that later steps read (or null), fetched into the cache row by row.
  // kWeights: whether gu_t and the step's share of gc are kept (for the weight
  // gradients, or gu_out); the test phase's window needs neither.
  template <bool kWeights>
  void state_step(const float* gh, const float* gd, const float* d, const float* const (&ahead)[3]) {
    if constexpr (kWeights)
      for (auto& v : gc_step) v = vf{};
    for (int s = 0; s < S; ++s) {
      const int64_t row = static_cast<int64_t>(s) * D;
      for (const float* a : ahead) prefetch(a ? a + row : nullptr, D * sizeof(float));
      for (int v = 0; v < nv; ++v) {
        const int m = layout.width[v];
        const int64_t unit = row + layout.first[v];
        const int at = s * P + v * kLanes;
        const vf dk = load_mask(d + unit, m);
        vf rest = load(&back[static_cast<size_t>(s) * PC + v * kLanes]);
        if (gd) rest += load_mask(gd + unit, m);
        vf next = load(&keep[v * kLanes]) * load(&total[at]);
        if (gh) next += load_mask(gh + unit, m);
        next += rest * (1.0f - dk * dk);
        store(&total[at], next);
        if constexpr (kWeights) {
          const vf scaled = next * load(&gain[v * kLanes]);
          store(&gu[at], scaled);
          gc_step[v] += scaled;
        }
      }
    }
    if constexpr (kWeights)
      for (int i = 0; i < D; ++i) gc[i] += gc_step[layout.lane[i] / kLanes][layout.lane[i] % kLanes];
  }

  // x = [d_{t−1} | z_t] row by row (d_prev rows of D floats, z rows of Z floats).
  void gather_inputs(const float* d_prev, const float* z_t) {
    float* xf = reinterpret_cast<float*>(x.data());
    const int PX = nvx * kLanes, nd = vectors(D), tail = D - (nd - 1) * kLanes;
    for (int s = 0; s < S; ++s) {
      float* row = xf + static_cast<int64_t>(s) * PX;
      for (int v = 0; v < nd; ++v)
        store(row + v * kLanes, load_mask(d_prev + static_cast<int64_t>(s) * D + v * kLanes, v + 1 < nd ? kLanes : tail));
      // the latents' vector may reach into the next row, which its own stores then overwrite
      if (Z > 0) {
        for (int q = 0; q < Z; q += kLanes)
          store(row + D + q, load_mask(z_t + static_cast<int64_t>(s) * Z + q, std::min(kLanes, Z - q)));
      }
    }
  }

  // The weight gradients' share of the step, G += gu_tᵀ x: the rows of each of the
  // layout's vectors (its padded rows would add nothing).
  void add_weight_share() {
    G.begin();
    for (int v = 0; v < nv; ++v)
      outer(gu.data() + v * kLanes, P, x.data(), S, layout.width[v], nvx, G.step.data() + v * kLanes * nvx);
    G.end();
  }
};

// One batch element of the reverse loop. Per step t (from the last): the state
// cotangent δ_t, the drive cotangent gu_t = gain ⊙ δ_t, the weight gradients' share
// gu_tᵀ [d_{t−1} | z_t], and one product δ_t [Wb | gain L] that gives both the
// cotangent passed to step t − 1 and the latents' cotangent gu_t L. A null gw skips
// the weight gradients (gw, glat and gc are then not written).
void backward_loop(const Sizes& z, int64_t b, const LeakyPlan& plan, const float* zs, const float* gh,
                   const float* gd, const float* ds, const float* d0, float* gu_out, float* gw, float* glat, float* gz,
                   float* gc, float* gh0, float* gd0) {
  const int S = z.S, D = z.D, Z = z.Z;
  const int64_t n = static_cast<int64_t>(S) * D;
  const bool keep_gu = gw || gu_out;
  Reverse r(z, plan, loop_scratch(), keep_gu);
  const std::vector<int>& lane = r.layout.lane;
  const Factor delta{r.total.data(), r.P, r.M.data(), &r.runs};
  for (int64_t t = z.T - 1; t >= 0; --t) {
    const int64_t at = (b * z.T + t) * n;
    const float* const ahead[3] = {gh && t > 0 ? gh + at - n : nullptr, gd && t > 0 ? gd + at - n : nullptr,
                                   t > 1 ? ds + at - 2 * n : nullptr};  // step t − 1's, and its gather's
    const float* gd_t = gd ? gd + at : nullptr;
    if (keep_gu)
      r.state_step<true>(gh ? gh + at : nullptr, gd_t, ds + at, ahead);
    else
      r.state_step<false>(gh ? gh + at : nullptr, gd_t, ds + at, ahead);
    if (gu_out)
      for (int s = 0; s < S; ++s)
        for (int i = 0; i < D; ++i) gu_out[at + s * D + i] = r.gu[static_cast<size_t>(s) * r.P + lane[i]];
    const float* z_t = zs + (b * z.T + t) * S * Z;
    if (t > 0) {
      // the next step's latents and their cotangent: the loop walks back through them,
      // which the hardware's prefetchers do not follow
      if (gw) prefetch(z_t - S * Z, static_cast<int64_t>(S) * Z * sizeof(float));
      prefetch_for_write(gz + (b * z.T + t - 1) * S * Z, static_cast<int64_t>(S) * Z * sizeof(float));
    }
    if (gw) {
      r.gather_inputs(t > 0 ? ds + at - n : d0 + b * n, z_t);
      r.add_weight_share();
    }
    times(delta, nullptr, S, r.nvc, r.back.data(), r.PC);
    float* gz_t = gz + (b * z.T + t) * S * Z;
    for (int s = 0; s < S; ++s)  // a few floats a row: a loop, not a memcpy call per row
      for (int q = 0; q < Z; ++q) gz_t[s * Z + q] = r.back[static_cast<size_t>(s) * r.PC + r.P + q];
  }
  if (gw) {
    unpad_columns(r.G.total, r.layout, D, r.nvx, 0, D, gw + b * D * D);
    if (Z > 0) unpad_columns(r.G.total, r.layout, D, r.nvx, D, Z, glat + b * D * Z);
    for (int i = 0; i < D; ++i) gc[b * D + i] = static_cast<float>(r.gc[i]);
  }
  for (int s = 0; s < S; ++s)
    for (int i = 0; i < D; ++i) {
      gh0[b * n + s * D + i] = r.keep[lane[i]] * r.total[static_cast<size_t>(s) * r.P + lane[i]];
      gd0[b * n + s * D + i] = r.back[static_cast<size_t>(s) * r.PC + lane[i]];
    }
}

void backward_one(const Sizes& z, int64_t b, const float* wb, const float* lat, const float* zs,
                  const float* keep, const float* gain, const float* gh, const float* gd, const float* ds,
                  const float* d0, float* gu_out, float* gw, float* glat, float* gz, float* gc, float* gh0,
                  float* gd0) {
  const int64_t D = z.D, Z = z.Z;
  LeakyPlan& p = loop_scratch().plan;
  plan_reverse(z.D, z.Z, wb + b * D * D, lat + b * D * Z, keep + b * D, gain + b * D, p);
  backward_loop(z, b, p, zs, gh, gd, ds, d0, gu_out, gw, glat, gz, gc, gh0, gd0);
}

// The kernels' own worker threads. fn(b) runs for b in [0, B) on the calling thread
// and on up to threads − 1 workers. Batch elements are independent and each is
// computed by one thread from start to end, so the split changes no result: the
// numbers are the same for any thread count.
//
// Each element is claimed by one thread (a counter tagged with the call's number), and
// the caller waits only for elements that a worker has claimed and not finished, never
// for a worker to wake up: a worker whose core is busy elsewhere (another process,
// another pvrnn run, a host that gives this machine less than its cores) simply
// claims nothing, and the caller does the work itself. Waiting for every worker to
// join each call made the test phase (about 50,000 short calls) several times slower
// whenever the machine was shared. Waiting threads spin briefly (calls follow each
// other within microseconds) and then sleep, so that they do not hold a core that
// another process's working thread needs.
class Workers {
 public:
  static Workers& instance() {
    static Workers* pool = new Workers();  // never destroyed: workers may outlive static destructors
    return *pool;
  }

  template <typename F>
  void run(int threads, int64_t B, double work, F fn) {
    const int64_t wanted = work < kParallelWork ? 0 : std::min<int64_t>({threads - 1, B - 1, kMaxWorkers});
    const int helpers = static_cast<int>(std::max<int64_t>(wanted, 0));
    std::unique_lock<std::mutex> busy(run_mu_, std::try_to_lock);
    // a concurrent call runs on its own thread, and so does a batch too big for the claim word
    if (helpers == 0 || B >= static_cast<int64_t>(kNoElement) || !busy.owns_lock()) {
      for (int64_t b = 0; b < B; ++b) fn(b);
      return;
    }
    grow(helpers);
    std::function<void(int64_t)> job = fn;
    // Two numbers per call. The first closes the previous call's claims before its
    // fields change: a worker that read the previous call's claim word late (all its
    // elements claimed) and this call's larger size could otherwise still claim a
    // "next" element of the previous word, and run and count an element of this call
    // twice: done_ then passes B (the caller waits forever) or reaches it with an
    // element unfinished. A test phase was once seen to hang so, the caller waiting for
    // done_ and the worker asleep.
    calls_ += 2;
    const uint64_t call = calls_;
    claim_.store(((call - 1) << 32) | kNoElement, std::memory_order_release);
    job_.store(&job, std::memory_order_relaxed);
    size_.store(B, std::memory_order_release);  // a worker that sees it sees the closed word too
    helpers_.store(helpers, std::memory_order_relaxed);
    done_.store(0, std::memory_order_relaxed);
    {
      std::lock_guard<std::mutex> lock(mu_);
      claim_.store(call << 32, std::memory_order_release);  // publishes the fields above
    }
    cv_.notify_all();
    drain(call, false);
    await_done(B);
  }

  int64_t parallel_calls() const { return parallel_calls_.load(); }

 private:
  static constexpr double kParallelWork = 2e5;  // multiply-adds below which one thread is quicker
  static constexpr int64_t kMaxWorkers = 255;
  static constexpr std::chrono::microseconds kSpin{200};  // how long a waiting thread spins before it sleeps
  static constexpr uint64_t kNoElement = 0xffffffffu;     // a claim word's element part that no call has

  static void pause() {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#endif
  }

  // Spins until ``until`` or ``ready()``; true when ready.
  template <typename P>
  static bool spin_until(std::chrono::steady_clock::time_point until, P ready) {
    while (!ready()) {
      for (int i = 0; i < 64; ++i) pause();
      if (std::chrono::steady_clock::now() > until) return ready();
    }
    return true;
  }

  uint64_t current_call() const { return claim_.load(std::memory_order_acquire) >> 32; }

  // Claims and runs elements of call ``call`` until none is left (or a later call has
  // begun, for a worker that woke up late). ``worker``: a worker thread, not the caller.
  void drain(uint64_t call, bool worker) {
    for (;;) {
      uint64_t c = claim_.load(std::memory_order_acquire);
      if ((c >> 32) != call) return;
      const int64_t size = size_.load(std::memory_order_acquire), b = static_cast<int64_t>(c & 0xffffffffu);
      if (b >= size) return;
      // the exchange fails if another call began since the load, so size was this call's
      if (!claim_.compare_exchange_weak(c, c + 1, std::memory_order_acq_rel)) continue;
      // claimed: the call cannot end before this element is done, so its job is current
      if (worker && shared_.exchange(call, std::memory_order_relaxed) != call)
        parallel_calls_.fetch_add(1, std::memory_order_relaxed);  // the call's first element on a worker
      (*job_.load(std::memory_order_relaxed))(b);
      if (done_.fetch_add(1, std::memory_order_acq_rel) + 1 == size) {
        // under the caller's mutex: a caller between its test of done_ and its wait
        // holds it, so this notification cannot fall into that gap
        std::lock_guard<std::mutex> lock(done_mu_);
        done_cv_.notify_one();
      }
    }
  }

  void await_done(int64_t B) {
    auto done = [this, B] { return done_.load(std::memory_order_acquire) == B; };
    if (spin_until(std::chrono::steady_clock::now() + kSpin, done)) return;
    std::unique_lock<std::mutex> lock(done_mu_);
    done_cv_.wait(lock, done);
  }

  void grow(int helpers) {
    while (started_ < helpers) {
      const int id = started_++;
      std::thread([this, id] { work(id); }).detach();
    }
  }

  void work(int id) {
    uint64_t seen = current_call();
    auto fresh = [&] { return current_call() != seen; };
    for (;;) {
      if (!spin_until(std::chrono::steady_clock::now() + kSpin, fresh)) {
        std::unique_lock<std::mutex> lock(mu_);
        cv_.wait(lock, fresh);
      }
      seen = current_call();
      if (id < helpers_.load(std::memory_order_relaxed)) drain(seen, true);  // the call's thread count
    }
  }

  std::mutex run_mu_, mu_, done_mu_;
  std::condition_variable cv_, done_cv_;
  std::atomic<uint64_t> claim_{0};  // (the call's number << 32) | its next unclaimed element
  std::atomic<const std::function<void(int64_t)>*> job_{nullptr};
  std::atomic<int64_t> size_{0}, done_{0};
  std::atomic<int> helpers_{0};
  std::atomic<uint64_t> shared_{0};        // the last call that a worker ran an element of
  std::atomic<int64_t> parallel_calls_{0};  // calls that a worker ran at least one element of
  uint64_t calls_ = 0;                      // under run_mu_
  int started_ = 0;
};

// How many threads a call may use (PvrnnSetThreads; 0 = one per core this process may run on).
std::atomic<int> g_threads{0};

int thread_count() {
  const int n = g_threads.load(std::memory_order_relaxed);
  if (n > 0) return n;
  cpu_set_t set;
  if (sched_getaffinity(0, sizeof set, &set) == 0) return std::max(1, CPU_COUNT(&set));
  return std::max(1u, std::thread::hardware_concurrency());
}

template <typename F>
void parallel_for(int64_t B, double work, F fn) {
  Workers::instance().run(thread_count(), B, work, fn);
}

int64_t leading(ffi::Span<const int64_t> dims, size_t trailing) {
  int64_t b = 1;
  for (size_t i = 0; i + trailing < dims.size(); ++i) b *= dims[i];
  return b;
}

// Sizes from the states (..., T, S, D) and the latents (..., T, S, Z); checks that
// every operand has the element count these sizes imply.
ffi::Error sizes_of(ffi::Span<const int64_t> seq, ffi::Span<const int64_t> lat_seq, Sizes* z) {
  const size_t r = seq.size();
  if (r < 3 || lat_seq.size() != r)
    return ffi::Error::InvalidArgument("pvrnn recurrence: states and latents need (..., T, S, D|Z)");
  *z = Sizes{leading(seq, 3), seq[r - 3], seq[r - 2], seq[r - 1], lat_seq[r - 1]};
  if (z->D <= 0 || z->S <= 0 || z->T < 0 || z->Z < 0) return ffi::Error::InvalidArgument("pvrnn recurrence: bad sizes");
  return ffi::Error::Success();
}

constexpr const char* kKernel = "recurrence";  // in shape errors

ffi::Error Forward(F32 w, F32 lat, F32 zs, F32 c, F32 u, F32 h0, F32 d0, F32 keep, F32 gain,
                   R32 hs, R32 ds, int32_t with_u, int32_t with_hs) {
  Sizes z;
  ffi::Error err = sizes_of(ds->dimensions(), zs.dimensions(), &z);
  if (err.failure()) return err;
  const size_t B = z.B, T = z.T, S = z.S, D = z.D, Z = z.Z;
  PVRNN_CHECK(w.element_count() == B * D * D, "w");
  PVRNN_CHECK(lat.element_count() == B * D * Z, "the latent matrix");
  PVRNN_CHECK(zs.element_count() == B * T * S * Z, "the latents");
  PVRNN_CHECK(c.element_count() == B * D && keep.element_count() == B * D && gain.element_count() == B * D, "c, keep or gain");
  PVRNN_CHECK(!with_u || u.element_count() == B * T * S * D, "u");
  PVRNN_CHECK(h0.element_count() == B * S * D && d0.element_count() == B * S * D, "h0 or d0");
  PVRNN_CHECK(ds->element_count() == B * T * S * D, "ds");
  PVRNN_CHECK(!with_hs || hs->element_count() == B * T * S * D, "hs");
  const float *wp = w.typed_data(), *lp = lat.typed_data(), *zp = zs.typed_data(), *cp = c.typed_data(),
              *up = with_u ? u.typed_data() : nullptr, *h = h0.typed_data(), *d = d0.typed_data(),
              *k = keep.typed_data(), *g = gain.typed_data();
  float *ho = with_hs ? hs->typed_data() : nullptr, *dout = ds->typed_data();
  const double work = static_cast<double>(B) * T * S * D * (D + Z);
  parallel_for(z.B, work, [=](int64_t b) { forward_one(z, b, wp, lp, zp, cp, up, h, d, k, g, ho, dout); });
  return ffi::Error::Success();
}

ffi::Error Backward(F32 wb, F32 lat, F32 zs, F32 keep, F32 gain, F32 gh, F32 gd, F32 ds,
                    F32 d0, R32 gu, R32 gw, R32 glat, R32 gz, R32 gc, R32 gh0, R32 gd0, int32_t with_gh,
                    int32_t with_gd, int32_t with_gu) {
  Sizes z;
  ffi::Error err = sizes_of(ds.dimensions(), zs.dimensions(), &z);
  if (err.failure()) return err;
  const size_t B = z.B, T = z.T, S = z.S, D = z.D, Z = z.Z, seq = B * T * S * D;
  PVRNN_CHECK(wb.element_count() == B * D * D && gw->element_count() == B * D * D, "wb or gw");
  PVRNN_CHECK(lat.element_count() == B * D * Z && glat->element_count() == B * D * Z, "the latent matrix");
  PVRNN_CHECK(gz->element_count() == B * T * S * Z, "the latents' cotangent");
  PVRNN_CHECK(keep.element_count() == B * D && gain.element_count() == B * D && gc->element_count() == B * D,
              "keep, gain or gc");
  PVRNN_CHECK((!with_gh || gh.element_count() == seq) && (!with_gd || gd.element_count() == seq), "gh or gd");
  PVRNN_CHECK(!with_gu || gu->element_count() == seq, "gu");
  PVRNN_CHECK(d0.element_count() == B * S * D && gh0->element_count() == B * S * D &&
              gd0->element_count() == B * S * D, "d0, gh0 or gd0");
  const float *w = wb.typed_data(), *l = lat.typed_data(), *zp = zs.typed_data(), *k = keep.typed_data(),
              *g = gain.typed_data(), *g_h = with_gh ? gh.typed_data() : nullptr,
              *g_d = with_gd ? gd.typed_data() : nullptr, *d = ds.typed_data(), *dz = d0.typed_data();
  float *g_u = with_gu ? gu->typed_data() : nullptr, *g_w = gw->typed_data(), *g_l = glat->typed_data(),
        *g_z = gz->typed_data(), *g_c = gc->typed_data(), *g_h0 = gh0->typed_data(), *g_d0 = gd0->typed_data();
  const double work = 2.0 * B * T * S * D * (D + Z);
  parallel_for(z.B, work, [=](int64_t b) {
    backward_one(z, b, w, l, zp, k, g, g_h, g_d, d, dz, g_u, g_w, g_l, g_z, g_c, g_h0, g_d0);
  });
  return ffi::Error::Success();
}

}  // namespace

const LeakyPlan& pvrnn::leaky_plan(const LoopSizes& z, const float* w, const float* lat, const float* c,
                                   const float* keep, const float* gain, int64_t slot) {
  return cached_plan(z, w, lat, c, keep, gain, slot, true);
}

void pvrnn::leaky_forward(const LeakyPlan& p, const float* zs, const float* h0, const float* d0, float* hs,
                          float* ds) {
  forward_loop(Sizes{1, p.size.T, p.size.S, p.size.D, p.size.Z}, p, zs, nullptr, h0, d0, hs, ds);
}

void pvrnn::leaky_backward(const LeakyPlan& p, const float* zs, const float* gd, const float* ds, const float* d0,
                           float* gz, float* gh0, float* gd0) {
  backward_loop(Sizes{1, p.size.T, p.size.S, p.size.D, p.size.Z}, 0, p, zs, nullptr, gd, ds, d0, nullptr, nullptr,
                nullptr, gz, nullptr, gh0, gd0);
}

void pvrnn::parallel_for_each(int64_t B, double work, const std::function<void(int64_t)>& fn) {
  parallel_for(B, work, fn);
}

// The thread count of later calls: n ≥ 1, or 0 for one per available core. Any count
// gives the same numbers; it only changes the speed.
extern "C" void PvrnnSetThreads(int n) { g_threads.store(n < 0 ? 0 : n); }
extern "C" int PvrnnThreads() { return thread_count(); }
// How the kernels hold a 16-lane vector (kernel.h): 1 in one AVX-512 register, 2 in a
// pair of AVX2 registers, 0 as GCC's lowering of a 64-byte vector (other machines).
extern "C" int PvrnnVectorKind() {
#if defined(__AVX512F__)
  return 1;
#elif PVRNN_VECTOR_PAIRS
  return 2;
#else
  return 0;
#endif
}
// How many calls so far ran on more than one thread: a worker ran at least one of their
// batch elements (for tests).
extern "C" int64_t PvrnnParallelCalls() { return Workers::instance().parallel_calls(); }

XLA_FFI_DEFINE_HANDLER_SYMBOL(PvrnnLeakyForward, Forward,
                              ffi::Ffi::Bind()
                                  .Arg<F32>()   // w (B,D,D)
                                  .Arg<F32>()   // lat (B,D,Z)
                                  .Arg<F32>()   // zs (B,T,S,Z)
                                  .Arg<F32>()   // c (B,D)
                                  .Arg<F32>()   // u (B,T,S,D), read only with_u
                                  .Arg<F32>()   // h0 (B,S,D)
                                  .Arg<F32>()   // d0 (B,S,D)
                                  .Arg<F32>()   // keep (B,D)
                                  .Arg<F32>()   // gain (B,D)
                                  .Ret<F32>()   // hs (B,T,S,D), written only with_hs
                                  .Ret<F32>()   // ds (B,T,S,D)
                                  .Attr<int32_t>("with_u")
                                  .Attr<int32_t>("with_hs"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(PvrnnLeakyBackward, Backward,
                              ffi::Ffi::Bind()
                                  .Arg<F32>()   // wb (B,D,D) = diag(gain) W
                                  .Arg<F32>()   // lat (B,D,Z)
                                  .Arg<F32>()   // zs (B,T,S,Z)
                                  .Arg<F32>()   // keep (B,D)
                                  .Arg<F32>()   // gain (B,D)
                                  .Arg<F32>()   // gh (B,T,S,D), read only with_gh
                                  .Arg<F32>()   // gd (B,T,S,D), read only with_gd
                                  .Arg<F32>()   // ds (B,T,S,D)
                                  .Arg<F32>()   // d0 (B,S,D)
                                  .Ret<F32>()   // gu (B,T,S,D), written only with_gu
                                  .Ret<F32>()   // gw (B,D,D)
                                  .Ret<F32>()   // glat (B,D,Z)
                                  .Ret<F32>()   // gz (B,T,S,Z)
                                  .Ret<F32>()   // gc (B,D)
                                  .Ret<F32>()   // gh0 (B,S,D)
                                  .Ret<F32>()   // gd0 (B,S,D)
                                  .Attr<int32_t>("with_gh")
                                  .Attr<int32_t>("with_gd")
                                  .Attr<int32_t>("with_gu"));
