// CPU kernel of action_future_scores (ALGORITHM.md section 1).
//
// Work item = (sample b, frame f, tile of kKeyTile keys). For each kv head, the
// tile's keys are converted once to float32 in the worker's own buffer, straight
// from k_fut's own layout (any strides with a unit stride along d, any of the
// three dtypes), and every query head of that kv head and every query of frame
// f's own group passes over them. The tile's partial sums stay in a small local
// array and the output is written once. Heads are visited in ascending order
// (kv head, then its query heads), so the sums follow the reference's order.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#include "checks.h"
#include "ops.h"

namespace sparse_wam_rt {
namespace {

constexpr int64_t kKeyTile = 64;
constexpr int kKeysPerPass = 4;  // keys whose dot products share one pass over the query

// Eight floats as one value: an AVX register in the AVX2 build, two SSE
// registers in the baseline one. Named variables of this type stay in
// registers, where an array of accumulators would round-trip through the stack.
typedef float Float8 __attribute__((vector_size(32)));
// The helpers below return Float8 by value (and take it by reference). GCC
// warns that the baseline build returns 32-byte vectors differently from an
// AVX build; the helpers are always inlined into functions of this file, so
// no call ever crosses that ABI.
#pragma GCC diagnostic ignored "-Wpsabi"

__attribute__((always_inline)) inline Float8 load8(const float* p) {
  Float8 v;
  std::memcpy(&v, p, sizeof(v));  // unaligned load
  return v;
}

__attribute__((always_inline)) inline float reduce8(const Float8& a) {
  return ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]));
}

// Dot products of one query with kKeysPerPass = 4 keys (rows of `keys`, `d`
// apart) into out[0..3], eight lanes of partial sums per key: the query's loads are shared by
// the keys. No -ffast-math reassociation is needed, and per key the additions
// are in the same order as a one-key loop of eight accumulators would do them.
__attribute__((always_inline)) inline void dot_keys(const float* query, const float* keys, int64_t d,
                                                    float* out) {
  static_assert(kKeysPerPass == 4, "four accumulators below");
  Float8 a0 = {}, a1 = {}, a2 = {}, a3 = {};
  int64_t i = 0;
  for (; i + 8 <= d; i += 8) {
    const Float8 qv = load8(query + i);
    a0 += qv * load8(keys + i);
    a1 += qv * load8(keys + d + i);
    a2 += qv * load8(keys + 2 * d + i);
    a3 += qv * load8(keys + 3 * d + i);
  }
  const Float8 acc[kKeysPerPass] = {a0, a1, a2, a3};
  for (int t = 0; t < kKeysPerPass; ++t) {
    float tail = 0.f;
    for (int64_t e = i; e < d; ++e) tail += query[e] * keys[t * d + e];
    out[t] = reduce8(acc[t]) + tail;
  }
}

// What add_kv_head needs of one (work item, kv head): the item's sample, frame
// and tile of keys (j0, nj keys), and the kv head.
struct TileTask {
  const float* q;      // (B, Nh, H, d) float32, contiguous
  const float* lse;    // (B, Nh, H)
  const float* alpha;  // (F, G)
  const bool* visible; // (H, F*Ns) or null
  int64_t b, f, kv, j0, nj;
  float scale;
};

typedef int32_t Int8 __attribute__((vector_size(32)));

// exp of eight floats at once (Cephes' expf: x = n ln2 + r with ln2 in two
// parts, a degree-7 polynomial for e^r on |r| <= ln2/2, 2^n built in the
// exponent bits). Under 1 ulp from the exact value over the normal range:
// every eighth float from -87.3 to 88.7 was checked against double-precision
// exp, in the AVX2 and the baseline builds. Below the smallest normal result
// it returns 0 (the true value is a subnormal under 1.2e-38); above FLT_MAX's
// log, +inf; NaN stays NaN. Written on vectors so that the AVX2 build does
// eight lanes per instruction, which scalar std::exp calls cannot.
__attribute__((always_inline)) inline Float8 exp8(const Float8& x) {
  const Float8 lo = Float8{} - 87.3365447f, hi = Float8{} + 88.7228391f;
  const Int8 under = x < lo, over = x > hi;
  const Float8 xc = under ? lo : (over ? hi : x);  // NaN compares false: stays NaN
  const Float8 magic = Float8{} + 12582912.f;      // 1.5 * 2^23: adding it rounds to an integer
  const Float8 n = (xc * 1.44269504088896341f + magic) - magic;
  const Float8 r = (xc - n * 0.693359375f) - n * -2.12194440e-4f;
  Float8 p = Float8{} + 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * (r * r) + r + 1.f;
  // 2^n as 2^(n/2) * 2^(n - n/2): n runs from -126 to 128, and 2^128 has no
  // float exponent; each half does, and both factors are exact.
  const Int8 ni = __builtin_convertvector(n, Int8), n1 = ni >> 1, n2 = ni - n1;
  const Int8 bits1 = (n1 + 127) << 23, bits2 = (n2 + 127) << 23;
  Float8 s1, s2;
  std::memcpy(&s1, &bits1, sizeof(s1));
  std::memcpy(&s2, &bits2, sizeof(s2));
  const Float8 inf = Float8{} + std::numeric_limits<float>::infinity();
  return under ? Float8{} : (over ? inf : (p * s1) * s2);
}

// One kv head's contribution to a tile's sums: for every query head h of the
// kv head and every query g of frame f's group, acc[j] += alpha[f, g] *
// exp(scale <q, k_j> - lse) over the tile's visible keys. `keys` holds the
// tile as float32 rows (kKeyTile rows of d, of which the first nj are the tile's).
// Built for AVX2 as well as the baseline ISA; the loader picks the best the
// CPU has.
__attribute__((target_clones("avx2", "default"))) void add_kv_head(const ScoreDims& s, const TileTask& t,
                                                                 const float* keys, float* acc) {
  static_assert(kKeyTile % 8 == 0 && kKeyTile % kKeysPerPass == 0, "whole passes and exp8 groups");
  const int64_t heads_per_kv = s.Nh / s.Nkv;
  const int64_t keys_total = s.F * s.Ns;
  // Zeroed once: a short tile's exp8 groups read up to 7 slots past nj, which
  // the 4-key passes may not have written (their results are never added).
  float logit[kKeyTile] = {};
  for (int64_t h = t.kv * heads_per_kv; h < (t.kv + 1) * heads_per_kv; ++h) {
    for (int64_t g = 0; g < s.G; ++g) {
      const int64_t row = t.f * s.G + g;  // action query of frame f's group
      const float* query = t.q + ((t.b * s.Nh + h) * s.H + row) * s.d;
      const float row_lse = t.lse[(t.b * s.Nh + h) * s.H + row];
      const float weight = t.alpha[t.f * s.G + g];
      const bool* row_vis = t.visible ? t.visible + row * keys_total + t.f * s.Ns + t.j0 : nullptr;
      for (int64_t j = 0; j < t.nj; j += kKeysPerPass) dot_keys(query, keys + j * s.d, s.d, logit + j);
      for (int64_t j = 0; j < t.nj; j += 8) {
        const Float8 e = exp8(load8(logit + j) * t.scale - row_lse) * weight;
        for (int u = 0; u < 8 && j + u < t.nj; ++u)
          if (!row_vis || row_vis[j + u]) acc[j + u] += e[u];
      }
    }
  }
}

// Scores of work items [begin, end): item = (sample b, frame f, tile of keys).
// `common` holds the inputs every item shares; k is read through its element
// strides (k_sb, k_sh, k_sl; unit stride along d).
template <typename T>
void score_items(const ScoreDims& s, const TileTask& common, const T* k, int64_t k_sb, int64_t k_sh,
                 int64_t k_sl, float* out, int64_t tiles, int64_t begin, int64_t end) {
  // This worker's float32 copy of one tile of one kv head's keys. A short
  // tile's last pass reads rows past nj (zero or a previous tile's keys): their
  // dots are computed and never added.
  std::vector<float> keys(static_cast<size_t>(kKeyTile * s.d), 0.f);
  float acc[kKeyTile];
  for (int64_t item = begin; item < end; ++item) {
    TileTask task = common;
    task.b = item / (s.F * tiles);
    task.f = (item / tiles) % s.F;
    task.j0 = (item % tiles) * kKeyTile;
    task.nj = std::min(kKeyTile, s.Ns - task.j0);
    std::fill(acc, acc + task.nj, 0.f);
    for (task.kv = 0; task.kv < s.Nkv; ++task.kv) {
      const T* src = k + task.b * k_sb + task.kv * k_sh + (task.f * s.Ns + task.j0) * k_sl;
      for (int64_t j = 0; j < task.nj; ++j)
        for (int64_t e = 0; e < s.d; ++e) keys[j * s.d + e] = static_cast<float>(src[j * k_sl + e]);
      add_kv_head(s, task, keys.data(), acc);
    }
    float* dst = out + (task.b * s.F + task.f) * s.Ns + task.j0;
    for (int64_t j = 0; j < task.nj; ++j) dst[j] = acc[j] / static_cast<float>(s.Nh);
  }
}

}  // namespace

at::Tensor action_future_scores_cpu(const at::Tensor& q_act, const at::Tensor& k_fut,
                                    const at::Tensor& lse, const at::Tensor& alpha,
                                    double scale, const std::optional<at::Tensor>& visible) {
  const ScoreDims s = check_scores_args(q_act, k_fut, lse, alpha, scale, visible);
  // The queries are few (B*Nh*H rows): one float32 copy. The keys are read in
  // place, tile by tile; only a unit stride along d is needed.
  const at::Tensor q = q_act.to(at::kFloat).contiguous();
  const at::Tensor k = k_fut.stride(3) == 1 ? k_fut : k_fut.contiguous();
  const at::Tensor l = lse.to(at::kFloat).contiguous();
  const at::Tensor a = alpha.to(at::kFloat).contiguous();
  const at::Tensor vis = visible.has_value() ? visible->contiguous() : at::Tensor();
  at::Tensor out = at::empty({s.B, s.F, s.Ns}, q_act.options().dtype(at::kFloat));

  const int64_t tiles = (s.Ns + kKeyTile - 1) / kKeyTile;
  TileTask common{};
  common.q = q.data_ptr<float>();
  common.lse = l.data_ptr<float>();
  common.alpha = a.data_ptr<float>();
  common.visible = vis.defined() ? vis.data_ptr<bool>() : nullptr;
  common.scale = static_cast<float>(scale);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, k.scalar_type(), "action_future_scores_cpu", [&] {
    const scalar_t* kp = k.data_ptr<scalar_t>();
    at::parallel_for(0, s.B * s.F * tiles, 1, [&](int64_t begin, int64_t end) {
      score_items<scalar_t>(s, common, kp, k.stride(0), k.stride(1), k.stride(2), out.data_ptr<float>(),
                            tiles, begin, end);
    });
  });
  return out;
}

}  // namespace sparse_wam_rt
