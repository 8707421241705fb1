// Device helpers shared by the sparse_wam_rt CUDA kernels. Framework-free (no
// torch headers): plain CUDA C++, usable from any launcher.
#pragma once

#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include <cstdint>

#include "common/topk_rule.h"

namespace sparse_wam_rt {
namespace cuda {

constexpr unsigned kFullMask = 0xffffffffu;

// ---- element conversion -------------------------------------------------------
template <typename T>
__device__ __forceinline__ float to_float(T v);
template <>
__device__ __forceinline__ float to_float<float>(float v) { return v; }
template <>
__device__ __forceinline__ float to_float<__half>(__half v) { return __half2float(v); }
template <>
__device__ __forceinline__ float to_float<__nv_bfloat16>(__nv_bfloat16 v) {
  return __bfloat162float(v);
}

// ---- loads --------------------------------------------------------------------
// Read-only, cached (data reused by other warps of the block: queries, keys of
// the selection stage).
__device__ __forceinline__ uint4 ld_nc_v4(const void* p) {
  uint4 r;
  asm volatile("ld.global.nc.v4.u32 {%0, %1, %2, %3}, [%4];"
               : "=r"(r.x), "=r"(r.y), "=r"(r.z), "=r"(r.w)
               : "l"(p));
  return r;
}
// Streaming: read exactly once (keys of the scoring kernel); keep out of L1.
__device__ __forceinline__ uint4 ld_stream_v4(const void* p) {
  uint4 r;
  asm volatile("ld.global.nc.L1::no_allocate.v4.u32 {%0, %1, %2, %3}, [%4];"
               : "=r"(r.x), "=r"(r.y), "=r"(r.z), "=r"(r.w)
               : "l"(p));
  return r;
}

// ---- warp reductions (fixed xor-tree order: deterministic) ---------------------
__device__ __forceinline__ double warp_sum(double v) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v = __dadd_rn(v, __shfl_xor_sync(kFullMask, v, o));
  return v;
}

// ---- ordering keys --------------------------------------------------------------
// Maps a double to an unsigned 64-bit integer whose unsigned order is the rank
// order of topk_rule.h: NaN ranks as -inf, -0 equals +0. Equal keys (after that
// canonicalisation) give equal integers, so "larger key first, ties to the
// smaller index" becomes a comparison of (order_key, index) pairs.
__device__ __forceinline__ unsigned long long order_key(double x) {
  x = rank_key(x);
  if (x == 0.0) x = 0.0;  // -0 -> +0
  const unsigned long long u = static_cast<unsigned long long>(__double_as_longlong(x));
  return (u >> 63) ? ~u : (u | 0x8000000000000000ull);
}

// ---- float64 sums in torch's CPU order -------------------------------------------
// torch's CPU sum over an outer (non-contiguous) dimension (`t.sum(0)` of a
// (K, ...) tensor) adds the K rows in a fixed cascade (aten/src/ATen/native/cpu/
// SumKernel.cpp, multi_row_sum: chunks of 2^max(4, ceil_log2(K)/4) rows summed
// in order, chunk sums carried through up to 4 levels). The reference computes
// V, V_all and mu that way; summing in the same order keeps equal inputs equal
// and matches it bit for bit where the terms are the same.
__device__ __forceinline__ int ceil_log2(long long x) {
  return x <= 1 ? 0 : 64 - __clzll(static_cast<unsigned long long>(x - 1));
}

template <class Get>
__device__ __forceinline__ double torch_outer_sum(int size, Get get) {
  const int lp = max(4, ceil_log2(size) / 4);
  const long long step = 1ll << lp;
  const long long mask = step - 1;
  double a0 = 0.0, a1 = 0.0, a2 = 0.0, a3 = 0.0;
  long long i = 0;
  while (i + step <= size) {
    for (long long j = 0; j < step; ++j, ++i) a0 = __dadd_rn(a0, get(static_cast<int>(i)));
    a1 = __dadd_rn(a1, a0);
    a0 = 0.0;
    if ((i & (mask << lp)) != 0) continue;
    a2 = __dadd_rn(a2, a1);
    a1 = 0.0;
    if ((i & (mask << (2 * lp))) != 0) continue;
    a3 = __dadd_rn(a3, a2);
    a2 = 0.0;
  }
  for (; i < size; ++i) a0 = __dadd_rn(a0, get(static_cast<int>(i)));
  a0 = __dadd_rn(a0, a1);
  a0 = __dadd_rn(a0, a2);
  a0 = __dadd_rn(a0, a3);
  return a0;
}

}  // namespace cuda
}  // namespace sparse_wam_rt
