// C++ entry points of every sparse_wam_rt op, one per backend.
//
// Shapes and semantics are those of python/sparse_wam_rt/reference.py (the
// spec) and ALGORITHM.md; registration.cpp binds these functions to the op
// schemas. Each entry point validates its inputs with checks.h before touching
// memory, so a direct torch.ops call with bad arguments raises, never crashes.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/Optional.h>

#include <tuple>

namespace sparse_wam_rt {

// ---- CPU (csrc/cpu) ---------------------------------------------------------
// q_act (B,Nh,H,d), k_fut (B,Nkv,F*Ns,d), lse (B,Nh,H), alpha (F,G),
// visible optional bool (H,F*Ns) -> float32 (B,F,Ns).
at::Tensor action_future_scores_cpu(const at::Tensor& q_act, const at::Tensor& k_fut,
                                    const at::Tensor& lse, const at::Tensor& alpha,
                                    double scale, const std::optional<at::Tensor>& visible);
// scores (B,L,F,Ns) -> (R, E, Q), each float32 (B,L).
std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_quality_cpu(const at::Tensor& scores);
// scores (B,L,F,Ns) -> int64 (B,F,core+anchors), rows ascending.
at::Tensor select_tokens_cpu(const at::Tensor& scores, int64_t core, int64_t anchors,
                             int64_t informative_layers, double cv_penalty);
// x (B,N,D), index (B,M) -> (B,M,D).
at::Tensor pack_tokens_cpu(const at::Tensor& x, const at::Tensor& index);
// packed (B,M,D), cached (B,N,D), index (B,M) -> (B,N,D).
at::Tensor scatter_merge_cpu(const at::Tensor& packed, const at::Tensor& cached,
                             const at::Tensor& index);
// The same merge written into cached itself: cached[b, index[b,m]] = packed[b,m];
// index rows distinct.
void scatter_merge_inplace_cpu(const at::Tensor& packed, const at::Tensor& cached,
                               const at::Tensor& index);

#ifdef SPARSE_WAM_RT_WITH_CUDA
// ---- CUDA (csrc/cuda): same contracts, launched on the current stream. ------
at::Tensor action_future_scores_cuda(const at::Tensor& q_act, const at::Tensor& k_fut,
                                     const at::Tensor& lse, const at::Tensor& alpha,
                                     double scale, const std::optional<at::Tensor>& visible);
std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_quality_cuda(const at::Tensor& scores);
at::Tensor select_tokens_cuda(const at::Tensor& scores, int64_t core, int64_t anchors,
                              int64_t informative_layers, double cv_penalty);
at::Tensor pack_tokens_cuda(const at::Tensor& x, const at::Tensor& index);
at::Tensor scatter_merge_cuda(const at::Tensor& packed, const at::Tensor& cached,
                              const at::Tensor& index);
void scatter_merge_inplace_cuda(const at::Tensor& packed, const at::Tensor& cached,
                                const at::Tensor& index);
#endif

}  // namespace sparse_wam_rt
