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

// frame_stats_kernel over contiguous scores (B, L, F, Ns): a plain launch, so
// it waits for whatever produced the scores.
void launch_frame_stats(const at::Tensor& s, cuda::FrameStats* stats, cudaStream_t stream) {
  const int64_t BL = s.size(0) * s.size(1), F = s.size(2), Ns = s.size(3);
  const dim3 grid(static_cast<unsigned>(BL), static_cast<unsigned>(F));
  const dim3 block(32 * cuda::frame_stats_warps(static_cast<int>(F)));
  dispatch_scores(s, [&](auto* sp) {
    cuda::frame_stats_kernel<<<grid, block, 0, stream>>>(sp, static_cast<int>(Ns), stats);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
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
  at::Tensor stats = at::empty({static_cast<int64_t>(B * L * F * sizeof(cuda::FrameStats))},
                               scores.options().dtype(at::kByte));
  auto* st = reinterpret_cast<cuda::FrameStats*>(stats.data_ptr());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream(scores.get_device()).stream();
  launch_frame_stats(s, st, stream);
  const int BL = static_cast<int>(B * L);
  cuda::launch_dependent(true, cuda::quality_kernel, dim3(cuda::ceil_div(BL, cuda::kQualityThreads)),
                         dim3(cuda::kQualityThreads), 0, stream, static_cast<const cuda::FrameStats*>(st),
                         BL, static_cast<int>(F), static_cast<int>(Ns), R.data_ptr<float>(),
                         E.data_ptr<float>(), Q.data_ptr<float>());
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
  // Positions per values_kernel block (one thread each): 64, fewer where the
  // staged column tile (all layers) would not fit.
  int TJ = cuda::kValuesThreads;
  while (TJ > 1 && cuda::values_smem_bytes(iL, TJ) > smem_limit) TJ /= 2;
  const size_t values_smem = cuda::values_smem_bytes(iL, TJ);
  TORCH_CHECK(values_smem <= smem_limit, "select_tokens (CUDA): L = ", L, " layers need ",
              values_smem, " bytes of shared memory (at most ", smem_limit, ")");
  // rank_kernel stages its per-sample arrays in shared memory where they fit,
  // dropping the largest first; the rest stay in the global workspace.
  unsigned staged = cuda::kStageAll;
  for (const unsigned drop : {cuda::kStageKeys, cuda::kStageCore, cuda::kStageStabKey,
                              cuda::kStageMaxKey, cuda::kStageFlags})
    if (cuda::rank_smem_bytes(iF, iNs, staged) > smem_limit) staged &= ~drop;
  const size_t rank_smem = cuda::rank_smem_bytes(iF, iNs, staged);

  at::Tensor out = at::empty({B, F, kept}, scores.options().dtype(at::kLong));
  // One workspace: frame stats (B*L*F FrameStats), V keys and V_all (B*F*Ns each), then the
  // global homes of rank_kernel's arrays: max_f V keys and anchor keys (B*Ns
  // each), core flags (B*F*Ns bytes), pool/free/anchor flags (B*3*Ns bytes).
  const int64_t n_stats = B * L * F, n_v = B * F * Ns, n_pos = B * Ns;
  const int64_t bytes = static_cast<int64_t>(sizeof(cuda::FrameStats)) * n_stats +
                        8 * (2 * n_v + 2 * n_pos) + n_v + 3 * n_pos;
  at::Tensor ws = at::empty({bytes}, scores.options().dtype(at::kByte));
  auto* base = static_cast<uint8_t*>(ws.data_ptr());
  auto* st = reinterpret_cast<cuda::FrameStats*>(base);
  auto* vkey = reinterpret_cast<unsigned long long*>(st + n_stats);
  auto* vall = reinterpret_cast<double*>(vkey + n_v);
  cuda::RankWorkspace rank_ws{};
  rank_ws.maxkey = reinterpret_cast<unsigned long long*>(vall + n_v);
  rank_ws.stabkey = rank_ws.maxkey + n_pos;
  rank_ws.core = reinterpret_cast<uint8_t*>(rank_ws.stabkey + n_pos);
  rank_ws.flags = rank_ws.core + n_v;

  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream(scores.get_device()).stream();
  // frame_stats_kernel waits for whatever produced the scores, and so does
  // values_kernel for frame_stats_kernel (plain launches); rank_kernel is a
  // programmatic dependent of values_kernel. Measured on an H100 (graph replay
  // per call, bench/results/cuda_kernels_notes.md): overlapping values_kernel
  // with frame_stats_kernel made the call about 9 us slower at the Edge and
  // Nano shapes (values' early blocks waiting beside frame_stats' 448), while
  // overlapping rank_kernel with values_kernel is neutral to 0.6 us faster.
  constexpr bool overlap_values = false, overlap_rank = true;
  launch_frame_stats(s, st, stream);
  dispatch_scores(s, [&](auto* sp) {
    auto* values = cuda::values_kernel<std::remove_const_t<std::remove_pointer_t<decltype(sp)>>>;
    cuda::allow_dynamic_smem(values, values_smem, scores.get_device());
    cuda::launch_dependent(overlap_values, values,
                           dim3(cuda::ceil_div(Ns, TJ), static_cast<unsigned>(F), static_cast<unsigned>(B)),
                           dim3(TJ), values_smem, stream, sp, static_cast<const cuda::FrameStats*>(st), iL,
                           iF, iNs, k_layers, vkey, vall);
  });
  // One rank_kernel instance per (keys per lane, all staged or not).
  auto launch_rank = [&](auto kernel) {
    cuda::allow_dynamic_smem(kernel, rank_smem, scores.get_device());
    cuda::launch_dependent(overlap_rank, kernel, dim3(static_cast<unsigned>(B)), dim3(cuda::kRankThreads),
                           rank_smem, stream, vkey, vall, iF, iNs, static_cast<int>(core),
                           static_cast<int>(anchors), static_cast<int>(kept), cv_penalty, staged,
                           rank_ws, reinterpret_cast<long long*>(out.data_ptr<int64_t>()));
  };
  const bool all_staged = staged == cuda::kStageAll;
  auto launch_with = [&](auto keys_per_lane) {
    constexpr int R = decltype(keys_per_lane)::value;
    if (all_staged)
      launch_rank(cuda::rank_kernel<R, true>);
    else
      launch_rank(cuda::rank_kernel<R, false>);
  };
  switch (cuda::rank_registers_for(iNs)) {
    case 4: launch_with(std::integral_constant<int, 4>{}); break;
    case 12: launch_with(std::integral_constant<int, 12>{}); break;
    case 16: launch_with(std::integral_constant<int, 16>{}); break;
    default: launch_with(std::integral_constant<int, 0>{}); break;
  }
  return out;
}

}  // namespace sparse_wam_rt
