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
// block-wide radix select on the 64-bit keys plus an index-ordered scan for the
// elements equal to the threshold.
//
// Four launches for select_tokens (one for layer_quality), chained with
// programmatic dependent launch (PDL): each kernel lets the next one start
// early, and the next one does what it can (staging its inputs) before it
// waits for its predecessor's results (griddepcontrol.wait), so launch latency
// and prologues overlap the previous kernel's tail. Every stage works from
// shared memory: a global-memory read inside a dependent chain (a sum over
// layers, a radix pass) costs an L2 round trip, and at these sizes those round
// trips, not bandwidth or arithmetic, set the time.
//   1. quality_kernel   grid B*L        R, E, Q per (sample, layer): Q as float64
//   2. values_kernel    grid (tiles, B) V (core layers), V_all (all layers) per
//                                       (f, j): order keys of V, of max_f V, and
//                                       of the anchor key mu / (1 + lambda CV)
//   3. core_kernel      grid (F, B)     candidate pool (top Ns-Ks of max_f V) and
//                                       frame f's Kc core tokens inside it
//   4. anchors_kernel   grid B          anchors (top Ks of the anchor key outside
//                                       every core set), then each frame's kept
//                                       positions, ascending, into the output
#pragma once

#include "common.cuh"

namespace sparse_wam_rt {
namespace cuda {

template <typename T>
__device__ __forceinline__ double load_sanitised(const T* p) {
  return sanitised_score(static_cast<double>(to_float(*p)));
}

// ---- 1. layer quality ---------------------------------------------------------------
// One block per (b, l), kQualityThreads threads. The warps form teams of
// W = nwarps / F warps (at least 1); team t takes frames t, t + nteams, ...,
// and inside a frame its warps take 32-position slices in turn. Frame mass and
// entropy go lane-strided, through a fixed xor tree, then over the team's
// warps in order; the frames then in team order: deterministic. F = 8 at 1024
// threads gives each lane about Ns/128 float64 divide+log terms: the pass is
// latency-bound, so the width is what matters.
constexpr int kQualityThreads = 1024;

template <typename T>
__global__ void __launch_bounds__(kQualityThreads) quality_kernel(const T* __restrict__ scores,
                                                                  int F, int Ns, float* R,
                                                                  float* E, float* Q,
                                                                  double* Q64) {
  __shared__ double warp_part[32], team_mass[32], team_ent[32];
  pdl_launch_dependents();  // the next kernel waits for this grid's completion anyway
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, nwarps = blockDim.x >> 5;
  const int W = max(1, nwarps / F), nteams = nwarps / W;
  const int team = warp / W, u = warp % W;
  const long long bl = blockIdx.x;
  const T* s = scores + bl * F * Ns;
  double my_mass = 0.0, my_ent = 0.0;  // this team's frames, in order
  for (int f0 = 0; f0 < F; f0 += nteams) {  // every thread runs the same rounds (barriers)
    const int f = f0 + team;
    const bool active = team < nteams && f < F;
    const T* row = s + (long long)f * Ns;
    // The sum of one value per lane over the team's warps (xor tree, then warps in order).
    auto team_sum = [&](double x) {
      x = warp_sum(x);
      if (lane == 0) warp_part[warp] = x;
      __syncthreads();
      double t = 0.0;
      if (active)
        for (int v = 0; v < W; ++v) t = __dadd_rn(t, warp_part[team * W + v]);
      __syncthreads();  // warp_part is rewritten by the next call
      return t;
    };
    double m = 0.0;
    if (active)
      for (int j = u * 32 + lane; j < Ns; j += W * 32) m = __dadd_rn(m, load_sanitised(row + j));
    const double fm = team_sum(m);
    double e = 0.0;
    if (active && fm > 0.0)
      for (int j = u * 32 + lane; j < Ns; j += W * 32) {
        const double sb = __ddiv_rn(load_sanitised(row + j), fm);
        if (sb > 0.0) e = __dadd_rn(e, __dmul_rn(sb, log(sb)));
      }
    const double fe = team_sum(e);
    if (active) {
      my_mass = __dadd_rn(my_mass, fm);
      my_ent = __dadd_rn(my_ent, fe);
    }
  }
  if (u == 0 && lane == 0 && team < nteams) {
    team_mass[team] = my_mass;
    team_ent[team] = my_ent;
  }
  __syncthreads();
  if (threadIdx.x == 0) {
    double total = 0.0, ent = 0.0;
    for (int t = 0; t < nteams; ++t) {
      total = __dadd_rn(total, team_mass[t]);
      ent = __dadd_rn(ent, team_ent[t]);
    }
    const double norm = Ns > 1 ? __dmul_rn(static_cast<double>(F), log(static_cast<double>(Ns))) : 1.0;
    const double r = __ddiv_rn(total, static_cast<double>(F));
    const double e = __ddiv_rn(-ent, norm);
    const double q = __dmul_rn(r, __dsub_rn(1.0, e));
    if (R) R[bl] = static_cast<float>(r);
    if (E) E[bl] = static_cast<float>(e);
    if (Q) Q[bl] = static_cast<float>(q);
    if (Q64) Q64[bl] = q;
  }
}

// ---- 2. V, V_all and the per-position keys ---------------------------------------------
// Block (tile of TJ positions, sample b), kValuesThreads threads. Dynamic
// shared memory, in this order (values_smem_bytes):
//   double Qs[L]; double vall[F*TJ]; unsigned long long vk[F*TJ];
//   float tile[L][F*TJ]; int order[L].
// The block first stages its tile of the scores (all layers) with independent,
// coalesced loads, before waiting for quality_kernel (PDL: the staging overlaps
// it); the ordered sums over layers then read shared memory. (Summing straight
// from global memory made each of the L + K_layer terms one dependent L2 round
// trip.) The tile holds the scores converted to float, which is exact for
// fp32/fp16/bf16 inputs; sanitising happens on use, as in load_sanitised.
constexpr int kValuesThreads = 256;

inline size_t values_smem_bytes(int L, int F, int TJ) {
  return sizeof(float) * static_cast<size_t>(L) * F * TJ + sizeof(double) * L +
         2 * sizeof(double) * static_cast<size_t>(F) * TJ + sizeof(int) * L;
}

template <typename T>
__global__ void __launch_bounds__(kValuesThreads) values_kernel(const T* __restrict__ scores,
                                                     const double* __restrict__ Q64, int L, int F,
                                                     int Ns, int k_layers, int TJ, double lam,
                                                     unsigned long long* vkey,
                                                     unsigned long long* maxkey,
                                                     unsigned long long* stabkey) {
  extern __shared__ unsigned long long smem_u64[];
  const int P = F * TJ;  // positions (f, j) of this block
  double* Qs = reinterpret_cast<double*>(smem_u64);
  double* vall = Qs + L;
  unsigned long long* vk = reinterpret_cast<unsigned long long*>(vall + P);
  float* tile = reinterpret_cast<float*>(vk + P);
  int* order = reinterpret_cast<int*>(tile + static_cast<size_t>(L) * P);
  __shared__ double tot_core, tot_all;

  const int b = blockIdx.y;
  const int j0 = blockIdx.x * TJ;
  const long long layer_stride = (long long)F * Ns;
  const T* sb = scores + (long long)b * L * layer_stride;
  for (int i = threadIdx.x; i < L * P; i += blockDim.x) {
    const int l = i / P, pidx = i - l * P, f = pidx / TJ, j = j0 + (pidx - f * TJ);
    tile[i] = j < Ns ? to_float(sb[l * layer_stride + (long long)f * Ns + j]) : 0.f;
  }
  pdl_launch_dependents();
  pdl_wait();  // Q64 comes from quality_kernel
  for (int l = threadIdx.x; l < L; l += blockDim.x) Qs[l] = Q64[(long long)b * L + l];
  __syncthreads();
  // Rank of each layer by Q (ties to the lower layer): order[rank] = layer.
  for (int l = threadIdx.x; l < L; l += blockDim.x) {
    int rank = 0;
    for (int m = 0; m < L; ++m) rank += ranks_before(Qs[m], m, Qs[l], l) ? 1 : 0;
    order[rank] = l;
  }
  __syncthreads();
  if (threadIdx.x == 0) {
    double tc = 0.0, ta = 0.0;
    for (int r = 0; r < k_layers; ++r) tc = __dadd_rn(tc, Qs[order[r]]);
    for (int l = 0; l < L; ++l) ta = __dadd_rn(ta, Qs[l]);
    tot_core = tc;
    tot_all = ta;
  }
  __syncthreads();

  const double tc = tot_core, ta = tot_all;
  for (int pidx = threadIdx.x; pidx < P; pidx += blockDim.x) {
    const int f = pidx / TJ, j = j0 + pidx % TJ;
    if (j >= Ns) continue;
    const float* col = tile + pidx;  // layer l at col[l * P]
    auto at = [&](int l) { return sanitised_score(static_cast<double>(col[l * P])); };
    // reference: (q_sel[:, None, None] * s_sel).sum(0) / q_sel.sum(), or s_sel.mean(0)
    double v, va;
    if (tc != 0.0) {
      v = ordered_sum(k_layers, [&](int r) { return __dmul_rn(Qs[order[r]], at(order[r])); });
      v = __ddiv_rn(v, tc);
    } else {
      v = ordered_sum(k_layers, [&](int r) { return at(order[r]); });
      v = __ddiv_rn(v, static_cast<double>(k_layers));
    }
    if (ta != 0.0) {
      va = ordered_sum(L, [&](int l) { return __dmul_rn(Qs[l], at(l)); });
      va = __ddiv_rn(va, ta);
    } else {
      va = ordered_sum(L, [&](int l) { return at(l); });
      va = __ddiv_rn(va, static_cast<double>(L));
    }
    const unsigned long long key = order_key(v);
    vk[pidx] = key;
    vall[pidx] = va;
    vkey[((long long)b * F + f) * Ns + j] = key;
  }
  __syncthreads();
  for (int jl = threadIdx.x; jl < TJ; jl += blockDim.x) {
    const int j = j0 + jl;
    if (j >= Ns) continue;
    unsigned long long mk = 0ull;
    for (int f = 0; f < F; ++f) mk = max(mk, vk[f * TJ + jl]);
    // mu = mean over frames; std = population std, two passes (as the reference).
    const double mu = __ddiv_rn(ordered_sum(F, [&](int f) { return vall[f * TJ + jl]; }),
                                static_cast<double>(F));
    const double m2 = ordered_sum(F, [&](int f) {
      const double dev = __dsub_rn(vall[f * TJ + jl], mu);
      return __dmul_rn(dev, dev);
    });
    const double sd = __dsqrt_rn(__ddiv_rn(m2, static_cast<double>(F)));
    const double cv = mu > 0.0 ? __ddiv_rn(sd, mu) : 0.0;
    const double stab = __ddiv_rn(mu, __dadd_rn(1.0, __dmul_rn(lam, cv)));
    maxkey[(long long)b * Ns + j] = mk;
    stabkey[(long long)b * Ns + j] = order_key(stab);
  }
}

// ---- block-wide exact top-k -------------------------------------------------------------
struct TopKShared {
  unsigned int hist[256];
  unsigned long long part_and[32], part_or[32];
  unsigned int part_cnt[32];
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
  __shared__ unsigned int tie_part[32];
  int run = 0;
  for (int base = 0; base < n; base += bs) {
    const int i = base + tid;
    bool c = i < n && cand(i);
    const unsigned long long u = c ? key(i) : 0ull;
    const bool eq = c && u == tkey;
    const unsigned int bal = __ballot_sync(kFullMask, eq);
    if (lane == 0) tie_part[warp] = __popc(bal);
    __syncthreads();
    int before = run, total = 0;
    for (int w = 0; w < nwarps; ++w) {
      if (w < warp) before += tie_part[w];
      total += tie_part[w];
    }
    before += __popc(bal & ((1u << lane) - 1u));
    if (i < n) store(i, c && (u > tkey || (eq && before < k_rem)));
    run += total;
    __syncthreads();
  }
}

// ---- 3. pool and core tokens of frame f ---------------------------------------------------
// Block (f, b), kRankThreads threads. Dynamic shared memory: Ns bytes (pool
// membership), then, when `stage`, the two key rows (2 * Ns * 8 bytes): the
// radix passes of block_top_k then read shared memory instead of making one L2
// round trip each. Without `stage` (very large Ns) they read global memory.
constexpr int kRankThreads = 512;

inline size_t core_smem_bytes(int Ns, bool stage) {
  return (stage ? 2 * sizeof(unsigned long long) * static_cast<size_t>(Ns) : 0) +
         static_cast<size_t>(Ns);
}

__global__ void __launch_bounds__(kRankThreads) core_kernel(const unsigned long long* __restrict__ vkey,
                                                            const unsigned long long* __restrict__ maxkey,
                                                            int F, int Ns, int core, int anchors,
                                                            bool stage, uint8_t* core_flags) {
  extern __shared__ unsigned long long core_smem[];
  __shared__ TopKShared s;
  const int f = blockIdx.x, b = blockIdx.y;
  pdl_launch_dependents();
  pdl_wait();  // vkey / maxkey come from values_kernel
  const unsigned long long* mk = maxkey + (long long)b * Ns;
  const unsigned long long* vk = vkey + ((long long)b * F + f) * Ns;
  uint8_t* pool;
  if (stage) {
    unsigned long long* smk = core_smem;
    unsigned long long* svk = core_smem + Ns;
    for (int j = threadIdx.x; j < Ns; j += blockDim.x) {
      smk[j] = __ldg(mk + j);
      svk[j] = __ldg(vk + j);
    }
    mk = smk;
    vk = svk;
    pool = reinterpret_cast<uint8_t*>(core_smem + 2 * Ns);
    __syncthreads();
  } else {
    pool = reinterpret_cast<uint8_t*>(core_smem);
  }
  uint8_t* out = core_flags + ((long long)b * F + f) * Ns;
  block_top_k(
      Ns, Ns - anchors, [](int) { return true; }, [&](int j) { return mk[j]; },
      [&](int j, bool sel) { pool[j] = sel ? 1 : 0; }, s);
  __syncthreads();
  block_top_k(
      Ns, core, [&](int j) { return pool[j] != 0; }, [&](int j) { return vk[j]; },
      [&](int j, bool sel) { out[j] = sel ? 1 : 0; }, s);
}

// ---- 4. anchors and the output rows ----------------------------------------------------------
// Block b, kRankThreads threads. Dynamic shared memory: when `stage`, the
// anchor keys (Ns * 8 bytes) and the sample's core flags (F * Ns bytes), then
// free-position and anchor flags (2 * Ns bytes).
inline size_t anchors_smem_bytes(int F, int Ns, bool stage) {
  return (stage ? (sizeof(unsigned long long) + static_cast<size_t>(F)) * Ns : 0) +
         2 * static_cast<size_t>(Ns);
}

__global__ void __launch_bounds__(kRankThreads) anchors_kernel(const unsigned long long* __restrict__ stabkey,
                                                               const uint8_t* __restrict__ core_flags,
                                                               int F, int Ns, int anchors, int kept,
                                                               bool stage, long long* out) {
  extern __shared__ unsigned long long anchor_smem[];
  __shared__ TopKShared s;
  const int b = blockIdx.x;
  pdl_launch_dependents();
  pdl_wait();  // stabkey from values_kernel, core flags from core_kernel
  const unsigned long long* sk = stabkey + (long long)b * Ns;
  const uint8_t* cf = core_flags + (long long)b * F * Ns;
  uint8_t* flags;
  if (stage) {
    unsigned long long* ssk = anchor_smem;
    uint8_t* scf = reinterpret_cast<uint8_t*>(anchor_smem + Ns);
    for (int j = threadIdx.x; j < Ns; j += blockDim.x) ssk[j] = __ldg(sk + j);
    for (int i = threadIdx.x; i < F * Ns; i += blockDim.x) scf[i] = cf[i];
    sk = ssk;
    cf = scf;
    flags = scf + static_cast<size_t>(F) * Ns;
    __syncthreads();
  } else {
    flags = reinterpret_cast<uint8_t*>(anchor_smem);
  }
  uint8_t* is_free = flags;
  uint8_t* is_anchor = flags + Ns;
  for (int j = threadIdx.x; j < Ns; j += blockDim.x) {
    uint8_t taken = 0;
    for (int f = 0; f < F; ++f) taken |= cf[(long long)f * Ns + j];
    is_free[j] = taken ? 0 : 1;
  }
  __syncthreads();
  block_top_k(
      Ns, anchors, [&](int j) { return is_free[j] != 0; }, [&](int j) { return sk[j]; },
      [&](int j, bool sel) { is_anchor[j] = sel ? 1 : 0; }, s);
  __syncthreads();
  // Frame f keeps core(f) | anchors, emitted in ascending order by a ballot scan.
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, nwarps = blockDim.x >> 5;
  for (int f = warp; f < F; f += nwarps) {
    const uint8_t* c = cf + (long long)f * Ns;
    long long* row = out + ((long long)b * F + f) * kept;
    int run = 0;
    for (int base = 0; base < Ns; base += 32) {
      const int j = base + lane;
      const bool keep = j < Ns && (c[j] || is_anchor[j]);
      const unsigned int bal = __ballot_sync(kFullMask, keep);
      const int pos = run + __popc(bal & ((1u << lane) - 1u));
      if (keep && pos < kept) row[pos] = j;
      run += __popc(bal);
    }
    // Never leave a slot unwritten (cannot happen: |core(f)| + |anchors| == kept).
    for (int pos = run + lane; pos < kept; pos += 32) row[pos] = -1;
  }
}

}  // namespace cuda
}  // namespace sparse_wam_rt
