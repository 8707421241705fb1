// The ranking rule every backend follows (ALGORITHM.md section 3), framework-free
// so that CPU and CUDA code share it: larger key first, equal keys to the smaller
// index, NaN ranks as -infinity.
#pragma once

#include <cmath>

#if defined(__CUDACC__)
#define SWR_HOST_DEVICE __host__ __device__ __forceinline__
#else
#define SWR_HOST_DEVICE inline
#endif

namespace sparse_wam_rt {

// NaN -> -inf, so that a NaN key ties with -inf and never beats a number.
SWR_HOST_DEVICE double rank_key(double key) { return key != key ? -INFINITY : key; }

// True when (key_a, index_a) ranks strictly before (key_b, index_b).
SWR_HOST_DEVICE bool ranks_before(double key_a, long long index_a, double key_b,
                                  long long index_b) {
  key_a = rank_key(key_a);
  key_b = rank_key(key_b);
  return key_a > key_b || (key_a == key_b && index_a < index_b);
}

// A score as selection sees it: negative or non-finite entries carry no mass.
SWR_HOST_DEVICE double sanitised_score(double s) {
  return (s > 0.0 && s < INFINITY) ? s : 0.0;
}

}  // namespace sparse_wam_rt
