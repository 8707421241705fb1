// pack_tokens and scatter_merge on the GPU, framework-free.
//
// Rows of `row_units` units of type U (uint4 = 16 bytes on the fast path; a
// smaller unit when the row length, the strides or the pointers are not
// 16-byte multiples). Strides are in units; the row itself is contiguous.
//
//   pack:  x (B, N, row) strided, index (B, M) int32/int64 contiguous
//          -> out (B, M, row) contiguous; out[b,m] = x[b, index[b,m]]
//          (an index outside [0, N) writes a zero row and reads nothing)
//   merge: packed (B, M, row), cached (B, N, row) strided, index (B, M)
//          -> out (B, N, row) contiguous; out[b,n] = packed[b,m] if index[b,m] == n
//          (the largest such m if an index repeats), else cached[b,n].
//
// The merge is one pass: each output row is read once, from packed or from
// cached, and written once (2N rows of traffic). Copy-then-scatter would move
// 2N + 2M rows and need a second launch. Each block owns RB consecutive output
// rows of one sample, builds its slice of the inverse map (n -> m) in shared
// memory from the index row (M small integers, read from L2), then copies.
#pragma once

#include "common.cuh"

namespace sparse_wam_rt {
namespace cuda {

constexpr int kCopyUnroll = 4;

// Copies one row of n units with a warp: kCopyUnroll loads in flight per lane.
template <typename U>
__device__ __forceinline__ void warp_copy_row(U* __restrict__ dst, const U* __restrict__ src, int n,
                                              int lane) {
  int i = lane;
  for (; i + 32 * (kCopyUnroll - 1) < n; i += 32 * kCopyUnroll) {
    U v[kCopyUnroll];
#pragma unroll
    for (int u = 0; u < kCopyUnroll; ++u) v[u] = __ldg(src + i + 32 * u);
#pragma unroll
    for (int u = 0; u < kCopyUnroll; ++u) dst[i + 32 * u] = v[u];
  }
  for (; i < n; i += 32) dst[i] = __ldg(src + i);
}

template <typename U>
__device__ __forceinline__ void warp_zero_row(U* __restrict__ dst, int n, int lane) {
  U z;
  memset(&z, 0, sizeof(U));
  for (int i = lane; i < n; i += 32) dst[i] = z;
}

// Grid: ceil(B*M / rows_per_block); one warp per output row.
template <typename U, typename I>
__global__ void __launch_bounds__(256) pack_kernel(const U* __restrict__ x, long long x_sb,
                                                   long long x_sn, const I* __restrict__ index,
                                                   U* __restrict__ out, int B, int N, int M,
                                                   int row_units) {
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  const long long r = (long long)blockIdx.x * (blockDim.x >> 5) + warp;
  if (r >= (long long)B * M) return;
  const long long b = r / M;
  const long long src_row = static_cast<long long>(index[r]);
  U* dst = out + r * row_units;
  if (src_row < 0 || src_row >= N) {
    warp_zero_row(dst, row_units, lane);
    return;
  }
  warp_copy_row(dst, x + b * x_sb + src_row * x_sn, row_units, lane);
}

// Grid: (ceil(N / RB), B). Dynamic shared memory: RB ints.
template <typename U, typename I>
__global__ void __launch_bounds__(256) merge_kernel(const U* __restrict__ packed, long long p_sb,
                                                    long long p_sm, const U* __restrict__ cached,
                                                    long long c_sb, long long c_sn,
                                                    const I* __restrict__ index,
                                                    U* __restrict__ out, int N, int M,
                                                    int row_units, int RB) {
  extern __shared__ int inv[];
  const int b = blockIdx.y;
  const int n0 = blockIdx.x * RB;
  for (int i = threadIdx.x; i < RB; i += blockDim.x) inv[i] = -1;
  __syncthreads();
  const I* idx = index + (long long)b * M;
  for (int m = threadIdx.x; m < M; m += blockDim.x) {
    const long long n = static_cast<long long>(idx[m]);
    if (n >= n0 && n < n0 + RB && n < N) atomicMax(&inv[n - n0], m);
  }
  __syncthreads();
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, nwarps = blockDim.x >> 5;
  for (int i = warp; i < RB; i += nwarps) {
    const long long n = n0 + i;
    if (n >= N) break;
    const int m = inv[i];
    const U* src = m >= 0 ? packed + b * p_sb + (long long)m * p_sm : cached + b * c_sb + n * c_sn;
    warp_copy_row(out + ((long long)b * N + n) * row_units, src, row_units, lane);
  }
}

}  // namespace cuda
}  // namespace sparse_wam_rt
