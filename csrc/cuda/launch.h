// Host-side helpers shared by the CUDA launch files (scores.cu, selection.cu,
// packing.cu): device guard, current stream, multiprocessor count. Light
// headers only (no torch/extension.h, no ATen/cuda/CUDAContext.h).
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_runtime.h>

#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <utility>

namespace sparse_wam_rt {
namespace cuda {

inline void check_cuda_tensor(const char* name, const at::Tensor& t) {
  TORCH_CHECK(t.is_cuda(), name, " must be a CUDA tensor, got device ", t.device());
}

// A device attribute of `device`, read once per device (no stream work, so
// it is safe during graph capture); `fallback` where it cannot be read.
template <cudaDeviceAttr Attr>
int device_attribute(int device, int fallback) {
  static int cached[64] = {0};
  if (device < 0 || device >= 64) return fallback;
  if (cached[device] == 0) {
    int n = 0;
    C10_CUDA_CHECK(cudaDeviceGetAttribute(&n, Attr, device));
    cached[device] = n > 0 ? n : fallback;
  }
  return cached[device];
}

// Multiprocessor count of `device`.
inline int sm_count(int device) {
  return device_attribute<cudaDevAttrMultiProcessorCount>(device, 132);
}

// Dynamic shared memory one block may use on `device` (opt-in maximum).
inline size_t max_dynamic_smem(int device) {
  return static_cast<size_t>(
      device_attribute<cudaDevAttrMaxSharedMemoryPerBlockOptin>(device, 48 * 1024));
}

// Whether launch_dependent overlaps a kernel with its predecessor: on unless
// the environment sets SPARSE_WAM_RT_PDL=0 (read once per process). Off, each
// kernel starts after the previous one has finished, so a profiler shows each
// kernel's own duration rather than spans that include the wait in pdl_wait().
inline bool programmatic_launch_enabled() {
  static const bool enabled = [] {
    const char* v = std::getenv("SPARSE_WAM_RT_PDL");
    return v == nullptr || std::strcmp(v, "0") != 0;
  }();
  return enabled;
}

// Launches `kernel` on `stream` with programmatic stream serialization: it may
// start while the previous kernel in the stream is still running, and must
// call pdl_wait() (common.cuh) before it reads that kernel's output (where
// the launch is not programmatic, pdl_wait() returns at once). Works under
// CUDA-graph capture (the edge becomes a programmatic dependency).
// `overlap` false launches it plainly (for an edge where overlapping measured
// slower); SPARSE_WAM_RT_PDL=0 turns every overlap off.
template <typename... Params, typename... Args>
void launch_dependent(bool overlap, void (*kernel)(Params...), dim3 grid, dim3 block, size_t smem,
                      cudaStream_t stream, Args&&... args) {
  cudaLaunchAttribute attr[1];
  attr[0].id = cudaLaunchAttributeProgrammaticStreamSerialization;
  attr[0].val.programmaticStreamSerializationAllowed = overlap && programmatic_launch_enabled() ? 1 : 0;
  cudaLaunchConfig_t config{};
  config.gridDim = grid;
  config.blockDim = block;
  config.dynamicSmemBytes = smem;
  config.stream = stream;
  config.attrs = attr;
  config.numAttrs = 1;
  C10_CUDA_CHECK(cudaLaunchKernelEx(&config, kernel, std::forward<Args>(args)...));
}

// Lets `kernel` use `smem` bytes of dynamic shared memory on `device` where
// that is more than the default 48 KiB (a host-side attribute: no stream
// work). The cap is raised to the device's maximum, not to this call's size:
// it is a per-function setting, and two host threads launching the kernel
// with different sizes must not lower it between the other's set and launch.
template <typename Kernel>
void allow_dynamic_smem(Kernel kernel, size_t smem, int device) {
  if (smem > 48 * 1024)
    C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                        static_cast<int>(max_dynamic_smem(device))));
}

inline bool aligned16(const void* p) { return (reinterpret_cast<uintptr_t>(p) & 15u) == 0; }

inline unsigned int ceil_div(long long a, long long b) {
  return static_cast<unsigned int>((a + b - 1) / b);
}

}  // namespace cuda
}  // namespace sparse_wam_rt
