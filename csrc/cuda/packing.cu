// Launchers of pack_tokens' and scatter_merge's (functional and in-place) CUDA kernels (packing.cuh).
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>

#include <algorithm>
#include <limits>
#include <type_traits>

#include "checks.h"
#include "cuda/launch.h"
#include "cuda/packing.cuh"
#include "ops.h"

namespace sparse_wam_rt {
namespace {

constexpr int kThreads = cuda::kPackThreads;
constexpr int kWarps = cuda::kPackWarps;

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

// How a warp copies a row: K units per lane in flight, `segs` segments of 32*K
// units per row (packing.cuh). 16-byte units: the whole row in one segment when
// it needs at most 16 vectors per lane (K = 2, 4, 8, 12 or 16, the smallest
// that holds it; D = 3072 bf16 is 384 units, K = 12), else segments of K = 8.
// When there are fewer rows than one block's worth of warps per SM, rows of
// more than 4 vectors per lane are cut into K = 4 segments so that more warps
// (and SMs) share them. Narrower units: segments of K = 8.
struct CopyPlan {
  int K;
  int segs;
};

CopyPlan copy_plan(int64_t row_units, int unit, int64_t rows, int sms) {
  const int64_t v = (row_units + 31) / 32;  // vectors per lane, one warp per row
  int K = 8;
  if (unit == 16 && v <= 16) {
    if (v > 4 && rows < int64_t{kWarps} * sms)
      K = 4;
    else
      K = v <= 2 ? 2 : v <= 4 ? 4 : v <= 8 ? 8 : v <= 12 ? 12 : 16;
  }
  const int64_t segs = (row_units + 32 * K - 1) / (32 * K);
  return CopyPlan{K, static_cast<int>(segs)};
}

// Calls fn(U{}, std::integral_constant<int, K>{}) for the unit and K of a plan.
template <typename F>
void dispatch_copy(int unit, int K, F&& fn) {
  using std::integral_constant;
  switch (unit) {
    case 16:
      switch (K) {
        case 2: fn(uint4{}, integral_constant<int, 2>{}); return;
        case 4: fn(uint4{}, integral_constant<int, 4>{}); return;
        case 8: fn(uint4{}, integral_constant<int, 8>{}); return;
        case 12: fn(uint4{}, integral_constant<int, 12>{}); return;
        case 16: fn(uint4{}, integral_constant<int, 16>{}); return;
      }
      break;
    case 8: if (K == 8) { fn(uint2{}, integral_constant<int, 8>{}); return; } break;
    case 4: if (K == 8) { fn(uint32_t{}, integral_constant<int, 8>{}); return; } break;
    case 2: if (K == 8) { fn(uint16_t{}, integral_constant<int, 8>{}); return; } break;
  }
  TORCH_CHECK(false, "internal error: copy unit ", unit, ", K ", K);
}

template <typename F>
void dispatch_index(const at::Tensor& index, F&& fn) {
  if (index.scalar_type() == at::kLong)
    fn(static_cast<const int64_t*>(index.data_ptr()));
  else
    fn(static_cast<const int32_t*>(index.data_ptr()));
}

// Launches row_copy_kernel over the M kept rows of every sample: x (B, N, D)
// is the full tensor (read by pack, written by the in-place merge), rows
// (B, M, D) the packed one. Both have contiguous rows (stride(2) == 1).
template <bool kScatter>
void launch_row_copy(const char* op, const at::Tensor& x, const at::Tensor& index, const at::Tensor& rows) {
  const int64_t B = x.size(0), N = x.size(1), D = x.size(2), M = index.size(1);
  TORCH_CHECK(N <= std::numeric_limits<int>::max() && M <= std::numeric_limits<int>::max(), op,
              " (CUDA): too many rows");
  TORCH_CHECK(B <= std::numeric_limits<int>::max(), op, " (CUDA): batch B = ", B,
              " exceeds 2^31 - 1 (the kernel's sample index is an int)");
  const at::Tensor idx = index.contiguous();
  const int64_t elem = x.element_size();
  const int unit = copy_unit(D * elem, {&x, &rows});
  const int64_t row_units = D * elem / unit;
  TORCH_CHECK(row_units <= std::numeric_limits<int>::max(), op, " (CUDA): rows too long");
  const CopyPlan plan = copy_plan(row_units, unit, B * M, cuda::sm_count(x.get_device()));
  const int64_t items = M * plan.segs;  // per sample
  TORCH_CHECK(items <= std::numeric_limits<int>::max() - 32 * kWarps, op, " (CUDA): too many rows");
  const int64_t by = std::min<int64_t>(B, 65535), bz = (B + by - 1) / by;
  TORCH_CHECK(bz <= 65535, op, " (CUDA): batch too large");
  const dim3 grid(cuda::ceil_div(items, kWarps), static_cast<unsigned>(by), static_cast<unsigned>(bz));
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream(x.get_device()).stream();
  dispatch_copy(unit, plan.K, [&](auto u, auto k) {
    using U = decltype(u);
    constexpr int K = decltype(k)::value;
    using XPtr = std::conditional_t<kScatter, U*, const U*>;
    using RowPtr = std::conditional_t<kScatter, const U*, U*>;
    const int64_t per = sizeof(U) / elem;  // elements per unit
    dispatch_index(idx, [&](auto* ip) {
      cuda::row_copy_kernel<U, K, std::remove_const_t<std::remove_pointer_t<decltype(ip)>>, kScatter>
          <<<grid, kThreads, 0, stream>>>(
              static_cast<XPtr>(x.data_ptr()), x.stride(0) / per, x.stride(1) / per, ip,
              static_cast<RowPtr>(rows.data_ptr()), rows.stride(0) / per, rows.stride(1) / per,
              static_cast<int>(B), static_cast<int>(N), static_cast<int>(M),
              static_cast<int>(row_units), plan.segs);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
}

}  // namespace

at::Tensor pack_tokens_cuda(const at::Tensor& x, const at::Tensor& index) {
  check_pack_args(x, index);
  cuda::check_cuda_tensor("x", x);
  const c10::cuda::CUDAGuard guard(x.device());
  at::Tensor out = at::empty({x.size(0), index.size(1), x.size(2)}, x.options());
  if (out.numel() == 0) return out;
  launch_row_copy<false>("pack_tokens", x.stride(2) == 1 ? x : x.contiguous(), index, out);
  return out;
}

void scatter_merge_inplace_cuda(const at::Tensor& packed, const at::Tensor& cached,
                                const at::Tensor& index) {
  cuda::check_cuda_tensor("cached", cached);
  const c10::cuda::CUDAGuard guard(cached.device());
  const MergeSources in = check_merge_inplace_args(packed, cached, index);
  if (packed.numel() == 0) return;
  // Rows must be contiguous to be copied as units: write through a copy of
  // cached otherwise, then write it back.
  const at::Tensor dst = cached.stride(2) == 1 ? cached : cached.contiguous();
  const at::Tensor rows = in.packed.stride(2) == 1 ? in.packed : in.packed.contiguous();
  launch_row_copy<true>("scatter_merge_", dst, in.index, rows);
  if (!dst.is_same(cached)) cached.copy_(dst);
}

at::Tensor scatter_merge_cuda(const at::Tensor& packed, const at::Tensor& cached,
                              const at::Tensor& index) {
  check_merge_args(packed, cached, index);
  cuda::check_cuda_tensor("cached", cached);
  const c10::cuda::CUDAGuard guard(cached.device());
  const int64_t B = cached.size(0), N = cached.size(1), D = cached.size(2), M = index.size(1);
  // The index scan steps m by kThreads * kScanUnroll in int arithmetic: keep M below that margin.
  TORCH_CHECK(N <= std::numeric_limits<int>::max() &&
                  M <= std::numeric_limits<int>::max() - 2 * kThreads * cuda::kScanUnroll,
              "scatter_merge (CUDA): too many rows");
  TORCH_CHECK(B <= 65535, "scatter_merge (CUDA): batch B = ", B,
              " exceeds 65535 (one grid row per sample); scatter_merge_ or a split batch has no such limit");
  at::Tensor out = at::empty({B, N, D}, cached.options().memory_format(at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  const at::Tensor ps = packed.stride(2) == 1 ? packed : packed.contiguous();
  const at::Tensor cs = cached.stride(2) == 1 ? cached : cached.contiguous();
  const at::Tensor idx = index.contiguous();
  const int64_t elem = cached.element_size();
  const int64_t row_bytes = D * elem;
  const int unit = M > 0 ? copy_unit(row_bytes, {&ps, &cs}) : copy_unit(row_bytes, {&cs});
  const int64_t row_units = row_bytes / unit;
  TORCH_CHECK(row_units <= std::numeric_limits<int>::max(), "scatter_merge (CUDA): rows too long");
  const int sms = cuda::sm_count(cached.get_device());
  const CopyPlan plan = copy_plan(row_units, unit, B * N, sms);

  // Output rows per block: 16 by default (two rows per warp; at the bench shape
  // one wave of blocks); fewer where that leaves the chip under-filled, more
  // where rows are so short that the per-block scan of the index row would
  // dominate. Each block scans all M indices once.
  auto blocks = [&](int64_t rb) { return B * ((N + rb - 1) / rb); };
  int64_t rb = 16;
  while (rb > 1 && blocks(rb) < 2LL * sms) rb /= 2;
  while (rb < 1024 && row_bytes * rb < 8 * M * index.element_size() && blocks(2 * rb) >= 2LL * sms)
    rb *= 2;
  TORCH_CHECK(rb * plan.segs <= std::numeric_limits<int>::max(), "scatter_merge (CUDA): rows too long");
  const dim3 grid(cuda::ceil_div(N, rb), static_cast<unsigned>(B));
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream(cached.get_device()).stream();
  dispatch_copy(unit, plan.K, [&](auto u, auto k) {
    using U = decltype(u);
    constexpr int K = decltype(k)::value;
    const int64_t per = sizeof(U) / elem;
    dispatch_index(idx, [&](auto* ip) {
      cuda::merge_kernel<U, K><<<grid, kThreads, sizeof(int) * rb, stream>>>(
          static_cast<const U*>(ps.data_ptr()), ps.stride(0) / per, ps.stride(1) / per,
          static_cast<const U*>(cs.data_ptr()), cs.stride(0) / per, cs.stride(1) / per, ip,
          static_cast<U*>(out.data_ptr()), static_cast<int>(N), static_cast<int>(M),
          static_cast<int>(row_units), plan.segs, static_cast<int>(rb));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return out;
}

}  // namespace sparse_wam_rt
