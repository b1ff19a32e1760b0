// Learning's recurrence (pvrnn.recurrence's leaky-integrator loop) in columns: one
// vector holds one unit of 16 sequences, the layout of the terms' kernel (terms.cc).
// Learning's one kernel (terms.cc, LearningPass) runs this forward pass and then the
// terms' reverse pass inside this reverse pass, and hands the states and the states'
// cotangents between the two as they are, with no transposes.
//
//   forward:  h_t = keep ⊙ h_{t−1} + gain ⊙ (W d_{t−1} + L z_t + c),   d_t = tanh(h_t)
//   reverse:  δ_t = keep ⊙ δ_{t+1} + (gd_t + Wᵀ gu_{t+1}) ⊙ (1 − d_t²),   gu_t = gain ⊙ δ_t
//             gW = Σ_t gu_t d_{t−1}ᵀ,  gL = Σ_t gu_t z_tᵀ,  gc = Σ_t gu_t,  gz_t = Lᵀ gu_t,
//             gh0 = keep ⊙ δ_0,  gd0 = Wᵀ gu_0
// summed over the sequences too. W (D, D) and L (D, Z) are [out, in], as the model's
// recurrence (pvrnn.model.loop_operands) gives them.
//
// Why columns: the terms' arithmetic (a few latents and sensed columns per area) fills
// whole vectors only with sequences in the lanes, and the recurrence's products lose
// nothing so: with 16 units per vector (recurrence.cc, the test phase's layout), every
// state the terms read and every cotangent they wrote had to be transposed, about a
// fifth of learning's kernel time on the Zen 5. Here each product broadcasts one weight
// per output and input and multiplies it into the input's vectors of sequences, and the
// weight gradients sum products of two columns lane by lane, their lanes added only at
// the end.
//
// A column holds S floats rounded up to whole vectors (ld); the lanes past S hold zeros
// in every cotangent, so they add nothing to a sum over the sequences. Deterministic:
// each network runs on one thread, its sums in a fixed order.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#include "kernel.h"

namespace {

using namespace pvrnn;

// One factor of a product in columns: input k's column at x + k·ldx and its weights to
// the outputs at M + k·O (row-major [input, output]).
struct Source {
  const float* x;
  int64_t ldx;
  const float* M;
};

// A product's outputs in groups of consecutive outputs whose entries of M share their
// zeros, and per group and factor the runs of inputs with a nonzero entry to them. The
// kernels plan from the model's structure (LoopStructure), where a zero is a zero of
// the weights too: skipping it changes no sum (x · 0 adds nothing to a sum that starts
// at +0), and the weight gradients run over the same groups and runs.
struct ProductPlan {
  int O = 0;
  std::vector<int> first, count;                   // per group
  std::vector<std::vector<int>> begin[2], end[2];  // per factor, per group

  void plan(int outputs, const float* M0, int K0, const float* M1, int K1) {
    O = outputs;
    first.clear();
    count.clear();
    const float* M[2] = {M0, M1};
    const int K[2] = {K0, K1};
    auto same = [&](int a, int b) {
      for (int f = 0; f < 2; ++f)
        for (int k = 0; k < K[f]; ++k)
          if ((M[f][static_cast<int64_t>(k) * O + a] != 0.0f) != (M[f][static_cast<int64_t>(k) * O + b] != 0.0f))
            return false;
      return true;
    };
    for (int o = 0; o < O; ++o) {
      if (o == 0 || !same(o - 1, o)) {
        first.push_back(o);
        count.push_back(0);
      }
      ++count.back();
    }
    for (int f = 0; f < 2; ++f) {
      begin[f].assign(first.size(), {});
      end[f].assign(first.size(), {});
      for (size_t g = 0; g < first.size(); ++g) {
        bool open = false;
        for (int k = 0; k < K[f]; ++k) {
          const bool nonzero = M[f][static_cast<int64_t>(k) * O + first[g]] != 0.0f;  // NaN counts as nonzero
          if (nonzero && !open) begin[f][g].push_back(k);
          if (!nonzero && open) end[f][g].push_back(k);
          open = nonzero;
        }
        if (open) end[f][g].push_back(K[f]);
      }
    }
  }
};

// Outputs per register block, and vectors of sequences per block: 8 × 3 accumulators,
// the 3 input vectors and a broadcast weight fit AVX-512's 32 registers; with AVX2's 16,
// where a vector takes two (kernel.h's Pair), 2 × 2 of them.
constexpr int kOutputs = PVRNN_VECTOR_PAIRS ? 2 : 8;
constexpr int kSequenceVectors = PVRNN_VECTOR_PAIRS ? 2 : 3;

// acc[i][v] = Σ over group g's runs of M[k][o + i] x_k[lane0 + 16 v], k ascending, factor 0 first.
template <int R, int NS>
PVRNN_VECTOR_INLINE void sum_block(const Source (&src)[2], const ProductPlan& p, size_t g, int o, int64_t lane0,
                                   vf (&acc)[R][NS]) {
  for (int f = 0; f < 2; ++f) {
    const Source& in = src[f];
    const std::vector<int>&begin = p.begin[f][g], &end = p.end[f][g];
    for (size_t r = 0; r < begin.size(); ++r)
      for (int k = begin[r]; k < end[r]; ++k) {
        const float* xk = in.x + k * in.ldx + lane0;
        vf x[NS];
        for (int v = 0; v < NS; ++v) x[v] = in_registers(load(xk + v * kLanes));
        const float* w = in.M + static_cast<int64_t>(k) * p.O + o;
        for (int i = 0; i < R; ++i) {
          const vf wi = in_registers(broadcast(w + i));
          for (int v = 0; v < NS; ++v) acc[i][v] += wi * x[v];
        }
      }
  }
}

template <int R, int NS, class Out>
PVRNN_VECTOR_INLINE void product_block(const Source (&src)[2], const ProductPlan& p, size_t g, int o, int64_t lane0,
                                       Out& out) {
  vf acc[R][NS] = {};
  sum_block<R, NS>(src, p, g, o, lane0, acc);
  for (int i = 0; i < R; ++i)
    for (int v = 0; v < NS; ++v) out(o + i, lane0 + v * kLanes, acc[i][v]);
}

template <int NS, class Out>
void product_lanes(const Source (&src)[2], const ProductPlan& p, int64_t lane0, Out& out) {
  for (size_t g = 0; g < p.first.size(); ++g) {
    int o = p.first[g];
    const int end = o + p.count[g];
    for (; o + kOutputs <= end; o += kOutputs) product_block<kOutputs, NS>(src, p, g, o, lane0, out);
    if constexpr (kOutputs > 4)
      for (; o + 4 <= end; o += 4) product_block<4, NS>(src, p, g, o, lane0, out);
    for (; o + 2 <= end; o += 2) product_block<2, NS>(src, p, g, o, lane0, out);
    for (; o < end; ++o) product_block<1, NS>(src, p, g, o, lane0, out);
  }
}

// For every output o and vector of sequences: out(o, lane, Σ_k M[k][o] x_k[lane ..]).
// ``vectors``: vectors per column.
template <class Out>
void product(const Source (&src)[2], const ProductPlan& p, int64_t vectors, Out out) {
  for (int64_t v0 = 0; v0 < vectors; v0 += kSequenceVectors) {
    const int64_t lane0 = v0 * kLanes;
    const int64_t n = std::min<int64_t>(kSequenceVectors, vectors - v0);
    if constexpr (kSequenceVectors > 2)
      if (n == 3) {
        product_lanes<3>(src, p, lane0, out);
        continue;
      }
    if (n == 2)
      product_lanes<2>(src, p, lane0, out);
    else
      product_lanes<1>(src, p, lane0, out);
  }
}

// The weight gradients' register tiles: RI rows of gu by RJ input columns.
constexpr int kTileRows = PVRNN_VECTOR_PAIRS ? 2 : 4;
constexpr int kTileColumns = PVRNN_VECTOR_PAIRS ? 2 : 6;

// G[i][j] += Σ over the steps and the lanes of gu_τ[i] x_τ[j], for rows i0 .. i0 + RI − 1
// and inputs j0 .. j0 + RJ − 1 (G's entries are vectors of lane sums, rows ldg apart).
template <int RI, int RJ>
void outer_tile(const float* const* gu, const float* const* x, int steps, int64_t ld, int64_t vectors, int i0, int j0,
                vf* G, int ldg) {
  vf acc[RI][RJ] = {};
  for (int s = 0; s < steps; ++s)
    for (int64_t v = 0; v < vectors; ++v) {
      vf g[RI];
      for (int r = 0; r < RI; ++r) g[r] = in_registers(load(gu[s] + (i0 + r) * ld + v * kLanes));
      for (int c = 0; c < RJ; ++c) {
        const vf xc = in_registers(load(x[s] + (j0 + c) * ld + v * kLanes));
        for (int r = 0; r < RI; ++r) acc[r][c] += g[r] * xc;
      }
    }
  for (int r = 0; r < RI; ++r)
    for (int c = 0; c < RJ; ++c) G[(i0 + r) * ldg + j0 + c] += acc[r][c];
}

template <int RI>
void outer_rows(const float* const* gu, const float* const* x, int steps, int64_t ld, int64_t vectors, int i0,
                int j_begin, int j_end, vf* G, int ldg) {
  int j = j_begin;
  for (; j + kTileColumns <= j_end; j += kTileColumns)
    outer_tile<RI, kTileColumns>(gu, x, steps, ld, vectors, i0, j, G, ldg);
  if constexpr (kTileColumns > 4)
    for (; j + 4 <= j_end; j += 4) outer_tile<RI, 4>(gu, x, steps, ld, vectors, i0, j, G, ldg);
  for (; j + 2 <= j_end; j += 2) outer_tile<RI, 2>(gu, x, steps, ld, vectors, i0, j, G, ldg);
  for (; j < j_end; ++j) outer_tile<RI, 1>(gu, x, steps, ld, vectors, i0, j, G, ldg);
}

// G[i][j] (rows ldg vectors apart) += Σ_τ gu_τ[i] x_τ[j] for the rows [i_begin, i_end)
// and the inputs [j_begin, j_end).
void add_outer(const float* const* gu, const float* const* x, int steps, int64_t ld, int64_t vectors, int i_begin,
               int i_end, int j_begin, int j_end, vf* G, int ldg) {
  int i = i_begin;
  for (; i + kTileRows <= i_end; i += kTileRows)
    outer_rows<kTileRows>(gu, x, steps, ld, vectors, i, j_begin, j_end, G, ldg);
  if constexpr (kTileRows > 2)
    for (; i + 2 <= i_end; i += 2) outer_rows<2>(gu, x, steps, ld, vectors, i, j_begin, j_end, G, ldg);
  for (; i < i_end; ++i) outer_rows<1>(gu, x, steps, ld, vectors, i, j_begin, j_end, G, ldg);
}

// Σ of a vector's lanes, in lane order.
float lane_sum(vf v) {
  float lanes[kLanes];
  std::memcpy(lanes, &v, sizeof lanes);
  float sum = 0.0f;
  for (float x : lanes) sum += x;
  return sum;
}

// Steps whose weight-gradient shares are summed apart before they join the total, so
// that rounding grows with kBlockSteps·S/16 + T/kBlockSteps + 16 additions, not T·S.
constexpr int kBlockSteps = 8;

// Each thread's storage for one network's pass, reused by later calls.
struct ColumnScratch {
  std::vector<float> hist, latents, h, forward_w, forward_l, keep, gain, bias, mask_w, mask_l;
  std::vector<float> delta, back, gu, gz;
  std::vector<vf> G, gc;
  ProductPlan forward, back_plan, latent_plan;
};

// Not inlined: the caller then holds a plain reference, not a thread-local address that
// the compiler would look up again inside its loops.
__attribute__((noinline)) ColumnScratch& column_scratch() {
  static thread_local ColumnScratch s;
  return s;
}

}  // namespace

const float* pvrnn::columns_forward(const LoopSizes& z, const float* w, const float* lat, const LoopStructure& where,
                                    const float* zs, const float* c, const float* h0, const float* d0,
                                    const float* start, const float* keep, const float* gain) {
  ColumnScratch& m = column_scratch();
  const int D = static_cast<int>(z.D), Z = static_cast<int>(z.Z);
  const int64_t T = z.T, S = z.S, ld = lanes_for(S), step = D * ld, vectors = ld / kLanes;
  // Wᵀ diag(gain) and Lᵀ diag(gain) as [input, output], gain ⊙ c
  float* wf = reused(m.forward_w, static_cast<size_t>(D) * D);
  float* lf = reused(m.forward_l, static_cast<size_t>(Z) * D + 1);
  float* bias = reused(m.bias, static_cast<size_t>(D));
  float* mask_w = reused(m.mask_w, static_cast<size_t>(D) * D);
  float* mask_l = reused(m.mask_l, static_cast<size_t>(Z) * D + 1);
  for (int i = 0; i < D; ++i) {
    for (int j = 0; j < D; ++j) {
      wf[static_cast<int64_t>(j) * D + i] = w[static_cast<int64_t>(i) * D + j] * gain[i];
      mask_w[static_cast<int64_t>(j) * D + i] = where.w[static_cast<int64_t>(i) * D + j];
    }
    for (int q = 0; q < Z; ++q) {
      lf[static_cast<int64_t>(q) * D + i] = lat[static_cast<int64_t>(i) * Z + q] * gain[i];
      mask_l[static_cast<int64_t>(q) * D + i] = where.lat[static_cast<int64_t>(i) * Z + q];
    }
    bias[i] = gain[i] * c[i];
  }
  // the products run over the model's blocks, and so do the weight gradients (the
  // reverse pass reads this plan): entries outside them are zero, and get no gradient
  m.forward.plan(D, mask_w, D, mask_l, Z);
  float* hist = reused(m.hist, static_cast<size_t>((T + 2) * step));
  float* latents = reused(m.latents, static_cast<size_t>(T * Z * ld + 1));
  float* h = reused(m.h, static_cast<size_t>(2 * step));
  // zeros in the lanes past S, which the transposes and copies leave as they are
  std::fill(hist, hist + 2 * step, 0.0f);
  if (ld != S) std::fill(latents, latents + T * Z * ld, 0.0f);
  std::fill(h, h + step, 0.0f);
  to_columns(start, S, D, ld, hist);
  to_columns(d0, S, D, ld, hist + step);
  to_columns(h0, S, D, ld, h);
  for (int64_t k = 0; k < T * Z; ++k) copy_floats(latents + k * ld, zs + k * S, S);
  for (int64_t t = 0; t < T; ++t) {
    const Source src[2] = {{hist + (t + 1) * step, ld, wf}, {latents + t * Z * ld, ld, lf}};
    const float* h_prev = h + (t % 2) * step;
    float* h_next = h + ((t + 1) % 2) * step;
    float* d = hist + (t + 2) * step;
    product(src, m.forward, vectors, [&](int o, int64_t lane, vf acc) {
      const int64_t at = o * ld + lane;
      const vf hk = broadcast(keep + o) * load(h_prev + at) + acc + broadcast(bias + o);
      store(h_next + at, hk);
      store(d + at, tanh_v(hk));
    });
  }
  return hist;
}

void pvrnn::columns_backward(const LoopSizes& z, const float* w, const float* lat, const LoopStructure& where,
                             const float* keep, const float* gain, const StateCotangentFeed& gd_at, float* gw,
                             float* glat, float* gz, float* gc, float* gh0, float* gd0) {
  ColumnScratch& m = column_scratch();
  const int D = static_cast<int>(z.D), Z = static_cast<int>(z.Z);
  const int64_t T = z.T, S = z.S, ld = lanes_for(S), step = D * ld, vectors = ld / kLanes;
  const float *hist = m.hist.data(), *latents = m.latents.data();
  m.back_plan.plan(D, where.w, D, nullptr, 0);     // Wᵀ gu: W's row i is input i's weights to the outputs j
  m.latent_plan.plan(Z, where.lat, D, nullptr, 0);  // Lᵀ gu
  float* delta = reused(m.delta, static_cast<size_t>(step));
  float* back = reused(m.back, static_cast<size_t>(step));
  float* gu = reused(m.gu, static_cast<size_t>(kBlockSteps * step));
  float* gzc = reused(m.gz, static_cast<size_t>(Z * ld + 1));
  std::fill(delta, delta + step, 0.0f);
  std::fill(back, back + step, 0.0f);
  const int J = D + Z;
  vf* G = reused(m.G, static_cast<size_t>(D) * J);
  vf* gcv = reused(m.gc, static_cast<size_t>(D));
  std::fill(G, G + static_cast<int64_t>(D) * J, vf{});
  std::fill(gcv, gcv + D, vf{});
  const float* gu_steps[kBlockSteps];
  const float* d_steps[kBlockSteps];
  const float* z_steps[kBlockSteps];
  for (int64_t t = T - 1; t >= 0; --t) {
    const int slot = static_cast<int>((T - 1 - t) % kBlockSteps);
    const float* gd = gd_at(t);
    const float* d = hist + (t + 2) * step;
    float* gu_t = gu + slot * step;
    for (int i = 0; i < D; ++i) {
      const vf k = broadcast(keep + i), g = broadcast(gain + i);
      for (int64_t v = 0; v < vectors; ++v) {
        const int64_t at = i * ld + v * kLanes;
        const vf dk = load(d + at);
        const vf next = k * load(delta + at) + (load(gd + at) + load(back + at)) * (1.0f - dk * dk);
        store(delta + at, next);
        store(gu_t + at, g * next);
      }
    }
    const Source by_gu[2] = {{gu_t, ld, w}, {nullptr, 0, nullptr}};
    product(by_gu, m.back_plan, vectors, [&](int o, int64_t lane, vf acc) { store(back + o * ld + lane, acc); });
    const Source by_gu_l[2] = {{gu_t, ld, lat}, {nullptr, 0, nullptr}};
    product(by_gu_l, m.latent_plan, vectors, [&](int o, int64_t lane, vf acc) { store(gzc + o * ld + lane, acc); });
    for (int q = 0; q < Z; ++q) copy_floats(gz + (t * Z + q) * S, gzc + q * ld, S);
    gu_steps[slot] = gu_t;
    d_steps[slot] = hist + (t + 1) * step;  // d_{t−1}
    z_steps[slot] = latents + t * Z * ld;
    if (slot == kBlockSteps - 1 || t == 0) {
      const int steps = slot + 1;
      const ProductPlan& f = m.forward;  // rows i in groups, their inputs in runs
      for (size_t g = 0; g < f.first.size(); ++g) {
        const int i0 = f.first[g], i1 = i0 + f.count[g];
        for (size_t r = 0; r < f.begin[0][g].size(); ++r)
          add_outer(gu_steps, d_steps, steps, ld, vectors, i0, i1, f.begin[0][g][r], f.end[0][g][r], G, J);
        for (size_t r = 0; r < f.begin[1][g].size(); ++r)
          add_outer(gu_steps, z_steps, steps, ld, vectors, i0, i1, f.begin[1][g][r], f.end[1][g][r], G + D, J);
      }
      for (int i = 0; i < D; ++i) {
        vf sum = {};
        for (int s = 0; s < steps; ++s)
          for (int64_t v = 0; v < vectors; ++v) sum += load(gu_steps[s] + i * ld + v * kLanes);
        gcv[i] += sum;
      }
    }
  }
  for (int i = 0; i < D; ++i) {
    for (int j = 0; j < D; ++j) gw[static_cast<int64_t>(i) * D + j] = lane_sum(G[static_cast<int64_t>(i) * J + j]);
    for (int q = 0; q < Z; ++q) glat[static_cast<int64_t>(i) * Z + q] = lane_sum(G[static_cast<int64_t>(i) * J + D + q]);
    gc[i] = lane_sum(gcv[i]);
  }
  // gh0 = keep ⊙ δ_0, in the delta columns' place (they are not read again)
  for (int i = 0; i < D; ++i) {
    const vf k = broadcast(keep + i);
    for (int64_t v = 0; v < vectors; ++v) store(delta + i * ld + v * kLanes, k * load(delta + i * ld + v * kLanes));
  }
  from_columns(delta, S, D, ld, gh0);
  from_columns(back, S, D, ld, gd0);
}
