// Launchers of pack_tokens and scatter_merge's CUDA kernels (packing.cuh).
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>

#include <limits>

#include "checks.h"
#include "cuda/launch.h"
#include "cuda/packing.cuh"
#include "ops.h"

namespace sparse_wam_rt {
namespace {

constexpr int kThreads = 256;
constexpr int kRowsPerPackBlock = kThreads / 32;

// Largest copy unit (16, 8, 4 or 2 bytes) dividing the row length, every used
// stride (in bytes) and every base pointer.
int copy_unit(int64_t row_bytes, std::initializer_list<const at::Tensor*> tensors) {
  for (int u : {16, 8, 4, 2}) {
    bool ok = row_bytes % u == 0;
    for (const at::Tensor* t : tensors) {
      ok = ok && (reinterpret_cast<uintptr_t>(t->data_ptr()) % u == 0);
      for (int64_t i = 0; i < 2; ++i)
        if (t->size(i) > 1) ok = ok && (t->stride(i) * t->element_size()) % u == 0;
    }
    if (ok) return u;
  }
  return 1;
}

template <typename F>
void dispatch_unit(int unit, F&& fn) {
  switch (unit) {
    case 16: fn(uint4{}); break;
    case 8: fn(uint2{}); break;
    case 4: fn(uint32_t{}); break;
    case 2: fn(uint16_t{}); break;
    default: TORCH_CHECK(false, "internal error: copy unit ", unit);
  }
}

template <typename F>
void dispatch_index(const at::Tensor& index, F&& fn) {
  if (index.scalar_type() == at::kLong)
    fn(static_cast<const int64_t*>(index.data_ptr()));
  else
    fn(static_cast<const int32_t*>(index.data_ptr()));
}

}  // namespace

at::Tensor pack_tokens_cuda(const at::Tensor& x, const at::Tensor& index) {
  check_pack_args(x, index);
  cuda::check_cuda_tensor("x", x);
  const c10::cuda::CUDAGuard guard(x.device());
  const int64_t B = x.size(0), N = x.size(1), D = x.size(2), M = index.size(1);
  TORCH_CHECK(N <= std::numeric_limits<int>::max() && M <= std::numeric_limits<int>::max(),
              "pack_tokens (CUDA): too many rows");
  at::Tensor out = at::empty({B, M, D}, x.options());
  if (out.numel() == 0) return out;
  const at::Tensor xs = x.stride(2) == 1 ? x : x.contiguous();
  const at::Tensor idx = index.contiguous();
  const int64_t elem = x.element_size();
  const int unit = copy_unit(D * elem, {&xs});
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream(x.get_device()).stream();
  const unsigned grid = cuda::ceil_div(B * M, kRowsPerPackBlock);
  dispatch_unit(unit, [&](auto u) {
    using U = decltype(u);
    const int64_t per = sizeof(U) / elem;  // elements per unit
    dispatch_index(idx, [&](auto* ip) {
      cuda::pack_kernel<<<grid, kThreads, 0, stream>>>(
          static_cast<const U*>(xs.data_ptr()), xs.stride(0) / per, xs.stride(1) / per, ip,
          static_cast<U*>(out.data_ptr()), static_cast<int>(B), static_cast<int>(N),
          static_cast<int>(M), static_cast<int>(D / per));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return out;
}

at::Tensor scatter_merge_cuda(const at::Tensor& packed, const at::Tensor& cached,
                              const at::Tensor& index) {
  check_merge_args(packed, cached, index);
  cuda::check_cuda_tensor("cached", cached);
  const c10::cuda::CUDAGuard guard(cached.device());
  const int64_t B = cached.size(0), N = cached.size(1), D = cached.size(2), M = index.size(1);
  TORCH_CHECK(N <= std::numeric_limits<int>::max() && B <= 65535,
              "scatter_merge (CUDA): too many rows");
  at::Tensor out = at::empty({B, N, D}, cached.options().memory_format(at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  const at::Tensor ps = packed.stride(2) == 1 ? packed : packed.contiguous();
  const at::Tensor cs = cached.stride(2) == 1 ? cached : cached.contiguous();
  const at::Tensor idx = index.contiguous();
  const int64_t elem = cached.element_size();
  const int64_t row_bytes = D * elem;
  const int unit = M > 0 ? copy_unit(row_bytes, {&ps, &cs}) : copy_unit(row_bytes, {&cs});

  // Output rows per block: 16 by default; fewer where that leaves the chip
  // under-filled, more where rows are so short that the per-block scan of the
  // index row would dominate.
  const int sms = cuda::sm_count(cached.get_device());
  auto blocks = [&](int64_t rb) { return B * ((N + rb - 1) / rb); };
  int64_t rb = 16;
  while (rb > 1 && blocks(rb) < 4LL * sms) rb /= 2;
  while (rb < 1024 && row_bytes * rb < 16 * M * index.element_size() && blocks(2 * rb) >= 4LL * sms)
    rb *= 2;
  const dim3 grid(cuda::ceil_div(N, rb), static_cast<unsigned>(B));
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream(cached.get_device()).stream();
  dispatch_unit(unit, [&](auto u) {
    using U = decltype(u);
    const int64_t per = sizeof(U) / elem;
    dispatch_index(idx, [&](auto* ip) {
      cuda::merge_kernel<<<grid, kThreads, sizeof(int) * rb, stream>>>(
          static_cast<const U*>(ps.data_ptr()), ps.stride(0) / per, ps.stride(1) / per,
          static_cast<const U*>(cs.data_ptr()), cs.stride(0) / per, cs.stride(1) / per, ip,
          static_cast<U*>(out.data_ptr()), static_cast<int>(N), static_cast<int>(M),
          static_cast<int>(D / per), static_cast<int>(rb));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return out;
}

}  // namespace sparse_wam_rt
