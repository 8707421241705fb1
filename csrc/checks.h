// Argument checks shared by the CPU and CUDA entry points. The Python wrappers
// (ops.py) give the friendlier messages; these guard direct torch.ops calls so
// that no kernel ever reads or writes out of bounds. Metadata only: no check
// here touches tensor data. So index *values* (in range, distinct) are checked
// by the CPU kernels and by the wrappers' check_index, not here: a direct
// torch.ops call on the GPU gets the kernels' documented out-of-range and
// repeated-index behaviour (packing.cuh), never an out-of-bounds access.
#pragma once

#include <ATen/MemoryOverlap.h>
#include <ATen/core/Tensor.h>
#include <c10/util/Exception.h>
#include <c10/util/Optional.h>

#include <cmath>

namespace sparse_wam_rt {

inline bool is_float_input(const at::Tensor& t) {
  const auto s = t.scalar_type();
  return s == at::kFloat || s == at::kHalf || s == at::kBFloat16;
}

inline void check_float_tensor(const char* name, const at::Tensor& t, int64_t rank) {
  TORCH_CHECK(t.dim() == rank, name, " must have ", rank, " dims, got shape ", t.sizes());
  TORCH_CHECK(is_float_input(t), name, " must be float32, float16 or bfloat16, got ",
              t.scalar_type());
}

inline void check_same_device(const char* name, const at::Tensor& t, const at::Tensor& ref,
                              const char* ref_name) {
  TORCH_CHECK(t.device() == ref.device(), name, " is on ", t.device(), " but ", ref_name,
              " is on ", ref.device());
}

// Sizes of one action_future_scores call, derived and checked once.
struct ScoreDims {
  int64_t B, Nh, Nkv, H, d, F, G, Ns;
};

inline ScoreDims check_scores_args(const at::Tensor& q_act, const at::Tensor& k_fut,
                                   const at::Tensor& lse, const at::Tensor& alpha, double scale,
                                   const std::optional<at::Tensor>& visible) {
  TORCH_CHECK(std::isfinite(scale) && scale > 0, "scale must be finite and > 0, got ", scale);
  check_float_tensor("q_act", q_act, 4);
  check_float_tensor("k_fut", k_fut, 4);
  TORCH_CHECK(lse.dim() == 3, "lse must have 3 dims, got shape ", lse.sizes());
  TORCH_CHECK(lse.scalar_type() == at::kFloat, "lse must be float32, got ", lse.scalar_type());
  check_float_tensor("alpha", alpha, 2);
  check_same_device("k_fut", k_fut, q_act, "q_act");
  check_same_device("lse", lse, q_act, "q_act");
  check_same_device("alpha", alpha, q_act, "q_act");
  TORCH_CHECK(k_fut.scalar_type() == q_act.scalar_type(), "k_fut dtype ", k_fut.scalar_type(),
              " must match q_act dtype ", q_act.scalar_type());
  ScoreDims s{q_act.size(0), q_act.size(1), k_fut.size(1), q_act.size(2), q_act.size(3),
              alpha.size(0), alpha.size(1), 0};
  TORCH_CHECK(s.B > 0 && s.Nh > 0 && s.H > 0 && s.d > 0, "q_act has an empty dim: ", q_act.sizes());
  TORCH_CHECK(k_fut.size(0) == s.B && k_fut.size(3) == s.d, "k_fut must be (B=", s.B,
              ", Nkv, F*Ns, d=", s.d, "), got ", k_fut.sizes());
  TORCH_CHECK(s.Nkv > 0 && s.Nh % s.Nkv == 0, "Nh=", s.Nh, " must be a multiple of Nkv=", s.Nkv);
  TORCH_CHECK(s.F > 0 && s.H % s.F == 0, "H=", s.H, " must be divisible by F=", s.F);
  TORCH_CHECK(s.G == s.H / s.F, "alpha must be (F, H/F) = (", s.F, ", ", s.H / s.F, "), got ",
              alpha.sizes());
  TORCH_CHECK(k_fut.size(2) > 0 && k_fut.size(2) % s.F == 0, "k_fut dim 2 = ", k_fut.size(2),
              " must be a positive multiple of F=", s.F);
  s.Ns = k_fut.size(2) / s.F;
  TORCH_CHECK(lse.size(0) == s.B && lse.size(1) == s.Nh && lse.size(2) == s.H,
              "lse must be (B, Nh, H) = (", s.B, ", ", s.Nh, ", ", s.H, "), got ", lse.sizes());
  if (visible.has_value()) {
    const auto& v = *visible;
    check_same_device("visible", v, q_act, "q_act");
    TORCH_CHECK(v.scalar_type() == at::kBool, "visible must be bool, got ", v.scalar_type());
    TORCH_CHECK(v.dim() == 2 && v.size(0) == s.H && v.size(1) == s.F * s.Ns,
                "visible must be (H, F*Ns) = (", s.H, ", ", s.F * s.Ns, "), got ", v.sizes());
  }
  return s;
}

inline void check_scores_tensor(const at::Tensor& scores) {
  check_float_tensor("scores", scores, 4);
  for (int64_t i = 0; i < 4; ++i)
    TORCH_CHECK(scores.size(i) > 0, "scores (B, L, F, Ns) has an empty dim: ", scores.sizes());
}

inline void check_select_args(const at::Tensor& scores, int64_t core, int64_t anchors,
                              int64_t informative_layers, double cv_penalty) {
  check_scores_tensor(scores);
  TORCH_CHECK(core >= 0, "core must be >= 0, got ", core);
  TORCH_CHECK(anchors >= 0, "anchors must be >= 0, got ", anchors);
  // core <= Ns - anchors rather than core + anchors <= Ns: no overflow for huge arguments.
  TORCH_CHECK(anchors <= scores.size(3) && core <= scores.size(3) - anchors, "core + anchors = ", core,
              " + ", anchors, " exceeds Ns = ", scores.size(3));
  TORCH_CHECK(informative_layers >= 1, "informative_layers must be >= 1, got ", informative_layers);
  TORCH_CHECK(cv_penalty >= 0.0 && cv_penalty < INFINITY, "cv_penalty must be finite and >= 0, got ",
              cv_penalty);
}

inline void check_index(const at::Tensor& index, int64_t batch, int64_t rows) {
  TORCH_CHECK(index.dim() == 2, "index must be (B, M), got shape ", index.sizes());
  TORCH_CHECK(index.scalar_type() == at::kLong || index.scalar_type() == at::kInt,
              "index must be int64 or int32, got ", index.scalar_type());
  TORCH_CHECK(index.size(0) == batch, "index batch ", index.size(0), " must be ", batch);
  TORCH_CHECK(index.size(1) <= rows || rows < 0, "index selects ", index.size(1),
              " rows of only ", rows);
}

inline void check_pack_args(const at::Tensor& x, const at::Tensor& index) {
  check_float_tensor("x", x, 3);
  check_same_device("index", index, x, "x");
  check_index(index, x.size(0), -1);
}

inline void check_merge_args(const at::Tensor& packed, const at::Tensor& cached,
                             const at::Tensor& index) {
  check_float_tensor("packed", packed, 3);
  check_float_tensor("cached", cached, 3);
  check_same_device("packed", packed, cached, "cached");
  check_same_device("index", index, cached, "cached");
  TORCH_CHECK(packed.scalar_type() == cached.scalar_type(), "packed dtype ", packed.scalar_type(),
              " must match cached dtype ", cached.scalar_type());
  TORCH_CHECK(packed.size(0) == cached.size(0) && packed.size(2) == cached.size(2),
              "packed must be (B=", cached.size(0), ", M, D=", cached.size(2), "), got ",
              packed.sizes());
  check_index(index, cached.size(0), cached.size(1));
  TORCH_CHECK(index.size(1) == packed.size(1), "index must be (B, M=", packed.size(1), "), got ",
              index.sizes());
}

// The in-place merge's arguments: those of the merge, and a cached with no
// internal overlap. Returns the sources to read, packed and index, as copies
// where they share cached's memory: the rows written must not be rows still
// to be read.
struct MergeSources {
  at::Tensor packed, index;
};

inline MergeSources check_merge_inplace_args(const at::Tensor& packed, const at::Tensor& cached,
                                             const at::Tensor& index) {
  check_merge_args(packed, cached, index);
  at::assert_no_internal_overlap(cached);
  auto unaliased = [&](const at::Tensor& t) {
    return t.storage().is_alias_of(cached.storage()) ? t.clone(at::MemoryFormat::Contiguous) : t;
  };
  return {unaliased(packed), unaliased(index)};
}

}  // namespace sparse_wam_rt
