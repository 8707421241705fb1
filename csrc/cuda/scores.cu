// Launcher of action_future_scores' CUDA kernels (kernels: scores.cuh).
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>

#include <algorithm>
#include <limits>

#include "checks.h"
#include "cuda/launch.h"
#include "cuda/scores.cuh"
#include "ops.h"

namespace sparse_wam_rt {
namespace {

using cuda::ScoreParams;

// Block shape for kpw keys per warp round: WK warps over kv heads (balanced
// rounds, at most 16), KS warps over keys (8 warps in all where the kv heads
// leave room), NR rounds per warp: as many as keep >= 16 warp tasks per SM, so
// that big problems amortise the query loads and small ones fill the chip.
void choose_launch(ScoreParams& p, int kpw, int sms, int max_warps) {
  int wk = std::min(p.Nkv, max_warps);
  const int kv_rounds = (p.Nkv + wk - 1) / wk;
  wk = (p.Nkv + kv_rounds - 1) / kv_rounds;
  const long long units = (p.Ns + kpw - 1) / kpw;  // warp-rounds of keys per (b, f, kv)
  int ks = std::max(1, std::min(8, max_warps) / wk);
  ks = static_cast<int>(std::min<long long>(ks, units));
  const long long tasks = static_cast<long long>(p.B) * p.F * p.Nkv * units;
  int nr = 1;
  while (nr < 8 && 2LL * nr * ks <= units && tasks / (2LL * nr) >= 16LL * sms) nr *= 2;
  p.WK = wk;
  p.KS = ks;
  p.NR = nr;
  p.TK = ks * nr * kpw;
}

dim3 grid_of(const ScoreParams& p) {
  return dim3(cuda::ceil_div(p.Ns, p.TK), static_cast<unsigned>(p.F), static_cast<unsigned>(p.B));
}
size_t smem_of(const ScoreParams& p) { return sizeof(float) * static_cast<size_t>(p.WK) * p.TK; }

template <typename Kernel>
void launch(Kernel kernel, const ScoreParams& p, cudaStream_t stream) {
  kernel<<<grid_of(p), dim3(32 * p.WK * p.KS), smem_of(p), stream>>>(p);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// Waves of resident blocks that `kernel` needs for this launch on `sms` SMs
// (occupancy from the runtime: registers, threads and shared memory).
template <typename Kernel>
long long waves(Kernel kernel, const ScoreParams& p, int sms) {
  int per_sm = 0;
  C10_CUDA_CHECK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kernel, 32 * p.WK * p.KS, smem_of(p)));
  const dim3 g = grid_of(p);
  const long long blocks = static_cast<long long>(g.x) * g.y * g.z;
  const long long slots = static_cast<long long>(std::max(per_sm, 1)) * sms;
  return (blocks + slots - 1) / slots;
}

template <typename T, int NCHUNK>
void launch_mma(ScoreParams& p, bool vec, int sms, cudaStream_t stream) {
  constexpr int NT = NCHUNK <= 2 ? 4 : (NCHUNK <= 4 ? 2 : 1);
  // The element-wise (unaligned) loads need more registers: smaller blocks.
  if (vec) {
    choose_launch(p, 8 * NT, sms, 16);
    const auto kernel = cuda::scores_mma_kernel<T, NCHUNK, NT, true, 512>;
    // A grid a little over two blocks per SM (the cosmos3-edge and -nano
    // layers at B 2, as the kernel bench and a batch-2 engine score them: 352
    // and 368 blocks of 8 warps on 132 SMs) runs in two waves at this
    // instance's ~98 registers, each a full memory latency. Compiled for three
    // blocks of 8 warps an SM (at most 80 registers), it runs in one. H100,
    // 2026-12-23: Edge 12.0 -> 10.8 us after a read-only L2 flush, 14.2-14.5
    // -> 13.1-13.8 after a dirty one. Only in that measured case, two waves
    // made one: it spills a few bytes, and at the large shape (two waves
    // either way, eight key rounds a warp) it took 91.5 us against 61.3, so a
    // wave of it can cost more than the one it saves in bigger grids. Only for
    // 64 < d <= 128, the paper shapes' head dim, where it was timed.
    if constexpr (NCHUNK == 4) {
      const auto one_wave = cuda::scores_mma_kernel<T, NCHUNK, NT, true, 256, 3>;
      if (p.WK * p.KS <= 8) {
        const long long default_waves = waves(kernel, p, sms);
        if (default_waves == 2 && waves(one_wave, p, sms) == 1) {
          launch(one_wave, p, stream);
          return;
        }
      }
    }
    launch(kernel, p, stream);
  } else {
    choose_launch(p, 8 * NT, sms, 8);
    launch(cuda::scores_mma_kernel<T, NCHUNK, NT, false, 256>, p, stream);
  }
}

template <typename T>
void launch_mma_dispatch(ScoreParams& p, bool vec, int sms, cudaStream_t stream) {
  if (p.d <= 64)
    launch_mma<T, 2>(p, vec, sms, stream);
  else if (p.d <= 128)
    launch_mma<T, 4>(p, vec, sms, stream);
  else
    launch_mma<T, 8>(p, vec, sms, stream);
}

bool strides_multiple_of(const at::Tensor& t, int64_t m) {
  for (int64_t i = 0; i < t.dim() - 1; ++i)
    if (t.stride(i) % m != 0) return false;
  return true;
}

}  // namespace

at::Tensor action_future_scores_cuda(const at::Tensor& q_act, const at::Tensor& k_fut,
                                     const at::Tensor& lse, const at::Tensor& alpha,
                                     double scale, const std::optional<at::Tensor>& visible) {
  const ScoreDims s = check_scores_args(q_act, k_fut, lse, alpha, scale, visible);
  cuda::check_cuda_tensor("q_act", q_act);
  TORCH_CHECK(s.d <= 256, "action_future_scores (CUDA): head dim d = ", s.d,
              " is not supported (at most 256)");
  TORCH_CHECK(s.F <= 65535 && s.B <= 65535, "action_future_scores (CUDA): B = ", s.B, " and F = ",
              s.F, " must each be at most 65535");
  TORCH_CHECK(s.F * s.Ns < std::numeric_limits<int>::max() && s.Nh * s.H < (1LL << 30),
              "action_future_scores (CUDA): too many keys or queries");
  const c10::cuda::CUDAGuard guard(q_act.device());
  // Vector loads need a unit stride along d; otherwise take a contiguous copy.
  const at::Tensor q = q_act.stride(3) == 1 ? q_act : q_act.contiguous();
  const at::Tensor k = k_fut.stride(3) == 1 ? k_fut : k_fut.contiguous();
  const at::Tensor l = lse.to(at::kFloat).contiguous();
  const at::Tensor a = alpha.to(at::kFloat).contiguous();
  const at::Tensor vis = visible.has_value() ? visible->contiguous() : at::Tensor();
  at::Tensor out = at::empty({s.B, s.F, s.Ns}, q_act.options().dtype(at::kFloat));

  ScoreParams p{};
  p.q = q.data_ptr();
  p.k = k.data_ptr();
  p.lse = l.data_ptr<float>();
  p.alpha = a.data_ptr<float>();
  p.vis = vis.defined() ? reinterpret_cast<const uint8_t*>(vis.data_ptr<bool>()) : nullptr;
  p.out = out.data_ptr<float>();
  p.q_sb = q.stride(0);
  p.q_sh = q.stride(1);
  p.q_sl = q.stride(2);
  p.k_sb = k.stride(0);
  p.k_sh = k.stride(1);
  p.k_sl = k.stride(2);
  p.B = static_cast<int>(s.B);
  p.Nh = static_cast<int>(s.Nh);
  p.Nkv = static_cast<int>(s.Nkv);
  p.H = static_cast<int>(s.H);
  p.d = static_cast<int>(s.d);
  p.F = static_cast<int>(s.F);
  p.G = static_cast<int>(s.G);
  p.Ns = static_cast<int>(s.Ns);
  p.R = static_cast<int>(s.Nh / s.Nkv);
  p.rows = p.R * p.G;
  p.scale_log2e = static_cast<float>(scale * 1.4426950408889634);

  const int sms = cuda::sm_count(q_act.get_device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream(q_act.get_device()).stream();
  switch (q.scalar_type()) {
    case at::kBFloat16:
    case at::kHalf: {
      const bool vec = s.d % 8 == 0 && strides_multiple_of(q, 8) && strides_multiple_of(k, 8) &&
                       cuda::aligned16(q.data_ptr()) && cuda::aligned16(k.data_ptr());
      if (q.scalar_type() == at::kBFloat16)
        launch_mma_dispatch<__nv_bfloat16>(p, vec, sms, stream);
      else
        launch_mma_dispatch<__half>(p, vec, sms, stream);
      break;
    }
    case at::kFloat: {
      const bool vec = s.d % 4 == 0 && strides_multiple_of(q, 4) && strides_multiple_of(k, 4) &&
                       cuda::aligned16(q.data_ptr()) && cuda::aligned16(k.data_ptr());
      TORCH_CHECK(q.numel() == 0 || (s.Nh - 1) * q.stride(1) + (s.H - 1) * q.stride(2) + s.d <
                                         std::numeric_limits<int>::max(),
                  "action_future_scores (CUDA): q_act is too large per sample");
      choose_launch(p, cuda::kSimtKPW, sms, cuda::kSimtMaxThreads / 32);
      if (vec)
        launch(cuda::scores_simt_kernel<float, true>, p, stream);
      else
        launch(cuda::scores_simt_kernel<float, false>, p, stream);
      break;
    }
    default:
      TORCH_CHECK(false, "action_future_scores (CUDA): unsupported dtype ", q.scalar_type());
  }
  return out;
}

}  // namespace sparse_wam_rt
