// Launchers of layer_quality and select_tokens' CUDA kernels (selection.cuh):
// one launch each.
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
                  L * F < (1LL << 30) && B <= 65535 && F <= 65535,
              "scores (CUDA): shape ", scores.sizes(), " is too large");
}

// Device facts read once per device (no stream work: safe during graph capture).
struct DeviceFacts {
  int cc_major = 0;
  int smem_optin = 0;
};

const DeviceFacts& device_facts(int device) {
  static DeviceFacts cached[64];
  static DeviceFacts fallback;
  DeviceFacts& d = (device >= 0 && device < 64) ? cached[device] : fallback;
  if (d.cc_major == 0) {
    int major = 0, optin = 0;
    C10_CUDA_CHECK(cudaDeviceGetAttribute(&major, cudaDevAttrComputeCapabilityMajor, device));
    C10_CUDA_CHECK(cudaDeviceGetAttribute(&optin, cudaDevAttrMaxSharedMemoryPerBlockOptin, device));
    d.smem_optin = optin;
    d.cc_major = major > 0 ? major : 1;
  }
  return d;
}

// Raises the kernel's dynamic shared memory limit to `bytes` when above the
// default 48 KB (once per device, kernel and size class).
template <typename Kernel>
void allow_dynamic_smem(Kernel kernel, int device, size_t bytes) {
  static size_t allowed[64] = {0};
  if (bytes <= 48 * 1024) return;
  size_t* slot = (device >= 0 && device < 64) ? &allowed[device] : nullptr;
  if (slot && *slot >= bytes) return;
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                      static_cast<int>(bytes)));
  if (slot) *slot = bytes;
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
        Q.data_ptr<float>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {R, E, Q};
}

at::Tensor select_tokens_cuda(const at::Tensor& scores, int64_t core, int64_t anchors,
                              int64_t informative_layers, double cv_penalty) {
  check_select_args(scores, core, anchors, informative_layers, cv_penalty);
  check_sizes(scores);
  const c10::cuda::CUDAGuard guard(scores.device());
  const int device = scores.get_device();
  const DeviceFacts& facts = device_facts(device);
  TORCH_CHECK(facts.cc_major >= 9,
              "select_tokens (CUDA) needs compute capability 9.0 or newer (thread-block "
              "clusters); this device has ", facts.cc_major, ".x");
  const at::Tensor s = scores.contiguous();
  const int64_t B = s.size(0), L = s.size(1), F = s.size(2), Ns = s.size(3);
  const int64_t kept = core + anchors;
  // One cluster per sample keeps all of a sample's intermediate data in shared
  // memory (select_smem_layout); its size bounds L, F and Ns.
  const cuda::SelectSmem lay =
      cuda::select_smem_layout(static_cast<int>(L), static_cast<int>(F), static_cast<int>(Ns));
  const size_t smem = lay.total;
  const size_t static_reserve = 4096;  // TopKShared and what the compiler adds
  TORCH_CHECK(smem + static_reserve <= static_cast<size_t>(facts.smem_optin),
              "select_tokens (CUDA): L = ", L, ", F = ", F, ", Ns = ", Ns, " need ", smem,
              " bytes of shared memory per block; this device allows ",
              facts.smem_optin - static_cast<int>(static_reserve),
              " (covered: L <= 64, F <= 16, Ns <= 4096)");

  at::Tensor out = at::empty({B, F, kept}, scores.options().dtype(at::kLong));
  if (kept == 0) return out;

  cuda::SelectArgs args;
  args.L = static_cast<int>(L);
  args.F = static_cast<int>(F);
  args.Ns = static_cast<int>(Ns);
  args.k_layers = static_cast<int>(std::min<int64_t>(informative_layers, L));
  args.core = static_cast<int>(core);
  args.anchors = static_cast<int>(anchors);
  args.kept = static_cast<int>(kept);
  args.lam = cv_penalty;
  long long* op = reinterpret_cast<long long*>(out.data_ptr<int64_t>());

  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream(device).stream();
  dispatch_scores(s, [&](auto* sp) {
    using T = std::remove_cv_t<std::remove_pointer_t<decltype(sp)>>;
    auto* kernel = &cuda::select_kernel<T>;
    allow_dynamic_smem(kernel, device, smem);
    cudaLaunchConfig_t cfg = {};
    cfg.gridDim = dim3(cuda::kSelectCluster, static_cast<unsigned>(B), 1);
    cfg.blockDim = dim3(cuda::kSelectThreads, 1, 1);
    cfg.dynamicSmemBytes = smem;
    cfg.stream = stream;
    cudaLaunchAttribute attr[1];
    attr[0].id = cudaLaunchAttributeClusterDimension;
    attr[0].val.clusterDim.x = cuda::kSelectCluster;
    attr[0].val.clusterDim.y = 1;
    attr[0].val.clusterDim.z = 1;
    cfg.attrs = attr;
    cfg.numAttrs = 1;
    C10_CUDA_CHECK(cudaLaunchKernelEx(&cfg, kernel, sp, args, op));
  });
  return out;
}

}  // namespace sparse_wam_rt
