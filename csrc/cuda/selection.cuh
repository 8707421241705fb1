// layer_quality and select_tokens on the GPU (ALGORITHM.md sections 2-3),
// framework-free.
//
// scores (B, L, F, Ns), float32 / fp16 / bf16, contiguous. All selection
// arithmetic is float64 and follows python/sparse_wam_rt/reference.py term by
// term (same sanitising, same formulas; the sums over layers and frames in the
// reference's fixed sequential order, the population std in two passes, no FMA
// contraction; inside a quality row, lane-strided partials and a fixed xor
// tree, so Q agrees to a few ulp), so the indices agree with the reference
// except on near-ties, and exact ties stay exact. No host
// synchronisation, no dynamic shapes; every ranking is exact and deterministic:
// "larger key first, equal keys to the smaller index" becomes an order on
// (order_key(x), index) pairs, and the k best of a set are found by a
// warp-wide radix select (8 bits a pass) of the threshold on the 64-bit keys plus,
// where only some keys equal to it are taken, an index-ordered scan of those
// (warp_top_k).
//
// Three launches for select_tokens (two for layer_quality). Each kernel is
// written to run as a programmatic dependent launch (PDL) of the one before:
// it lets the next one start early, and does what it can (staging its inputs)
// before it waits for its predecessor's results (griddepcontrol.wait), so
// launch latency and prologues can overlap the previous kernel's tail. Which
// edges actually overlap is the launcher's choice (selection.cu: measured, only
// values -> rank pays off; pdl_wait returns at once after a plain launch).
// At these sizes the stages
// are latency-bound, not bandwidth- or compute-bound (Nsight Compute on an
// H100, bench/results/cuda_kernels_notes.md): what sets the time is the length
// of each thread's chain of dependent loads, barriers and float64 operations,
// so the work is spread over many small blocks where it is independent and
// kept in one warp, without block barriers, where it is a sequence.
//   1. frame_stats_kernel grid (B*L, F) mass and entropy of each frame of
//                                         each (sample, layer), float64
//   2. values_kernel   grid (tiles, F, B) Q of every layer from the frame stats
//                                         (layer_quality_of), then V (core
//                                         layers) as an order key and V_all (all
//                                         layers) per (f, j)
//   3. rank_kernel     grid B            candidate pool (top Ns-Ks of max_f V),
//                                         each frame's Kc core tokens in it (one
//                                         warp per frame), the anchors (top Ks of
//                                         mu / (1 + lambda CV) outside every core
//                                         set), then each frame's kept positions,
//                                         ascending, into the output
// layer_quality runs frame_stats_kernel, then quality_kernel (R, E, Q per
// (sample, layer) from the frame stats).
#pragma once

#include "common.cuh"

namespace sparse_wam_rt {
namespace cuda {

template <typename T>
__device__ __forceinline__ double load_sanitised(const T* p) {
  return sanitised_score(static_cast<double>(to_float(*p)));
}

// ---- 1. layer quality ---------------------------------------------------------------
// 1a. frame_stats_kernel: grid (B*L, F), one block of W warps per (sample,
// layer, frame), W = frame_stats_warps(F). It writes the frame's attention
// mass and its entropy term sum_j Sbar log Sbar (float64). Lane-strided
// partials over the frame's positions (warp u, lane x takes j = 32 u + x, then
// every 32 W), a fixed xor tree, then the W warps in order: deterministic.
// Many small blocks rather than one wide block per layer: the pass is a chain
// of float64 divide and log per position, and spread over every SM the chains
// run side by side (one 1024-thread block per layer used 56 of the H100's 132
// SMs at Edge and was close to issue-bound there).
constexpr int kFrameStatsMaxThreads = 1024;

// Warps per frame block: at least 4; 32 / F for F < 8 (up to 1024 threads),
// which is the partition of a 1024-thread block split evenly among F frames.
__host__ __device__ inline int frame_stats_warps(int F) { return F >= 8 ? 4 : 32 / F; }

struct FrameStats {
  double mass;     // sum_j S[f, j]
  double entropy;  // sum_j Sbar log Sbar, Sbar = S / mass (0 where mass == 0)
};

template <typename T>
__global__ void __launch_bounds__(kFrameStatsMaxThreads) frame_stats_kernel(const T* __restrict__ scores,
                                                                          int Ns, FrameStats* stats) {
  __shared__ double warp_part[32];
  pdl_launch_dependents();  // the next kernel waits for this grid's completion anyway
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, W = blockDim.x >> 5;
  const long long frame = (long long)blockIdx.x * gridDim.y + blockIdx.y;  // (b*L + l)*F + f
  const T* row = scores + frame * Ns;
  // The sum of one value per lane over the block's warps (xor tree, then warps in order).
  auto block_sum = [&](double x) {
    x = warp_sum(x);
    if (lane == 0) warp_part[warp] = x;
    __syncthreads();
    double t = 0.0;
    for (int v = 0; v < W; ++v) t = __dadd_rn(t, warp_part[v]);
    __syncthreads();  // warp_part is rewritten by the next call
    return t;
  };
  double m = 0.0;
#pragma unroll 4
  for (int j = warp * 32 + lane; j < Ns; j += W * 32) m = __dadd_rn(m, load_sanitised(row + j));
  const double mass = block_sum(m);
  double e = 0.0;
  if (mass > 0.0) {
    for (int j = warp * 32 + lane; j < Ns; j += W * 32) {
      const double sb = __ddiv_rn(load_sanitised(row + j), mass);
      if (sb > 0.0) e = __dadd_rn(e, __dmul_rn(sb, log(sb)));
    }
  }
  const double entropy = block_sum(e);
  if (threadIdx.x == 0) stats[frame] = FrameStats{mass, entropy};
}

// 1b. R, E and Q of one (sample, layer) from its F frame stats, the frames
// summed in order (reference: R = total mass / F, E = -entropy / (F log Ns),
// Q = R (1 - E)).
struct LayerQuality {
  double r, e, q;
};

__device__ __forceinline__ LayerQuality layer_quality_of(const FrameStats* frames, int F, int Ns) {
  double total = 0.0, ent = 0.0;
  for (int f = 0; f < F; ++f) {
    total = __dadd_rn(total, frames[f].mass);
    ent = __dadd_rn(ent, frames[f].entropy);
  }
  const double norm = Ns > 1 ? __dmul_rn(static_cast<double>(F), log(static_cast<double>(Ns))) : 1.0;
  LayerQuality out;
  out.r = __ddiv_rn(total, static_cast<double>(F));
  out.e = __ddiv_rn(-ent, norm);
  out.q = __dmul_rn(out.r, __dsub_rn(1.0, out.e));
  return out;
}

// 1c. quality_kernel (the layer_quality op): one thread per (sample, layer),
// a programmatic dependent of frame_stats_kernel.
constexpr int kQualityThreads = 128;

__global__ void __launch_bounds__(kQualityThreads) quality_kernel(const FrameStats* __restrict__ stats,
                                                                  int BL, int F, int Ns, float* R,
                                                                  float* E, float* Q) {
  pdl_wait();  // stats come from frame_stats_kernel
  const int bl = blockIdx.x * blockDim.x + threadIdx.x;
  if (bl >= BL) return;
  const LayerQuality lq = layer_quality_of(stats + (long long)bl * F, F, Ns);
  R[bl] = static_cast<float>(lq.r);
  E[bl] = static_cast<float>(lq.e);
  Q[bl] = static_cast<float>(lq.q);
}

// The Q-weighted mean of one position's scores over a set of layers,
// sum_r Q s / sum_r Q, or their plain mean where the Qs sum to 0 (the
// reference's two cases); layer_of(r) is the set's r-th layer. Each sum adds
// its terms in r order, as the reference does. The weight total runs beside
// the weighted sum in one loop, in every thread: a block-wide total would
// cost a serial pass by one thread and a barrier before anyone could divide.
template <class LayerOf, class Score>
__device__ __forceinline__ double q_weighted_mean(int n, const double* Qs, LayerOf layer_of, Score at) {
  double total = 0.0, weighted = 0.0;
#pragma unroll 4
  for (int r = 0; r < n; ++r) {
    const int l = layer_of(r);
    const double q = Qs[l];
    total = __dadd_rn(total, q);
    weighted = __dadd_rn(weighted, __dmul_rn(q, at(l)));
  }
  if (total != 0.0) return __ddiv_rn(weighted, total);
  return __ddiv_rn(ordered_sum(n, [&](int r) { return at(layer_of(r)); }), static_cast<double>(n));
}

// ---- 2. V and V_all per position ------------------------------------------------------
// Block (tile of TJ positions, frame f, sample b), TJ = blockDim.x threads, one
// position each: many small blocks, because the stage is latency-bound (each
// position's L scores are one column, read once). Dynamic shared memory, in
// this order (values_smem_bytes): double Qs[L]; float tile[L][TJ]; int order[L].
// Each thread first stages its own column of the scores (all layers) with
// independent loads, before waiting for frame_stats_kernel (PDL: the staging
// overlaps it); the ordered sums over layers then read shared memory. The tile
// holds the scores converted to float, which is exact for fp32/fp16/bf16
// inputs; sanitising happens on use, as in load_sanitised.
constexpr int kValuesThreads = 64;

inline size_t values_smem_bytes(int L, int TJ) {
  return sizeof(double) * L + sizeof(float) * static_cast<size_t>(L) * TJ + sizeof(int) * L;
}

template <typename T>
__global__ void __launch_bounds__(kValuesThreads) values_kernel(const T* __restrict__ scores,
                                                     const FrameStats* __restrict__ stats, int L, int F,
                                                     int Ns, int k_layers,
                                                     unsigned long long* vkey, double* vall) {
  extern __shared__ unsigned long long smem_u64[];
  const int TJ = blockDim.x, t = threadIdx.x;
  double* Qs = reinterpret_cast<double*>(smem_u64);
  float* tile = reinterpret_cast<float*>(Qs + L);  // layer l of this thread at tile[l * TJ + t]
  int* order = reinterpret_cast<int*>(tile + static_cast<size_t>(L) * TJ);

  const int f = blockIdx.y, b = blockIdx.z;
  const int j = blockIdx.x * TJ + t;
  const bool valid = j < Ns;
  const long long layer_stride = (long long)F * Ns;
  if (valid) {
    const T* col = scores + (long long)b * L * layer_stride + (long long)f * Ns + j;
#pragma unroll 8
    for (int l = 0; l < L; ++l) tile[l * TJ + t] = to_float(col[l * layer_stride]);
  }
  pdl_launch_dependents();
  pdl_wait();  // the frame stats come from frame_stats_kernel
  for (int l = t; l < L; l += TJ) Qs[l] = layer_quality_of(stats + ((long long)b * L + l) * F, F, Ns).q;
  __syncthreads();
  // Rank of each layer by Q (ties to the lower layer): order[rank] = layer.
  for (int l = t; l < L; l += TJ) {
    int rank = 0;
    for (int m = 0; m < L; ++m) rank += ranks_before(Qs[m], m, Qs[l], l) ? 1 : 0;
    order[rank] = l;
  }
  __syncthreads();
  if (!valid) return;

  auto at = [&](int l) { return sanitised_score(static_cast<double>(tile[l * TJ + t])); };
  // reference: (q_sel[:, None, None] * s_sel).sum(0) / q_sel.sum(), or s_sel.mean(0)
  const double v = q_weighted_mean(k_layers, Qs, [&](int r) { return order[r]; }, at);
  const double va = q_weighted_mean(L, Qs, [](int l) { return l; }, at);
  const long long idx = ((long long)b * F + f) * Ns + j;
  vkey[idx] = order_key(v);
  vall[idx] = va;
}

// ---- warp-wide exact top-k ----------------------------------------------------------------
// Among the candidates i in [0, n), marks the k best by (key(i) descending, i
// ascending): store(i, selected) is called once for every i in [0, n), by
// some lane. One whole warp calls it with the same arguments; no block barrier
// inside, so the warps of a block can each run their own.
//
// The k-th best key is found digit by digit from the highest bit in which
// the candidates differ: `mask` covers the bits decided so far and `prefix`
// holds them; `match` candidates agree with the prefix on the mask and `need`
// of them are still to be taken (those above the prefix are all taken). Each
// pass decides the next 8 bits: a histogram of the matching candidates' digits
// in `hist` (256 counters of shared memory, this warp's own, zero on entry and
// left zero), then a scan of it from the largest digit. It stops as soon as
// every matching candidate is needed (typically after two passes: then every
// candidate at or above the prefix is taken, and each store depends only on
// its own key), or, all 64 bits decided, takes the first `need` equal keys by
// index with a ballot scan (the same set a one-bit-per-step select finds). It
// replaced such a select, whose 10-11 steps a ranking at Edge were each a warp
// reduction's round trip of latency: rank_kernel 11.6 -> 9.4 us there, and
// skipping the ballot scan where no tie is split, 9.4 -> 8.4 us
// (bench/results/cuda_kernels_notes.md).
//
// Every pass rereads all n keys, so where they are read from sets the time:
// lane-owned registers (KeysInRegisters, position lane + 32 r in slot r, for
// n <= 32 R) make a pass a few ALU operations and one increment per key;
// KeysInMemory rereads them through cand/key (shared or global memory) for
// larger n. Both present the same two walks to warp_select:
//   for_each(fn):        fn(key) for each of this lane's candidates;
//   for_each_chunk(fn):  fn(i, is_candidate, key) for i = base + lane, base =
//                        0, 32, ... < n in order, on every lane (ballots inside).
template <int R>
struct KeysInRegisters {
  int n;
  unsigned cand = 0u;  // bit r: position lane + 32 r is a candidate
  unsigned long long key[R];

  template <class Cand, class Key>
  __device__ __forceinline__ KeysInRegisters(int n_, Cand is_cand, Key key_of) : n(n_) {
    static_assert(R >= 1 && R <= 32, "one candidate bit per slot");
    const int lane = threadIdx.x & 31;
    // Every key is loaded whether or not it is a candidate: the loads then
    // issue back to back instead of each waiting for its candidate flag.
#pragma unroll
    for (int r = 0; r < R; ++r) {
      const int i = lane + 32 * r;
      key[r] = i < n ? key_of(i) : 0ull;
      cand |= (i < n && is_cand(i) ? 1u : 0u) << r;
    }
  }
  template <class Fn>
  __device__ __forceinline__ void for_each(Fn fn) const {
#pragma unroll
    for (int r = 0; r < R; ++r)
      if ((cand >> r) & 1u) fn(key[r]);
  }
  template <class Fn>
  __device__ __forceinline__ void for_each_chunk(Fn fn) const {
    const int lane = threadIdx.x & 31;
#pragma unroll
    for (int r = 0; r < R; ++r) {
      if (32 * r >= n) break;  // warp-uniform
      fn(lane + 32 * r, ((cand >> r) & 1u) != 0u, key[r]);
    }
  }
};

template <class Cand, class Key>
struct KeysInMemory {
  int n;
  Cand is_cand;
  Key key_of;

  template <class Fn>
  __device__ __forceinline__ void for_each(Fn fn) const {
#pragma unroll 4
    for (int i = (threadIdx.x & 31); i < n; i += 32)
      if (is_cand(i)) fn(key_of(i));
  }
  template <class Fn>
  __device__ __forceinline__ void for_each_chunk(Fn fn) const {
    for (int base = 0; base < n; base += 32) {
      const int i = base + (threadIdx.x & 31);
      const bool c = i < n && is_cand(i);
      fn(i, c, c ? key_of(i) : 0ull);
    }
  }
};

// Bits of the threshold decided per histogram pass of warp_select.
constexpr int kSelectDigitBits = 8;
constexpr int kSelectBins = 1 << kSelectDigitBits;
static_assert(kSelectBins == 32 * 8, "each lane scans 8 bins, two 16-byte loads");

template <class Keys, class Store>
__device__ __forceinline__ void warp_select(const Keys& keys, int k, unsigned* hist, Store store) {
  const int lane = threadIdx.x & 31, n = keys.n;
  unsigned long long all_and = ~0ull, any_or = 0ull;
  unsigned int count = 0u;
  keys.for_each([&](unsigned long long u) {
    all_and &= u;
    any_or |= u;
    ++count;
  });
#pragma unroll
  for (int off = 16; off > 0; off >>= 1) {
    all_and &= __shfl_xor_sync(kFullMask, all_and, off);
    any_or |= __shfl_xor_sync(kFullMask, any_or, off);
  }
  const int cnt = static_cast<int>(__reduce_add_sync(kFullMask, count));
  unsigned long long mask = 0ull, prefix = 0ull;
  int need;
  // Whether the ballot scan must pick among keys equal to the prefix: where only
  // some are taken, and for k <= 0, whose empty mask and prefix match every key.
  bool ties_by_index = true;
  if (k <= 0) {
    need = 0;  // nothing matches "above", and no equal key is needed
  } else if (k >= cnt) {
    need = cnt;  // an empty mask: every candidate is equal, and all are needed
    ties_by_index = false;
  } else {
    const int hb = all_and == any_or ? -1 : 63 - __clzll(static_cast<long long>(all_and ^ any_or));
    mask = hb < 0 ? ~0ull : ~((2ull << hb) - 1ull);  // the bits every candidate shares
    prefix = all_and & mask;
    need = k;
    int match = cnt;
    // One pass decides the next (up to) 8 bits, from hb down: a histogram of
    // the matching candidates' digits (shared-memory increments), a scan from
    // the largest digit to the one where the count reaches `need`. The
    // candidates above that digit are all taken; those on it still match.
    for (int bit = hb; bit >= 0 && match != need;) {
      const int lo = bit >= kSelectDigitBits - 1 ? bit - (kSelectDigitBits - 1) : 0;
      const unsigned dmask = (2u << (bit - lo)) - 1u;
      keys.for_each([&](unsigned long long u) {
        if ((u & mask) == prefix) atomicAdd(hist + (static_cast<unsigned>(u >> lo) & dmask), 1u);
      });
      __syncwarp();
      // Lane x holds digits 255 - 8x down to 248 - 8x (c[0] the largest), and
      // sets them back to zero for the next pass.
      uint4* mine = reinterpret_cast<uint4*>(hist + (kSelectBins - 8) - 8 * lane);
      const uint4 lo4 = mine[0], hi4 = mine[1];
      mine[0] = make_uint4(0u, 0u, 0u, 0u);
      mine[1] = make_uint4(0u, 0u, 0u, 0u);
      const unsigned c[8] = {hi4.w, hi4.z, hi4.y, hi4.x, lo4.w, lo4.z, lo4.y, lo4.x};
      unsigned own = 0u;
#pragma unroll
      for (int t = 0; t < 8; ++t) own += c[t];
      unsigned incl = own;  // inclusive scan over the lanes (larger digits first)
#pragma unroll
      for (int off = 1; off < 32; off <<= 1) {
        const unsigned v = __shfl_up_sync(kFullMask, incl, off);
        if (lane >= off) incl += v;
      }
      const unsigned before = incl - own, un = static_cast<unsigned>(need);
      // The one lane whose digits take the count to `need` finds the digit.
      const unsigned crossing = __ballot_sync(kFullMask, before < un && un <= incl);
      const int src = __ffs(crossing) - 1;
      unsigned above = 0u, digit = 0u, on_digit = 0u, acc = before;
#pragma unroll
      for (int t = 0; t < 8; ++t) {  // the digit on which the running count reaches `need`
        if (acc < un && un <= acc + c[t]) {
          above = acc;
          digit = static_cast<unsigned>(kSelectBins - 1 - 8 * lane - t);
          on_digit = c[t];
        }
        acc += c[t];
      }
      above = __shfl_sync(kFullMask, above, src);
      digit = __shfl_sync(kFullMask, digit, src);
      on_digit = __shfl_sync(kFullMask, on_digit, src);
      __syncwarp();  // every lane has cleared its bins before the next pass adds
      need -= static_cast<int>(above);
      match = static_cast<int>(on_digit);
      prefix |= static_cast<unsigned long long>(digit) << lo;
      mask |= static_cast<unsigned long long>(dmask) << lo;
      bit = lo - 1;
    }
    ties_by_index = match != need;
  }
  if (!ties_by_index) {
    // Every candidate at or above the prefix is taken (the usual end: the
    // passes stop once the matching candidates are exactly the ones needed),
    // so no rank among equal keys is needed, and the stores depend on no
    // ballot chain.
    keys.for_each_chunk([&](int i, bool c, unsigned long long key) {
      if (i < n) store(i, c && (key & mask) >= prefix);
    });
    return;
  }
  // Selected: the candidates above the prefix, and the first `need` equal to it.
  int run = 0;
  keys.for_each_chunk([&](int i, bool c, unsigned long long key) {
    const unsigned long long u = key & mask;
    const bool eq = c && u == prefix;
    const unsigned int bal = __ballot_sync(kFullMask, eq);
    const int rank = run + __popc(bal & ((1u << lane) - 1u));
    if (i < n) store(i, c && (u > prefix || (eq && rank < need)));
    run += __popc(bal);
  });
}

// The k best of the candidates in [0, n) (see warp_select), keys held in R
// registers per lane when R > 0 (n <= 32 R), else reread from memory; hist:
// the calling warp's 256 zeroed counters (warp_select).
template <int R, class Cand, class Key, class Store>
__device__ __forceinline__ void warp_top_k(int n, int k, unsigned* hist, Cand cand, Key key, Store store) {
  if constexpr (R > 0)
    warp_select(KeysInRegisters<R>(n, cand, key), k, hist, store);
  else
    warp_select(KeysInMemory<Cand, Key>{n, cand, key}, k, hist, store);
}

// ---- 3. pool, core tokens, anchors and the output rows -------------------------------------
// Block b, kRankThreads threads:
//   max_f V keys of every position (and the sample's V keys staged);
//   warp 0: the candidate pool (top Ns-Ks of max_f V), while the other warps
//     compute each position's anchor key mu / (1 + lambda CV) from V_all;
//   warp f (one per frame, in parallel): frame f's Kc core tokens in the pool;
//   warp 0: the anchors (top Ks of the anchor key outside every core set);
//   warp f: frame f's kept positions, ascending, into the output.
// Dynamic shared memory starts with every warp's select histogram
// (kRankHistBytes); the per-sample arrays follow where they fit (bits of
// `staged`, in the order below, rank_smem_bytes), else live in the global
// workspace (RankWorkspace, one row per sample): every ranking pass rereads
// them, and from shared memory a reread is not an L2 round trip.
constexpr int kRankThreads = 512;
static_assert(kRankThreads >= 64 && kRankThreads % 32 == 0, "warp 0 ranks while the others work");

enum : unsigned {
  kStageKeys = 1u,      // V keys of every frame, F * Ns * 8 bytes (else read from vkey)
  kStageMaxKey = 2u,    // max_f V keys, Ns * 8 bytes
  kStageStabKey = 4u,   // anchor keys, Ns * 8 bytes
  kStageCore = 8u,      // core flags of every frame, F * Ns bytes
  kStageFlags = 16u,    // pool, free-position and anchor flags, 3 * Ns bytes
  kStageAll = 31u,
};

// warp_select's counters, one set per warp of the kRankThreads-thread block
// (16-byte aligned at the start).
constexpr size_t kRankHistBytes = sizeof(unsigned) * kSelectBins * (kRankThreads / 32);

__host__ __device__ inline size_t rank_smem_bytes(int F, int Ns, unsigned staged) {
  const size_t fns = static_cast<size_t>(F) * Ns, ns = static_cast<size_t>(Ns);
  return kRankHistBytes + ((staged & kStageKeys) ? 8 * fns : 0) + ((staged & kStageMaxKey) ? 8 * ns : 0) +
         ((staged & kStageStabKey) ? 8 * ns : 0) + ((staged & kStageCore) ? fns : 0) +
         ((staged & kStageFlags) ? 3 * ns : 0);
}

// Global homes of the arrays that are not staged (B rows each).
struct RankWorkspace {
  unsigned long long* maxkey;   // (B, Ns)
  unsigned long long* stabkey;  // (B, Ns)
  uint8_t* core;                // (B, F, Ns)
  uint8_t* flags;               // (B, 3, Ns)
};

// Keys per lane of the rankings (KeysInRegisters<R>): the smallest of 4, 12
// and 16 slots that holds Ns (a ranking step costs a few instructions per
// slot, used or not); past 512 positions they are reread from memory (R = 0).
constexpr int rank_registers_for(int Ns) { return Ns <= 128 ? 4 : Ns <= 384 ? 12 : Ns <= 512 ? 16 : 0; }

// R: keys per lane (rank_registers_for(Ns), or 0). kAllStaged: every array
// is in shared memory (staged == kStageAll), known at compile time, so that
// their accesses compile to shared-memory instructions rather than generic
// ones. One block per SM is all it needs (minBlocks 1): without it ptxas
// capped some instances at 64 registers and spilled the keys.
template <int R, bool kAllStaged>
__global__ void __launch_bounds__(kRankThreads, 1) rank_kernel(const unsigned long long* __restrict__ vkey,
                                                            const double* __restrict__ vall, int F,
                                                            int Ns, int core, int anchors, int kept,
                                                            double lam, unsigned staged_arg,
                                                            RankWorkspace ws, long long* out) {
  extern __shared__ __align__(16) unsigned long long rank_smem[];
  const unsigned staged = kAllStaged ? static_cast<unsigned>(kStageAll) : staged_arg;
  const int b = blockIdx.x, tid = threadIdx.x;
  const int warp = tid >> 5, lane = tid & 31, nwarps = blockDim.x >> 5;
  const long long fns = (long long)F * Ns;
  unsigned* hist_all = reinterpret_cast<unsigned*>(rank_smem);
  unsigned* hist = hist_all + warp * kSelectBins;  // this warp's (warp_select)
  uint8_t* next = reinterpret_cast<uint8_t*>(rank_smem) + kRankHistBytes;
  auto place = [&](unsigned bit, size_t bytes, auto* global) {
    if (!(staged & bit)) return global;
    auto* p = reinterpret_cast<decltype(global)>(next);
    next += bytes;
    return p;
  };
  const unsigned long long* gkeys = vkey + b * fns;
  unsigned long long* staged_keys =
      place(kStageKeys, 8 * static_cast<size_t>(fns), static_cast<unsigned long long*>(nullptr));
  unsigned long long* maxk = place(kStageMaxKey, 8 * static_cast<size_t>(Ns), ws.maxkey + (long long)b * Ns);
  unsigned long long* stab = place(kStageStabKey, 8 * static_cast<size_t>(Ns), ws.stabkey + (long long)b * Ns);
  uint8_t* cf = place(kStageCore, static_cast<size_t>(fns), ws.core + b * fns);
  uint8_t* flags = place(kStageFlags, 3 * static_cast<size_t>(Ns), ws.flags + 3LL * b * Ns);
  uint8_t* in_pool = flags;
  uint8_t* is_free = flags + Ns;
  uint8_t* is_anchor = flags + 2 * Ns;
  const bool keys_staged = kAllStaged || staged_keys != nullptr;
  const unsigned long long* vk = keys_staged ? staged_keys : gkeys;

  for (int i = tid; i < kSelectBins * nwarps; i += blockDim.x) hist_all[i] = 0u;  // before the barrier below
  pdl_launch_dependents();
  pdl_wait();  // vkey / vall come from values_kernel
  // max_f V keys, staging the V keys on the way. A group of frames' loads
  // issue before any of their stores: shared and global pointers may alias as
  // far as the compiler knows, so a store would otherwise hold the next load back.
  constexpr int kFramesPerGroup = 8;
  for (int j = tid; j < Ns; j += blockDim.x) {
    unsigned long long mk = 0ull;
    for (int f0 = 0; f0 < F; f0 += kFramesPerGroup) {
      unsigned long long u[kFramesPerGroup];
#pragma unroll
      for (int t = 0; t < kFramesPerGroup; ++t)
        u[t] = f0 + t < F ? gkeys[(long long)(f0 + t) * Ns + j] : 0ull;
#pragma unroll
      for (int t = 0; t < kFramesPerGroup; ++t) {
        if (keys_staged && f0 + t < F) staged_keys[(long long)(f0 + t) * Ns + j] = u[t];
        mk = max(mk, u[t]);
      }
    }
    maxk[j] = mk;
  }
  __syncthreads();
  if (warp == 0) {
    warp_top_k<R>(
        Ns, Ns - anchors, hist, [](int) { return true; }, [&](int j) { return maxk[j]; },
        [&](int j, bool sel) { in_pool[j] = sel ? 1 : 0; });
  } else {
    // mu = mean over frames; std = population std, two passes (as the reference).
    const double* va = vall + b * fns;
    for (int j = tid - 32; j < Ns; j += blockDim.x - 32) {
      const double mu = __ddiv_rn(ordered_sum(F, [&](int f) { return va[(long long)f * Ns + j]; }),
                                  static_cast<double>(F));
      const double m2 = ordered_sum(F, [&](int f) {
        const double dev = __dsub_rn(va[(long long)f * Ns + j], mu);
        return __dmul_rn(dev, dev);
      });
      const double sd = __dsqrt_rn(__ddiv_rn(m2, static_cast<double>(F)));
      const double cv = mu > 0.0 ? __ddiv_rn(sd, mu) : 0.0;
      stab[j] = order_key(__ddiv_rn(mu, __dadd_rn(1.0, __dmul_rn(lam, cv))));
    }
  }
  __syncthreads();
  for (int f = warp; f < F; f += nwarps) {
    const unsigned long long* row = vk + (long long)f * Ns;
    uint8_t* flag = cf + (long long)f * Ns;
    warp_top_k<R>(
        Ns, core, hist, [&](int j) { return in_pool[j] != 0; }, [&](int j) { return row[j]; },
        [&](int j, bool sel) { flag[j] = sel ? 1 : 0; });
  }
  __syncthreads();
  int has_free = 0;  // whether this thread saw a free position
  for (int j = tid; j < Ns; j += blockDim.x) {
    uint8_t taken = 0;
    for (int f = 0; f < F; ++f) taken |= cf[(long long)f * Ns + j];
    is_free[j] = taken ? 0 : 1;
    has_free |= taken ? 0 : 1;
  }
  // At least Ks positions are free (the cores lie in the pool, which leaves Ks
  // out). Where exactly Ks are, every free position is an anchor and the
  // ranking is skipped: at cosmos3-edge the cores fill the pool. With one
  // position per thread (Ns <= blockDim) the count of threads is the count of
  // free positions; with more, the ranking always runs.
  const int threads_with_free = __syncthreads_count(has_free);
  const bool free_are_anchors = Ns <= static_cast<int>(blockDim.x) && threads_with_free <= anchors;
  if (warp == 0 && !free_are_anchors)
    warp_top_k<R>(
        Ns, anchors, hist, [&](int j) { return is_free[j] != 0; }, [&](int j) { return stab[j]; },
        [&](int j, bool sel) { is_anchor[j] = sel ? 1 : 0; });
  __syncthreads();
  const uint8_t* anchor_flags = free_are_anchors ? is_free : is_anchor;
  // Frame f keeps core(f) | anchors, emitted in ascending order by a ballot scan.
  for (int f = warp; f < F; f += nwarps) {
    const uint8_t* c = cf + (long long)f * Ns;
    long long* row = out + ((long long)b * F + f) * kept;
    int run = 0;
    // One round of the ballot scan: lanes that keep position j write it at
    // their rank among this round's keepers, after the rounds before.
    auto emit_round = [&](bool keep, int j) {
      const unsigned int bal = __ballot_sync(kFullMask, keep);
      const int pos = run + __popc(bal & ((1u << lane) - 1u));
      if (keep && pos < kept) row[pos] = j;
      run += __popc(bal);
    };
    if constexpr (R > 0) {
      // Every flag of this lane first, as independent loads; then the scan,
      // whose stores no longer sit between one round's loads and the next.
      unsigned keep_bits = 0u;
#pragma unroll
      for (int r = 0; r < R; ++r) {
        const int j = lane + 32 * r;
        // | rather than ||: both loads issue, neither waits for the other
        keep_bits |= (j < Ns ? static_cast<unsigned>(c[j] | anchor_flags[j]) != 0u : false) ? 1u << r : 0u;
      }
#pragma unroll
      for (int r = 0; r < R; ++r) {
        if (32 * r >= Ns) break;  // warp-uniform
        emit_round((keep_bits >> r) & 1u, lane + 32 * r);
      }
    } else {
      for (int base = 0; base < Ns; base += 32) {
        const int j = base + lane;
        emit_round(j < Ns && (c[j] || anchor_flags[j]), j);
      }
    }
    // Never leave a slot unwritten (cannot happen: |core(f)| + |anchors| == kept).
    for (int pos = run + lane; pos < kept; pos += 32) row[pos] = -1;
  }
}

}  // namespace cuda
}  // namespace sparse_wam_rt
