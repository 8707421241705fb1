// CPU kernels of pack_tokens and scatter_merge (functional and in place): row
// gathers and scatters of (B, N, D) tensors, any float dtype, int32 or int64
// indices. Indices are range-checked (and, for the scatters, checked distinct
// per row) before any row is touched.
#include <ATen/core/Tensor.h>
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstring>
#include <vector>

#include "checks.h"
#include "ops.h"

namespace sparse_wam_rt {
namespace {

template <typename index_t>
void check_rows_in_range(const at::Tensor& index, int64_t rows) {
  const index_t* ip = index.data_ptr<index_t>();
  for (int64_t i = 0; i < index.numel(); ++i)
    TORCH_CHECK(ip[i] >= 0 && ip[i] < rows, "index[", i / index.size(1), ", ", i % index.size(1),
                "] = ", static_cast<int64_t>(ip[i]), " is outside [0, ", rows, ")");
}

// A repeated target row would race in the parallel copies of the in-place
// merge and leave the functional merge's row to the order of its writes; the
// CPU checks for it always (one pass over the index; the functional merge in
// its source map), the GPU where the wrapper's check_index asks.
constexpr const char* kRepeatedIndex = "index must hold distinct values in each row; row ";

template <typename index_t>
void check_rows_distinct(const at::Tensor& index, int64_t rows) {
  const index_t* ip = index.data_ptr<index_t>();
  const int64_t B = index.size(0), M = index.size(1);
  std::vector<char> hit(rows);
  for (int64_t b = 0; b < B; ++b) {
    std::fill(hit.begin(), hit.end(), 0);
    for (int64_t m = 0; m < M; ++m) {
      char& h = hit[ip[b * M + m]];
      TORCH_CHECK(!h, kRepeatedIndex, b, " repeats ", static_cast<int64_t>(ip[b * M + m]));
      h = 1;
    }
  }
}

// Copies rows src[b, from(b, m)] -> dst[b, to(b, m)] for every (b, m); src and
// dst are contiguous (B, *, D) buffers of `row_bytes` per row.
template <typename index_t, typename From, typename To>
void copy_rows(const char* src, int64_t src_rows, char* dst, int64_t dst_rows, int64_t B, int64_t M,
               int64_t row_bytes, From from, To to) {
  at::parallel_for(0, B * M, 64, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const int64_t b = i / M, m = i % M;
      std::memcpy(dst + (b * dst_rows + to(b, m)) * row_bytes,
                  src + (b * src_rows + from(b, m)) * row_bytes, row_bytes);
    }
  });
}

}  // namespace

at::Tensor pack_tokens_cpu(const at::Tensor& x, const at::Tensor& index) {
  check_pack_args(x, index);
  const at::Tensor src = x.contiguous();
  const at::Tensor idx = index.contiguous();
  const int64_t B = x.size(0), N = x.size(1), D = x.size(2), M = index.size(1);
  at::Tensor out = at::empty({B, M, D}, x.options());
  const int64_t row_bytes = D * x.element_size();
  AT_DISPATCH_INDEX_TYPES(idx.scalar_type(), "pack_tokens_cpu", [&] {
    check_rows_in_range<index_t>(idx, N);
    const index_t* ip = idx.data_ptr<index_t>();
    copy_rows<index_t>(
        static_cast<const char*>(src.data_ptr()), N, static_cast<char*>(out.data_ptr()), M, B, M,
        row_bytes, [&](int64_t b, int64_t m) { return static_cast<int64_t>(ip[b * M + m]); },
        [](int64_t, int64_t m) { return m; });
  });
  return out;
}

at::Tensor scatter_merge_cpu(const at::Tensor& packed, const at::Tensor& cached,
                             const at::Tensor& index) {
  check_merge_args(packed, cached, index);
  const at::Tensor src = packed.contiguous();
  const at::Tensor old = cached.contiguous();
  const at::Tensor idx = index.contiguous();
  const int64_t B = cached.size(0), N = cached.size(1), D = cached.size(2), M = index.size(1);
  at::Tensor out = at::empty({B, N, D}, cached.options());
  const int64_t row_bytes = D * cached.element_size();
  // One pass over the output: each row comes from packed (if some m maps to
  // it) or from cached, so every output byte is written exactly once.
  std::vector<int64_t> source(B * N, -1);
  AT_DISPATCH_INDEX_TYPES(idx.scalar_type(), "scatter_merge_cpu", [&] {
    check_rows_in_range<index_t>(idx, N);
    const index_t* ip = idx.data_ptr<index_t>();
    // The source map is the distinctness check too: a second source for a row is a repeat.
    for (int64_t b = 0; b < B; ++b)
      for (int64_t m = 0; m < M; ++m) {
        int64_t& from = source[b * N + ip[b * M + m]];
        TORCH_CHECK(from < 0, kRepeatedIndex, b, " repeats ", static_cast<int64_t>(ip[b * M + m]));
        from = m;
      }
  });
  const char* packed_rows = static_cast<const char*>(src.data_ptr());
  const char* cached_rows = static_cast<const char*>(old.data_ptr());
  char* out_rows = static_cast<char*>(out.data_ptr());
  at::parallel_for(0, B * N, 64, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const int64_t b = i / N, m = source[i];
      const char* from = m >= 0 ? packed_rows + (b * M + m) * row_bytes : cached_rows + i * row_bytes;
      std::memcpy(out_rows + i * row_bytes, from, row_bytes);
    }
  });
  return out;
}

void scatter_merge_inplace_cpu(const at::Tensor& packed, const at::Tensor& cached,
                               const at::Tensor& index) {
  const MergeSources in = check_merge_inplace_args(packed, cached, index);
  const at::Tensor src = in.packed.contiguous();
  const at::Tensor idx = in.index.contiguous();
  const int64_t B = cached.size(0), N = cached.size(1), M = index.size(1);
  // A contiguous cached takes the rows straight into its memory; any other is
  // written through its own strides below (only the M kept rows move: a
  // contiguous copy written back would move all N, and, where cached's rows
  // overlap in memory, write stale rows over merged ones).
  const bool contiguous = cached.is_contiguous();
  const int64_t row_bytes = cached.size(2) * cached.element_size();
  AT_DISPATCH_INDEX_TYPES(idx.scalar_type(), "scatter_merge_inplace_cpu", [&] {
    check_rows_in_range<index_t>(idx, N);
    check_rows_distinct<index_t>(idx, N);
    const index_t* ip = idx.data_ptr<index_t>();
    if (!contiguous) return;
    copy_rows<index_t>(
        static_cast<const char*>(src.data_ptr()), M, static_cast<char*>(cached.data_ptr()), N, B, M,
        row_bytes, [](int64_t, int64_t m) { return m; },
        [&](int64_t b, int64_t m) { return static_cast<int64_t>(ip[b * M + m]); });
  });
  if (!contiguous)
    cached.scatter_(1, idx.to(at::kLong).unsqueeze(-1).expand({B, M, cached.size(2)}), src);
}

}  // namespace sparse_wam_rt
