// pack_tokens and scatter_merge on the GPU, framework-free.
//
//   pack:  x (B, N, row) strided, index (B, M) int32/int64 contiguous
//          -> out (B, M, row) contiguous; out[b,m] = x[b, index[b,m]]
//          (an index outside [0, N) writes a zero row and reads nothing)
//   merge: packed (B, M, row), cached (B, N, row) strided, index (B, M)
//          -> out (B, N, row) contiguous; out[b,n] = packed[b,m] if index[b,m] == n
//          (the largest such m if an index repeats), else cached[b,n].
//   merge in place: packed (B, M, row) strided, cached (B, N, row) strided,
//          index (B, M) distinct per row: cached[b, index[b,m]] = packed[b,m]
//          (an index outside [0, N) writes nothing; a repeated one leaves its row
//          unspecified: the warps' writes race).
//
// Rows are `row_units` units of type U: uint4 (16 bytes) on the fast path, a
// narrower unit (8, 4 or 2 bytes) when the row length, a stride or a base
// pointer is not a 16-byte multiple (the launcher picks the widest unit that
// divides all of them). Strides are in units; each row is contiguous.
//
// Copy unit of work: a warp copies one *segment* of a row, up to 32*K units:
// lane l moves units l, l+32, ..., l+32*(K-1) of the segment. All K loads of a
// lane are issued into registers before its first store (unrolled, predicated
// on the segment length, one base register + immediate offsets), so each lane
// has K loads in flight and a warp up to K*512 bytes (16-byte units). The
// launcher picks K per call (copy_plan in packing.cu): one segment per row
// whenever the row fits in 16 vectors per lane (K in {2, 4, 8, 12, 16}, the
// smallest that holds it: D = 3072 bf16 is 384 units, K = 12, one round trip
// per row), else segments of K = 8; K = 4 segments when the call has fewer rows
// than 8 per SM, so that more warps and SMs share them; narrow units K = 8.
// The kernels are compiled for 4 resident blocks per SM (<= 64 registers; 3
// for K = 16): the benchmark's pack (3600 rows, 450 blocks) is one wave.
//
// Loads: ld.global.L1::no_allocate.L2::cache_hint with an L2 evict-first
// policy (createpolicy): every source byte is read once, so its L2 line is
// the first candidate for replacement. Without the hint, the lines the copy
// reads evict other lines from L2, often dirty ones (the previous kernel's
// output, or a benchmark's cache flush), and each such eviction is an extra
// DRAM write: a plain-load copy of R bytes into R bytes then moves up to
// R reads + 2R writes. The loads are deliberately not .nc: ptxas may move a
// non-coherent load past a store and, short of registers, interleaves them
// (measured in SASS: 5-6 loads in flight instead of K); a coherent load cannot
// pass an earlier store, so the SASS keeps all K LDG.E.NA.128 ahead of the K
// STG.E.128. Stores: plain write-back (the output is what the next kernel
// reads, so it may stay in L2; st.global.cs would only move the write-back).
//
// pack and merge in place: one warp per (kept row, segment) item; the index
// load is the only dependent access before the data loads. No loops, no
// 64-bit division. The in-place merge moves 2M rows where the merge into a new
// tensor moves 2N.
//
// merge: one pass, each output row is read once, from packed or from cached,
// and written once (2N rows of traffic; copy-then-scatter would move 2N + 2M
// rows and need a second launch). Each block owns RB consecutive output rows of
// one sample. Phase 1 builds its slice of the inverse map (n -> m) in shared
// memory from the index row: each thread issues 8 index loads before their
// compares (one L2 round trip per 2048 indices: one for M = 1800), then a
// shared atomicMax for the few that fall in the block's range (deterministic:
// the largest m wins). Phase 2 copies the block's rows as (row, segment) items,
// one per warp at a time, like pack. The scan is the only serial part: about
// one L2 round trip per block before its first data load.
#pragma once

#include <type_traits>

#include "common.cuh"

namespace sparse_wam_rt {
namespace cuda {

constexpr int kPackThreads = 256;  // both kernels; the launchers rely on it
constexpr int kPackWarps = kPackThreads / 32;
constexpr int kScanUnroll = 8;
// Resident blocks per SM the kernels are compiled for: 4 (<= 64 registers) up to
// K = 12, 3 (<= 85 registers) for K = 16, whose 64 data registers alone would
// not fit in 64.
template <int K>
constexpr int pack_min_blocks() {
  return K <= 12 ? 4 : 3;
}

// ---- loads and stores of one unit at base + OFF bytes ------------------------------
// Loads: read-only, no L1 allocation, L2 evict-first. sm_90's ld has no plain
// .L2::evict_first qualifier for these widths (ptxas accepts it only on 256-bit
// loads), so the policy goes through an L2 cache-policy operand (createpolicy;
// in SASS it is the load's memory descriptor): LDG.E.NA.128.CONSTANT desc[URx].
// Stores: plain write-back st.global (the output is what the next kernel reads).
// Both are asm volatile with an immediate offset: the K loads of a lane stay
// ahead of its K stores in program order (a non-volatile asm load is sunk next
// to its store by the compiler, which serialises the copy), and one base
// register serves all K accesses.
__device__ __forceinline__ uint64_t l2_evict_first_policy() {
  uint64_t p;
  asm volatile("createpolicy.fractional.L2::evict_first.b64 %0, 1.0;" : "=l"(p));
  return p;
}

template <typename U>
struct Unit;
template <>
struct Unit<uint4> {
  template <int OFF>
  static __device__ __forceinline__ uint4 load(const uint4* p, uint64_t pol) {
    uint4 r;
    asm volatile("ld.global.L1::no_allocate.L2::cache_hint.v4.u32 {%0, %1, %2, %3}, [%4+%5], %6;"
                 : "=r"(r.x), "=r"(r.y), "=r"(r.z), "=r"(r.w)
                 : "l"(p), "n"(OFF), "l"(pol));
    return r;
  }
  template <int OFF>
  static __device__ __forceinline__ void store(uint4* p, uint4 v) {
    asm volatile("st.global.v4.u32 [%0+%1], {%2, %3, %4, %5};"
                 :
                 : "l"(p), "n"(OFF), "r"(v.x), "r"(v.y), "r"(v.z), "r"(v.w));
  }
};
template <>
struct Unit<uint2> {
  template <int OFF>
  static __device__ __forceinline__ uint2 load(const uint2* p, uint64_t pol) {
    uint2 r;
    asm volatile("ld.global.L1::no_allocate.L2::cache_hint.v2.u32 {%0, %1}, [%2+%3], %4;"
                 : "=r"(r.x), "=r"(r.y)
                 : "l"(p), "n"(OFF), "l"(pol));
    return r;
  }
  template <int OFF>
  static __device__ __forceinline__ void store(uint2* p, uint2 v) {
    asm volatile("st.global.v2.u32 [%0+%1], {%2, %3};" : : "l"(p), "n"(OFF), "r"(v.x), "r"(v.y));
  }
};
template <>
struct Unit<uint32_t> {
  template <int OFF>
  static __device__ __forceinline__ uint32_t load(const uint32_t* p, uint64_t pol) {
    uint32_t r;
    asm volatile("ld.global.L1::no_allocate.L2::cache_hint.u32 %0, [%1+%2], %3;"
                 : "=r"(r)
                 : "l"(p), "n"(OFF), "l"(pol));
    return r;
  }
  template <int OFF>
  static __device__ __forceinline__ void store(uint32_t* p, uint32_t v) {
    asm volatile("st.global.u32 [%0+%1], %2;" : : "l"(p), "n"(OFF), "r"(v));
  }
};
template <>
struct Unit<uint16_t> {
  template <int OFF>
  static __device__ __forceinline__ uint16_t load(const uint16_t* p, uint64_t pol) {
    uint16_t r;
    asm volatile("ld.global.L1::no_allocate.L2::cache_hint.u16 %0, [%1+%2], %3;"
                 : "=h"(r)
                 : "l"(p), "n"(OFF), "l"(pol));
    return r;
  }
  template <int OFF>
  static __device__ __forceinline__ void store(uint16_t* p, uint16_t v) {
    asm volatile("st.global.u16 [%0+%1], %2;" : : "l"(p), "n"(OFF), "h"(v));
  }
};

// Compile-time loop: f(std::integral_constant<int, k>) for k = 0 .. K-1.
template <int K, int k = 0, typename F>
__device__ __forceinline__ void static_for(F&& f) {
  if constexpr (k < K) {
    f(std::integral_constant<int, k>{});
    static_for<K, k + 1>(f);
  }
}

// Copies units [0, n) of one segment (n <= 32*K) with a warp: all K loads of a
// lane are issued before its first store. A full segment (n == 32*K, the
// common case: the launcher picks K to fit the row) needs no predicates; a
// partial one predicates unit k of lane l on k < ceil((n - l) / 32).
template <typename U, int K>
__device__ __forceinline__ void warp_copy_segment(U* __restrict__ dst, const U* __restrict__ src,
                                                  int n, int lane, uint64_t pol) {
  const U* s = src + lane;
  U* d = dst + lane;
  U v[K];
  constexpr int kStride = 32 * sizeof(U);  // bytes between a lane's units
  const int c = (n - lane + 31) >> 5;  // units of this lane: K on a full segment
  static_for<K>([&](auto kc) {
    constexpr int k = decltype(kc)::value;
    if (k < c) v[k] = Unit<U>::template load<k * kStride>(s, pol);
  });
  static_for<K>([&](auto kc) {
    constexpr int k = decltype(kc)::value;
    if (k < c) Unit<U>::template store<k * kStride>(d, v[k]);
  });
}

template <typename U, int K>
__device__ __forceinline__ void warp_zero_segment(U* __restrict__ dst, int n, int lane) {
  U z;
  memset(&z, 0, sizeof(U));
  U* d = dst + lane;
  const int c = (n - lane + 31) >> 5;
#pragma unroll
  for (int k = 0; k < K; ++k)
    if (k < c) d[32 * k] = z;
}

// Grid: (ceil(M * segs / kPackWarps), By, Bz) with By * Bz >= B, kPackThreads
// threads; warp w of column x copies item w of sample b = z * By + y: kept row
// m = w / segs, segment s = w % segs, a segment being 32*K units (a row's last
// one possibly shorter). The launcher checks M * segs < 2^31.
//
// kScatter = false (pack):  rows[b, m] = x[b, index[b, m]], rows contiguous;
//                           an index outside [0, N) writes a zero row.
// kScatter = true (merge in place): x[b, index[b, m]] = rows[b, m], rows
//                           strided; an index outside [0, N) writes nothing.
// Either way a warp moves one kept row's segment: the only difference is
// which side of the copy the index picks.
template <typename U, int K, typename I, bool kScatter>
__global__ void __launch_bounds__(kPackThreads, pack_min_blocks<K>()) row_copy_kernel(
    std::conditional_t<kScatter, U*, const U*> __restrict__ x, long long x_sb, long long x_sn,
    const I* __restrict__ index, std::conditional_t<kScatter, const U*, U*> __restrict__ rows,
    long long r_sb, long long r_sm, int B, int N, int M, int row_units, int segs) {
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  const int it = blockIdx.x * kPackWarps + warp;
  if (it >= M * segs) return;
  int m = it, s = 0;
  if (segs > 1) {
    m = it / segs;
    s = it - m * segs;
  }
  const int b = blockIdx.z * gridDim.y + blockIdx.y;
  if (b >= B) return;
  const int u0 = s * 32 * K;
  const int n = min(32 * K, row_units - u0);
  const long long x_row = static_cast<long long>(__ldg(index + (long long)b * M + m));
  const bool in_range = x_row >= 0 && x_row < N;
  const long long x_off = b * x_sb + x_row * x_sn + u0, r_off = b * r_sb + m * r_sm + u0;
  if constexpr (kScatter) {
    if (in_range) warp_copy_segment<U, K>(x + x_off, rows + r_off, n, lane, l2_evict_first_policy());
  } else if (in_range) {
    warp_copy_segment<U, K>(rows + r_off, x + x_off, n, lane, l2_evict_first_policy());
  } else {
    warp_zero_segment<U, K>(rows + r_off, n, lane);
  }
}

// Grid: (ceil(N / RB), B), kPackThreads threads. Dynamic shared memory: RB ints.
template <typename U, int K, typename I>
__global__ void __launch_bounds__(kPackThreads, pack_min_blocks<K>()) merge_kernel(
    const U* __restrict__ packed, long long p_sb, long long p_sm, const U* __restrict__ cached,
    long long c_sb, long long c_sn, const I* __restrict__ index, U* __restrict__ out, int N,
    int M, int row_units, int segs, int RB) {
  extern __shared__ int inv[];
  const int b = blockIdx.y;
  const int n0 = blockIdx.x * RB;
  const int rows = min(RB, N - n0);  // >= 1: the grid has ceil(N / RB) columns
  for (int i = threadIdx.x; i < rows; i += kPackThreads) inv[i] = -1;
  __syncthreads();

  // Phase 1: inverse map of this block's rows. Loads first, then compares.
  const I* idx = index + (long long)b * M;
#pragma unroll 1
  for (int m0 = threadIdx.x; m0 < M; m0 += kPackThreads * kScanUnroll) {
    long long v[kScanUnroll];
#pragma unroll
    for (int u = 0; u < kScanUnroll; ++u) {
      const int m = m0 + u * kPackThreads;
      v[u] = m < M ? static_cast<long long>(__ldg(idx + m)) : -1;
    }
#pragma unroll
    for (int u = 0; u < kScanUnroll; ++u) {
      const long long i = v[u] - n0;  // out-of-range indices (< 0 or >= N) never match
      if (i >= 0 && i < rows) atomicMax(&inv[i], m0 + u * kPackThreads);
    }
  }
  __syncthreads();

  // Phase 2: copy, one (row, segment) item per warp at a time.
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  const int items = rows * segs;
  const uint64_t pol = l2_evict_first_policy();
#pragma unroll 1
  for (int it = warp; it < items; it += kPackWarps) {
    int i = it, s = 0;
    if (segs > 1) {
      i = it / segs;
      s = it - i * segs;
    }
    const long long n = n0 + i;
    const int m = inv[i];
    const int u0 = s * 32 * K;
    const U* src = (m >= 0 ? packed + b * p_sb + (long long)m * p_sm : cached + b * c_sb + n * c_sn) + u0;
    warp_copy_segment<U, K>(out + ((long long)b * N + n) * row_units + u0, src,
                            min(32 * K, row_units - u0), lane, pol);
  }
}

}  // namespace cuda
}  // namespace sparse_wam_rt
