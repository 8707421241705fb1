// CPU kernel of action_future_scores (ALGORITHM.md section 1).
//
// Work item = (sample b, frame f, tile of kKeyTile keys). For each item the
// tile's partial sums stay in a small local array while every head and every
// query of frame f's own group passes over it, so each key row is read from
// memory once per head and the output is written once.
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

#include "checks.h"
#include "ops.h"

namespace sparse_wam_rt {
namespace {

constexpr int64_t kKeyTile = 64;

// Dot product with eight independent accumulators: lets the compiler keep the
// loop in vector registers without -ffast-math reassociation.
__attribute__((always_inline)) inline float dot(const float* a, const float* b, int64_t n) {
  float acc[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  int64_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int r = 0; r < 8; ++r) acc[r] += a[i + r] * b[i + r];
  float tail = 0.f;
  for (; i < n; ++i) tail += a[i] * b[i];
  return ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + tail;
}

struct ScoreArgs {
  const float *q, *k, *lse, *alpha;
  const bool* visible;
  float* out;
  ScoreDims s;
  int64_t tiles;
  float scale;
};

// Scores of work items [begin, end): item = (sample b, frame f, tile of keys).
// Built for AVX2 as well as the baseline ISA; the loader picks the best the CPU
// has (the 8-wide accumulators then fill one AVX register).
__attribute__((target_clones("avx2", "default"))) void score_items(const ScoreArgs& a,
                                                                  int64_t begin, int64_t end) {
  const ScoreDims& s = a.s;
  const int64_t heads_per_kv = s.Nh / s.Nkv;
  const int64_t keys = s.F * s.Ns;
  float acc[kKeyTile];
  for (int64_t item = begin; item < end; ++item) {
    const int64_t b = item / (s.F * a.tiles);
    const int64_t f = (item / a.tiles) % s.F;
    const int64_t j0 = (item % a.tiles) * kKeyTile;
    const int64_t nj = std::min(kKeyTile, s.Ns - j0);
    for (int64_t j = 0; j < nj; ++j) acc[j] = 0.f;
    for (int64_t h = 0; h < s.Nh; ++h) {
      const int64_t kv = h / heads_per_kv;
      const float* key0 = a.k + ((b * s.Nkv + kv) * keys + f * s.Ns + j0) * s.d;
      for (int64_t g = 0; g < s.G; ++g) {
        const int64_t row = f * s.G + g;  // action query of frame f's group
        const float* query = a.q + ((b * s.Nh + h) * s.H + row) * s.d;
        const float row_lse = a.lse[(b * s.Nh + h) * s.H + row];
        const float weight = a.alpha[f * s.G + g];
        const bool* row_vis = a.visible ? a.visible + row * keys + f * s.Ns + j0 : nullptr;
        for (int64_t j = 0; j < nj; ++j) {
          if (row_vis && !row_vis[j]) continue;
          acc[j] += weight * std::exp(a.scale * dot(query, key0 + j * s.d, s.d) - row_lse);
        }
      }
    }
    float* dst = a.out + (b * s.F + f) * s.Ns + j0;
    for (int64_t j = 0; j < nj; ++j) dst[j] = acc[j] / static_cast<float>(s.Nh);
  }
}

}  // namespace

at::Tensor action_future_scores_cpu(const at::Tensor& q_act, const at::Tensor& k_fut,
                                    const at::Tensor& lse, const at::Tensor& alpha,
                                    double scale, const std::optional<at::Tensor>& visible) {
  const ScoreDims s = check_scores_args(q_act, k_fut, lse, alpha, visible);
  const at::Tensor q = q_act.to(at::kFloat).contiguous();
  const at::Tensor k = k_fut.to(at::kFloat).contiguous();
  const at::Tensor l = lse.to(at::kFloat).contiguous();
  const at::Tensor a = alpha.to(at::kFloat).contiguous();
  const at::Tensor vis = visible.has_value() ? visible->contiguous() : at::Tensor();
  at::Tensor out = at::empty({s.B, s.F, s.Ns}, q_act.options().dtype(at::kFloat));

  const ScoreArgs args{q.data_ptr<float>(), k.data_ptr<float>(), l.data_ptr<float>(),
                       a.data_ptr<float>(), vis.defined() ? vis.data_ptr<bool>() : nullptr,
                       out.data_ptr<float>(), s, (s.Ns + kKeyTile - 1) / kKeyTile,
                       static_cast<float>(scale)};
  at::parallel_for(0, s.B * s.F * args.tiles, 1,
                   [&](int64_t begin, int64_t end) { score_items(args, begin, end); });
  return out;
}

}  // namespace sparse_wam_rt
