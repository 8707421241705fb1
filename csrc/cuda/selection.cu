// Launchers of layer_quality and select_tokens' CUDA kernels (selection.cuh).
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>

#include <algorithm>
#include <limits>
#include <type_traits>

#include "checks.h"
#include "cuda/launch.h"
#include "cuda/selection.cuh"
#include "ops.h"

namespace sparse_wam_rt {
namespace {

template <typename F>
void dispatch_scores(const at::Tensor& s, F&& fn) {
  switch (s.scalar_type()) {
    case at::kFloat: fn(static_cast<const float*>(s.data_ptr())); break;
    case at::kHalf: fn(static_cast<const __half*>(s.data_ptr())); break;
    case at::kBFloat16: fn(static_cast<const __nv_bfloat16*>(s.data_ptr())); break;
    default: TORCH_CHECK(false, "scores: unsupported dtype ", s.scalar_type());
  }
}

void check_sizes(const at::Tensor& scores) {
  cuda::check_cuda_tensor("scores", scores);
  const int64_t B = scores.size(0), L = scores.size(1), F = scores.size(2), Ns = scores.size(3);
  TORCH_CHECK(B * L <= std::numeric_limits<int>::max() && F * Ns < (1LL << 30) &&
                  B <= 65535 && F <= 65535,
              "scores (CUDA): shape ", scores.sizes(), " is too large");
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_quality_cuda(const at::Tensor& scores) {
  check_scores_tensor(scores);
  check_sizes(scores);
  const c10::cuda::CUDAGuard guard(scores.device());
  const at::Tensor s = scores.contiguous();
  const int64_t B = s.size(0), L = s.size(1), F = s.size(2), Ns = s.size(3);
  const auto opts = scores.options().dtype(at::kFloat);
  at::Tensor R = at::empty({B, L}, opts), E = at::empty({B, L}, opts), Q = at::empty({B, L}, opts);
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream(scores.get_device()).stream();
  dispatch_scores(s, [&](auto* sp) {
    cuda::quality_kernel<<<static_cast<unsigned>(B * L), cuda::kQualityThreads, 0, stream>>>(
        sp, static_cast<int>(F), static_cast<int>(Ns), R.data_ptr<float>(), E.data_ptr<float>(),
        Q.data_ptr<float>(), nullptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {R, E, Q};
}

at::Tensor select_tokens_cuda(const at::Tensor& scores, int64_t core, int64_t anchors,
                              int64_t informative_layers, double cv_penalty) {
  check_select_args(scores, core, anchors, informative_layers, cv_penalty);
  check_sizes(scores);
  const c10::cuda::CUDAGuard guard(scores.device());
  const at::Tensor s = scores.contiguous();
  const int64_t B = s.size(0), L = s.size(1), F = s.size(2), Ns = s.size(3);
  const int64_t kept = core + anchors;
  const int k_layers = static_cast<int>(std::min<int64_t>(informative_layers, L));
  const int iF = static_cast<int>(F), iNs = static_cast<int>(Ns), iL = static_cast<int>(L);
  const size_t smem_limit = cuda::max_dynamic_smem(scores.get_device());
  // Positions per values_kernel block: 32 (coalesced rows), fewer where the
  // staged tile (all layers x frames x positions) would not fit.
  int TJ = 32;
  while (TJ > 1 && cuda::values_smem_bytes(iL, iF, TJ) > smem_limit) TJ /= 2;
  const size_t values_smem = cuda::values_smem_bytes(iL, iF, TJ);
  TORCH_CHECK(values_smem <= smem_limit, "select_tokens (CUDA): L = ", L, " layers and F = ", F,
              " frames need ", values_smem, " bytes of shared memory (at most ", smem_limit, ")");
  // The ranking kernels stage their keys in shared memory where they fit.
  const bool stage_core = cuda::core_smem_bytes(iNs, true) <= smem_limit;
  const bool stage_anchors = cuda::anchors_smem_bytes(iF, iNs, true) <= smem_limit;
  const size_t core_smem = cuda::core_smem_bytes(iNs, stage_core);
  const size_t anchors_smem = cuda::anchors_smem_bytes(iF, iNs, stage_anchors);
  TORCH_CHECK(core_smem <= smem_limit && anchors_smem <= smem_limit, "select_tokens (CUDA): Ns = ",
              Ns, " is too large (shared memory)");

  at::Tensor out = at::empty({B, F, kept}, scores.options().dtype(at::kLong));
  // One workspace: Q (B*L doubles), V keys (B*F*Ns), max_f V keys (B*Ns), anchor
  // keys (B*Ns), core flags (B*F*Ns bytes).
  const int64_t n_q = B * L, n_v = B * F * Ns, n_pos = B * Ns;
  const int64_t bytes = 8 * (n_q + n_v + 2 * n_pos) + n_v;
  at::Tensor ws = at::empty({bytes}, scores.options().dtype(at::kByte));
  auto* base = static_cast<uint8_t*>(ws.data_ptr());
  auto* q64 = reinterpret_cast<double*>(base);
  auto* vkey = reinterpret_cast<unsigned long long*>(q64 + n_q);
  auto* maxkey = vkey + n_v;
  auto* stabkey = maxkey + n_pos;
  auto* core_flags = reinterpret_cast<uint8_t*>(stabkey + n_pos);

  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream(scores.get_device()).stream();
  // quality_kernel waits for whatever produced the scores (a plain launch);
  // the next three are programmatic dependents of the one before.
  dispatch_scores(s, [&](auto* sp) {
    cuda::quality_kernel<<<static_cast<unsigned>(B * L), cuda::kQualityThreads, 0, stream>>>(
        sp, iF, iNs, nullptr, nullptr, nullptr, q64);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    auto* values = cuda::values_kernel<std::remove_const_t<std::remove_pointer_t<decltype(sp)>>>;
    cuda::allow_dynamic_smem(values, values_smem);
    cuda::launch_dependent(values, dim3(cuda::ceil_div(Ns, TJ), static_cast<unsigned>(B)),
                           dim3(cuda::kValuesThreads), values_smem, stream, sp, q64, iL, iF, iNs,
                           k_layers, TJ, cv_penalty, vkey, maxkey, stabkey);
  });
  cuda::allow_dynamic_smem(cuda::core_kernel, core_smem);
  cuda::launch_dependent(cuda::core_kernel, dim3(static_cast<unsigned>(F), static_cast<unsigned>(B)),
                         dim3(cuda::kRankThreads), core_smem, stream, vkey, maxkey, iF, iNs,
                         static_cast<int>(core), static_cast<int>(anchors), stage_core, core_flags);
  cuda::allow_dynamic_smem(cuda::anchors_kernel, anchors_smem);
  cuda::launch_dependent(cuda::anchors_kernel, dim3(static_cast<unsigned>(B)),
                         dim3(cuda::kRankThreads), anchors_smem, stream, stabkey, core_flags, iF,
                         iNs, static_cast<int>(anchors), static_cast<int>(kept), stage_anchors,
                         reinterpret_cast<long long*>(out.data_ptr<int64_t>()));
  return out;
}

}  // namespace sparse_wam_rt
