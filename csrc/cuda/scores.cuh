// action_future_scores on the GPU (ALGORITHM.md section 1), framework-free.
//
//   q    (B, Nh, H, d)      bf16 / fp16 / fp32, element strides q_s*, stride(d) = 1
//   k    (B, Nkv, F*Ns, d)  same dtype, element strides k_s*, stride(d) = 1
//   lse  (B, Nh, H)         float32, contiguous
//   alpha (F, G)            float32, contiguous
//   vis  (H, F*Ns)          bool (one byte each), contiguous, or null
//   out  (B, F, Ns)         float32, contiguous
//
//   out[b,f,j] = 1/Nh sum_h sum_g alpha[f,g]
//                * exp(scale <q[b,h,f*G+g], k[b,h/R,f*Ns+j]> - lse[b,h,f*G+g]),  R = Nh/Nkv
//
// One block per (key tile, frame f, sample b). Its warps form a WK x KS grid:
// warp (wk, ks) takes kv heads wk, wk+WK, ... and the ks-th slice of the key
// tile, NR rounds of KPW keys each. Every key of the tile is read once (per kv
// head, from HBM) against the R*G queries that read that kv head in frame f:
// logits, exp, alpha weighting and the sums over heads and queries stay in
// registers and shared memory, and only the (B, F, Ns) result is written. Each
// warp adds its per-key partial sums into its own shared-memory row, in a
// fixed order, and the rows are summed in wk order at the end: no atomics, the
// result is deterministic.
//
// Two inner engines:
//  * scores_mma_kernel (bf16/fp16): tensor-core mma.sync m16n8k16, fp32
//    accumulation. Fragments are loaded straight from global memory with
//    16-byte loads: the head dimension is permuted identically for queries and
//    keys (a dot product does not care about the order of d), so that each
//    lane's 8 contiguous elements are exactly its fragment registers of two
//    k-steps. Queries (16 rows of the kv group: heads x group queries) sit in
//    registers for a whole kv head; keys stream through once.
//  * scores_simt_kernel (fp32, or any dtype as a fallback): one key per lane,
//    FFMA dot products against 16 query rows at a time (uniform loads).
#pragma once

#include "common.cuh"

namespace sparse_wam_rt {
namespace cuda {

struct ScoreParams {
  const void* q;
  const void* k;
  const float* lse;
  const float* alpha;
  const uint8_t* vis;
  float* out;
  long long q_sb, q_sh, q_sl;  // element strides of q (b, head, query); d stride is 1
  long long k_sb, k_sh, k_sl;  // element strides of k (b, kv head, key)
  int B, Nh, Nkv, H, d, F, G, Ns;
  int R;     // Nh / Nkv: query heads per kv head
  int rows;  // R * G: query rows per (kv head, frame)
  float scale_log2e;
  // launch shape (see choose_score_launch in scores.cu)
  int WK, KS, NR, TK;
};

// Query row r (0 <= r < rows) of kv head kv in frame f -> (head h, query index in H).
__device__ __forceinline__ void row_to_query(const ScoreParams& p, int kv, int r, int f, int& h,
                                             int& qi) {
  h = kv * p.R + r / p.G;
  qi = f * p.G + r % p.G;
}

// ---- tensor-core engine -----------------------------------------------------------

template <typename T>
__device__ __forceinline__ void mma_16816(float (&c)[4], uint32_t a0, uint32_t a1, uint32_t a2,
                                          uint32_t a3, uint32_t b0, uint32_t b1);
template <>
__device__ __forceinline__ void mma_16816<__nv_bfloat16>(float (&c)[4], uint32_t a0, uint32_t a1,
                                                         uint32_t a2, uint32_t a3, uint32_t b0,
                                                         uint32_t b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, "
      "{%8,%9}, {%0,%1,%2,%3};"
      : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
      : "r"(a0), "r"(a1), "r"(a2), "r"(a3), "r"(b0), "r"(b1));
}
template <>
__device__ __forceinline__ void mma_16816<__half>(float (&c)[4], uint32_t a0, uint32_t a1,
                                                  uint32_t a2, uint32_t a3, uint32_t b0,
                                                  uint32_t b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, "
      "{%8,%9}, {%0,%1,%2,%3};"
      : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
      : "r"(a0), "r"(a1), "r"(a2), "r"(a3), "r"(b0), "r"(b1));
}

// 8 consecutive 16-bit elements at p, of which the first `n` (0..8) are real,
// the rest zero. VEC: p is 16-byte aligned and n is 0 or 8.
template <bool VEC, bool STREAM>
__device__ __forceinline__ uint4 load8_16bit(const uint16_t* p, int n) {
  if (VEC) {
    if (n <= 0) return make_uint4(0u, 0u, 0u, 0u);
    return STREAM ? ld_stream_v4(p) : ld_nc_v4(p);
  } else {
    uint32_t w[4] = {0u, 0u, 0u, 0u};
#pragma unroll
    for (int e = 0; e < 8; ++e)
      if (e < n) w[e >> 1] |= static_cast<uint32_t>(__ldg(p + e)) << (16 * (e & 1));
    return make_uint4(w[0], w[1], w[2], w[3]);
  }
}

// NCHUNK: head dim handled in chunks of 32 (d <= 32*NCHUNK); NT n-tiles of 8
// keys per warp round (KPW = 8*NT keys).
// MAXT: the block size the kernel is compiled for, MINB: the blocks of MAXT
// threads an SM must hold at once (registers per thread follow from both).
template <typename T, int NCHUNK, int NT, bool VEC, int MAXT, int MINB = 1>
__global__ void __launch_bounds__(MAXT, MINB) scores_mma_kernel(const ScoreParams p) {
  extern __shared__ float part[];  // [WK][TK]
  constexpr int KPW = 8 * NT;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  const int wk = warp % p.WK, ks = warp / p.WK;
  const int f = blockIdx.y, b = blockIdx.z;
  const int j_block = blockIdx.x * p.TK;  // frame-local index of the tile's first key
  for (int i = threadIdx.x; i < p.WK * p.TK; i += blockDim.x) part[i] = 0.f;
  __syncthreads();

  const int gid = lane >> 2, tig = lane & 3;  // mma groupID / thread-in-group
  const int FNs = p.F * p.Ns;
  const int mtiles = (p.rows + 15) >> 4;
  const int warp_keys = p.NR * KPW;
  const int j_warp = j_block + ks * warp_keys;
  const uint16_t* qg = static_cast<const uint16_t*>(p.q) + b * p.q_sb;
  const uint16_t* kg = static_cast<const uint16_t*>(p.k) + b * p.k_sb + (long long)f * p.Ns * p.k_sl;
  float* my_part = part + wk * p.TK + ks * warp_keys;

  if (j_warp < p.Ns) {
    for (int kv = wk; kv < p.Nkv; kv += p.WK) {
      const uint16_t* kh = kg + kv * p.k_sh;
      for (int mt = 0; mt < mtiles; ++mt) {
        // A fragments and per-row epilogue constants for rows gid and gid+8.
        uint4 qa[2][NCHUNK];
        float lse2[2], w[2];
        bool live[2];  // rows past p.rows pad the tile: their zero queries meet an inf key as NaN
        const uint8_t* vrow[2];
#pragma unroll
        for (int hf = 0; hf < 2; ++hf) {
          const int r = mt * 16 + gid + 8 * hf;
          const bool valid = r < p.rows;
          live[hf] = valid;
          int h = 0, qi = 0;
          if (valid) row_to_query(p, kv, r, f, h, qi);
          const uint16_t* qrow = qg + h * p.q_sh + qi * p.q_sl;
#pragma unroll
          for (int c = 0; c < NCHUNK; ++c) {
            const int d0 = 32 * c + 8 * tig;
            qa[hf][c] = load8_16bit<VEC, false>(qrow + d0, valid ? min(8, p.d - d0) : 0);
          }
          lse2[hf] = valid ? p.lse[((long long)b * p.Nh + h) * p.H + qi] * 1.4426950408889634f : 0.f;
          w[hf] = valid ? p.alpha[qi] : 0.f;  // alpha is (F, G) contiguous: alpha[f*G+g] = alpha[qi]
          vrow[hf] = (valid && p.vis) ? p.vis + (long long)qi * FNs + (long long)f * p.Ns : nullptr;
        }
        for (int rd = 0; rd < p.NR; ++rd) {
          const int jr = j_warp + rd * KPW;  // first key of this round (frame-local)
          if (jr >= p.Ns) break;
          uint4 kb[NT][NCHUNK];
#pragma unroll
          for (int nt = 0; nt < NT; ++nt) {
            const int jk = jr + nt * 8 + gid;
            const bool kvalid = jk < p.Ns;
            const uint16_t* krow = kh + (long long)(kvalid ? jk : 0) * p.k_sl;
#pragma unroll
            for (int c = 0; c < NCHUNK; ++c) {
              const int d0 = 32 * c + 8 * tig;
              kb[nt][c] = load8_16bit<VEC, true>(krow + d0, kvalid ? min(8, p.d - d0) : 0);
            }
          }
          float acc[NT][4];
#pragma unroll
          for (int nt = 0; nt < NT; ++nt) {
            acc[nt][0] = acc[nt][1] = acc[nt][2] = acc[nt][3] = 0.f;
#pragma unroll
            for (int c = 0; c < NCHUNK; ++c) {
              mma_16816<T>(acc[nt], qa[0][c].x, qa[1][c].x, qa[0][c].y, qa[1][c].y, kb[nt][c].x,
                           kb[nt][c].y);
              mma_16816<T>(acc[nt], qa[0][c].z, qa[1][c].z, qa[0][c].w, qa[1][c].w, kb[nt][c].z,
                           kb[nt][c].w);
            }
          }
          // Epilogue: weighted probabilities, summed over this lane's two rows,
          // then over the 8 row groups of the warp (lanes with equal tig).
#pragma unroll
          for (int nt = 0; nt < NT; ++nt) {
            float col[2];
#pragma unroll
            for (int e = 0; e < 2; ++e) {
              const int jc = jr + nt * 8 + 2 * tig + e;
              // A padding row adds nothing, whatever its accumulator holds (0 * inf
              // keys is NaN): selected away, not multiplied by its zero weight.
              float v0 = live[0] ? w[0] * exp2f(fmaf(acc[nt][e], p.scale_log2e, -lse2[0])) : 0.f;
              float v1 = live[1] ? w[1] * exp2f(fmaf(acc[nt][2 + e], p.scale_log2e, -lse2[1])) : 0.f;
              if (p.vis) {
                const bool in = jc < p.Ns;
                v0 = (vrow[0] && in && vrow[0][jc]) ? v0 : 0.f;
                v1 = (vrow[1] && in && vrow[1][jc]) ? v1 : 0.f;
              }
              col[e] = v0 + v1;
            }
#pragma unroll
            for (int e = 0; e < 2; ++e) {
              col[e] += __shfl_xor_sync(kFullMask, col[e], 4);
              col[e] += __shfl_xor_sync(kFullMask, col[e], 8);
              col[e] += __shfl_xor_sync(kFullMask, col[e], 16);
            }
            if (gid == 0) {
              float* dst = my_part + rd * KPW + nt * 8 + 2 * tig;
              dst[0] += col[0];
              dst[1] += col[1];
            }
          }
        }
      }
    }
  }
  __syncthreads();
  const float inv_div = static_cast<float>(p.Nh);
  for (int jl = threadIdx.x; jl < p.TK; jl += blockDim.x) {
    const int j = j_block + jl;
    if (j >= p.Ns) continue;
    float s = 0.f;
    for (int i = 0; i < p.WK; ++i) s += part[i * p.TK + jl];
    p.out[((long long)b * p.F + f) * p.Ns + j] = s / inv_div;
  }
}

// ---- CUDA-core engine (fp32, and the general fallback) -------------------------------

template <typename T, bool VEC>
struct SimtLoad;
// 4 consecutive elements as floats; VEC: 16-byte (fp32) / 8-byte (16-bit) aligned.
template <bool VEC>
struct SimtLoad<float, VEC> {
  static __device__ __forceinline__ float4 get(const float* p, int n) {
    if (VEC && n >= 4) return __ldg(reinterpret_cast<const float4*>(p));
    float v[4] = {0.f, 0.f, 0.f, 0.f};
#pragma unroll
    for (int e = 0; e < 4; ++e)
      if (e < n) v[e] = __ldg(p + e);
    return make_float4(v[0], v[1], v[2], v[3]);
  }
};
template <typename T16, bool VEC>
struct SimtLoad16 {
  static __device__ __forceinline__ float4 get(const T16* p, int n) {
    if (VEC && n >= 4) {
      const uint2 u = __ldg(reinterpret_cast<const uint2*>(p));
      T16 h[4];
      memcpy(h, &u, sizeof(u));
      return make_float4(to_float(h[0]), to_float(h[1]), to_float(h[2]), to_float(h[3]));
    }
    float v[4] = {0.f, 0.f, 0.f, 0.f};
#pragma unroll
    for (int e = 0; e < 4; ++e)
      if (e < n) v[e] = to_float(p[e]);
    return make_float4(v[0], v[1], v[2], v[3]);
  }
};
template <bool VEC>
struct SimtLoad<__half, VEC> : SimtLoad16<__half, VEC> {};
template <bool VEC>
struct SimtLoad<__nv_bfloat16, VEC> : SimtLoad16<__nv_bfloat16, VEC> {};

constexpr int kSimtRows = 16;  // query rows per pass over a key
constexpr int kSimtKPW = 32;   // keys per warp round (one per lane)
constexpr int kSimtMaxThreads = 256;

template <typename T, bool VEC>
__global__ void __launch_bounds__(kSimtMaxThreads) scores_simt_kernel(const ScoreParams p) {
  extern __shared__ float part[];  // [WK][TK]
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  const int wk = warp % p.WK, ks = warp / p.WK;
  const int f = blockIdx.y, b = blockIdx.z;
  const int j_block = blockIdx.x * p.TK;
  for (int i = threadIdx.x; i < p.WK * p.TK; i += blockDim.x) part[i] = 0.f;
  __syncthreads();

  const int FNs = p.F * p.Ns;
  const int warp_keys = p.NR * kSimtKPW;
  const int j_warp = j_block + ks * warp_keys;
  const T* qg = static_cast<const T*>(p.q) + b * p.q_sb;
  const T* kg = static_cast<const T*>(p.k) + b * p.k_sb + (long long)f * p.Ns * p.k_sl;
  float* my_part = part + wk * p.TK + ks * warp_keys;

  if (j_warp < p.Ns) {
    for (int kv = wk; kv < p.Nkv; kv += p.WK) {
      const T* kh = kg + kv * p.k_sh;
      for (int r0 = 0; r0 < p.rows; r0 += kSimtRows) {
        int qoff[kSimtRows];  // element offsets within sample b (the launcher checks they fit)
        float lse2[kSimtRows], w[kSimtRows];
        int qidx[kSimtRows];
#pragma unroll
        for (int i = 0; i < kSimtRows; ++i) {
          const int r = r0 + i;
          int h = 0, qi = 0;
          const bool valid = r < p.rows;
          if (valid) row_to_query(p, kv, r, f, h, qi);
          qoff[i] = static_cast<int>(h * p.q_sh + qi * p.q_sl);
          lse2[i] = valid ? p.lse[((long long)b * p.Nh + h) * p.H + qi] * 1.4426950408889634f : 0.f;
          w[i] = valid ? p.alpha[qi] : 0.f;
          qidx[i] = valid ? qi : -1;
        }
        for (int rd = 0; rd < p.NR; ++rd) {
          const int jr = j_warp + rd * kSimtKPW;
          if (jr >= p.Ns) break;
          const int j = jr + lane;
          const bool kvalid = j < p.Ns;
          const T* krow = kh + (long long)(kvalid ? j : 0) * p.k_sl;
          float dot[kSimtRows];
#pragma unroll
          for (int i = 0; i < kSimtRows; ++i) dot[i] = 0.f;
          for (int d0 = 0; d0 < p.d; d0 += 4) {
            const int n = min(4, p.d - d0);
            const float4 kv4 = SimtLoad<T, VEC>::get(krow + d0, kvalid ? n : 0);
#pragma unroll
            for (int i = 0; i < kSimtRows; ++i) {
              if (qidx[i] < 0) continue;
              const float4 q4 = SimtLoad<T, VEC>::get(qg + qoff[i] + d0, n);
              dot[i] = fmaf(q4.x, kv4.x, dot[i]);
              dot[i] = fmaf(q4.y, kv4.y, dot[i]);
              dot[i] = fmaf(q4.z, kv4.z, dot[i]);
              dot[i] = fmaf(q4.w, kv4.w, dot[i]);
            }
          }
          float s = 0.f;
#pragma unroll
          for (int i = 0; i < kSimtRows; ++i) {
            if (qidx[i] < 0) continue;
            float v = w[i] * exp2f(fmaf(dot[i], p.scale_log2e, -lse2[i]));
            if (p.vis && !(kvalid && p.vis[(long long)qidx[i] * FNs + (long long)f * p.Ns + j]))
              v = 0.f;
            s += v;
          }
          my_part[rd * kSimtKPW + lane] += s;
        }
      }
    }
  }
  __syncthreads();
  const float inv_div = static_cast<float>(p.Nh);
  for (int jl = threadIdx.x; jl < p.TK; jl += blockDim.x) {
    const int j = j_block + jl;
    if (j >= p.Ns) continue;
    float s = 0.f;
    for (int i = 0; i < p.WK; ++i) s += part[i * p.TK + jl];
    p.out[((long long)b * p.F + f) * p.Ns + j] = s / inv_div;
  }
}

}  // namespace cuda
}  // namespace sparse_wam_rt
