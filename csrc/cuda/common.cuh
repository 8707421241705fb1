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

// ---- programmatic dependent launch (sm_90+; no-ops elsewhere) ---------------------
// A kernel launched with the programmatic-serialization attribute (launch.h,
// launch_dependent) may start before its predecessor in the stream has
// finished: pdl_wait() blocks until that predecessor has completed and its
// writes are visible, so everything that reads the predecessor's output must
// come after it. pdl_launch_dependents() lets the next such kernel start; it
// never weakens the next kernel's pdl_wait().
__device__ __forceinline__ void pdl_wait() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.wait;" ::: "memory");
#endif
}
__device__ __forceinline__ void pdl_launch_dependents() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.launch_dependents;" :::);
#endif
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

// ---- float64 sums in the reference's order ------------------------------------------
// Every sum in selection adds its terms one by one, first to last, without FMA
// contraction (python/sparse_wam_rt/reference.py, _ordered_sum): equal inputs
// give bit-equal sums, so exact ties stay exact, and the CPU kernel and the
// reference round the same way. (Unrolling keeps that order; it lets the
// terms' loads issue ahead of the dependent adds.)
template <class Get>
__device__ __forceinline__ double ordered_sum(int size, Get get) {
  double acc = 0.0;
#pragma unroll 8
  for (int i = 0; i < size; ++i) acc = __dadd_rn(acc, get(i));
  return acc;
}

}  // namespace cuda
}  // namespace sparse_wam_rt
