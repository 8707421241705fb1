// Launchers of layer_quality and select_tokens' CUDA kernels (selection.cuh).
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>

#include <algorithm>
#include <limits>

#include "checks.h"
#include "cuda/launch.h"
#include "cuda/selection.cuh"
#include "ops.h"

namespace sparse_wam_rt {
namespace {

constexpr int kThreads = 256;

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
    cuda::quality_kernel<<<static_cast<unsigned>(B * L), kThreads, 0, stream>>>(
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
  // Positions per values_kernel block: 32 (coalesced), fewer for very many frames
  // so that its shared tiles stay small.
  const int TJ = F <= 64 ? 32 : (F <= 384 ? 8 : 1);
  const size_t values_smem = sizeof(double) * L + 2 * sizeof(double) * F * TJ + sizeof(int) * L;
  TORCH_CHECK(values_smem <= 48 * 1024, "select_tokens (CUDA): L = ", L, " layers and F = ", F,
              " frames need too much shared memory");
  TORCH_CHECK(2 * Ns <= 48 * 1024, "select_tokens (CUDA): Ns = ", Ns, " is too large (at most 24576)");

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
  const int iF = static_cast<int>(F), iNs = static_cast<int>(Ns), iL = static_cast<int>(L);
  dispatch_scores(s, [&](auto* sp) {
    cuda::quality_kernel<<<static_cast<unsigned>(B * L), kThreads, 0, stream>>>(
        sp, iF, iNs, nullptr, nullptr, nullptr, q64);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    const dim3 vgrid(cuda::ceil_div(Ns, TJ), static_cast<unsigned>(B));
    cuda::values_kernel<<<vgrid, kThreads, values_smem, stream>>>(
        sp, q64, iL, iF, iNs, k_layers, TJ, cv_penalty, vkey, maxkey, stabkey);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  cuda::core_kernel<<<dim3(static_cast<unsigned>(F), static_cast<unsigned>(B)), kThreads,
                      static_cast<size_t>(Ns), stream>>>(vkey, maxkey, iF, iNs,
                                                         static_cast<int>(core),
                                                         static_cast<int>(anchors), core_flags);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  cuda::anchors_kernel<<<static_cast<unsigned>(B), kThreads, static_cast<size_t>(2 * Ns), stream>>>(
      stabkey, core_flags, iF, iNs, static_cast<int>(anchors), static_cast<int>(kept),
      reinterpret_cast<long long*>(out.data_ptr<int64_t>()));
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return out;
}

}  // namespace sparse_wam_rt
