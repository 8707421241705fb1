// layer_quality and select_tokens on the GPU (ALGORITHM.md sections 2-3),
// framework-free.
//
// scores (B, L, F, Ns), float32 / fp16 / bf16, contiguous. Selection
// arithmetic is float64, scores are sanitised as in the reference, and no
// float64 expression is contracted into an FMA (explicit __d*_rn intrinsics).
//
// Summation order.
// * Everything after the layer qualities follows python/sparse_wam_rt/
//   reference.py term by term: the sums over layers (rank order for the core
//   layers, index order for all layers), over frames (mean of V_all) and the
//   two-pass population std add their terms one by one, first to last
//   (_ordered_sum), so equal inputs give bit-equal keys and exact ties stay
//   exact. These are the same operations as the CPU kernel.
// * Layer quality: the mass and the entropy of one (layer, frame) row are
//   summed by one warp, lane j % 32 over its positions in ascending order, then
//   a fixed xor tree over the lanes; a layer's R and E then add its frames'
//   row sums sequentially in frame order. The reference adds the row (and, for
//   E, the whole layer) strictly sequentially: a 2720-term float64 chain per
//   layer at the Edge shape, several microseconds of dependent adds. The
//   device log() may also differ from the host's by an ulp. Q therefore
//   matches the reference to a few ulp, not bit for bit. That changes no
//   result away from near-ties, and exact ties stay exact: Q weighs every
//   position of a layer alike, and identical layers get identical Q. The
//   order is fixed, so results are deterministic, and layer_quality and
//   select_tokens compute the same Q bit for bit.
//
// Rankings are exact and deterministic: "larger key first, equal keys to the
// smaller index" becomes an order on (order_key(x), index) pairs. The k best
// of a set are found by a block-wide MSB radix select on the 64-bit keys plus
// an index-ordered scan for the elements equal to the threshold.
//
// layer_quality: one launch, quality_kernel, one block per (sample, layer).
//
// select_tokens: one launch, select_kernel: a thread-block cluster of
// kSelectCluster (8) CTAs per sample, grid (8, B), kSelectThreads per CTA.
// Everything stays in shared memory; the CTAs exchange data through
// distributed shared memory (DSMEM), with four cluster barriers:
//   A  quality rows: row r = (l, f) of the sample belongs to CTA r % 8; one
//      warp per row computes (mass, sum p log p) into that CTA's shared memory.
//   -- barrier 1 (while it is pending, each thread loads the scores of its
//      first stage-B position, up to 32 layers, into registers)
//   A2 every CTA gathers all row sums and computes Q of every layer, the rank
//      order of the layers and the two Q totals itself (the same operations
//      in the same order in every CTA, so every CTA gets the same bits).
//   B  values: CTA c owns positions [c*TJ, (c+1)*TJ), TJ = ceil(Ns/8); one
//      thread per (frame, position) computes V (core layers, rank order) and
//      V_all (all layers, index order); then one thread per position computes
//      max_f V and mu / (1 + lambda CV). Their order keys stay in shared memory.
//   -- barrier 2
//   C  CTA c < F gathers the position keys (max_f V, anchor key) and the V
//      keys of its frames c, c+8, ... from their owners, selects the pool
//      (top Ns-Ks of max_f V, computed by each such CTA alike) and then each
//      own frame's Kc core tokens inside the pool.
//   -- barrier 3
//   D  CTA c < F gathers every frame's core flags (the free positions), then
//      arrives at barrier 4 (its last remote read), selects the Ks anchors
//      among the free positions (every such CTA alike) and writes its own
//      frames' kept positions, ascending, into the output. It waits at
//      barrier 4 before it exits, so no CTA's shared memory goes away while
//      another CTA still reads it.
// No global workspace, no host synchronisation, fixed launch shape: capturable
// in a CUDA graph. Needs compute capability 9.0 (clusters).
#pragma once

#include <cooperative_groups.h>

#include "common.cuh"

namespace sparse_wam_rt {
namespace cuda {

constexpr int kQualityThreads = 512;
constexpr int kSelectThreads = 512;
constexpr int kSelectCluster = 8;
constexpr int kRowChunk = 16;     // positions per lane loaded at once by a quality row
constexpr int kLayerChunk = 16;   // layers per register chunk of stage B (two in flight)

template <typename T>
__device__ __forceinline__ double load_sanitised(const T* p) {
  return sanitised_score(static_cast<double>(to_float(*p)));
}

// sum_{i < n} get(i), added one by one, first to last, from 0.0 (as
// ordered_sum); the terms are fetched K at a time into registers first, so that
// their loads overlap and only the adds form the dependent chain.
template <int K, class Get>
__device__ __forceinline__ double ordered_sum_prefetch(int n, Get get) {
  double acc = 0.0;
#pragma unroll 1
  for (int base = 0; base < n; base += K) {
    double t[K];
#pragma unroll
    for (int i = 0; i < K; ++i) t[i] = base + i < n ? get(base + i) : 0.0;
#pragma unroll
    for (int i = 0; i < K; ++i)
      if (base + i < n) acc = __dadd_rn(acc, t[i]);
  }
  return acc;
}

// ---- layer quality ------------------------------------------------------------------
// (mass, sum_j p_j log p_j) of one frame row of Ns scores, p_j = s_j / mass; the
// whole warp calls it and every lane gets the same result. Lane partials run
// over j = lane, lane + 32, ... in ascending order (out-of-range terms are
// +0.0, which leaves a non-negative partial unchanged), then a fixed xor tree.
template <typename T>
__device__ __forceinline__ double2 quality_row(const T* __restrict__ row, int Ns, int lane) {
  double m = 0.0;
#pragma unroll 1
  for (int base = 0; base < Ns; base += 32 * kRowChunk) {
    float v[kRowChunk];
#pragma unroll
    for (int i = 0; i < kRowChunk; ++i) {
      const int j = base + i * 32 + lane;
      v[i] = j < Ns ? to_float(row[j]) : 0.0f;
    }
#pragma unroll
    for (int i = 0; i < kRowChunk; ++i)
      m = __dadd_rn(m, sanitised_score(static_cast<double>(v[i])));
  }
  m = warp_sum(m);
  double e = 0.0;
  if (m > 0.0) {  // warp-uniform: every lane holds the same m
#pragma unroll 1
    for (int base = 0; base < Ns; base += 32 * kRowChunk) {
      float v[kRowChunk];
#pragma unroll
      for (int i = 0; i < kRowChunk; ++i) {
        const int j = base + i * 32 + lane;
        v[i] = j < Ns ? to_float(row[j]) : 0.0f;
      }
#pragma unroll
      for (int i = 0; i < kRowChunk; ++i) {
        const double p = __ddiv_rn(sanitised_score(static_cast<double>(v[i])), m);
        if (p > 0.0) e = __dadd_rn(e, __dmul_rn(p, log(p)));
      }
    }
    e = warp_sum(e);
  }
  return make_double2(m, e);
}

struct Quality64 {
  double R, E, Q;
};

// R, E, Q of one layer from its frames' mass total and sum of p log p (each
// added over the frames in order by the caller).
__device__ __forceinline__ Quality64 quality_from_sums(int F, int Ns, double total, double plogp) {
  const double norm =
      Ns > 1 ? __dmul_rn(static_cast<double>(F), log(static_cast<double>(Ns))) : 1.0;
  Quality64 q;
  q.R = __ddiv_rn(total, static_cast<double>(F));
  q.E = __ddiv_rn(-plogp, norm);
  q.Q = __dmul_rn(q.R, __dsub_rn(1.0, q.E));
  return q;
}

// layer_quality: one block per (b, l). Warps take frames f0 + warp of each group
// of nwarps frames; thread 0 adds the group's row sums in frame order.
template <typename T>
__global__ void __launch_bounds__(kQualityThreads) quality_kernel(const T* __restrict__ scores,
                                                                  int F, int Ns, float* R,
                                                                  float* E, float* Q) {
  constexpr int kWarps = kQualityThreads / 32;
  __shared__ double2 part[kWarps];
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  const long long bl = blockIdx.x;
  const T* s = scores + bl * F * Ns;
  double total = 0.0, plogp = 0.0;  // thread 0's running sums
  for (int f0 = 0; f0 < F; f0 += kWarps) {
    const int f = f0 + warp;
    if (f < F) {
      const double2 r = quality_row(s + static_cast<long long>(f) * Ns, Ns, lane);
      if (lane == 0) part[warp] = r;
    }
    __syncthreads();
    if (threadIdx.x == 0) {
      const int n = min(kWarps, F - f0);
      for (int w = 0; w < n; ++w) {
        total = __dadd_rn(total, part[w].x);
        plogp = __dadd_rn(plogp, part[w].y);
      }
    }
    __syncthreads();
  }
  if (threadIdx.x == 0) {
    const Quality64 q = quality_from_sums(F, Ns, total, plogp);
    R[bl] = static_cast<float>(q.R);
    E[bl] = static_cast<float>(q.E);
    Q[bl] = static_cast<float>(q.Q);
  }
}

// ---- block-wide exact top-k -------------------------------------------------------------
struct TopKShared {
  unsigned int hist[256];
  unsigned long long part_and[32], part_or[32];
  unsigned int part_cnt[32];
  unsigned int tie_part[32];
  unsigned long long prefix;
  int shift, width, k_rem, mode;
};

enum : int { kSearch = 0, kExact = 1, kTies = 2, kAll = 3, kNone = 4 };

// Among the candidates i in [0, n) (cand(i)), marks the k best by
// (key(i) descending, i ascending): store(i, selected) is called once for every
// i in [0, n), by some thread. All threads of the block must call this with the
// same arguments; blockDim.x must be a multiple of 32. Ends with the block in
// sync only for `s`; the caller syncs before reading what store() wrote.
template <class Cand, class Key, class Store>
__device__ void block_top_k(int n, int k, Cand cand, Key key, Store store, TopKShared& s) {
  const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5, nwarps = blockDim.x >> 5;
  const int bs = blockDim.x;
  // Bits shared by all candidates, and their number.
  unsigned long long a = ~0ull, o = 0ull;
  unsigned int cnt = 0;
  for (int i = tid; i < n; i += bs)
    if (cand(i)) {
      const unsigned long long u = key(i);
      a &= u;
      o |= u;
      ++cnt;
    }
#pragma unroll
  for (int off = 16; off > 0; off >>= 1) {
    a &= __shfl_xor_sync(kFullMask, a, off);
    o |= __shfl_xor_sync(kFullMask, o, off);
  }
  cnt = __reduce_add_sync(kFullMask, cnt);
  if (lane == 0) {
    s.part_and[warp] = a;
    s.part_or[warp] = o;
    s.part_cnt[warp] = cnt;
  }
  __syncthreads();
  if (tid == 0) {
    unsigned long long aa = ~0ull, oo = 0ull;
    unsigned int c = 0;
    for (int w = 0; w < nwarps; ++w) {
      aa &= s.part_and[w];
      oo |= s.part_or[w];
      c += s.part_cnt[w];
    }
    s.k_rem = k;
    if (k <= 0) {
      s.mode = kNone;
    } else if (static_cast<unsigned int>(k) >= c) {
      s.mode = kAll;
    } else if (aa == oo) {  // every candidate has the same key: ties only
      s.mode = kTies;
      s.prefix = aa;
      s.shift = 0;
    } else {
      const int hb = 63 - __clzll(static_cast<long long>(aa ^ oo));  // highest differing bit
      s.prefix = hb >= 63 ? 0ull : (aa & ~((2ull << hb) - 1ull));
      s.shift = max(hb - 7, 0);
      s.width = hb - s.shift + 1;
      s.mode = kSearch;
    }
  }
  __syncthreads();

  // MSB-first radix select: find the bucket holding the k-th best, narrow the
  // prefix, stop when the bucket holds exactly the number still needed (then
  // every candidate with the prefix is in) or when all 64 bits are resolved.
  while (s.mode == kSearch) {
    const int shift = s.shift, width = s.width, hi = shift + width;
    const unsigned long long prefix = s.prefix;
    for (int i = tid; i < 256; i += bs) s.hist[i] = 0u;
    __syncthreads();
    for (int base = 0; base < n; base += bs) {
      const int i = base + tid;
      bool in = i < n && cand(i);
      unsigned int digit = 0u;
      if (in) {
        const unsigned long long u = key(i);
        in = hi >= 64 || (u >> hi) == (prefix >> hi);
        digit = static_cast<unsigned int>(u >> shift) & ((1u << width) - 1u);
      }
      const unsigned int peers = __match_any_sync(kFullMask, in ? digit : 256u + lane);
      if (in && lane == __ffs(peers) - 1) atomicAdd(&s.hist[digit], __popc(peers));
    }
    __syncthreads();
    if (warp == 0) {
      const unsigned int need = static_cast<unsigned int>(s.k_rem);
      __syncwarp();  // every lane has read k_rem before the finder lane rewrites it
      unsigned int h[8], lane_sum = 0u;
#pragma unroll
      for (int q = 0; q < 8; ++q) {
        h[q] = s.hist[lane * 8 + q];
        lane_sum += h[q];
      }
      unsigned int suffix = lane_sum;  // sum over lanes >= lane
#pragma unroll
      for (int off = 1; off < 32; off <<= 1) {
        const unsigned int y = __shfl_down_sync(kFullMask, suffix, off);
        if (lane + off < 32) suffix += y;
      }
      unsigned int above = suffix - lane_sum;  // candidates in higher buckets
#pragma unroll
      for (int q = 7; q >= 0; --q) {
        if (above < need && need <= above + h[q]) {
          const unsigned int rem = need - above;
          s.prefix = prefix | (static_cast<unsigned long long>(lane * 8 + q) << shift);
          s.k_rem = static_cast<int>(rem);
          if (h[q] == rem) {
            s.mode = kExact;
          } else if (shift == 0) {
            s.mode = kTies;
          } else {
            s.width = min(8, shift);
            s.shift = shift - s.width;
          }
        }
        above += h[q];
      }
    }
    __syncthreads();
  }

  const int mode = s.mode, shift = s.shift, k_rem = s.k_rem;
  const unsigned long long tkey = s.prefix >> shift;
  if (mode != kTies) {
    for (int i = tid; i < n; i += bs) {
      bool sel = false;
      if (mode == kAll) sel = cand(i);
      else if (mode == kExact) sel = cand(i) && (key(i) >> shift) >= tkey;
      store(i, sel);
    }
    return;
  }
  // Ties at the threshold: the k_rem smallest indices among keys == threshold.
  int run = 0;
  for (int base = 0; base < n; base += bs) {
    const int i = base + tid;
    bool c = i < n && cand(i);
    const unsigned long long u = c ? key(i) : 0ull;
    const bool eq = c && u == tkey;
    const unsigned int bal = __ballot_sync(kFullMask, eq);
    if (lane == 0) s.tie_part[warp] = __popc(bal);
    __syncthreads();
    int before = run, total = 0;
    for (int w = 0; w < nwarps; ++w) {
      if (w < warp) before += s.tie_part[w];
      total += s.tie_part[w];
    }
    before += __popc(bal & ((1u << lane) - 1u));
    if (i < n) store(i, c && (u > tkey || (eq && before < k_rem)));
    run += total;
    __syncthreads();
  }
}

// Scores of layers [0, 2*kLayerChunk) at one position (`col` = layer 0,
// layers FNs elements apart) into two register chunks; 0 beyond L.
template <typename T>
__device__ __forceinline__ void load_layers(const T* col, long long FNs, int L,
                                            float (&c0)[kLayerChunk], float (&c1)[kLayerChunk]) {
#pragma unroll
  for (int i = 0; i < kLayerChunk; ++i) c0[i] = i < L ? to_float(col[i * FNs]) : 0.0f;
#pragma unroll
  for (int i = 0; i < kLayerChunk; ++i)
    c1[i] = kLayerChunk + i < L ? to_float(col[(kLayerChunk + i) * FNs]) : 0.0f;
}

// acc + w_l * s_l for the layers l = l0 + i < L of one register chunk, in order
// (w_l = Q_l, or 1 for the plain mean: then the term is s_l itself).
__device__ __forceinline__ double add_layer_terms(double acc, const float (&ch)[kLayerChunk],
                                                  int l0, int L, const double* qs, bool plain) {
#pragma unroll
  for (int i = 0; i < kLayerChunk; ++i) {
    if (l0 + i < L) {
      const double s = sanitised_score(static_cast<double>(ch[i]));
      acc = __dadd_rn(acc, plain ? s : __dmul_rn(qs[l0 + i], s));
    }
  }
  return acc;
}

// ---- select_tokens: one cluster per sample ---------------------------------------------------
struct SelectArgs {
  int L, F, Ns;
  int k_layers;  // min(informative_layers, L)
  int core, anchors, kept;
  double lam;
};

// Byte offsets of the dynamic shared memory of select_kernel (host and device
// compute the same layout). TJ = positions owned per CTA.
struct SelectSmem {
  unsigned int rowres, qs, vk, maxk, stab, uni, order, pool, core, isfree, anchor, total;
  int TJ, nslots, nfl;
};

__host__ __device__ inline unsigned int select_align16(unsigned long long x) {
  return static_cast<unsigned int>((x + 15ull) & ~15ull);
}

__host__ __device__ inline SelectSmem select_smem_layout(int L, int F, int Ns) {
  SelectSmem m;
  const unsigned long long C = kSelectCluster;
  m.TJ = static_cast<int>((Ns + C - 1) / C);
  m.nslots = static_cast<int>((static_cast<unsigned long long>(L) * F + C - 1) / C);
  m.nfl = static_cast<int>((F + C - 1) / C);
  const unsigned long long TJ = m.TJ, LF = static_cast<unsigned long long>(L) * F;
  const unsigned long long n = static_cast<unsigned long long>(Ns);
  unsigned long long off = 0;
  auto take = [&](unsigned long long bytes) {
    const unsigned int at = select_align16(off);
    off = at + bytes;
    return at;
  };
  m.rowres = take(16ull * m.nslots);             // double2 [nslots]: own quality rows (remote)
  m.qs = take(8ull * L);                         // double  [L]: Q of every layer
  m.vk = take(8ull * F * TJ);                    // u64 [F][TJ]: V keys of own positions (remote)
  m.maxk = take(8ull * TJ);                      // u64 [TJ]: max_f V keys (remote)
  m.stab = take(8ull * TJ);                      // u64 [TJ]: anchor keys (remote)
  unsigned long long uni = 16ull * LF;           // double2 [L*F]: all rows (stage A2)
  if (8ull * F * TJ > uni) uni = 8ull * F * TJ;  // double [F][TJ]: V_all (stage B)
  if (24ull * n > uni) uni = 24ull * n;          // u64 [3][Ns]: gathered keys (stages C, D)
  m.uni = take(uni);
  m.order = take(4ull * L);                      // int [L]: layers in rank order
  m.pool = take(n);                              // u8 [Ns]: pool membership
  m.core = take(n * m.nfl);                      // u8 [nfl][Ns]: own frames' core flags (remote)
  m.isfree = take(n);                            // u8 [Ns]
  m.anchor = take(n);                            // u8 [Ns]
  m.total = select_align16(off);
  return m;
}

__device__ __forceinline__ void cluster_arrive_release() {
  asm volatile("barrier.cluster.arrive.release;" ::: "memory");
}
__device__ __forceinline__ void cluster_wait_acquire() {
  asm volatile("barrier.cluster.wait.acquire;" ::: "memory");
}

// Grid (kSelectCluster, B), cluster (kSelectCluster, 1, 1), kSelectThreads
// threads, select_smem_layout(L, F, Ns).total bytes of dynamic shared memory.
// Output (B, F, kept) int64, every element written.
template <typename T>
__global__ void __launch_bounds__(kSelectThreads, 1)
    select_kernel(const T* __restrict__ scores, SelectArgs a, long long* __restrict__ out) {
#if defined(__CUDA_ARCH__) && (__CUDA_ARCH__ < 900)
  __trap();  // clusters need sm_90; the launcher refuses older devices
#else
  namespace cg = cooperative_groups;
  constexpr int C = kSelectCluster, NT = kSelectThreads, NW = kSelectThreads / 32;
  extern __shared__ __align__(16) unsigned char smem[];
  __shared__ TopKShared tks;
  cg::cluster_group cluster = cg::this_cluster();

  const int L = a.L, F = a.F, Ns = a.Ns;
  const SelectSmem lay = select_smem_layout(L, F, Ns);
  const int TJ = lay.TJ;
  double2* rowres = reinterpret_cast<double2*>(smem + lay.rowres);
  double* qs = reinterpret_cast<double*>(smem + lay.qs);
  unsigned long long* vk = reinterpret_cast<unsigned long long*>(smem + lay.vk);
  unsigned long long* maxk_own = reinterpret_cast<unsigned long long*>(smem + lay.maxk);
  unsigned long long* stab_own = reinterpret_cast<unsigned long long*>(smem + lay.stab);
  unsigned char* uni = smem + lay.uni;
  int* order = reinterpret_cast<int*>(smem + lay.order);
  uint8_t* pool = smem + lay.pool;
  uint8_t* corefl = smem + lay.core;
  uint8_t* isfree = smem + lay.isfree;
  uint8_t* anchor = smem + lay.anchor;

  const int c = static_cast<int>(cluster.block_rank());
  const int b = blockIdx.y;
  const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;
  const long long FNs = static_cast<long long>(F) * Ns;
  const T* sb = scores + static_cast<long long>(b) * L * FNs;
  const int LF = L * F;

  // ---- A. quality rows r = l*F + f owned by this CTA (r % C == c), one warp each.
  for (int k = warp; c + C * k < LF; k += NW) {
    const int r = c + C * k;
    const double2 q = quality_row(sb + static_cast<long long>(r) * Ns, Ns, lane);
    if (lane == 0) rowres[k] = q;
  }
  cluster_arrive_release();  // barrier 1: rows visible to the cluster

  // Stage B's first position of this thread: its scores of layers < 32, loaded
  // while the barrier is pending (inputs only).
  const int j0 = c * TJ;
  const int nj = max(0, min(Ns - j0, TJ));
  const int nitems = F * nj;
  float pre0[kLayerChunk], pre1[kLayerChunk];
  if (tid < nitems) {
    const int f = tid / nj, j = j0 + (tid - f * nj);
    load_layers(sb + static_cast<long long>(f) * Ns + j, FNs, L, pre0, pre1);
  }
  cluster_wait_acquire();

  // ---- A2. Q of every layer (identical in every CTA), rank order, totals.
  {
    double2* rows_all = reinterpret_cast<double2*>(uni);
    for (int r = tid; r < LF; r += NT) rows_all[r] = cluster.map_shared_rank(rowres, r % C)[r / C];
    __syncthreads();
    for (int l = tid; l < L; l += NT) {
      const double2* rl = rows_all + l * F;
      const double total = ordered_sum_prefetch<8>(F, [&](int f) { return rl[f].x; });
      const double plogp = ordered_sum_prefetch<8>(F, [&](int f) { return rl[f].y; });
      qs[l] = quality_from_sums(F, Ns, total, plogp).Q;
    }
    __syncthreads();
    // Rank of each layer by Q (ties to the lower layer): order[rank] = layer.
    for (int l = tid; l < L; l += NT) {
      const double ql = qs[l];
      int rank = 0;
      for (int m = 0; m < L; ++m) rank += ranks_before(qs[m], m, ql, l) ? 1 : 0;
      order[rank] = l;
    }
    __syncthreads();
  }
  const int kl = a.k_layers;
  // Every thread adds the totals itself (same terms, same order: same bits).
  const double tot_core = ordered_sum_prefetch<8>(kl, [&](int r) { return qs[order[r]]; });
  const double tot_all = ordered_sum_prefetch<8>(L, [&](int l) { return qs[l]; });
  const bool plain_core = tot_core == 0.0, plain_all = tot_all == 0.0;

  // ---- B. V, V_all of the own positions (all frames), then per position keys.
  double* vall = reinterpret_cast<double*>(uni);  // rows_all is dead (synced above)
  for (int it = tid; it < nitems; it += NT) {
    const int f = it / nj, jl = it - f * nj;
    const T* col = sb + static_cast<long long>(f) * Ns + (j0 + jl);
    if (it != tid) load_layers(col, FNs, L, pre0, pre1);
    // V_all: all layers in index order; reference: (q * s).sum(0) / q.sum(), or s.mean(0).
    double va = 0.0;
    va = add_layer_terms(va, pre0, 0, L, qs, plain_all);
    va = add_layer_terms(va, pre1, kLayerChunk, L, qs, plain_all);
#pragma unroll 1
    for (int l0 = 2 * kLayerChunk; l0 < L; l0 += kLayerChunk) {
      float ch[kLayerChunk];
#pragma unroll
      for (int i = 0; i < kLayerChunk; ++i)
        ch[i] = l0 + i < L ? to_float(col[(l0 + i) * FNs]) : 0.0f;
      va = add_layer_terms(va, ch, l0, L, qs, plain_all);
    }
    va = __ddiv_rn(va, plain_all ? static_cast<double>(L) : tot_all);
    // V: the core layers in rank order (these loads hit the lines just read).
    double v = ordered_sum_prefetch<8>(kl, [&](int r) {
      const int l = order[r];
      const double s = load_sanitised(col + l * FNs);
      return plain_core ? s : __dmul_rn(qs[l], s);
    });
    v = __ddiv_rn(v, plain_core ? static_cast<double>(kl) : tot_core);
    vk[f * TJ + jl] = order_key(v);
    vall[f * TJ + jl] = va;
  }
  __syncthreads();
  const double lam = a.lam;
  for (int jl = tid; jl < nj; jl += NT) {
    unsigned long long mk = 0ull;
    for (int f = 0; f < F; ++f) mk = max(mk, vk[f * TJ + jl]);
    // mu = mean over frames; std = population std, two passes (as the reference).
    const double mu = __ddiv_rn(ordered_sum_prefetch<8>(F, [&](int f) { return vall[f * TJ + jl]; }),
                                static_cast<double>(F));
    const double m2 = ordered_sum_prefetch<8>(F, [&](int f) {
      const double dev = __dsub_rn(vall[f * TJ + jl], mu);
      return __dmul_rn(dev, dev);
    });
    const double sd = __dsqrt_rn(__ddiv_rn(m2, static_cast<double>(F)));
    const double cv = mu > 0.0 ? __ddiv_rn(sd, mu) : 0.0;
    const double st = __ddiv_rn(mu, __dadd_rn(1.0, __dmul_rn(lam, cv)));
    maxk_own[jl] = mk;
    stab_own[jl] = order_key(st);
  }
  cluster_arrive_release();  // barrier 2: position keys visible to the cluster
  cluster_wait_acquire();

  // ---- C. pool and core tokens of the own frames f = c, c + C, ...
  const bool has_frames = c < F;  // uniform over the CTA
  unsigned long long* maxk_all = reinterpret_cast<unsigned long long*>(uni);  // vall is dead
  unsigned long long* vrow = maxk_all + Ns;
  unsigned long long* stab_all = vrow + Ns;
  if (has_frames) {
    for (int j = tid; j < Ns; j += NT) {
      const int owner = j / TJ, jl = j - owner * TJ;
      maxk_all[j] = cluster.map_shared_rank(maxk_own, owner)[jl];
      stab_all[j] = cluster.map_shared_rank(stab_own, owner)[jl];
      vrow[j] = cluster.map_shared_rank(vk, owner)[c * TJ + jl];
    }
    __syncthreads();
    block_top_k(
        Ns, Ns - a.anchors, [](int) { return true; }, [&](int j) { return maxk_all[j]; },
        [&](int j, bool sel) { pool[j] = sel ? 1 : 0; }, tks);
    __syncthreads();
    for (int f = c, fl = 0; f < F; f += C, ++fl) {
      if (fl > 0) {  // the previous frame's top-k is done with vrow (synced)
        for (int j = tid; j < Ns; j += NT) {
          const int owner = j / TJ, jl = j - owner * TJ;
          vrow[j] = cluster.map_shared_rank(vk, owner)[f * TJ + jl];
        }
        __syncthreads();
      }
      uint8_t* cf = corefl + static_cast<long long>(fl) * Ns;
      block_top_k(
          Ns, a.core, [&](int j) { return pool[j] != 0; }, [&](int j) { return vrow[j]; },
          [&](int j, bool sel) { cf[j] = sel ? 1 : 0; }, tks);
      __syncthreads();
    }
  }
  cluster_arrive_release();  // barrier 3: core flags visible to the cluster
  cluster_wait_acquire();

  // ---- D. free positions, anchors, output rows of the own frames.
  if (has_frames) {
    for (int j = tid; j < Ns; j += NT) {
      unsigned int taken = 0u;
      for (int f = 0; f < F; ++f)
        taken |= cluster.map_shared_rank(corefl, f % C)[static_cast<long long>(f / C) * Ns + j];
      isfree[j] = taken ? 0 : 1;
    }
  }
  cluster_arrive_release();  // barrier 4: this CTA's last remote read is done
  if (has_frames) {
    __syncthreads();
    block_top_k(
        Ns, a.anchors, [&](int j) { return isfree[j] != 0; }, [&](int j) { return stab_all[j]; },
        [&](int j, bool sel) { anchor[j] = sel ? 1 : 0; }, tks);
    __syncthreads();
    // Frame f keeps core(f) | anchors, emitted in ascending order by a ballot scan.
    const int kept = a.kept;
    for (int fl = warp; c + C * fl < F; fl += NW) {
      const int f = c + C * fl;
      const uint8_t* cf = corefl + static_cast<long long>(fl) * Ns;
      long long* row = out + (static_cast<long long>(b) * F + f) * kept;
      int run = 0;
      for (int base = 0; base < Ns; base += 32) {
        const int j = base + lane;
        const bool keep = j < Ns && (cf[j] || anchor[j]);
        const unsigned int bal = __ballot_sync(kFullMask, keep);
        const int pos = run + __popc(bal & ((1u << lane) - 1u));
        if (keep && pos < kept) row[pos] = j;
        run += __popc(bal);
      }
      // Never leave a slot unwritten (cannot happen: |core(f)| + |anchors| == kept).
      for (int pos = run + lane; pos < kept; pos += 32) row[pos] = -1;
    }
  }
  cluster_wait_acquire();  // no CTA leaves while another may still read its shared memory
#endif
}

}  // namespace cuda
}  // namespace sparse_wam_rt
