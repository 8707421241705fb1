// CPU kernels of layer_quality and select_tokens (ALGORITHM.md sections 2-3).
//
// One work item per sample. Arithmetic is float64, scores are sanitised
// (negative or non-finite -> 0) and every ranking uses ranks_before() from
// common/topk_rule.h, exactly as python/sparse_wam_rt/reference.py does.
#include <ATen/core/Tensor.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>

#include <algorithm>
#include <cmath>
#include <numeric>
#include <vector>

#include "checks.h"
#include "common/topk_rule.h"
#include "ops.h"

namespace sparse_wam_rt {
namespace {

struct Quality {
  double R, E, Q;
};

// Quality of one layer's (F, Ns) score block.
Quality layer_quality_of(const float* s, int64_t F, int64_t Ns) {
  double total = 0.0, entropy = 0.0;
  for (int64_t f = 0; f < F; ++f) {
    const float* row = s + f * Ns;
    double mass = 0.0;
    for (int64_t j = 0; j < Ns; ++j) mass += sanitised_score(row[j]);
    total += mass;
    if (mass <= 0.0) continue;  // a frame without mass adds no entropy
    for (int64_t j = 0; j < Ns; ++j) {
      const double p = sanitised_score(row[j]) / mass;
      if (p > 0.0) entropy -= p * std::log(p);
    }
  }
  const double norm = Ns > 1 ? static_cast<double>(F) * std::log(static_cast<double>(Ns)) : 1.0;
  Quality q;
  q.R = total / static_cast<double>(F);
  q.E = entropy / norm;
  q.Q = q.R * (1.0 - q.E);
  return q;
}

// Indices of the k best entries of keys[candidates[...]], by ranks_before.
std::vector<int64_t> top_k(const std::vector<double>& keys, std::vector<int64_t> candidates,
                           int64_t k) {
  k = std::min<int64_t>(k, static_cast<int64_t>(candidates.size()));
  std::partial_sort(candidates.begin(), candidates.begin() + k, candidates.end(),
                    [&](int64_t a, int64_t b) { return ranks_before(keys[a], a, keys[b], b); });
  candidates.resize(k);
  return candidates;
}

std::vector<int64_t> all_of(int64_t n) {
  std::vector<int64_t> v(n);
  std::iota(v.begin(), v.end(), 0);
  return v;
}

// V(f, j) = sum_l q_l s_l(f, j) / sum_l q_l over `layers`; plain mean if sum q_l == 0.
std::vector<double> weighted_layer_mean(const float* s, const std::vector<double>& q,
                                        const std::vector<int64_t>& layers, int64_t FNs) {
  double total = 0.0;
  for (int64_t l : layers) total += q[l];
  const bool plain = total == 0.0;
  std::vector<double> v(FNs, 0.0);
  for (int64_t l : layers) {
    const double w = plain ? 1.0 : q[l];
    const float* sl = s + l * FNs;
    for (int64_t i = 0; i < FNs; ++i) v[i] += w * sanitised_score(sl[i]);
  }
  const double denom = plain ? static_cast<double>(layers.size()) : total;
  for (double& x : v) x /= denom;
  return v;
}

void select_one_sample(const float* s, int64_t L, int64_t F, int64_t Ns, int64_t core,
                       int64_t anchors, int64_t informative_layers, double cv_penalty,
                       int64_t* out) {
  const int64_t FNs = F * Ns;
  std::vector<double> q(L);
  for (int64_t l = 0; l < L; ++l) q[l] = layer_quality_of(s + l * FNs, F, Ns).Q;
  const std::vector<int64_t> core_layers = top_k(q, all_of(L), informative_layers);
  const std::vector<double> V = weighted_layer_mean(s, q, core_layers, FNs);
  const std::vector<double> V_all = weighted_layer_mean(s, q, all_of(L), FNs);

  // Common candidate pool from the best frame of each position.
  std::vector<double> best(Ns, -INFINITY);
  for (int64_t f = 0; f < F; ++f)
    for (int64_t j = 0; j < Ns; ++j) best[j] = std::max(best[j], V[f * Ns + j]);
  std::vector<int64_t> pool = top_k(best, all_of(Ns), Ns - anchors);
  std::sort(pool.begin(), pool.end());

  // Frame-specific core tokens inside the pool.
  std::vector<char> kept(FNs, 0), taken(Ns, 0);
  std::vector<double> frame_keys(Ns);
  for (int64_t f = 0; f < F; ++f) {
    std::copy(V.begin() + f * Ns, V.begin() + (f + 1) * Ns, frame_keys.begin());
    for (int64_t j : top_k(frame_keys, pool, core)) kept[f * Ns + j] = taken[j] = 1;
  }

  // Shared anchors: mu / (1 + lambda * CV) over positions no frame took as core.
  std::vector<double> stability(Ns);
  std::vector<int64_t> free_positions;
  for (int64_t j = 0; j < Ns; ++j) {
    double mu = 0.0;
    for (int64_t f = 0; f < F; ++f) mu += V_all[f * Ns + j];
    mu /= static_cast<double>(F);
    double var = 0.0;
    for (int64_t f = 0; f < F; ++f) {
      const double dev = V_all[f * Ns + j] - mu;
      var += dev * dev;
    }
    const double cv = mu > 0.0 ? std::sqrt(var / static_cast<double>(F)) / mu : 0.0;
    stability[j] = mu / (1.0 + cv_penalty * cv);
    if (!taken[j]) free_positions.push_back(j);
  }
  for (int64_t j : top_k(stability, free_positions, anchors))
    for (int64_t f = 0; f < F; ++f) kept[f * Ns + j] = 1;

  // Emit each frame's kept positions in ascending order.
  for (int64_t f = 0; f < F; ++f) {
    int64_t* row = out + f * (core + anchors);
    for (int64_t j = 0; j < Ns; ++j)
      if (kept[f * Ns + j]) *row++ = j;
  }
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_quality_cpu(const at::Tensor& scores) {
  check_scores_tensor(scores);
  const at::Tensor s = scores.to(at::kFloat).contiguous();
  const int64_t B = s.size(0), L = s.size(1), F = s.size(2), Ns = s.size(3);
  auto opts = scores.options().dtype(at::kFloat);
  at::Tensor R = at::empty({B, L}, opts), E = at::empty({B, L}, opts), Q = at::empty({B, L}, opts);
  const float* sp = s.data_ptr<float>();
  float *rp = R.data_ptr<float>(), *ep = E.data_ptr<float>(), *qp = Q.data_ptr<float>();
  at::parallel_for(0, B * L, 1, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const Quality q = layer_quality_of(sp + i * F * Ns, F, Ns);
      rp[i] = static_cast<float>(q.R);
      ep[i] = static_cast<float>(q.E);
      qp[i] = static_cast<float>(q.Q);
    }
  });
  return {R, E, Q};
}

at::Tensor select_tokens_cpu(const at::Tensor& scores, int64_t core, int64_t anchors,
                             int64_t informative_layers, double cv_penalty) {
  check_select_args(scores, core, anchors, informative_layers, cv_penalty);
  const at::Tensor s = scores.to(at::kFloat).contiguous();
  const int64_t B = s.size(0), L = s.size(1), F = s.size(2), Ns = s.size(3);
  at::Tensor out = at::empty({B, F, core + anchors}, scores.options().dtype(at::kLong));
  const float* sp = s.data_ptr<float>();
  int64_t* op = out.data_ptr<int64_t>();
  at::parallel_for(0, B, 1, [&](int64_t begin, int64_t end) {
    for (int64_t b = begin; b < end; ++b)
      select_one_sample(sp + b * L * F * Ns, L, F, Ns, core, anchors, informative_layers,
                        cv_penalty, op + b * F * (core + anchors));
  });
  return out;
}

}  // namespace sparse_wam_rt
