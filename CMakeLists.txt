# sparse_wam_rt: one shared library (`sparse_wam_rt/_C`) holding the op schemas,
# the C++ CPU kernels and, when available, the CUDA kernels.
#
# torch is taken from the interpreter that runs the build (pip install
# --no-build-isolation); torch's own CMake package is not used, which keeps its
# CUDA probing (toolkit root, GPU arch detection, nvrtc look-ups) out of the way.
cmake_minimum_required(VERSION 3.24)
project(sparse_wam_rt LANGUAGES CXX)

set(SPARSE_WAM_RT_CUDA "AUTO" CACHE STRING "Build the CUDA kernels: AUTO, ON or OFF")
set_property(CACHE SPARSE_WAM_RT_CUDA PROPERTY STRINGS AUTO ON OFF)
set(SPARSE_WAM_RT_CUDA_ARCHITECTURES "90" CACHE STRING "CUDA architectures to build for")

find_package(Python COMPONENTS Interpreter Development.Module REQUIRED)

execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
"import os, torch, torch.utils.cpp_extension as ce
print(','.join(ce.include_paths()))
print(os.path.join(os.path.dirname(torch.__file__), 'lib'))
print(int(torch._C._GLIBCXX_USE_CXX11_ABI))
print(torch.version.cuda or '')
print(torch.__version__)"
  OUTPUT_VARIABLE _torch_info OUTPUT_STRIP_TRAILING_WHITESPACE
  RESULT_VARIABLE _torch_rc)
if(NOT _torch_rc EQUAL 0)
  message(FATAL_ERROR "sparse_wam_rt: cannot import torch with ${Python_EXECUTABLE}. "
                      "Install torch first and build with `pip install --no-build-isolation .`")
endif()
string(REPLACE "\n" ";" _torch_info "${_torch_info}")
list(GET _torch_info 0 _torch_includes_raw)
list(GET _torch_info 1 TORCH_LIB_DIR)
list(GET _torch_info 2 TORCH_CXX11_ABI)
list(LENGTH _torch_info _n)
set(TORCH_CUDA_VERSION "")
if(_n GREATER 4)
  list(GET _torch_info 3 TORCH_CUDA_VERSION)
  list(GET _torch_info 4 TORCH_VERSION)
else()
  list(GET _torch_info 3 TORCH_VERSION)
endif()
string(REPLACE "," ";" TORCH_INCLUDE_DIRS "${_torch_includes_raw}")
message(STATUS "sparse_wam_rt: torch ${TORCH_VERSION} (CUDA '${TORCH_CUDA_VERSION}') at ${TORCH_LIB_DIR}")

# ---- CUDA: AUTO builds it when torch is a CUDA build and nvcc is found. -------
set(_with_cuda OFF)
if(NOT SPARSE_WAM_RT_CUDA STREQUAL "OFF")
  include(CheckLanguage)
  check_language(CUDA)
  if(TORCH_CUDA_VERSION AND CMAKE_CUDA_COMPILER)
    set(_with_cuda ON)
  elseif(SPARSE_WAM_RT_CUDA STREQUAL "ON")
    message(FATAL_ERROR "sparse_wam_rt: SPARSE_WAM_RT_CUDA=ON but "
      "torch CUDA version='${TORCH_CUDA_VERSION}' (empty: CPU-only torch) and "
      "nvcc='${CMAKE_CUDA_COMPILER}' (empty: not found). Install a CUDA build of torch and "
      "the CUDA toolkit, or build with SPARSE_WAM_RT_CUDA=OFF.")
  else()
    message(STATUS "sparse_wam_rt: CUDA kernels skipped (torch CUDA '${TORCH_CUDA_VERSION}', "
                   "nvcc '${CMAKE_CUDA_COMPILER}')")
  endif()
endif()

if(_with_cuda)
  # CMake < 3.26 does not know nvcc's C++20 flag.
  if(NOT DEFINED CMAKE_CUDA20_STANDARD_COMPILE_OPTION)
    set(CMAKE_CUDA20_STANDARD_COMPILE_OPTION "-std=c++20")
    set(CMAKE_CUDA20_EXTENSION_COMPILE_OPTION "-std=c++20")
  endif()
  set(CMAKE_CUDA_ARCHITECTURES ${SPARSE_WAM_RT_CUDA_ARCHITECTURES})
  enable_language(CUDA)
  find_package(CUDAToolkit REQUIRED)
endif()

file(GLOB _cpu_sources CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/csrc/cpu/*.cpp)
set(_sources ${CMAKE_CURRENT_SOURCE_DIR}/csrc/registration.cpp ${_cpu_sources})
if(_with_cuda)
  file(GLOB _cuda_sources CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/csrc/cuda/*.cu)
  list(APPEND _sources ${_cuda_sources})
endif()

Python_add_library(_C MODULE WITH_SOABI ${_sources})
set_target_properties(_C PROPERTIES
  CXX_STANDARD 20 CXX_STANDARD_REQUIRED ON
  CUDA_STANDARD 20 CUDA_STANDARD_REQUIRED ON
  BUILD_RPATH "${TORCH_LIB_DIR}"
  INSTALL_RPATH "$ORIGIN/../torch/lib")
target_include_directories(_C PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/csrc)
target_include_directories(_C SYSTEM PRIVATE ${TORCH_INCLUDE_DIRS})
target_compile_definitions(_C PRIVATE _GLIBCXX_USE_CXX11_ABI=${TORCH_CXX11_ABI})
# No FMA contraction: selection must round like the reference, term by term.
target_compile_options(_C PRIVATE $<$<COMPILE_LANGUAGE:CXX>:-O3 -Wall -Wno-unused-function -ffp-contract=off>)
target_link_directories(_C PRIVATE ${TORCH_LIB_DIR})
target_link_libraries(_C PRIVATE c10 torch_cpu)

find_package(OpenMP)
if(OpenMP_CXX_FOUND)
  # at::parallel_for runs on torch's OpenMP pool; the flag makes its inline
  # template use it instead of falling back to a serial loop.
  target_link_libraries(_C PRIVATE OpenMP::OpenMP_CXX)
endif()

if(_with_cuda)
  target_compile_definitions(_C PRIVATE SPARSE_WAM_RT_WITH_CUDA USE_CUDA)
  target_compile_options(_C PRIVATE
    $<$<COMPILE_LANGUAGE:CUDA>:-O3 -lineinfo --expt-relaxed-constexpr>)
  target_link_libraries(_C PRIVATE c10_cuda torch_cuda CUDA::cudart)
endif()

install(TARGETS _C LIBRARY DESTINATION sparse_wam_rt)
